"""Batched `reset` and `step` of an `Env`: one flat batch axis, traced once per batch shape.

    reset_envs, step_envs = envs.batched(env)     # reset_envs(keys [N]) -> EnvState [N]
    states = step_envs(states, actions [N, A])    # like jax.vmap(env.step)

Tracing the MJX step is most of a cold start's tracing, and `jax.vmap` multiplies it: a trainer's
programs (init, warm-up, chunk, evaluation) are vmapped over runs as well, so a plain
`jax.vmap(env.step)` is traced inside each program, and batched twice, through the fixed-point
batching of MJX's `while_loop`s at both levels. Here:

- `jax.vmap` of a batched function merges the new axis into the batch axis (`[W, N] -> [W·N]`) and
  calls the batched function once: the physics is batched once, however many `vmap`s sit above;
- the batched function is `jax.jit(jax.vmap(traced_once(fn)), inline=True)`: `fn` is traced
  once, without its dead code (`envs.traced`), JAX's trace cache keys the batched function on the
  argument shapes, so every program of a process that steps the same number of envs reuses one
  trace, and `inline` pastes it into each program, so XLA sees the program it saw before (no
  call boundary).

Each env's result is computed by the same operations as under nested `vmap`s; on the CPU the two
are bitwise equal (tests/test_envs.py). The merged function supports `jit` and `vmap`, not
differentiation of the batched call itself (`jax.custom_batching.custom_vmap`); differentiate
`env.model`'s functions instead, as the planners do.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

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
        return Batched(reset=flat_vmap(env.reset), step=flat_vmap(env.step))


@functools.cache
def _batched(env: Env) -> Batched:
    return Batched(reset=flat_vmap(env.reset), step=flat_vmap(env.step))


def flat_vmap(fn: Callable) -> Callable:
    """`jax.vmap(fn)` (over axis 0 of every argument) whose own `vmap`s merge into its batch axis."""
    once = jax.jit(jax.vmap(traced_once(fn)), inline=True)

    @custom_vmap
    def merged(*args):
        return once(*args)

    @merged.def_vmap
    def merge(axis_size: int, in_batched: list[Any], *args):
        def lead(x, is_batched):  # [W, N, ...] -> [W·N, ...]; an unbatched argument is broadcast
            x = x if is_batched else jnp.broadcast_to(x, (axis_size, *jnp.shape(x)))
            return x.reshape(axis_size * x.shape[1], *x.shape[2:])

        flat = [jax.tree.map(lead, a, b) for a, b in zip(args, in_batched, strict=True)]
        out = merged(*flat)
        out = jax.tree.map(lambda x: x.reshape(axis_size, x.shape[0] // axis_size, *x.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    return merged
