"""iLQG planner on the true model (issue #6): return and compute time per control step, per task.

For each task, `ddpg_jax.host.planner`'s receding-horizon iLQR (the task's `costs.SETTINGS`) plays
`--episodes` full episodes together (vmapped, one program), and a uniform random policy plays
`--random-episodes`: the two anchors of the normalised score. The planner programs of all tasks
compile first, in parallel threads (XLA compiles on the host's cores; tracing holds the GIL), then
run one after another, so that each task's run time is its own. Per task we report

- ``compile_s``: that task's tracing + lowering + compiling, measured in its thread (the threads
  overlap, so the sum exceeds ``compile_wall_s``, the wall time of the compile phase);
- ``run_s``: wall seconds of the episodes' run (one call of the compiled program; ``--repeats``
  calls give the median);
- ``ms_per_control_step`` = run_s / episode steps (all episodes advance together) and
  ``episodes_per_s`` = episodes / run_s;
- the planner's and the random policy's return (mean, std, per episode).

The random episodes play in the task's thread after its compile (``random_s`` includes their
compile). ``--lock PATH`` shares a card with other jobs: each task's timed part (its planner runs)
holds an exclusive `flock` on PATH, so nothing else holding that lock (for example a training job
started under the same lock) runs beside it, while the compiles need no lock.
``--anchors DIR`` also writes `DIR/<task>.json` in `ddpg-jax plan`'s anchors format (what
`ddpg-jax score --anchors DIR` reads). ``--tiny`` runs the pendulum for a few steps on a CPU.

Episodes longer than a process may run (walker_walk and hopper_stand in a ten-minute GPU call):
``--state DIR --segment-steps N --max-seconds S`` plays them in segments of N control steps, each
saved to DIR/<task>.npz, and goes on from there in the next process (`planner.plan_segmented`);
the process that ends the episodes writes the row's returns and the anchors.

Settings compared (issue #23): ``--variant TASK:NAME:FIELD=VALUE,...`` (repeatable) plays TASK with
its `costs.SETTINGS` changed in those `PlanSettings` fields (``TASK:NAME:`` alone: unchanged), one
row per variant; ``--compare`` plays the variants of `COMPARE` (the iLQR baseline and the sampling
settings of benchmarks/planner_sampling_cpu.md), e.g. full episodes on a GPU::

    python -m experiments.bench.planner --compare --episodes 8 --json planner_sampling.json

Anchors (``--anchors``) are written for the unchanged settings only.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import statistics
import sys
import threading
import time
from pathlib import Path

from experiments.bench.common import Rows

TASKS = "pendulum_swingup,cartpole_swingup,reacher_easy,cheetah_run,walker_walk,hopper_stand"
_PURE = "iterations_per_step=0,initial_iterations=0"  # sampling MPC alone: no iLQR compiled
COMPARE = (
    "reacher_easy:ilqr:sampling_iterations=0",
    "reacher_easy:shipped:",
    "reacher_easy:mppi2x64:sampling_iterations=2,samples=64," + _PURE,
    "cheetah_run:ilqr:sampling_iterations=0",
    "cheetah_run:shipped:",
    "cheetah_run:mppi2x64:sampling_iterations=2,samples=64,sampling_std=0.5," + _PURE,
    "cheetah_run:mppi2x64k4:sampling_iterations=2,samples=64,sampling_std=0.5,noise_knots=4," + _PURE,
    "cheetah_run:cem3x64k4:sampling_iterations=3,samples=64,sampling_std=0.5,noise_knots=4,"
    "sampling_method=cem,elites=8," + _PURE,
    "cheetah_run:mppi2x64k4+ilqr:sampling_iterations=2,samples=64,sampling_std=0.5,noise_knots=4",
    "pendulum_swingup:shipped:",
    "pendulum_swingup:mppi1x32+ilqr:sampling_iterations=1,samples=32,sampling_std=0.5",
    "cartpole_swingup:shipped:",
    "cartpole_swingup:ilqr:sampling_iterations=0,horizon_seconds=0.6",
)


def parse_variant(text: str):
    """'TASK:NAME:FIELD=VALUE,...' -> (task, name, {field: value}) with values of the fields' types."""
    import dataclasses

    from ddpg_jax.control import costs

    task, name, fields = (text.split(":", 2) + ["", ""])[:3]
    if not task or not name:
        raise SystemExit(f"--variant {text!r}; expected TASK:NAME:FIELD=VALUE,...")
    types = {f.name: type(f.default) for f in dataclasses.fields(costs.PlanSettings)}
    changes = {}
    for item in filter(None, fields.split(",")):
        field, _, value = item.partition("=")
        if field not in types:
            raise SystemExit(f"--variant {text!r}: unknown field {field!r}; expected one of {sorted(types)}")
        changes[field] = types[field](value)
    return task, name, changes


def prepare_all(envs_: dict, jobs: list, episodes: int, random_episodes: int, keys: dict, steps: dict):
    """In one thread per job (task, variant, settings): compile its planner program and its initial
    states, and (the task's first job) play the random episodes (compile included; not timed for the
    table). Returns ({(task, variant): planner compile seconds}, {task: (random returns, seconds)},
    wall seconds)."""
    import jax

    from ddpg_jax.host import planner

    seconds: dict[tuple, float] = {}
    random: dict[str, tuple] = {}
    errors: dict[tuple, BaseException] = {}
    firsts = {}
    for task, variant, _ in jobs:
        firsts.setdefault(task, variant)

    def one(task, variant, settings):
        try:
            env = envs_[task]
            plan_key, random_key = keys[task]
            t = time.perf_counter()
            x0 = planner.initial_states(env.model)(jax.random.split(plan_key, episodes))
            planner.compiled_episodes(env, settings, steps[task], x0.shape, x0.dtype)
            seconds[task, variant] = time.perf_counter() - t
            if firsts[task] == variant:
                t = time.perf_counter()
                returns = planner.random_returns(env, random_episodes, random_key, steps[task])
                random[task] = (returns, time.perf_counter() - t)
        except BaseException as err:  # noqa: BLE001 - re-raised in the main thread
            errors[task, variant] = err

    t = time.perf_counter()
    threads = [threading.Thread(target=one, args=job) for job in jobs]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    if errors:
        (task, variant), err = next(iter(errors.items()))
        raise RuntimeError(f"preparing the planner of {task} ({variant}) failed") from err
    return seconds, random, time.perf_counter() - t


@contextlib.contextmanager
def exclusive(path: Path | None):
    """Hold an exclusive flock on `path` (no-op for None); returns the seconds spent waiting for it."""
    if path is None:
        yield 0.0
        return
    t = time.perf_counter()
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield time.perf_counter() - t
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test sizes")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--tasks", default=TASKS)
    p.add_argument("--episodes", type=int, default=16, help="planner episodes per task, vmapped")
    p.add_argument("--random-episodes", type=int, default=100)
    p.add_argument("--repeats", type=int, default=1, help="timed calls of the compiled planner")
    p.add_argument("--steps", type=int, default=None, help="control steps (default: the episode)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--anchors", type=Path, default=None, help="also write DIR/<task>.json anchors")
    p.add_argument("--lock", type=Path, default=None, help="flock held during each task's timed part")
    p.add_argument("--variant", action="append", default=[], help="TASK:NAME:FIELD=VALUE,... (repeatable)")
    p.add_argument("--compare", action="store_true", help="play the variants of COMPARE")
    p.add_argument("--state", type=Path, default=None, help="segmented, resumable episodes: DIR/<task>.npz")
    p.add_argument("--segment-steps", type=int, default=100, help="control steps a segment (with --state)")
    p.add_argument("--max-seconds", type=float, default=None, help="this process's time (with --state)")
    args = p.parse_args(argv)
    if args.tiny:
        args.tasks = "pendulum_swingup" if args.tasks == p.get_default("tasks") else args.tasks
        args.episodes, args.random_episodes, args.steps = 2, 4, args.steps or 8

    import dataclasses

    import jax
    import mujoco
    import numpy as np

    import envs
    from ddpg_jax.control import costs
    from ddpg_jax.host import planner

    variants = [parse_variant(v) for v in ([*COMPARE] if args.compare else []) + args.variant]
    if variants:
        tasks = list(dict.fromkeys(task for task, _, _ in variants))
        jobs = [(t, n, dataclasses.replace(costs.settings_for(t), **c)) for t, n, c in variants]
    else:
        tasks = [t for t in args.tasks.split(",") if t]
        jobs = [(t, "default", costs.settings_for(t)) for t in tasks]
    if len({(t, n) for t, n, _ in jobs}) < len(jobs):
        raise SystemExit("two variants of one task share a name")
    envs_ = {t: envs.make(t) for t in tasks}
    keys = {t: jax.random.split(jax.random.key(args.seed)) for t in tasks}  # (planner, random), as `plan`
    steps = {t: args.steps or envs_[t].spec.episode_length for t in tasks}
    meta = {
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "episodes": args.episodes,
        "random_episodes": args.random_episodes,
        "repeats": args.repeats,
        "tasks": tasks,
        "variants": [f"{t}:{n}" for t, n, _ in jobs],
        "seed": args.seed,
    }
    rows = Rows(args.json, meta, hide=("returns", "settings"))
    if args.state is not None:
        return segmented(args, envs_, jobs, keys, steps, rows)
    compile_s, randoms, meta["compile_wall_s"] = prepare_all(
        envs_, jobs, args.episodes, args.random_episodes, keys, steps
    )
    print(f"compiled {len(jobs)} planner programs in {meta['compile_wall_s']:.1f} s (parallel)", flush=True)
    for task, variant, settings in jobs:
        env = envs_[task]
        runs, returns = [], None
        with exclusive(args.lock) as waited:
            started = time.time()
            for _ in range(args.repeats):
                returns, timing = planner.plan_with_timing(
                    env, args.episodes, keys[task][0], settings, steps[task]
                )
                runs.append(timing["run_seconds"])
            ended = time.time()
        rand, random_s = randoms[task]
        run_s = statistics.median(runs)
        row = {
            "figure": "planner",
            "task": task,
            "variant": variant,
            "episode_steps": steps[task],
            "horizon_s": settings.horizon_seconds,
            "horizon_steps": settings.horizon(env.spec.dt),
            "iterations_per_step": settings.iterations_per_step,
            "sampling": _sampling(settings),
            "episodes": args.episodes,
            "planner_mean": float(np.mean(returns)),
            "planner_std": float(np.std(returns)),
            "random_mean": float(np.mean(rand)),
            "random_std": float(np.std(rand)),
            "random_episodes": args.random_episodes,
            "compile_s": compile_s[task, variant],
            "run_s": run_s,
            "run_s_all": runs,
            "ms_per_control_step": run_s / steps[task] * 1e3,
            "episodes_per_s": args.episodes / run_s,
            "random_s": random_s,
            "lock_wait_s": waited,
            "timed_from_to": [started, ended],  # epoch seconds, to check what overlapped it
            "returns": [float(r) for r in returns],
            "settings": settings.to_json(),
        }
        rows.emit(row)
        if args.anchors and settings == costs.settings_for(task):
            timing = {"compile_seconds": row["compile_s"], "run_seconds": run_s}
            write_anchor(args.anchors, task, env, settings, steps[task], returns, timing, rand, random_s)
    head = [
        "task",
        "variant",
        "sampling",
        "iLQG return",
        "random return",
        "H (steps)",
        "it/step",
        "compile s",
        "ms / step",
        "episodes/s",
    ]
    print("\n| " + " | ".join(head) + " |\n|---|" + "---:|" * (len(head) - 1))
    for r in rows.rows:
        cells = [
            r["task"],
            r["variant"],
            r["sampling"],
            f"{r['planner_mean']:.1f} ± {r['planner_std']:.1f}",
            f"{r['random_mean']:.1f} ± {r['random_std']:.1f}",
            r["horizon_steps"],
            r["iterations_per_step"],
            f"{r['compile_s']:.1f}",
            f"{r['ms_per_control_step']:.2f}",
            f"{r['episodes_per_s']:.3f}",
        ]
        print("| " + " | ".join(map(str, cells)) + " |")
    return 0


def write_anchor(
    directory: Path, task: str, env, settings, steps: int, returns, timing: dict, rand, random_s: float
) -> None:
    """DIR/<task>.json in `ddpg-jax plan`'s anchors format, from the planner's and random returns."""
    from ddpg_jax.host import planner
    from ddpg_jax.host.rundir import write_json

    record = planner.anchor_record(env, settings, steps, returns, timing, rand, random_s)
    directory.mkdir(parents=True, exist_ok=True)
    write_json(directory / f"{task}.json", {"format": planner.ANCHORS_FORMAT, "tasks": {task: record}})


def segmented(args, envs_, jobs, keys, steps, rows) -> int:
    """``--state DIR``: each job's episodes in segments of ``--segment-steps``, going on from
    DIR/<task>.npz where an earlier process stopped; a segment starts only while this process has
    been running less than ``--max-seconds`` minus the last segment's time (the next compile and
    the random episodes are not foreseen: leave them a margin). ``--lock`` is not used here. A row
    per job: the steps done so far and their time per control step; once the episodes end, the
    returns, the random policy's, and (``--anchors``) the anchors file."""
    import numpy as np

    from ddpg_jax.control import costs
    from ddpg_jax.host import planner

    args.state.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for task, variant, settings in jobs:
        env = envs_[task]
        name = task if variant == "default" else f"{task}-{variant}"
        left = None if args.max_seconds is None else args.max_seconds - (time.perf_counter() - t0)
        returns, timing = planner.plan_segmented(
            env,
            args.episodes,
            keys[task][0],
            args.state / f"{name}.npz",
            settings=settings,
            steps=steps[task],
            segment_steps=args.segment_steps,
            max_seconds=left,
        )
        done = timing["done_steps"]
        row = {
            "figure": "planner_segmented",
            "task": task,
            "variant": variant,
            "episode_steps": steps[task],
            "done_steps": done,
            "episodes": args.episodes,
            "compile_s": timing["compile_seconds"],
            "run_s": timing["run_seconds"],
            "ms_per_control_step": timing["run_seconds"] / max(done, 1) * 1e3,
            "sampling": _sampling(settings),
            "settings": settings.to_json(),
        }
        if returns is not None:
            t = time.perf_counter()
            rand = planner.random_returns(env, args.random_episodes, keys[task][1], steps[task])
            random_s = time.perf_counter() - t
            row.update(
                planner_mean=float(np.mean(returns)),
                planner_std=float(np.std(returns)),
                returns=[float(r) for r in returns],
                random_mean=float(np.mean(rand)),
                random_s=random_s,
            )
            if args.anchors and settings == costs.settings_for(task):
                write_anchor(args.anchors, task, env, settings, steps[task], returns, timing, rand, random_s)
        rows.emit(row)
    return 0


def _sampling(settings) -> str:
    """One cell: the sampler of `settings` ("-" when off), e.g. "mppi 2×64 σ0.3 λ0.1 r1"."""
    s = settings
    if s.sampling_iterations == 0:
        return "-"
    scale = f"λ{s.temperature:g}" if s.sampling_method == "mppi" else f"E{s.elites}"
    cost = f" r{s.sampling_reward_weight:g}/c{s.sampling_cost_weight:g}"
    return f"{s.sampling_method} {s.sampling_iterations}×{s.samples} σ{s.sampling_std:g} {scale}{cost}"


if __name__ == "__main__":
    sys.exit(main())
