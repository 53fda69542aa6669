"""`ddpg-jax eval DIR`: restore a run's last checkpoint and evaluate its deterministic policy.

DIR is a run directory of `ddpg-jax train`, or one run of a sweep (`SWEEP/runs/<label>/seed_<k>`),
whose carry lives with its group's (`SWEEP/groups/<g>/checkpoints`) at its place on the run axis.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ddpg_jax.config import ConfigError
from ddpg_jax.host import driver, rundir
from ddpg_jax.host.checkpoint import Checkpointer, has_checkpoint
from ddpg_jax.train import episode_length, evaluate_policy


def checkpoint_of(run_dir: Path) -> tuple[Path, list[rundir.RunRecord], int]:
    """(the directory holding the run's checkpoints, the records of every run on that carry's run
    axis, the run's index on it). A run of `ddpg-jax train` is alone on its axis."""
    run_dir = Path(run_dir)
    if not (run_dir / rundir.CONFIG).exists():
        raise ConfigError(f"{run_dir} holds no run (config.json)")
    if has_checkpoint(run_dir):
        return run_dir, [rundir.read_config(run_dir)], 0
    found = rundir.sweep_of(run_dir)
    if found is not None:
        sweep_dir, group = found
        gdir = rundir.group_dir(sweep_dir, group["id"])
        if has_checkpoint(gdir):
            rel = str(run_dir.resolve().relative_to(sweep_dir))
            return gdir, [rundir.read_config(sweep_dir / r) for r in group["runs"]], group["runs"].index(rel)
    raise ConfigError(
        f"{run_dir} holds no run with a checkpoint (its own checkpoints/, or its sweep group's)"
    )


def restore_agent(run_dir: Path, trainer: Any) -> tuple[Any, int]:
    """The run's agent state (leaves without the run axis) from its last checkpoint, and that
    checkpoint's env step. `trainer` is the run's (`driver.build_trainer`)."""
    ckpt_dir, records, index = checkpoint_of(run_dir)
    num = len(records)

    def abstract_of(w):  # the runs and their padding copies (`driver.program_width`)
        idx = np.minimum(np.arange(w), num - 1)
        keys = jnp.stack([jax.random.key(records[i].seed) for i in idx])
        hps = driver.stack_hparams([records[i].hp for i in idx])
        return jax.eval_shape(jax.vmap(trainer.init), keys, hps)

    ckpt = Checkpointer(ckpt_dir, keep=records[0].cfg.keep_checkpoints)
    try:
        width = driver.program_width(num)
        state, _, _ = ckpt.restore_runs(abstract_of, [width, driver.program_width(num, per_device=1), num])
        step = ckpt.latest_step()
    finally:
        ckpt.close()
    return jax.tree.map(lambda x: x[index], state.agent), step


def evaluate_run(run_dir: str | Path, episodes: int, seed: int) -> dict:
    """Returns the checkpoint step and the per-episode undiscounted returns of the greedy policy."""
    run_dir = Path(run_dir)
    if episodes < 1:
        raise ConfigError(f"--episodes={episodes}; must be >= 1")
    _, records, index = checkpoint_of(run_dir)  # refuses a directory without one, before compiling
    rec = records[index]
    env = driver.make_env(rec.cfg)
    trainer = driver.build_trainer(rec.cfg, env, rec.mb)
    agent_state, step = restore_agent(run_dir, trainer)
    length = episode_length(rec.cfg, env)
    hp = rec.hp.as_arrays()
    run = jax.jit(lambda a, k: evaluate_policy(env, trainer.agent, a, k, episodes, hp, length))
    out = jax.device_get(run(agent_state, jax.random.key(seed)))
    returns = np.asarray(out["eval/returns"], float)
    return {
        "dir": str(run_dir),
        "checkpoint_step": step,
        "episodes": episodes,
        "mean": float(returns.mean()),
        "std": float(returns.std()),
        "returns": returns.tolist(),
    }
