"""ddpg-jax: DDPG, TD3 and NAF where physics, replay and updates run as one compiled JAX program.

The import paths code written against the package relies on (`from ddpg_jax import ddpg, naf,
ilqg, dynamics`); the library surface is documented in the README and docs/architecture.md.
"""

from ddpg_jax import dynamics, ilqg
from ddpg_jax.agents import ddpg, naf

__all__ = ["ddpg", "dynamics", "ilqg", "naf"]
