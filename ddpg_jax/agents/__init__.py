"""The agents as values (`types.Agent`) and the registry `Config.algo` names them by.

    from ddpg_jax import agents
    agent = agents.get("td3")          # the DDPG agent; the TD3 switches live in the Config
    state = agent.init(key, env.spec, agent.configure(cfg), hp)

`ddpg` (DDPG and TD3, Lillicrap et al. 2015; Fujimoto et al. 2018) and `naf` (Gu et al. 2016) each
export one `AGENT`. To add an algorithm, write a module with the same functions and register its
value here.
"""

from __future__ import annotations

from typing import Any

from ddpg_jax.agents import ddpg, naf, normalized
from ddpg_jax.types import Agent

REGISTRY: dict[str, Agent] = {"ddpg": ddpg.AGENT, "td3": ddpg.AGENT, "naf": naf.AGENT}
"""algo -> agent. td3 is DDPG's agent: twin critics, smoothing and delay come from the Config."""


def get(algo: str) -> Agent:
    """The agent for `algo` (ddpg, td3 or naf); ValueError naming the choices otherwise."""
    if algo not in REGISTRY:
        raise ValueError(f"unknown algo {algo!r}; choose one of {', '.join(REGISTRY)}")
    return REGISTRY[algo]


def for_config(cfg: Any) -> Agent:
    """The agent a trainer `Config` describes: `get(cfg.algo)`, with its observations normalised
    (`normalized.wrap`) when `cfg.obs_norm`."""
    agent = get(cfg.algo)
    return normalized.wrap(agent) if cfg.obs_norm else agent


__all__ = ["REGISTRY", "ddpg", "for_config", "get", "naf", "normalized"]
