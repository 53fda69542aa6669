"""`ddpg-jax eval DIR`: the deterministic policy of a run's last checkpoint on fresh episodes.

DIR is a run directory of `ddpg-jax train`, or one run of a sweep (`SWEEP/runs/<label>/seed_<k>`),
whose carry lives with its group's (`SWEEP/groups/<g>/checkpoints`) at its place on the run axis
(`checkpoint.locate`). The agent's state comes from `policy.load_policy` (the checkpoint's agent
alone); the episodes run in the task.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from ddpg_jax.config import ConfigError
from ddpg_jax.host import driver
from ddpg_jax.host.checkpoint import locate
from ddpg_jax.host.policy import load_policy
from ddpg_jax.train import episode_length, evaluate_policy


def evaluate_run(run_dir: str | Path, episodes: int, seed: int, *, record: bool = False) -> dict:
    """Returns the checkpoint step and the per-episode undiscounted returns of the greedy policy.

    With `record`, also "physics": the physics states the episodes acted in, [episodes, T, ...]
    (numpy; `evaluate_policy`'s eval/physics), which `video` draws: a video of an evaluation is the
    evaluation's own episodes, from the same compiled program."""
    run_dir = Path(run_dir)
    if episodes < 1:
        raise ConfigError(f"--episodes={episodes}; must be >= 1")
    _, records, index = locate(run_dir)  # refuses a directory without a checkpoint, before compiling
    env = driver.make_env(records[index].cfg)
    policy = load_policy(run_dir, env.spec)
    rec = policy.record
    length = episode_length(rec.cfg, env)
    hp = rec.hp.as_arrays()
    run = jax.jit(lambda a, k: evaluate_policy(env, policy.agent, a, k, episodes, hp, length, record))
    out = jax.device_get(run(policy.state, jax.random.key(seed)))
    returns = np.asarray(out["eval/returns"], float)
    result = {
        "dir": str(run_dir),
        "checkpoint_step": policy.step,
        "episodes": episodes,
        "mean": float(returns.mean()),
        "std": float(returns.std()),
        "returns": returns.tolist(),
    }
    if record:
        result["physics"] = np.asarray(out["eval/physics"])
    return result
