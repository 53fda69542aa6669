"""The generic device replay: a plain ring of whole items, added in batches of any size.

For user code and for transitions that do not come from a contiguous env stream (NAF's imagination
rollouts, the NN model's data). Items are `Transition`s by default (obs and next_obs both stored)
or any pytree (`item`); the state is a NamedTuple of arrays, so it lives in a `lax.scan` carry,
vmaps over seeds and checkpoints whole:

    buffer = make_flat_replay(100_000, 256, obs_dim=O, act_dim=A)
    state = buffer.add(buffer.init(), Transition(obs, action, reward, discount, next_obs))  # [N, ...]
    batch = buffer.sample(state, key)                                                     # [256, ...]

Sampling is uniform with replacement in O(batch) work; sampling an empty buffer returns the
initial zeros. The trainer's own buffer, which stores each observation once, is `ddpg_jax.replay`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ddpg_jax.types import Transition


class FlatReplayState(NamedTuple):
    """Arrays of `make_flat_replay`'s buffer, capacity C."""

    data: Transition  # every leaf [C, ...]
    insert: jax.Array  # [] int32  slot the next item goes to
    filled: jax.Array  # [] int32  filled slots, at most C


class FlatReplay(NamedTuple):
    """Pure functions of a plain ring of Transitions (see `make_flat_replay`).

    Attributes:
        init: `() -> FlatReplayState`, all zeros.
        add: `(state, Transition [N, ...]) -> state`; N is static and at most the capacity; a batch
            that runs past the end wraps around to the start.
        sample: `(state, key) -> Transition [batch_size, ...]`, uniform over filled slots.
        size: `(state) -> [] int32`, number of filled slots.
        get: `(state, idx [...] int32) -> Transition [...]`, items at `idx` in `[0, size)`, oldest first.
    """

    init: Callable[[], FlatReplayState]
    add: Callable[[FlatReplayState, Transition], FlatReplayState]
    sample: Callable[[FlatReplayState, jax.Array], Transition]
    size: Callable[[FlatReplayState], jax.Array]
    get: Callable[[FlatReplayState, jax.Array], Transition]


def _check_positive(**sizes: int) -> None:
    for name, value in sizes.items():
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"{name}={value!r} must be a positive int")


def _check_shape(name: str, x: jax.Array, shape: tuple[int, ...]) -> None:
    if tuple(jnp.shape(x)) != shape:
        raise ValueError(f"{name} has shape {tuple(jnp.shape(x))}, expected {shape}")


def _as_spec(x) -> jax.ShapeDtypeStruct:
    dtype = x.dtype if hasattr(x, "dtype") else jnp.asarray(x).dtype
    return jax.ShapeDtypeStruct(tuple(jnp.shape(x)), dtype)


def transition_spec(obs_dim: int, act_dim: int) -> Transition:
    """Shapes and dtypes (float32) of one unbatched Transition, for `make_flat_replay(item=...)`."""
    _check_positive(obs_dim=obs_dim, act_dim=act_dim)
    f32 = jnp.float32
    return Transition(
        obs=jax.ShapeDtypeStruct((obs_dim,), f32),
        action=jax.ShapeDtypeStruct((act_dim,), f32),
        reward=jax.ShapeDtypeStruct((), f32),
        discount=jax.ShapeDtypeStruct((), f32),
        next_obs=jax.ShapeDtypeStruct((obs_dim,), f32),
    )


def make_flat_replay(
    capacity: int,
    batch_size: int,
    *,
    item: Transition | None = None,
    obs_dim: int | None = None,
    act_dim: int | None = None,
) -> FlatReplay:
    """The generic device replay: a plain ring of C = capacity whole Transitions (or `item`s).

    `add` writes a batch `[N]` at slots `(insert + n) mod C`, n < N, so a batch may straddle the
    end; `sample` draws uniformly from the `min(items added, C)` filled slots.

    Args:
        capacity: C, items kept.
        batch_size: B, items per `sample`; at most capacity.
        item: one unbatched example (arrays or `jax.ShapeDtypeStruct`s) giving each leaf's shape
            and dtype. Give either `item` or both `obs_dim` and `act_dim`.
        obs_dim: O, for float32 storage of `transition_spec(obs_dim, act_dim)`.
        act_dim: A.

    Returns:
        `FlatReplay(init, add, sample, size, get)`; jittable, vmappable, scan-safe.

    Raises:
        ValueError: on non-positive sizes, batch_size > capacity, or not exactly one of `item` and
            (`obs_dim`, `act_dim`). `add` raises at trace time if N > capacity or shapes differ.
    """
    _check_positive(capacity=capacity, batch_size=batch_size)
    if batch_size > capacity:
        raise ValueError(f"batch_size={batch_size} must be <= capacity={capacity}")
    dims = (obs_dim, act_dim)
    if (item is None and None in dims) or (item is not None and dims != (None, None)):
        raise ValueError(
            f"give item or both obs_dim and act_dim; got item={'set' if item is not None else None}, "
            f"obs_dim={obs_dim}, act_dim={act_dim}"
        )
    spec = transition_spec(obs_dim, act_dim) if item is None else item
    spec = jax.tree.map(_as_spec, spec)
    i32 = jnp.int32

    def init() -> FlatReplayState:
        data = jax.tree.map(lambda s: jnp.zeros((capacity, *s.shape), s.dtype), spec)
        return FlatReplayState(data=data, insert=jnp.zeros((), i32), filled=jnp.zeros((), i32))

    def add(state: FlatReplayState, batch: Transition) -> FlatReplayState:
        n = jnp.shape(jax.tree.leaves(batch)[0])[0]
        if n > capacity:
            raise ValueError(f"add of {n} items exceeds capacity={capacity}")
        jax.tree.map(lambda s, x: _check_shape("batch leaf", x, (n, *s.shape)), spec, batch)
        slots = (state.insert + jnp.arange(n, dtype=i32)) % capacity  # distinct since n <= C
        data = jax.tree.map(lambda buf, x: buf.at[slots].set(x.astype(buf.dtype)), state.data, batch)
        return FlatReplayState(
            data=data,
            insert=((state.insert + n) % capacity).astype(i32),
            filled=jnp.minimum(state.filled + n, capacity).astype(i32),
        )

    def size(state: FlatReplayState) -> jax.Array:
        return state.filled

    def get(state: FlatReplayState, idx: jax.Array) -> Transition:
        oldest = (state.insert - state.filled + capacity) % capacity
        slots = (oldest + jnp.asarray(idx, i32)) % capacity
        return jax.tree.map(lambda buf: buf[slots], state.data)

    def sample(state: FlatReplayState, key: jax.Array) -> Transition:
        return get(state, jax.random.randint(key, (batch_size,), 0, state.filled, dtype=i32))

    return FlatReplay(init=init, add=add, sample=sample, size=size, get=get)
