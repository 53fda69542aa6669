"""Imagination rollouts (Gu et al. 2016, §5.1): short rollouts of the current policy under a
learned model, from start states of real episodes, as extra transitions for the NAF updates.

Start times are drawn uniformly from [0, T − l] by the plug-in so that each rollout stays inside
the fitted horizon (the TVLG has no model past step T − 1); steps near either end of an episode are
therefore under-represented as start states (they still occur inside rollouts). The NN model is
time-invariant and could start anywhere; it uses the same start-state distribution so that the two
models are compared on the same rollouts.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from ddpg_jax.control import nn_model, tvlg
from ddpg_jax.types import Agent, Transition

ModelStep = Callable[[jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]
"""step(x [K, n], u [K, m], t [K] int32, key) -> x' [K, n]: one step of K imagined states."""


def tvlg_step(model: tvlg.TVLG, *, sample: bool = False) -> ModelStep:
    """The TVLG as a `ModelStep`: the mean F_t [x; u] + f_t, or (`sample`) a draw from N(·, Σ_t)."""

    def step(x, u, t, key):
        if sample:
            keys = jax.random.split(key, x.shape[0])
            return jax.vmap(tvlg.sample, in_axes=(None, 0, 0, 0, 0))(model, x, u, t, keys)
        return jax.vmap(tvlg.predict, in_axes=(None, 0, 0, 0))(model, x, u, t)

    return step


def nn_step(model: nn_model.NNModel, params: nn_model.NNParams) -> ModelStep:
    """The NN model as a `ModelStep` (time-invariant, deterministic: t and key are unused)."""

    def step(x, u, t, key):
        del t, key
        return model.apply(params, x, u)

    return step


def imagine(
    env: Any,
    agent: Agent,
    agent_state: Any,
    step: ModelStep,
    x0: jax.Array,
    t0: jax.Array,
    key: jax.Array,
    sigma: jax.Array,
    steps: int,
) -> Transition:
    """Roll K start states x0 [K, n] at time indices t0 [K] forward `steps` steps under a model.

    Step j calls `step(x, u, t0 + j, key)` (`tvlg_step`, `nn_step`); actions are
    `agent.explore(μ, ε)` with ε ~ N(0, σ²I); the reward is env.model.reward(x, u) and observations
    env.model.observe(x) (the true functions: only the dynamics are learned). No step terminates
    (discount 1). Returns a `Transition` [steps, K].
    """
    model = env.model
    K, act_dim = x0.shape[0], env.spec.act_dim
    observe = jax.vmap(model.observe)

    def one(carry, step_key):
        x, t = carry
        eps_key, model_key = jax.random.split(step_key)
        obs = observe(x).astype(jnp.float32)
        eps = sigma * jax.random.normal(eps_key, (K, act_dim))
        u = agent.explore(agent_state, obs, eps)
        r = jax.vmap(model.reward)(x, u)
        x1 = step(x, u, t, model_key)
        tr = Transition(
            obs=obs,
            action=u,
            reward=r.astype(jnp.float32),
            discount=jnp.ones((K,), jnp.float32),
            next_obs=observe(x1).astype(jnp.float32),
        )
        return (x1.astype(x.dtype), t + 1), tr

    _, out = jax.lax.scan(one, (x0, t0), jax.random.split(key, steps))
    return out
