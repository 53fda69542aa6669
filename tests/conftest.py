"""Test-session setup: the XLA flags the CLI sets (before JAX's first computation), so in-process
tests see the same programs as `ddpg-jax` does."""

from ddpg_jax.host import xla_flags

xla_flags.configure()
