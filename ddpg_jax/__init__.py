"""ddpg-jax: DDPG, TD3 and NAF where physics, replay and updates run as one compiled JAX program.

The library surface (what the README's "For JAX programmers" shows):

    from ddpg_jax import Config, HParams, make_preset, make_train   # a run as one pure function
    from ddpg_jax import ddpg, naf, agents                          # the update kernels, as values
    from ddpg_jax import make_replay, make_flat_replay, make_noise  # device replay and noise
    from ddpg_jax import normalizer                                 # running observation statistics
    from ddpg_jax import ilqg, dynamics                             # iLQR/MPC, fitted dynamics
    from ddpg_jax import load_policy                                # a trained policy, no env needed
    ddpg_jax.configure_xla()                                        # CPU: the CLI's bitwise programs

Everything else is importable from its module (`docs/architecture.md` lists them).
"""

from ddpg_jax import agents, dynamics, ilqg, normalizer
from ddpg_jax.agents import ddpg, naf
from ddpg_jax.agents.ddpg import DDPGConfig
from ddpg_jax.agents.naf import NAFConfig
from ddpg_jax.config import Config, ConfigError, HParams, MBConfig, validate
from ddpg_jax.host.policy import Policy, export_policy, load_policy
from ddpg_jax.host.presets import make_preset
from ddpg_jax.host.xla_flags import configure as configure_xla
from ddpg_jax.model_based import make_plugin
from ddpg_jax.noise import NoiseParams, make_noise
from ddpg_jax.replay import make_flat_replay, make_replay
from ddpg_jax.train import Plugin, Trainer, TrainState, make_train, run_updates
from ddpg_jax.types import Agent, Transition

__all__ = [
    "Agent",
    "Config",
    "ConfigError",
    "DDPGConfig",
    "HParams",
    "MBConfig",
    "NAFConfig",
    "NoiseParams",
    "Plugin",
    "Policy",
    "TrainState",
    "Trainer",
    "Transition",
    "agents",
    "configure_xla",
    "ddpg",
    "dynamics",
    "export_policy",
    "ilqg",
    "load_policy",
    "make_flat_replay",
    "make_noise",
    "make_plugin",
    "make_preset",
    "make_replay",
    "make_train",
    "naf",
    "normalizer",
    "run_updates",
    "validate",
]
