"""iLQG model-predictive control on a task's true model: the normalised score's "1".

As in Lillicrap et al. 2015 (DDPG, Table 1), a score is normalised as (R − R_random) / (R_iLQG − R_random)
where R_iLQG is the return of a planner that knows the true dynamics and reward, and R_random is the
return of the uniform random policy. Here the planner is receding-horizon iLQR (`control.mpc`, Tassa,
Erez, Todorov 2012) on `env.model`, with the per-task costs and settings of `control.costs`:
warm-started from the previous plan shifted by one step, `iterations_per_step` iLQR iterations per
control step (after `initial_iterations` at the first), many episodes at once with `vmap`. Where a
task's settings ask for it (`sampling_iterations` > 0), each step's plan is first improved by MPPI or
CEM (`control.sampling`) on the sampler's cost (`costs.sampling_cost`), then by iLQR.

Keys: episode i starts from `model.init(split(key, B)[i])` and samples with `split(fold_in(key, 1),
B)[i]`, so the initial states do not depend on whether the planner samples.

Public: `plan_returns`, `plan_with_timing`, `compiled_episodes`, `episode_keys`, `initial_states`,
`random_returns`, `plan_anchors`, `anchor_record`, `write_anchors` (the `plan` command), `describe`,
`ANCHORS_FORMAT`.
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs
from ddpg_jax.config import ConfigError
from ddpg_jax.control.costs import PlanSettings, sampling_cost, settings_for, task_problem
from ddpg_jax.control.mpc import mpc
from ddpg_jax.host.rundir import write_json

ANCHORS_FORMAT = "ddpg-jax/anchors/1"


def _check(env, episodes: int, steps: int | None) -> int:
    if not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"episodes={episodes!r}; expected an int >= 1")
    steps = env.spec.episode_length if steps is None else steps
    if not isinstance(steps, int) or steps < 1:
        raise ConfigError(f"steps={steps!r}; expected an int >= 1")
    return steps


def _episode_fn(env, settings: PlanSettings, steps: int):
    """(x0 [B, n], keys [B]) -> (returns [B], executed controls [B, steps, m]); pure and jittable.
    The keys seed the sampler (unused when `settings.sampling_iterations` is 0)."""
    model = env.model
    H = settings.horizon(env.spec.dt)
    dynamics, cost, plant = task_problem(model, settings, H, env.spec.dt)
    sampler = {}
    if settings.sampling_iterations > 0:
        sampler = {
            "sampling_iterations": settings.sampling_iterations,
            "samples": settings.samples,
            "sampling_std": settings.sampling_std,
            "temperature": settings.temperature,
            "sampling_method": settings.sampling_method,
            "elites": settings.elites,
            "noise_knots": settings.noise_knots,
            "sampling_cost": sampling_cost(model, settings, H, env.spec.dt),
        }

    def run(x0, keys):  # noqa: D401
        res = mpc(
            dynamics,
            cost,
            x0,
            jnp.full((model.act_dim,), settings.initial_control, x0.dtype),
            horizon=H,
            steps=steps,
            iterations_per_step=settings.iterations_per_step,
            plant=plant,
            initial_iterations=settings.initial_iterations,
            **({**sampler, "key": keys} if sampler else {}),
        )
        rewards = jax.vmap(jax.vmap(model.reward))(res.X[:, :-1], res.U)
        return jnp.sum(rewards, axis=-1), res.U

    return run


@functools.cache
def compiled_episodes(env, settings: PlanSettings, steps: int, shape, dtype):
    """The compiled `(x0 [B, n], keys [B]) -> (returns [B], controls [B, steps, m])` for batch
    `shape`, cached; `keys` (typed PRNG keys) seed the sampler, if any (`episode_keys`)."""
    run = jax.jit(_episode_fn(env, settings, steps))
    keys = jax.eval_shape(lambda: jax.random.split(jax.random.key(0), shape[0]))
    return run.lower(jax.ShapeDtypeStruct(shape, dtype), keys).compile()


def episode_keys(key: jax.Array, episodes: int) -> tuple[jax.Array, jax.Array]:
    """(initial-state keys [B], sampler keys [B]) of `plan_returns(env, B, key)` (module docstring)."""
    return jax.random.split(key, episodes), jax.random.split(jax.random.fold_in(key, 1), episodes)


def plan_returns(
    env, episodes: int, key: jax.Array, settings: PlanSettings | None = None, steps: int | None = None
) -> np.ndarray:
    """Returns [episodes] of iLQG MPC on `env.model`, initial states from `model.init` with split keys.

    Args:
      env: an `envs.Env`.
      episodes: number of episodes, run together under `vmap` (each equals its solo run).
      key: PRNG key; episode i starts from `model.init(split(key, episodes)[i])` (`episode_keys`).
      settings: planner settings (default `settings_for(env.spec.name)`).
      steps: control steps per episode (default `spec.episode_length`).
    """
    return plan_with_timing(env, episodes, key, settings, steps)[0]


@functools.cache
def initial_states(model):
    """keys [B] -> initial states [B, n], compiled once per model (op by op, MJX's init is slow)."""
    return jax.jit(jax.vmap(model.init))


def plan_with_timing(env, episodes: int, key: jax.Array, settings: PlanSettings | None, steps: int | None):
    """`plan_returns` and {"compile_seconds", "run_seconds"} of its compile (0 when cached) and run."""
    settings = settings_for(env.spec.name) if settings is None else settings
    steps = _check(env, episodes, steps)
    init_keys, sample_keys = episode_keys(key, episodes)
    x0 = initial_states(env.model)(init_keys)
    t0 = time.perf_counter()
    compiled = compiled_episodes(env, settings, steps, x0.shape, x0.dtype)
    compile_s = time.perf_counter() - t0  # 0 when this (task, settings, steps, batch) ran before
    t0 = time.perf_counter()
    returns, _ = jax.block_until_ready(compiled(x0, sample_keys))
    run_s = time.perf_counter() - t0
    return np.asarray(returns, np.float64), {"compile_seconds": compile_s, "run_seconds": run_s}


@functools.cache
def _random_fn(model, steps: int):
    def episode(key):
        init_key, act_key = jax.random.split(key)
        x0 = model.init(init_key)

        def step(x, k):
            u = jax.random.uniform(k, (model.act_dim,), x0.dtype, -1.0, 1.0)
            x1, r, _, _ = model.transition(x, u)
            return x1, r

        _, rewards = jax.lax.scan(step, x0, jax.random.split(act_key, steps))
        return jnp.sum(rewards)

    return jax.jit(jax.vmap(episode))


def random_returns(env, episodes: int = 100, key: jax.Array | None = None, steps: int | None = None):
    """Returns [episodes] of the uniform random policy u ~ U[-1, 1]^m, vmapped over episodes."""
    steps = _check(env, episodes, steps)
    key = jax.random.key(0) if key is None else key
    return np.asarray(_random_fn(env.model, steps)(jax.random.split(key, episodes)), np.float64)


def plan_anchors(
    env,
    episodes: int,
    key: jax.Array,
    *,
    random_episodes: int = 100,
    settings: PlanSettings | None = None,
    steps: int | None = None,
) -> dict[str, Any]:
    """The anchor record of one task: planner and random returns (mean, std, episodes) and timings."""
    settings = settings_for(env.spec.name) if settings is None else settings
    plan_key, random_key = jax.random.split(key)
    steps_ = _check(env, episodes, steps)
    returns, timing = plan_with_timing(env, episodes, plan_key, settings, steps_)
    t0 = time.perf_counter()
    rand = random_returns(env, random_episodes, random_key, steps_)
    random_s = time.perf_counter() - t0
    return anchor_record(env, settings, steps_, returns, timing, rand, random_s)


def anchor_record(env, settings: PlanSettings, steps: int, returns, timing: dict, rand, random_s: float):
    """The anchors-file record of one task from its planner returns [N] (with `timing`'s
    compile_seconds and run_seconds) and random returns [M] (played in `random_s` seconds)."""
    return {
        "env": env.spec.name,
        "episode_steps": steps,
        "full_episode": steps == env.spec.episode_length,
        "planner": {
            "mean": float(np.mean(returns)),
            "std": float(np.std(returns)),
            "episodes": len(returns),
            "returns": [float(r) for r in returns],
            "settings": {**settings.to_json(), "horizon_steps": settings.horizon(env.spec.dt)},
            "compile_seconds": timing["compile_seconds"],
            "run_seconds": timing["run_seconds"],
            "wall_seconds_per_control_step": timing["run_seconds"] / steps,
        },
        "random": {
            "mean": float(np.mean(rand)),
            "std": float(np.std(rand)),
            "episodes": len(rand),
            "seconds": random_s,
        },
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
    }


def write_anchors(
    env_name: str, episodes: int, random_episodes: int, out: str | Path, *, steps: int | None, seed: int
) -> tuple[dict[str, Any], Path]:
    """`ddpg-jax plan`: the planner's and the random policy's returns on `env_name`, written to
    OUT/anchors.json. Returns (the task's record, that path); bad input raises `ConfigError`."""
    if episodes < 1 or random_episodes < 1:
        raise ConfigError(f"episodes={episodes}, random_episodes={random_episodes}; expected >= 1")
    if steps is not None and steps < 1:
        raise ConfigError(f"steps={steps}; expected >= 1")
    try:
        env = envs.make(env_name)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    print(f"{env.spec.name}: compiling the iLQG planner for {episodes} episodes …", file=sys.stderr)
    record = plan_anchors(env, episodes, jax.random.key(seed), random_episodes=random_episodes, steps=steps)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "anchors.json"
    write_json(path, {"format": ANCHORS_FORMAT, "tasks": {env.spec.name: record}})
    return record, path


def describe(record: dict[str, Any]) -> str:
    """One line of an anchor record: both returns, the episode length and the planner's speed."""
    p, r = record["planner"], record["random"]
    return (
        f"{record['env']}: iLQG {p['mean']:.1f} ± {p['std']:.1f} ({p['episodes']} episodes), random "
        f"{r['mean']:.1f} ± {r['std']:.1f} ({r['episodes']}), {record['episode_steps']} steps, "
        f"{p['wall_seconds_per_control_step'] * 1e3:.1f} ms per control step on {record['device']}"
    )
