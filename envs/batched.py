"""Batched `reset` and `step` of an `Env`, traced once per batch shape.

    reset_envs, step_envs = envs.batched(env)     # reset_envs(keys [N]) -> EnvState [N]
    states = step_envs(states, actions [N, A])    # same as jax.vmap(env.step), bitwise

Tracing the MJX step is most of a cold start's tracing, and a trainer traces it in each of its
programs (init, warm-up, chunk, evaluation). Here the batched function is
`jax.jit(jax.vmap(traced_once(fn)), inline=True)`:

- `traced_once` (`envs.traced`) runs `fn`'s Python once, dropping its dead code;
- JAX's trace cache keys the jitted function on the argument shapes, so the programs of a process
  that step the same number of envs share one batched trace;
- `inline` pastes that trace into each program, so XLA compiles the program it would without the
  wrapper (no call boundary: a call-structured program compiled 7 s slower, RESULTS.md).

The host's vmap over runs still batches the inlined step once per program. Merging the run axis
into the env axis instead (a `custom_vmap` that reshapes [W, N] to [W·N]) saved another 1.3 s of
tracing on cartpole (15.0 vs 16.3 s over four programs, CPU) but made XLA compile the physics for
a different shape, and the CPU results moved by 7e-7 after 30 steps: enough to change a seed's
training run. Bitwise reproducibility of recorded runs is worth more than 8% of tracing.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax

from envs.core import Env
from envs.traced import traced_once


class Batched(NamedTuple):
    reset: Callable[[jax.Array], Any]  # keys [N] -> EnvState [N]
    step: Callable[[Any, jax.Array], Any]  # (EnvState [N], actions [N, A]) -> EnvState [N]


def batched(env: Env) -> Batched:
    """`env`'s reset and step over a leading batch axis: one pair per env (so that its traces are
    shared), for any object with `reset(key)` and `step(state, action)`."""
    try:
        return _batched(env)
    except TypeError:  # not hashable: a pair of its own
        return _pair(env)


@functools.cache
def _batched(env: Env) -> Batched:
    return _pair(env)


def _pair(env: Any) -> Batched:
    def batch(fn):
        return jax.jit(jax.vmap(traced_once(fn)), inline=True)

    return Batched(reset=batch(env.reset), step=batch(env.step))
