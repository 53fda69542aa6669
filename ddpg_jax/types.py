"""Named containers shared by the agents, the replay buffer and the training loop.

Every array leaf is an array, so each container is a pytree that `jit`, `vmap`, `lax.scan` and orbax
handle without custom registration. Shapes are given for one environment / one sample; a leading
batch axis `[B, ...]` is added by the caller.

`Agent` is the seam between the loop and an algorithm: a NamedTuple of pure functions, in the
style of optax's `GradientTransformation`. `ddpg_jax.agents` holds the registry of the built-in ones.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

Metrics = dict[str, jax.Array]
ArrayLike = float | jax.Array
"""A scalar hyperparameter: a Python float, or a traced `[]` (or `[R]` under a sweep's vmap) array."""


class Transition(NamedTuple):
    """One environment transition (s, a, r, d, s').

    `discount` is gamma-free: 1.0 for a non-terminal step (including a time-limit truncation, which
    bootstraps from the pre-reset observation), 0.0 only on termination. Agents multiply by their
    traced `gamma`.
    """

    obs: jax.Array  # [O]
    action: jax.Array  # [A]   in [-1, 1]
    reward: jax.Array  # []
    discount: jax.Array  # []    0.0 only on termination
    next_obs: jax.Array  # [O]


class Agent(NamedTuple):
    """An algorithm as a value: pure functions over its own state pytree `S`.

    Attributes:
        name: the algorithm, e.g. "ddpg".
        configure: `(trainer Config) -> C`, the agent's own small static config (network widths,
            normalisation, switches) read from the trainer's `Config`.
        init: `(key, spec, C, hp) -> S`; `spec` has `obs_dim` and `act_dim` (an `envs.EnvSpec`).
        policy: `(S, obs [..., O]) -> action [..., A]` in [-1, 1], deterministic (evaluation).
        explore: `(S, obs [E, O], eps [E, A]) -> action [E, A]`, the behaviour policy given noise.
        value: `(S, obs [..., O]) -> [...]`, the agent's estimate of max_a Q(s, a).
        update: `(S, Transition [B], hp) -> (S, Metrics)`, one gradient step; hp traced.
        actor: `(S) -> (networks.Actor, variables)`, the deterministic policy as an actor network:
            `policy(S, obs) == actor.apply(variables, obs)` (what `load_policy` and `export` keep).
        observe: `(S, obs [E, O]) -> S`, sees the observations the loop collects (e.g. running
            statistics, `agents.normalized`); None: the agent does not look.

    All but `configure` are jittable and vmappable; `hp` is a `config.HParams`.
    """

    name: str
    configure: Callable[[Any], Any]
    init: Callable[[jax.Array, Any, Any, Any], Any]
    policy: Callable[[Any, jax.Array], jax.Array]
    explore: Callable[[Any, jax.Array, jax.Array], jax.Array]
    value: Callable[[Any, jax.Array], jax.Array]
    update: Callable[[Any, Transition, Any], tuple[Any, Metrics]]
    actor: Callable[[Any], tuple[Any, Any]]
    observe: Callable[[Any, jax.Array], Any] | None = None
