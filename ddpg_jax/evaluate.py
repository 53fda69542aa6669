"""`ddpg-jax eval DIR`: restore a run's last checkpoint and evaluate its deterministic policy."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from ddpg_jax.checkpoint import Checkpointer, has_checkpoint
from ddpg_jax.config import ConfigError


@dataclasses.dataclass
class EvalArgs:
    """Evaluate the deterministic policy of a run's last checkpoint on fresh episodes."""

    dir: tyro.conf.Positional[str]
    """Run directory (holds config.json and checkpoints/)."""
    episodes: int = 20
    """Evaluation episodes, run in parallel."""
    seed: int = 12345
    """Seed of the evaluation episodes' initial states."""


def evaluate_run(run_dir: str | Path, episodes: int, seed: int) -> dict:
    """Returns the checkpoint step and the per-episode undiscounted returns of the greedy policy."""
    from ddpg_jax import agents
    from ddpg_jax.run import build_trainer, make_env, program_width
    from ddpg_jax.sweep import load_model_based, load_run_config
    from ddpg_jax.train import evaluate_policy

    run_dir = Path(run_dir)
    if episodes < 1:
        raise ConfigError(f"--episodes={episodes}; must be >= 1")
    if not (run_dir / "config.json").exists() or not has_checkpoint(run_dir):
        raise ConfigError(f"{run_dir} holds no run with a checkpoint (config.json and checkpoints/)")
    cfg, hp, run_seed = load_run_config(run_dir)
    env = make_env(cfg)
    trainer = build_trainer(cfg, env, load_model_based(run_dir))

    def abstract_of(w):  # the run and its padding copies (`run.program_width`)
        hps = jax.tree.map(lambda x: jnp.full((w,), x, jnp.float32), hp)
        return jax.eval_shape(jax.vmap(trainer.init), jnp.stack([jax.random.key(run_seed)] * w), hps)

    ckpt = Checkpointer(run_dir, keep=cfg.keep_checkpoints)
    try:
        state, _, _ = ckpt.restore_runs(abstract_of, [program_width(1), 1])
        step = ckpt.latest_step()
    finally:
        ckpt.close()
    agent_state = jax.tree.map(lambda x: x[0], state.agent)
    length = cfg.episode_length or env.spec.episode_length
    run = jax.jit(
        lambda a, k: evaluate_policy(env, agents.get(cfg.algo), a, k, episodes, hp.as_arrays(), length)
    )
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


def cmd_eval(args: EvalArgs) -> int:
    result = evaluate_run(args.dir, args.episodes, args.seed)
    mean, std, n = result["mean"], result["std"], result["episodes"]
    print(
        f"checkpoint at env step {result['checkpoint_step']}: return {mean:.1f} ± {std:.1f} over {n} episodes"
    )
    print(json.dumps({k: v for k, v in result.items() if k != "returns"}))
    return 0
