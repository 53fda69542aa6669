"""Optimisers and target-network updates shared by the agents and the learned dynamics model.

The learning rate is a hyperparameter inside the optimiser state (`optax.inject_hyperparams`),
overwritten from `HParams` on every update, so that it is traced — sweepable without recompiling —
rather than baked into a static closure. Adam's betas and eps stay compile-time constants: as
state leaves they would be batched under a sweep's vmap and round differently from a solo run.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax


def adam() -> optax.GradientTransformation:
    """Adam (Kingma & Ba 2015) whose state carries `hyperparams["learning_rate"]`."""
    return optax.inject_hyperparams(optax.adam, static_args=("b1", "b2", "eps", "eps_root"))(
        learning_rate=1e-3
    )


def with_lr(opt_state: optax.OptState, lr: jax.Array) -> optax.OptState:
    """The same optimiser state with its learning rate set to `lr` (a traced scalar)."""
    hyper = dict(opt_state.hyperparams)
    hyper["learning_rate"] = jnp.asarray(lr, jnp.float32)
    return opt_state._replace(hyperparams=hyper)


def soft_update(target: Any, online: Any, tau: jax.Array) -> Any:
    """θ' ← τ·θ + (1 − τ)·θ' on every leaf (parameters and batch statistics alike); Lillicrap et al.
    2015, Alg. 1, with τ in optax's sense (`optax.incremental_update`)."""
    return jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


def l2_penalty(params: Any) -> jax.Array:
    """½ Σ ‖W‖² over the dense kernels (not biases, not norm scales): the DDPG paper's L2 weight decay
    (Lillicrap et al. 2015, §7), added to a loss with the traced weight `hp.critic_weight_decay`."""
    leaves = jax.tree_util.tree_leaves_with_path(params)
    return sum(0.5 * jnp.sum(jnp.square(w)) for path, w in leaves if getattr(path[-1], "key", "") == "kernel")
