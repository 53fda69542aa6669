"""A run's task, loaded only when a program has to be traced.

Loading a task — Playground's or Brax's import, the MJCF parsed, the MJX model built — costs 0.7 s
on a 2-core CPU and several seconds on a GPU host, and a warm start that takes every program from
the program cache (`host.program_cache`) needs none of it: the programs' keys need only the
task's origin (`envs.origin`) and its `EnvSpec`. So the first run of a config records those two in
the cache (`<key>.task`, keyed like a program by the config and everything that changes code), and
a later run gets a `Deferred` task: its `spec` and `origin` from the record, the real env built
on first use of anything else (a trace calls `reset` or `step`; the model-based plug-in reads
`model`). Built late, it is checked against the record: a mismatch is an error, never a silent run.

Only tasks built by the driver's own `make_env` are recorded (a test or a user that substitutes
another builder gets the built env every time), and only tasks with an origin (`envs.origin`).

The registry's names are recorded the same way (`names`): listing them imports Playground and
Brax (~2 s of `ddpg-jax envs` on a 2-core CPU), a record made by the same sources and versions
does not.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from typing import Any

import jax

import envs
from ddpg_jax.config import Config
from ddpg_jax.host.logger import say
from ddpg_jax.host.program_cache import ProgramCache, config_part, program_key, source_hash, versions


def task_key(cfg: Config) -> str:
    """The record's key: the config as the programs' keys see it (so a config's programs and its
    task are found together), with the sources, versions and device of `program_key`."""
    return program_key("task", {"config": config_part(cfg)})


def make(cfg: Config, cache: ProgramCache, build: Callable[[Config], Any], *, record: bool) -> Any:
    """The env of `cfg`: a `Deferred` one when `cache` holds its record, else `build(cfg)` (recorded
    when `record` — `build` is the driver's own — and the env has an origin)."""
    if cache.enabled and record:
        stored = cache.load_task(task_key(cfg))
        if stored is not None:
            return Deferred(cfg, *stored, build=build)
    env = build(cfg)
    made = envs.origin(env)
    if cache.enabled and record and made is not None:
        cache.store_task(task_key(cfg), made, env.spec)
    return env


def names(cache: ProgramCache) -> list[str]:
    """`envs.names()`, its built-in part from `cache`'s record when one was made by the same source
    files and package versions (Playground's and Brax's lists change only with those), else listed
    (importing both) and recorded. Keyed without the device: listing starts no backend."""
    part = {"record": "names", "sources": source_hash(), "versions": versions()}
    key = hashlib.sha256(json.dumps(part, sort_keys=True).encode()).hexdigest()
    builtin = cache.load_names(key)
    if builtin is None:
        builtin = sorted(envs.registry.builtin_names())
        cache.store_names(key, builtin)
    return envs.names(builtin)


def origin(env: Any) -> dict[str, Any] | None:
    """`envs.origin` of a built env, or the recorded origin of a deferred one."""
    return env.origin if isinstance(env, Deferred) else envs.origin(env)


class Deferred:
    """`build(cfg)`, built on first use of anything but `spec` and `origin` (see the module doc)."""

    def __init__(self, cfg: Config, origin: dict[str, Any], spec: envs.EnvSpec, *, build: Callable):
        self.cfg, self.origin, self.spec = cfg, origin, spec
        self._build, self._env = build, None

    @property
    def loaded(self) -> bool:
        return self._env is not None

    @property
    def env(self) -> Any:
        """The real env (built now if it was not)."""
        if self._env is None:
            t = time.perf_counter()
            # First use is mostly inside a program's trace: built there, the model's arrays
            # (`mjx.put_model`) would be that trace's tracers, kept by the env and leaked into every
            # later trace (session 34: `jax.export` of the next program failed on them). Built
            # eagerly, they are concrete arrays, as from a task built before any trace.
            with jax.ensure_compile_time_eval():
                env = self._build(self.cfg)
            if env.spec != self.spec or envs.origin(env) != self.origin:
                raise RuntimeError(
                    f"{self.cfg.env}: the program cache's record of this task differs from the task "
                    f"({self.spec} != {env.spec}); clear it with `ddpg-jax cache clear`"
                )
            self._env = env
            say(f"{self.cfg.env}: loaded the task ({time.perf_counter() - t:.1f} s)")
        return self._env

    def reset(self, key):
        return self.env.reset(key)

    def step(self, state, action):
        return self.env.step(state, action)

    def __getattr__(self, name: str) -> Any:  # model, render, …: the real env's
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.env, name)
