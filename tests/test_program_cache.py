"""The program cache (`host.program_cache`): a second identical run traces nothing and gives the same
bits; every key part misses when changed; a corrupt entry warns and is recompiled; the switch off;
`cache info` / `cache clear`; two processes filling the same entries at once.

Runs are tiny pendulum_swingup runs through the CLI, each cache in a directory of its own."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from ddpg_jax import cli
from ddpg_jax.config import Config, MBConfig
from ddpg_jax.host import program_cache, programs, task

TINY = [
    "num_envs=4",
    "batch_size=32",
    "eval_every=128",
    "warmup_steps=64",
    "replay_capacity=4096",
    "eval_episodes=2",
    "episode_length=50",
    "actor_hidden=32,32",
    "critic_hidden=32,32",
    "updates_per_step=1",
]
ARGV = ["train", "--env", "pendulum_swingup", "--total-steps", "320", "--no-progress"]
ARGV += [x for item in TINY for x in ("--set", item)]
CLOCKS = ("charts/SPS", "charts/wall_seconds")


@pytest.fixture
def lowerings(monkeypatch):
    """The names of the programs traced (none when all come from the cache)."""
    seen: list[str] = []
    export = programs._export

    def counted(name, *args):
        seen.append(name)
        return export(name, *args)

    monkeypatch.setattr(programs, "_export", counted)
    return seen


def train(out: Path, capsys, *extra: str) -> tuple[list[dict], str]:
    assert cli.main([*ARGV, "--out", str(out), *extra]) == 0
    err = capsys.readouterr().err
    return strip((out / "metrics.jsonl").read_text().splitlines()), err


def strip(lines: list[str]) -> list[dict]:
    return [{k: v for k, v in json.loads(t).items() if k not in CLOCKS} for t in lines]


@pytest.fixture(scope="module")
def cold(tmp_path_factory):
    """One cold run into a fresh cache: (its cache directory, its metrics, its stderr)."""
    root = tmp_path_factory.mktemp("cold")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DDPG_JAX_CACHE", str(root / "cache"))
        assert cli.main([*ARGV, "--out", str(root / "run")]) == 0
    return root / "cache", strip((root / "run" / "metrics.jsonl").read_text().splitlines())


@pytest.fixture
def cache_dir(cold, tmp_path, monkeypatch):
    """A copy of the cold run's cache, as this test's $DDPG_JAX_CACHE."""
    root = tmp_path / "cache"
    shutil.copytree(cold[0], root)
    monkeypatch.setenv("DDPG_JAX_CACHE", str(root))
    return root


def test_a_second_run_loads_every_program_and_equals_the_first(tmp_path, cold, cache_dir, lowerings, capsys):
    runs = program_cache.info(cache_dir)["last_runs"]
    assert runs[-1]["misses"] == list(programs.NAMES) and runs[-1]["hits"] == []  # the cold run
    assert len(list((cache_dir / "programs").glob("*.prog"))) == 4
    second, err = train(tmp_path / "b", capsys)
    assert lowerings == []  # nothing traced
    assert len(list((cache_dir / "programs").glob("*.task"))) == 1  # the task's spec, recorded cold
    assert "loaded the task" not in err  # nor the task built: its spec came from the record
    for name in programs.NAMES:
        assert f"pendulum_swingup: {name} loaded from the program cache" in err
    assert second == cold[1]  # bitwise, every metric of every chunk
    runs = program_cache.info(cache_dir)["last_runs"]
    assert runs[-1]["hits"] == list(programs.NAMES) and runs[-1]["misses"] == []


def test_a_longer_run_loads_the_programs_of_a_shorter_one(tmp_path, cold, cache_dir, lowerings, capsys):
    """total_steps (like checkpoint_every and keep_checkpoints) is read by the host only: not in
    the key. The longer run's first chunks are the shorter run's, bit for bit."""
    assert cli.main([*ARGV, "--out", str(tmp_path / "long"), "--total-steps", "640"]) == 0
    assert lowerings == []
    longer = strip((tmp_path / "long" / "metrics.jsonl").read_text().splitlines())
    assert len(longer) > len(cold[1]) and longer[: len(cold[1])] == cold[1]


def test_the_switch(cache_dir, monkeypatch):
    """--no-program-cache reaches the driver, and a disabled cache neither loads nor stores."""
    seen = {}

    def stand_in(*args, **kwargs):
        seen.update(kwargs)
        raise KeyboardInterrupt  # only the arguments matter

    monkeypatch.setattr(cli.training, "train_run", stand_in)
    with pytest.raises(KeyboardInterrupt):
        cli.cmd_train(cli.Train(env="pendulum_swingup", no_program_cache=True))
    assert seen["program_cache"] is False
    off = program_cache.ProgramCache(cache_dir / "programs", enabled=False)
    entry = sorted((cache_dir / "programs").glob("*.prog"))[0]
    assert off.load("init", entry.stem) is None and off.hits == off.misses == []
    before = sorted(p.name for p in (cache_dir / "programs").iterdir())
    off.store("new", None, None, None)
    off.record("run")
    assert sorted(p.name for p in (cache_dir / "programs").iterdir()) == before


def test_a_corrupt_entry_warns_and_is_traced_again(tmp_path, cold, cache_dir, lowerings, capsys, monkeypatch):
    waits: list[bool] = []  # whether each run's compiles all end before init runs

    class Recorded(programs._Compiler):
        def __init__(self, workers, wait_all=False):
            waits.append(wait_all)
            super().__init__(workers, wait_all)

    monkeypatch.setattr(programs, "_Compiler", Recorded)
    victim = sorted((cache_dir / "programs").glob("*.prog"))[0]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])  # cut short, as by a crash
    second, err = train(tmp_path / "b", capsys)
    warnings = [line for line in err.splitlines() if "warning: program cache entry" in line]
    assert len(warnings) == 1 and victim.name in warnings[0] and "checksum" in warnings[0]
    assert len(lowerings) == 1  # that one program, traced again and rewritten
    assert "pendulum_swingup: loaded the task" in err  # built for the trace, after the record
    assert second == cold[1]
    lowerings.clear()
    train(tmp_path / "c", capsys)
    assert lowerings == []
    # a program traced: all compiled (XLA autotuning alone) before init runs; all loaded: overlapped
    assert waits == [True, False]


def test_a_task_record_stands_in_for_the_task_until_it_is_used(tmp_path):
    """`host.task`: the first run of a config builds and records its task; a later one gets the
    record (spec, origin) and builds the task only when something else is asked of it; a record
    that disagrees with the built task is an error; another builder's tasks are never recorded."""
    cache, cfg, built = program_cache.ProgramCache(tmp_path), Config(env="pendulum_swingup"), []

    def build(c):
        built.append(c.env)
        return envs.make(c.env)

    env = task.make(cfg, cache, build, record=True)
    later = task.make(cfg, cache, build, record=True)
    assert not isinstance(env, task.Deferred) and isinstance(later, task.Deferred) and len(built) == 1
    assert later.spec == env.spec and task.origin(later) == envs.origin(env) and not later.loaded
    assert later.model is env.model and later.loaded and len(built) == 2  # built on first use
    other = dataclasses.replace(cfg, batch_size=7)
    assert not isinstance(task.make(other, cache, build, record=False), task.Deferred)
    assert not isinstance(task.make(other, cache, build, record=False), task.Deferred)  # not recorded
    cache.store_task(task.task_key(cfg), envs.origin(env), dataclasses.replace(env.spec, obs_dim=4))
    with pytest.raises(RuntimeError, match="cache clear"):
        task.make(cfg, cache, build, record=True).reset(jax.random.key(0))


def test_a_task_record_first_used_inside_a_trace_builds_concrete_arrays(tmp_path, monkeypatch):
    """A recorded task is built on first use, mostly inside a program's trace (a program missed the
    cache: a truncated entry, a new run width). Its model's arrays must be concrete there, not that
    trace's tracers kept by the env: in session 34 they leaked into the next trace and `jax.export`
    of a paper-preset sweep's evaluation failed ("Too many leaves for PyTreeDef")."""
    cache, cfg = program_cache.ProgramCache(tmp_path), Config(env="pendulum_swingup")
    build = lambda c: envs.make(c.env)  # noqa: E731
    task.make(cfg, cache, build, record=True)
    monkeypatch.setattr(envs.registry, "_cache", {})  # built afresh, not the first build again
    later = task.make(cfg, cache, build, record=True)
    assert isinstance(later, task.Deferred) and not later.loaded
    jax.jit(lambda key: later.reset(key).obs).lower(jax.random.key(0))  # first use: inside a trace
    arrays = jax.tree.leaves(later.env.physics.mjx_model)

    def concrete(x):
        try:
            return np.asarray(x) is not None
        except jax.errors.TracerArrayConversionError:  # the trace's, kept by the env
            return False

    assert len(arrays) > 100 and all(concrete(x) for x in arrays)
    assert later.reset(jax.random.key(1)).obs.shape == (later.spec.obs_dim,)  # and usable outside it


def test_the_listing_of_task_names_is_recorded_and_keyed_by_sources_and_versions(tmp_path, monkeypatch):
    """`ddpg-jax envs`: the first listing imports the simulators' lists and records them; a later
    one reads the record (Playground and Brax not asked); a changed version or source misses."""
    cache, asked = program_cache.ProgramCache(tmp_path), []
    real = envs.registry.builtin_names

    def counted():
        asked.append(1)
        return real()

    monkeypatch.setattr(envs.registry, "builtin_names", counted)
    first = task.names(cache)
    assert first == envs.names() and len(asked) == 2  # listed (and listed again for the check)
    assert {"cartpole_swingup", "playground/CheetahRun", "brax/hopper"} <= set(first)
    assert len(list(tmp_path.glob("*.names"))) == 1
    asked.clear()
    assert task.names(cache) == first and asked == []  # from the record
    monkeypatch.setattr(task, "versions", lambda: {"playground": "0.0.0"})
    assert task.names(cache) == first and asked == [1]  # another version: listed again
    monkeypatch.setattr(task, "source_hash", lambda: "an edited source file")
    assert task.names(cache) == first and asked == [1, 1]
    assert len(list(tmp_path.glob("*.names"))) == 3


def test_every_key_part_changes_the_key(monkeypatch):
    cfg, mb = Config(env="pendulum_swingup"), MBConfig()
    keys = jnp.stack([jax.random.key(0)] * 2)
    parts = {
        "config": program_cache.describe(cfg),
        "model_based": program_cache.describe(None),
        "task": {"name": "pendulum_swingup", "overrides": (), "x64": False, "episode_length": None},
        "spec": {"obs_dim": 3},
        "inputs": program_cache.describe((keys, jnp.zeros((2,)))),
        "sharding": "None",
    }
    base = program_cache.program_key("chunk", parts)
    assert program_cache.program_key("chunk", parts) == base  # deterministic
    changed = {
        "config": program_cache.describe(dataclasses.replace(cfg, batch_size=65)),
        "model_based": program_cache.describe(mb),
        "task": {**parts["task"], "episode_length": 50},
        "spec": {"obs_dim": 4},
        "inputs": program_cache.describe((jnp.stack([jax.random.key(0)] * 3), jnp.zeros((3,)))),
        "sharding": "NamedSharding(runs)",
    }
    seen = {base, program_cache.program_key("warmup", parts)}
    for k, v in changed.items():
        seen.add(program_cache.program_key("chunk", {**parts, k: v}))
    monkeypatch.setattr(program_cache, "source_hash", lambda: "an edited source file")
    seen.add(program_cache.program_key("chunk", parts))
    monkeypatch.undo()
    monkeypatch.setattr(program_cache, "versions", lambda: {"jax": "0.0.0"})
    seen.add(program_cache.program_key("chunk", parts))
    monkeypatch.undo()
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_fast_math=true")
    seen.add(program_cache.program_key("chunk", parts))
    monkeypatch.undo()
    monkeypatch.setattr(program_cache, "device_fingerprint", lambda: {"kind": "NVIDIA H100", "count": 1})
    seen.add(program_cache.program_key("chunk", parts))
    assert len(seen) == 2 + len(changed) + 4


def test_cache_info_and_clear(cache_dir, capsys):
    assert cli.main(["cache", "info"]) == 0
    out = capsys.readouterr().out
    assert f"{cache_dir}: 4 programs" in out and "compiled init, warmup, chunk, evaluate" in out
    assert cli.main(["cache", "clear"]) == 0
    assert "removed" in capsys.readouterr().out
    assert not list((cache_dir / "programs").glob("*.prog"))


WRITER = """
import sys
from ddpg_jax.host import program_cache
cache = program_cache.ProgramCache(sys.argv[1])
exported = program_cache.ProgramCache(sys.argv[1]).load("x", "source")[0]
for _ in range(int(sys.argv[2])):
    cache.store("shared", exported, None, None)
"""


def test_two_processes_fill_the_same_entry_at_once(tmp_path, cache_dir):
    """Two processes store the same entry 20 times each, at once: one whole file is left (it passes
    its checksum and loads), and no temporary file."""
    directory = cache_dir / "programs"
    shutil.copy(sorted(directory.glob("*.prog"))[0], directory / "source.prog")
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", WRITER, str(directory), "20"], env=env, stderr=subprocess.PIPE
        )
        for _ in range(2)
    ]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err.decode()[-2000:]
    assert not list(directory.glob("*.tmp"))
    loaded = program_cache.ProgramCache(directory).load("shared", "shared")
    assert (
        loaded is not None
        and loaded[0].serialize() == program_cache.ProgramCache(directory).load("s", "source")[0].serialize()
    )


class _Lowered:
    """A stand-in for a lowered program: `compile()` returns a callable naming it, after `gate` opens."""

    def __init__(self, name: str, gate=None, fail: bool = False):
        self.name, self.gate, self.fail = name, gate, fail

    def compile(self):
        if self.gate is not None:
            assert self.gate.wait(30)
        if self.fail:
            raise RuntimeError(f"{self.name} failed to compile")
        return lambda *args: (self.name, args)


def test_each_program_waits_for_its_own_compile_only(monkeypatch):
    """init runs while the chunk still compiles; a program that failed to compile raises at its call."""
    import threading
    import time

    gate = threading.Event()
    compiler = programs._Compiler(3)
    for lowered in (_Lowered("init"), _Lowered("chunk", gate), _Lowered("evaluate", fail=True)):
        compiler.submit(lowered)
    init, chunk, evaluate = compiler.results()
    assert init(1, 2) == ("init", (1, 2))
    assert not chunk.job.done()  # still compiling: init did not wait for it
    with pytest.raises(RuntimeError, match="evaluate failed to compile"):
        evaluate()
    opened = time.perf_counter()
    gate.set()
    assert chunk(3) == ("chunk", (3,)) and init.wait() < opened <= chunk.wait()  # when each was compiled
    compiler.close()
    # DDPG_JAX_WAIT_ALL=1 (the benchmarks' baseline): results() returns once every program is compiled
    monkeypatch.setenv("DDPG_JAX_WAIT_ALL", "1")
    gate = threading.Event()
    compiler = programs._Compiler(2)
    compiler.submit(_Lowered("init"))
    compiler.submit(_Lowered("chunk", gate))
    threading.Timer(0.3, gate.set).start()
    t = time.perf_counter()
    pending = compiler.results()
    assert time.perf_counter() - t >= 0.25 and all(isinstance(p.job, tuple) for p in pending)
    compiler.close()
    # DDPG_JAX_SERIAL_COMPILE=1: each compiled in this thread, at submit
    monkeypatch.setenv("DDPG_JAX_SERIAL_COMPILE", "1")
    compiler = programs._Compiler(1)
    compiler.submit(_Lowered("init"))
    assert isinstance(compiler.pending[0].job, tuple) and compiler.results()[0]() == ("init", ())


def test_the_chunk_goes_right_after_init_when_traced_and_first_when_loaded():
    """The chunk, the longest to compile and to load, starts before the warm-up is traced or lowered."""
    three, four = programs.NAMES[:3], programs.NAMES
    assert programs._order(three, traced=["warmup"]) == ["init", "chunk", "warmup"]
    assert programs._order(four, traced=list(four)) == ["init", "chunk", "warmup", "evaluate"]
    assert programs._order(four, traced=[]) == ["chunk", "init", "warmup", "evaluate"]
    assert programs._order(three, traced=[]) == ["chunk", "init", "warmup"]
