"""Task registry: names → lazy factories, with a cache so a task is loaded once per process.

Names: short ids (`SHORT_IDS`), "playground/<Name>" for every Playground DM Control task and
"brax/<name>" for every Brax env but the broken ones. Listing names imports Playground and Brax but
loads no model (`names(builtin)` takes a kept list of `builtin_names()` and imports neither);
`make` loads on first use and caches on (name, overrides, jax_enable_x64) — the last because MJX
bakes the model's float width in when the model is loaded. `episode_length` only changes the spec:
envs that differ in it share one `Model`.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import numbers
from collections.abc import Callable, Iterable
from typing import Any

import jax
import jax.numpy as jnp

from envs.core import Env

# Short id -> Playground task; the DDPG paper's low-dimensional set, in DM Control's naming.
SHORT_IDS = {
    "pendulum_swingup": "PendulumSwingup",
    "cartpole_swingup": "CartpoleSwingup",
    "cartpole_balance": "CartpoleBalance",
    "reacher_easy": "ReacherEasy",
    "reacher_hard": "ReacherHard",
    "cheetah_run": "CheetahRun",
    "walker_walk": "WalkerWalk",
    "hopper_stand": "HopperStand",
    "swimmer6": "SwimmerSwimmer6",
    "finger_spin": "FingerSpin",
}

Factory = Callable[..., Env]  # factory(**overrides) -> Env
_own: dict[str, Factory] = {}


def register(name: str, factory: Factory) -> None:
    """Adds an own task: `make(name, **overrides)` will call `factory(**overrides)`."""
    if name in builtin_names() or name in _own:
        raise ValueError(f"task '{name}' is already registered")
    _own[name] = factory


@functools.cache
def builtin_names() -> frozenset[str]:
    """The names of Playground's and Brax's tasks and the short ids (imports both, loads no model)."""
    from envs import brax as brax_envs
    from envs import playground

    return frozenset(
        list(SHORT_IDS)
        + [f"playground/{t}" for t in playground.task_names()]
        + [f"brax/{n}" for n in brax_envs.env_names()]
    )


def names(builtin: Iterable[str] | None = None) -> list[str]:
    """Every task `make` accepts, sorted. `builtin` stands in for `builtin_names()` when the caller
    kept a list of it, made by the same versions of Playground and Brax (`ddpg-jax envs` does)."""
    return sorted(set(builtin_names() if builtin is None else builtin) | set(_own))


def _factory(name: str) -> Factory:
    from envs import brax as brax_envs
    from envs import playground

    if name in _own:
        return _own[name]
    if name in SHORT_IDS:
        return functools.partial(playground.make, SHORT_IDS[name], name)
    source, _, task = name.partition("/")
    if source == "playground" and task in playground.task_names():
        return functools.partial(playground.make, task, name)
    if source == "brax" and (task in brax_envs.env_names() or task in brax_envs.EXCLUDED):
        return functools.partial(brax_envs.make, task, name)
    close = difflib.get_close_matches(name, names(), n=5, cutoff=0.5)
    hint = f"; did you mean: {', '.join(close)}?" if close else "; see envs.names()"
    raise ValueError(f"unknown task '{name}'{hint}")


def origin(env: Env) -> dict[str, Any] | None:
    """What `make` built `env` from — {"name", "overrides", "x64", "episode_length"} — when its code
    is this package's or a dependency's (built-in tasks, own tasks of `envs/`); None for an object
    `make` did not return, or a task a user registered (`register`) from code of their own. A
    program cache may key on the former; nothing would say what the code of the latter is. An env
    built from another (`derived`, e.g. a pixel env) is the other's origin plus its settings."""
    made = _derived.get(id(env))
    if made is not None and made[0] is env:
        task = origin(made[1])
        return None if task is None else {**task, **made[2]}
    for key, cached in _cache.items():
        if cached is env:
            name = key[0]
            if name in _own and not getattr(_own[name], "__module__", "").startswith("envs."):
                return None
            return {
                "name": name,
                "overrides": key[1],
                "x64": key[2],
                "episode_length": key[3] if len(key) > 3 else None,
            }
    return None


def derived(env: Env, base: Env, **settings: Any) -> Env:
    """Records that `env` was built from `base` with `settings` (JSON-able), for `origin`; returns env."""
    _derived[id(env)] = (env, base, settings)
    return env


def _freeze(value: Any) -> Any:
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, dict):
        return tuple(sorted((k, _freeze(v)) for k, v in value.items()))
    return value


_cache: dict[tuple, Env] = {}
_derived: dict[int, tuple[Env, Env, dict[str, Any]]] = {}  # id(env) -> (env, base, settings): `derived`


def make(name: str, **overrides: Any) -> Env:
    """The `Env` for task `name`, loaded once and cached.

    Args:
        name: one of `names()`.
        **overrides: `episode_length` (env.step calls per episode; changes only the spec, so the
            model and its compiled functions are shared with the default), Playground config keys,
            Brax constructor keywords. Unknown keys raise `ValueError` listing the allowed ones.

    Raises:
        ValueError: unknown name (with close matches), an excluded Brax env, or a bad override.
    """
    factory = _factory(name)
    episode_length = overrides.pop("episode_length", None)
    key = (name, _freeze(overrides), jax.dtypes.canonicalize_dtype(jnp.float64) == jnp.float64)
    if key not in _cache:
        _cache[key] = factory(**overrides)
    env = _cache[key]
    if episode_length is None:
        return env
    integral = isinstance(episode_length, numbers.Integral) and not isinstance(episode_length, bool)
    if not integral or episode_length < 1:
        raise ValueError(f"episode_length must be a positive int, got {episode_length!r}")
    episode_length = int(episode_length)
    if episode_length == env.spec.episode_length:
        return env
    key = (*key, episode_length)
    if key not in _cache:
        spec = dataclasses.replace(env.spec, episode_length=episode_length)
        _cache[key] = dataclasses.replace(env, spec=spec)
    return _cache[key]
