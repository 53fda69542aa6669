"""Learning thresholds on a real MJX task within a few CPU minutes.

cartpole_balance with 250-step episodes (max return 250). Measured on the 2-core CPU with this
config and seed, the `fast` preset of session 17 (3-step returns, per-env σ, the actor's penalty):
eval returns 140.8, 219.0, 230.1, 241.8, 245.1, 249.2, 249.7 over 30 K env steps (the preset
before them: 161 → 245); a uniformly random policy scores
about 160 and the untrained actor about 160–175. The threshold 225 leaves margin for float
differences between jax versions while failing when learning is broken: with the actor's gradient
sign flipped (tried once, not committed) the final return fell to 44.
"""

from __future__ import annotations

import jax
import numpy as np

from ddpg_jax.config import validate
from ddpg_jax.host.driver import make_env
from ddpg_jax.host.overrides import apply_overrides
from ddpg_jax.host.presets import make_preset
from ddpg_jax.train import make_train

SMALL = [
    "total_steps=30000",
    "num_envs=16",
    "updates_per_step=4",
    "batch_size=128",
    "actor_hidden=64,64",
    "critic_hidden=64,64",
    "warmup_steps=2000",
    "eval_every=4000",
    "eval_episodes=4",
    "episode_length=250",
    "replay_capacity=50000",
]


def test_ddpg_fast_learns_cartpole_balance():
    cfg, hp = make_preset("fast", "cartpole_balance", "ddpg")
    cfg, hp = apply_overrides(cfg, hp, SMALL)
    hp = hp._replace(actor_lr=1e-3, critic_lr=1e-3)
    validate(cfg, hp)
    trainer = make_train(cfg, make_env(cfg))
    _, history = jax.jit(trainer.train)(jax.random.key(0), hp.as_arrays())
    returns = np.asarray(history["eval/episodic_return"])
    assert returns[0] < 200, returns  # it starts near random
    assert returns[-1] > 225, returns
