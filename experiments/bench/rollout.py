"""Env stepping alone (issue #19): seconds of a jitted rollout of the batched env, random actions.

One program: `reset` of `--envs` envs, then `--steps` `env.step`s in a `lax.scan` (auto-resets
included: DM Control episodes end together, every 1 000 steps). Compile time apart; the median of
`--repeats` timed calls after a warm one, each from a new key. The sums of the rewards and of the last
observations are printed so that two trees can be checked to step the same physics.

`--ceiling` (MJX tasks) times a second program beside it: the same number of control steps of bare
`mjx.step` (`n_substeps` each, the action rescaled onto the actuators' range) from the same initial
states, with no observation, reward, reset or exact re-forward at the reached state — the physics'
own rate, the most an env step over it can reach.

`--full-forward` observes the reached state with a full `mjx.forward`, as every task did before
session 28, instead of the position and velocity stages alone where the task's readers allow
(`envs.readers.observed_by_early_stages`, patched where `envs.physics` calls it): the same tree's
two env steps side by side.

    python -m experiments.bench.rollout --env cheetah_run --envs 32 --steps 1100 --json out.json
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from unittest import mock

from experiments.bench.common import Rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="cheetah_run")
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--steps", type=int, default=1100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--ceiling", action="store_true", help="also time bare mjx.step (MJX tasks)")
    p.add_argument("--full-forward", action="store_true", help="observe x' with a full mjx.forward")
    args = p.parse_args(argv)

    import envs.physics
    import envs.registry

    if not args.full_forward:
        return _rollouts(args)
    # the task's readers are checked when its step is first traced: a task made afresh, away from
    # (and not left in) the registry's per-process cache, whose step another caller may have traced
    no_check = mock.patch.object(envs.physics, "observed_by_early_stages", lambda *_: False)
    with no_check, mock.patch.dict(envs.registry._cache, clear=True):
        return _rollouts(args)


def _rollouts(args) -> int:
    import jax
    import jax.numpy as jnp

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
        return reward.sum(), done.sum(), state.obs.astype(jnp.float32).sum()

    meta = {"device": str(jax.devices()[0].device_kind), "jax": jax.__version__}
    emit = Rows(args.json, meta).emit
    compile_s, runs, (reward, resets, obs) = _timed(rollout, args.repeats)
    row = {
        "figure": "rollout",
        "env": args.env,
        "envs": n,
        "steps": args.steps,
        "full_forward": args.full_forward,
    }
    emit(
        {
            **row,
            "compile_s": compile_s,
            "run_s": sorted(runs),
            "env_steps_per_s": n * args.steps / statistics.median(runs),
            "resets": int(resets),
            "reward_sum": float(reward),
            "final_obs_sum": float(obs),
        }
    )
    if args.ceiling:
        if getattr(env, "physics", None) is None:
            print(f"{args.env}: no MJX physics, no ceiling to time")
            return 0
        compile_s, runs, _ = _timed(_bare(env, reset, n, args.steps), args.repeats)
        emit(
            {
                **row,
                "figure": "rollout_ceiling",
                "compile_s": compile_s,
                "run_s": sorted(runs),
                "env_steps_per_s": n * args.steps / statistics.median(runs),
            }
        )
    return 0


def _bare(env, reset, n: int, steps: int):
    """A jitted rollout of bare `mjx.step`s: `steps` control steps of `n_substeps` each."""
    import jax

    from envs.mjx_import import mjx

    physics = env.physics

    def control_step(data, u):
        data = data.replace(ctrl=physics.ctrl(u).astype(data.qpos.dtype))
        return jax.lax.fori_loop(0, physics.n_substeps, lambda _, d: mjx.step(physics.mjx_model, d), data)

    @jax.jit
    def rollout(key):
        data = jax.vmap(physics.data)(reset(jax.random.split(key, n)).physics)

        def one(data, k):
            u = jax.random.uniform(k, (n, env.spec.act_dim), minval=-1.0, maxval=1.0)
            data = jax.vmap(control_step)(data, u)
            return data, data.qpos[:, 0]

        return jax.lax.scan(one, data, jax.random.split(key, steps))[1].sum()

    return rollout


def _timed(fn, repeats: int):
    """(compile s, [run s] over `repeats` calls after a warm one, the last call's result)."""
    import jax

    t = time.perf_counter()
    compiled = fn.lower(jax.random.key(0)).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(compiled(jax.random.key(0)))
    runs, out = [], None
    for i in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(jax.random.key(i + 1)))
        runs.append(time.perf_counter() - t)
    return compile_s, runs, out


if __name__ == "__main__":
    raise SystemExit(main())
