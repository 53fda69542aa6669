"""GPU figures for the DDPG loop (issue: the compiled training loop).

In one process, on one card:
  1. the physics ceiling — vmapped `env.step` in `lax.scan`, random actions — per task and env count;
  2. the training chunk's throughput (env steps/s and updates/s) for `fast`-preset variants;
  3. time-to-score: wall-clock (compile included) for `ddpg-jax train` with the chosen preset to
     reach an evaluation return threshold.

Prints a table and writes JSON (``--json``). Medians over ``--repeats`` timed calls after a warm-up
call; compile time is reported separately. ``--tiny`` shrinks everything to run on a CPU in CI.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from experiments.bench.common import TINY_RUN, Rows


def timed(fn, *args, repeats: int):
    """(compile seconds, median run seconds) of a jitted fn; blocks on the outputs."""
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(compiled(*args))  # warm-up
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t)
    return compile_s, statistics.median(runs)


def physics_ceiling(task: str, num_envs: int, steps: int, repeats: int) -> dict:
    import envs

    env = envs.make(task)
    act_dim = env.spec.act_dim

    def rollout(key):
        reset_key, act_key = jax.random.split(key)
        states = jax.vmap(env.reset)(jax.random.split(reset_key, num_envs))

        def one(states, k):
            a = jax.random.uniform(k, (num_envs, act_dim), minval=-1.0, maxval=1.0)
            states = jax.vmap(env.step)(states, a)
            return states, jnp.sum(states.reward)

        states, r = jax.lax.scan(one, states, jax.random.split(act_key, steps))
        return jnp.sum(r)

    compile_s, run_s = timed(rollout, jax.random.key(0), repeats=repeats)
    return {
        "figure": "physics",
        "task": task,
        "num_envs": num_envs,
        "steps_per_s": num_envs * steps / run_s,
        "compile_s": compile_s,
    }


def chunk_throughput(task: str, overrides: dict, repeats: int, *, updates: bool = True) -> dict:
    from ddpg_jax.config import validate
    from ddpg_jax.host.driver import make_env
    from ddpg_jax.host.overrides import apply_overrides
    from ddpg_jax.host.presets import make_preset
    from ddpg_jax.train import make_train

    sets = {k: v for k, v in overrides.items() if k != "algo"}
    cfg, hp = make_preset("fast", task, overrides.get("algo", "ddpg"))
    cfg, hp = apply_overrides(cfg, hp, [f"{k}={v}" for k, v in sets.items()])
    validate(cfg, hp)
    env = make_env(cfg)
    trainer = make_train(cfg, env, updates=updates)
    hp = hp.as_arrays()
    state = jax.jit(trainer.warmup)(jax.jit(trainer.init)(jax.random.key(0), hp), hp)
    compile_s, run_s = timed(lambda s: trainer.chunk(s, hp)[1], state, repeats=repeats)
    env_steps = cfg.steps_per_chunk * cfg.num_envs
    return {
        "figure": "chunk" if updates else "collect",
        "task": task,
        **overrides,
        "steps_per_s": env_steps / run_s,
        "updates_per_s": (cfg.steps_per_chunk * cfg.updates_per_step / run_s) if updates else 0.0,
        "compile_s": compile_s,
    }


def time_to_score(task: str, threshold: float, overrides: dict, out: Path, seed: int = 0) -> dict:
    from ddpg_jax.host.driver import train_run
    from ddpg_jax.host.overrides import apply_overrides
    from ddpg_jax.host.presets import make_preset

    cfg, hp = make_preset("fast", task, "ddpg")
    cfg, hp = apply_overrides(cfg, hp, [f"{k}={v}" for k, v in overrides.items()])
    t = time.perf_counter()
    result = train_run(
        cfg, hp, seed=seed, out=out / f"{task}-{seed}", overwrite=True, progress=False, plots=False
    )
    total = time.perf_counter() - t
    lines = [json.loads(x) for x in (out / f"{task}-{seed}" / "metrics.jsonl").read_text().splitlines()]
    hit = next((x for x in lines if x.get("eval/episodic_return", -1e9) >= threshold), None)
    return {
        "figure": "time_to_score",
        "task": task,
        "threshold": threshold,
        **overrides,
        "reached": hit is not None,
        "wall_s_to_score": hit["charts/wall_seconds"] if hit else None,
        "env_steps_to_score": hit.get("eval/step", hit["step"]) if hit else None,  # the policy's step
        "final_return": result.summary["final_eval_return"],
        "best_return": result.summary["best_eval_return"],
        "compile_s": result.summary["compile_seconds"],
        "total_s": total,
        "curve": [
            (
                x.get("eval/step", x["step"]),
                round(x["charts/wall_seconds"], 1),
                round(x["eval/episodic_return"], 1),
            )
            for x in lines
            if "eval/episodic_return" in x  # an inline evaluation is logged only in the chunk it ends in
        ],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test sizes")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--out", type=Path, default=Path("/tmp/ddpg-bench"))
    p.add_argument("--figures", default="physics,chunk,score")
    p.add_argument("--score-tasks", default="cartpole_swingup:800")
    p.add_argument("--score-set", default="", help="comma list KEY=VALUE for the time-to-score runs")
    p.add_argument("--variants", default="", help="semicolon list of comma KEY=VALUE chunk variants")
    p.add_argument(
        "--tasks", default="cartpole_swingup,cheetah_run", help="tasks for physics and chunk figures"
    )
    p.add_argument("--physics-envs", default="1024,4096,16384")
    args = p.parse_args(argv)
    figures = set(args.figures.split(","))
    tiny = args.tiny
    env_counts = [8] if tiny else [int(n) for n in args.physics_envs.split(",")]
    tasks = args.tasks.split(",")
    steps = 10 if tiny else 200

    meta = {"device": str(jax.devices()[0].device_kind), "jax": jax.__version__}

    emit = Rows(args.json, meta, hide=("curve",)).emit

    if "physics" in figures:
        for task in tasks:
            for n in env_counts:
                emit(physics_ceiling(task, n, steps, args.repeats))
    if "chunk" in figures:
        if args.variants:
            variants = [dict(kv.split("=") for kv in v.split(",")) for v in args.variants.split(";")]
        elif tiny:
            variants = [
                {
                    "num_envs": 4,
                    "updates_per_step": 1,
                    "batch_size": 32,
                    "eval_every": 64,
                    "warmup_steps": 64,
                    "replay_capacity": 4096,
                }
            ]
        else:
            variants = [{}]  # the preset itself
        for task in tasks:
            for v in variants:
                emit(chunk_throughput(task, v, args.repeats))
                emit(chunk_throughput(task, v, args.repeats, updates=False))
    if "score" in figures:
        extra = dict(kv.split("=") for kv in args.score_set.split(",") if kv)
        if tiny:
            extra = {**TINY_RUN, **extra}
        for item in args.score_tasks.split(","):
            task, threshold, *seeds = item.split(":")
            for seed in seeds or ["0"]:
                emit(time_to_score(task, float(threshold), extra, args.out, seed=int(seed)))
    print(json.dumps(meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
