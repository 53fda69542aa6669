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

TASKS = "pendulum_swingup,cartpole_swingup,reacher_easy,cheetah_run"


def prepare_all(envs_: dict, episodes: int, random_episodes: int, keys: dict, steps: dict):
    """In one thread per task: compile its planner program and its initial states, and play the random
    episodes (compile included; not timed for the table). Returns ({task: planner compile seconds},
    {task: (random returns, seconds)}, wall seconds)."""
    import jax

    from ddpg_jax.control import costs
    from ddpg_jax.host import planner

    seconds: dict[str, float] = {}
    random: dict[str, tuple] = {}
    errors: dict[str, BaseException] = {}

    def one(task):
        try:
            env = envs_[task]
            plan_key, random_key = keys[task]
            t = time.perf_counter()
            x0 = planner.initial_states(env.model)(jax.random.split(plan_key, episodes))
            planner.compiled_episodes(env, costs.settings_for(task), steps[task], x0.shape, x0.dtype)
            seconds[task] = time.perf_counter() - t
            t = time.perf_counter()
            returns = planner.random_returns(env, random_episodes, random_key, steps[task])
            random[task] = (returns, time.perf_counter() - t)
        except BaseException as err:  # noqa: BLE001 - re-raised in the main thread
            errors[task] = err

    t = time.perf_counter()
    threads = [threading.Thread(target=one, args=(task,)) for task in envs_]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    if errors:
        task, err = next(iter(errors.items()))
        raise RuntimeError(f"preparing the planner of {task} failed") from err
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
    args = p.parse_args(argv)
    if args.tiny:
        args.tasks = "pendulum_swingup" if args.tasks == p.get_default("tasks") else args.tasks
        args.episodes, args.random_episodes, args.steps = 2, 4, args.steps or 8

    import jax
    import mujoco
    import numpy as np

    import envs
    from ddpg_jax.control import costs
    from ddpg_jax.host import planner
    from ddpg_jax.host.rundir import write_json

    tasks = [t for t in args.tasks.split(",") if t]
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
        "seed": args.seed,
    }
    rows = Rows(args.json, meta, hide=("returns", "settings"))
    compile_s, randoms, meta["compile_wall_s"] = prepare_all(
        envs_, args.episodes, args.random_episodes, keys, steps
    )
    print(f"compiled {len(tasks)} planner programs in {meta['compile_wall_s']:.1f} s (parallel)", flush=True)
    for task in tasks:
        env, settings = envs_[task], costs.settings_for(task)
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
            "episode_steps": steps[task],
            "horizon_s": settings.horizon_seconds,
            "horizon_steps": settings.horizon(env.spec.dt),
            "iterations_per_step": settings.iterations_per_step,
            "episodes": args.episodes,
            "planner_mean": float(np.mean(returns)),
            "planner_std": float(np.std(returns)),
            "random_mean": float(np.mean(rand)),
            "random_std": float(np.std(rand)),
            "random_episodes": args.random_episodes,
            "compile_s": compile_s[task],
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
        if args.anchors:
            timing = {"compile_seconds": row["compile_s"], "run_seconds": run_s}
            record = planner.anchor_record(env, settings, steps[task], returns, timing, rand, random_s)
            args.anchors.mkdir(parents=True, exist_ok=True)
            write_json(
                args.anchors / f"{task}.json", {"format": planner.ANCHORS_FORMAT, "tasks": {task: record}}
            )
    head = [
        "task",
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


if __name__ == "__main__":
    sys.exit(main())
