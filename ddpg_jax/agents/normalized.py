"""Observation normalisation around any agent: `wrap(agent)` (issue #20, `Config.obs_norm`).

The wrapped agent's state is `NormalizedState(agent, obs_stats)`: the inner agent's state and the
running mean and variance of the observations the loop has collected (`normalizer.RunningStats`).
Every function the loop calls sees normalised observations, x̂ = clip((x − mean)/√(var + ε), ±10):

    acting      policy / explore / value(inner, x̂)
    learning    update(inner, batch with obs and next_obs normalised), with the statistics of now
    collecting  observe(state, obs [E, O]): the statistics absorb the collected observations —
                the only place they change, so evaluation runs with them frozen

The statistics are part of the agent's state, so they checkpoint, resume and vmap with it, and
`actor` returns an `networks.Actor` with `obs_norm=True` whose variables carry them: what
`load_policy` and `export` keep.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax

from ddpg_jax import normalizer
from ddpg_jax.types import Agent, Metrics, Transition


class NormalizedState(NamedTuple):
    agent: Any  # the inner agent's state
    obs_stats: normalizer.RunningStats  # mean [O], var [O], count []


def wrap(agent: Agent) -> Agent:
    """`agent` with its observations normalised by running statistics (module docstring)."""

    def norm(state: NormalizedState, obs: jax.Array) -> jax.Array:
        return normalizer.normalize(state.obs_stats, obs)

    def init(key: jax.Array, spec: Any, config: Any, hp: Any) -> NormalizedState:
        return NormalizedState(agent.init(key, spec, config, hp), normalizer.init(spec.obs_dim))

    def update(state: NormalizedState, batch: Transition, hp: Any) -> tuple[NormalizedState, Metrics]:
        batch = batch._replace(obs=norm(state, batch.obs), next_obs=norm(state, batch.next_obs))
        inner, metrics = agent.update(state.agent, batch, hp)
        return state._replace(agent=inner), metrics

    def observe(state: NormalizedState, obs: jax.Array) -> NormalizedState:
        inner = state.agent if agent.observe is None else agent.observe(state.agent, obs)
        return NormalizedState(inner, normalizer.update(state.obs_stats, obs))

    def actor(state: NormalizedState) -> tuple[Any, Any]:
        module, variables = agent.actor(state.agent)
        stats = {"mean": state.obs_stats.mean, "var": state.obs_stats.var}
        return dataclasses.replace(module, obs_norm=True), {**variables, "obs_norm": stats}

    return Agent(
        name=agent.name,
        configure=agent.configure,
        init=init,
        policy=lambda state, obs: agent.policy(state.agent, norm(state, obs)),
        explore=lambda state, obs, eps: agent.explore(state.agent, norm(state, obs), eps),
        value=lambda state, obs: agent.value(state.agent, norm(state, obs)),
        update=update,
        actor=actor,
        observe=observe,
    )
