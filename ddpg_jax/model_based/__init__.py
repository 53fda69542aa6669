"""Model-based acceleration of NAF (Gu et al. 2016, Alg. 2) as a plug-in of the one training loop.

    from ddpg_jax.model_based import make_plugin, make_train_mb
    trainer = make_train(cfg, env, agent, make_plugin(cfg, MBConfig(...), env, agent))
    trainer = make_train_mb(cfg, MBConfig(...), env)   # the same, with the registry's agent

- `plugin` — the hooks and their state (`MBState`, in `TrainState.ext`);
- `imagination` — rollouts of the policy under a learned model;
- `checks` — what can run (`validate_mb`), before tracing;
- `branch` — a `lax.cond` that stays a branch under the host's vmap over runs.
"""

from ddpg_jax.model_based.checks import validate_mb
from ddpg_jax.model_based.plugin import MBState, ModelData, make_model_nn, make_plugin, make_train_mb

__all__ = ["MBState", "ModelData", "make_model_nn", "make_plugin", "make_train_mb", "validate_mb"]
