"""Env stepping alone (issue #19): seconds of a jitted rollout of the batched env, random actions.

One program: `reset` of `--envs` envs, then `--steps` `env.step`s in a `lax.scan` (auto-resets
included: DM Control episodes end together, every 1 000 steps). Compile time apart; the median of
`--repeats` timed calls after a warm one, each from a new key. The reward sum is printed so that two
trees can be checked to step the same physics.

    python -m experiments.bench.rollout --env cheetah_run --envs 32 --steps 1100 --json out.json
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from experiments.bench.common import Rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="cheetah_run")
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--steps", type=int, default=1100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)

    import jax

    import envs

    env = envs.make(args.env)
    reset, step = envs.batched(env)
    n, act_dim = args.envs, env.spec.act_dim

    @jax.jit
    def rollout(key):
        def one(state, k):
            state = step(state, jax.random.uniform(k, (n, act_dim), minval=-1.0, maxval=1.0))
            return state, (state.reward, state.truncated | state.terminated)

        state, (reward, done) = jax.lax.scan(
            one, reset(jax.random.split(key, n)), jax.random.split(key, args.steps)
        )
        return reward.sum(), done.sum()

    t = time.perf_counter()
    compiled = rollout.lower(jax.random.key(0)).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(compiled(jax.random.key(0)))
    runs = []
    for i in range(args.repeats):
        t = time.perf_counter()
        reward, resets = jax.block_until_ready(compiled(jax.random.key(i + 1)))
        runs.append(time.perf_counter() - t)
    meta = {"device": str(jax.devices()[0].device_kind), "jax": jax.__version__}
    Rows(args.json, meta).emit(
        {
            "figure": "rollout",
            "env": args.env,
            "envs": n,
            "steps": args.steps,
            "compile_s": compile_s,
            "run_s": sorted(runs),
            "env_steps_per_s": n * args.steps / statistics.median(runs),
            "resets": int(resets),
            "reward_sum": float(reward),
        }
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
