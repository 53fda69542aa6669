"""Recipe search (issue #20): time to score of candidate configs, seeds vmapped in one compile each.

For each candidate — the `fast` preset with a list of `--set` overrides — one process-local program
per phase (init, warm-up, chunk, evaluation), vmapped over `--seeds` seeds, compiled once (compile
time reported apart). Then chunks and evaluations alternate, blocking after each evaluation, until
every seed has reached `--threshold` and been evaluated `--after` more times, or `--max-steps` env
steps per seed, or `--max-seconds` of training. Per seed: env steps and wall seconds (past compile,
evaluations included; the seeds share the card, so a seed's seconds are those of the whole vmapped
sweep at that chunk) to the first evaluation ≥ threshold, the best return, and stability — the
median of its evaluations after that first one, over the threshold (issue #20 asks ≥ 0.9).

Vmapped seeds share the card: where a recipe is physics- or bandwidth-bound, 3 seeds take longer
per chunk than one, so these seconds are an upper bound of a solo run's (used to rank candidates;
`compile_time --score` and `peers` time solo processes).

    python -m experiments.bench.recipe --env cartpole_swingup --threshold 800 \
        --candidate "fast=" --candidate "wide=num_envs=1024,updates_per_step=2,batch_size=4096" \
        --json $OUT/recipe_cartpole.json
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.common import TINY_RUN, Rows
from experiments.bench.compile_time import configure_xla


def parse_candidate(text: str) -> tuple[str, list[str]]:
    """ "NAME=KEY=VALUE,KEY=VALUE" -> (NAME, ["KEY=VALUE", ...]); widths are written 256x256."""
    name, _, sets = text.partition("=")
    return name, [s for s in sets.split(",") if s]


def run_candidate(env_name, algo, name, sets, seeds, threshold, max_steps, max_seconds, after) -> dict:
    from ddpg_jax.config import validate
    from ddpg_jax.host.driver import build_trainer, make_env
    from ddpg_jax.host.overrides import apply_overrides
    from ddpg_jax.host.presets import make_preset
    from ddpg_jax.host.thresholds import time_to_score

    cfg, hp = make_preset("fast", env_name, algo)
    cfg, hp = apply_overrides(cfg, hp, sets)
    validate(cfg, hp)
    trainer = build_trainer(cfg, make_env(cfg))
    keys = jnp.stack([jax.random.key(s) for s in range(seeds)])
    hp = hp.as_arrays()
    t = time.perf_counter()
    init = jax.jit(jax.vmap(trainer.init, in_axes=(0, None))).lower(keys, hp).compile()
    state = jax.eval_shape(jax.vmap(trainer.init, in_axes=(0, None)), keys, hp)
    warmup = jax.jit(jax.vmap(trainer.warmup, in_axes=(0, None))).lower(state, hp).compile()
    chunk = jax.jit(jax.vmap(trainer.chunk, in_axes=(0, None))).lower(state, hp).compile()
    evaluate = None  # an inline evaluation comes with the chunk's metrics (ddpg_jax.inline_eval)
    if not cfg.inline(jax.default_backend()):
        evaluate = jax.jit(jax.vmap(trainer.evaluate, in_axes=(0, None))).lower(state, hp).compile()
    compile_s = time.perf_counter() - t

    t = time.perf_counter()
    state = jax.block_until_ready(warmup(init(keys, hp), hp))
    steps_per_chunk = cfg.steps_per_chunk * cfg.num_envs
    steps = cfg.warmup_iterations * cfg.num_envs
    evals: list[np.ndarray] = []
    walls, at = [], []
    first = [None] * seeds
    while True:
        state, ev = chunk(state, hp)
        if evaluate is not None:
            state, ev = evaluate(state, hp)
        ret = np.asarray(ev["eval/episodic_return"])  # blocks: [seeds]
        steps += steps_per_chunk
        if evaluate is None and not np.asarray(ev["eval/fresh"]).any():
            if steps >= max_steps or time.perf_counter() - t >= max_seconds:
                break
            continue  # no inline evaluation ended in this chunk
        evals.append(ret)
        walls.append(time.perf_counter() - t)  # when the evaluation was known
        # the env step of the policy evaluated: the chunk's end, or an inline one's snapshot
        at.append(
            steps if evaluate is not None else int(np.asarray(ev["eval/iteration"]).flat[0]) * cfg.num_envs
        )
        returns = np.round(ret, 1).tolist()
        print(f"  {name}: {steps} env steps, {walls[-1]:.1f} s, returns {returns}", flush=True)
        for s in range(seeds):
            if first[s] is None and ret[s] >= threshold:
                first[s] = len(evals) - 1
        done = all(f is not None and len(evals) - 1 - f >= after for f in first)
        if done or steps >= max_steps or walls[-1] >= max_seconds:
            break
    evals_arr = np.stack(evals) if evals else np.full((1, seeds), -np.inf)  # [evaluations, seeds]
    per_seed = []
    for s in range(seeds):
        t = time_to_score(evals_arr[:, s], threshold)  # the first hit is first[s]
        f = t["index"]
        per_seed.append(
            {
                "seed": s,
                "env_steps_to_score": at[f] if f is not None else None,
                "train_s_to_score": walls[f] if f is not None else None,
                "best": float(evals_arr[:, s].max()),
                "later_median_over_threshold": t["later_ratio"],
                "stable": t["stable"],
            }
        )
    reached = [p for p in per_seed if p["train_s_to_score"] is not None]

    def median(key: str) -> float | None:  # a seed that never reached the score counts as infinite
        m = statistics.median([p[key] if p[key] is not None else float("inf") for p in per_seed])
        return None if m == float("inf") else m

    return {
        "figure": "recipe",
        "candidate": name,
        "sets": sets,
        "env": env_name,
        "algo": algo,
        "threshold": threshold,
        "seeds": seeds,
        "device": jax.devices()[0].device_kind,
        "compile_s": compile_s,
        "reached": f"{len(reached)}/{seeds}",
        "median_train_s_to_score": median("train_s_to_score"),
        "median_env_steps_to_score": median("env_steps_to_score"),
        "env_steps_run": steps,
        "train_s_run": walls[-1],
        "env_steps_per_s": steps * seeds / max(walls[-1], 1e-9),  # warm-up, chunks and evaluations
        "per_seed": per_seed,
        "returns": evals_arr.round(1).tolist(),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="cartpole_swingup")
    p.add_argument("--algo", default="ddpg")
    p.add_argument("--threshold", type=float, default=800.0)
    p.add_argument("--candidate", action="append", default=[], help='"NAME=KEY=VALUE,..." (repeatable)')
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--max-steps", type=int, default=2_000_000, help="env steps per seed")
    p.add_argument("--max-seconds", type=float, default=120.0, help="training seconds per candidate")
    p.add_argument("--after", type=int, default=3, help="evaluations after the first at the threshold")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test sizes")
    args = p.parse_args(argv)
    configure_xla()
    meta = {"env": args.env, "threshold": args.threshold, "jax": jax.__version__}
    if args.tiny:
        args.env, args.max_steps, args.seeds = "pendulum_swingup", 2_000, 2
        tiny = [f"{k}={v}" for k, v in TINY_RUN.items() if k != "total_steps"] + ["actor_hidden=16x16"]
        tiny += ["critic_hidden=16x16", "updates_per_step=1"]
    emit = Rows(args.json, meta, hide=("returns",)).emit
    for text in args.candidate or ["fast="]:
        name, sets = parse_candidate(text)
        sets = tiny + sets if args.tiny else sets
        row = run_candidate(
            args.env,
            args.algo,
            name,
            sets,
            args.seeds,
            args.threshold,
            args.max_steps,
            args.max_seconds,
            args.after,
        )
        emit(row)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
