"""Device replay buffers: pure functions over arrays, static sizes bound once.

Each factory validates its static sizes in Python and returns a NamedTuple of pure functions
(optax style) whose state is a NamedTuple of arrays, so the state can live in a `lax.scan` carry,
be vmapped over seeds and be checkpointed whole. Nothing is counted on the Python side.

- `make_replay` — the trainer's buffer. All `num_envs` envs step together, so storage is
  time-major `[R, E, ...]` (R = capacity // num_envs rows) with one shared row index, and each
  observation is stored once: the obs slot of row t+1 is the next_obs of row t. The exact
  pre-reset observation of a time-limit truncation lives in a small side ring.
- `make_flat_replay` (`ddpg_jax.flat_replay`, re-exported here) — the generic device replay of
  whole items, for transitions that do not come from a contiguous env stream.

Both sample uniformly with replacement in O(batch) work. Sampling an empty buffer returns finite
garbage (the initial zeros); the caller waits until `size(state) > 0` (learning starts).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ddpg_jax.flat_replay import (  # noqa: F401  (re-exported: the replay API in one place)
    FlatReplay,
    FlatReplayState,
    _check_positive,
    _check_shape,
    make_flat_replay,
    transition_spec,
)
from ddpg_jax.types import Transition

_F32_BYTES = 4


class StepBatch(NamedTuple):
    """One environment step of all `E` envs, as the trainer hands it to `Replay.add`."""

    obs: jax.Array  # [E, O]  the observation acted on
    action: jax.Array  # [E, A]
    reward: jax.Array  # [E]
    discount: jax.Array  # [E]    gamma-free: 0.0 only on termination
    next_obs: jax.Array  # [E, O]  after the step, before any auto-reset (the env's final obs)
    reset_obs: jax.Array  # [E, O]  the obs the env continues from: == next_obs unless it ended
    truncated: jax.Array  # [E] bool  time-limit end: bootstraps from next_obs
    terminated: jax.Array  # [E] bool  true end: discount 0


class ReplayState(NamedTuple):
    """Arrays of `make_replay`'s buffer. R rows, E envs, K side-ring slots."""

    obs: jax.Array  # [R, E, O]  obs slot; that of row t+1 is the next_obs of row t
    action: jax.Array  # [R, E, A]
    reward: jax.Array  # [R, E]
    discount: jax.Array  # [R, E]
    final_slot: jax.Array  # [R, E] int32  slot of final_obs if the row was truncated, else -1
    final_obs: jax.Array  # [K, E, O]  exact pre-reset obs of truncated rows
    final_next: jax.Array  # [E] int32  slot the env's next truncation writes
    insert: jax.Array  # [] int32  row the next add writes (its obs slot is already set)
    filled: jax.Array  # [] int32  complete rows, at most R - 1


class Replay(NamedTuple):
    """Pure functions of the trainer's buffer (see `make_replay`).

    Attributes:
        init: `() -> ReplayState`, all zeros.
        add: `(state, StepBatch) -> state`, one env step of all envs.
        sample: `(state, key, gamma=None) -> Transition` with leading `[batch_size]`, uniform with
            replacement over the `size(state)` sampleable transitions.
        size: `(state) -> [] int32`, number of sampleable transitions.
        get: `(state, idx [...] int32, gamma=None) -> Transition [...]`, the transitions at flat
            indices `idx` in `[0, size)`, oldest first and env-minor: `idx = age_rank * E + env`.
            `sample` is `get` of uniform indices; `get(state, arange(size))` dumps the buffer.
            `gamma` ([] float, the agents' traced γ) is ignored if n_step = 1; with n_step > 1 it is
            required, reward is Σ_{k<m} γ^k r[t+k] and discount carries γ^{m-1} (see `make_replay`).
    """

    init: Callable[[], ReplayState]
    add: Callable[[ReplayState, StepBatch], ReplayState]
    sample: Callable[..., Transition]
    size: Callable[[ReplayState], jax.Array]
    get: Callable[..., Transition]


def side_ring_slots(rows: int, episode_length: int) -> int:
    """Slots K of the truncation side ring: `ceil(rows / episode_length) + 1` (see `make_replay`)."""
    return -(-rows // episode_length) + 1


def bytes_per_transition(obs_dim: int, act_dim: int, episode_length: int, obs_bytes: int = 4) -> float:
    """Approximate device bytes per stored transition of `make_replay`'s buffer.

    Per (row, env): obs O of b = `obs_bytes` each, action A, reward and discount as float32, one
    int32 side-ring index; the side ring adds `K·O` obs per env over R rows, K/R ≈ 1/episode_length:

        bytes ≈ b·O + 4·(A + 2) + 4 + b·O / episode_length

    (versus 2·b·O + 4·(A + 2) for a buffer that stores next_obs too). Pixels: b = 1 (uint8).

    Args:
        obs_dim: O.
        act_dim: A.
        episode_length: the env's time limit L.
        obs_bytes: b, bytes per observation entry (4: float32, 1: uint8 frames).

    Returns:
        Bytes per transition, a float (the side ring's share is amortised).
    """
    _check_positive(obs_dim=obs_dim, act_dim=act_dim, episode_length=episode_length, obs_bytes=obs_bytes)
    return float(obs_bytes * obs_dim + _F32_BYTES * (act_dim + 2) + 4 + obs_bytes * obs_dim / episode_length)


def make_replay(
    capacity: int,
    num_envs: int,
    obs_dim: int,
    act_dim: int,
    batch_size: int,
    episode_length: int,
    *,
    n_step: int = 1,
    obs_dtype: jnp.dtype = jnp.float32,
) -> Replay:
    """The trainer's time-major ring buffer, storing each observation once.

    Layout: R = capacity // num_envs rows of E = num_envs envs. `add` at row t writes
    obs/action/reward/discount of row t and sets the obs slot of row t+1 to `reset_obs`, so the
    transition of row t is

        (obs[t], action[t], reward[t], discount[t], next_obs)
        next_obs = final_obs[final_slot[t]]  if row t was truncated (exact pre-reset obs)
                 = obs[t+1]                  otherwise (a terminated row's next_obs is the
                                             env's reset obs: finite, and discount is 0).

    Writing row t+1's obs slot overwrites the oldest row once the ring is full, so at most
    R - 1 rows per env are complete: `size = min(adds, R - 1)·E`. The newest row (obs only) and the
    overwritten oldest are never sampled.

    Truncation side ring: per env a ring of K = ceil(R / L) + 1 slots (L = episode_length) and a
    counter of the next slot. Why K slots never overwrite a live one: a truncation needs L steps
    since the env's last reset (of either kind), so two truncations of one env are at least L rows
    apart, and truncation j + K happens at least K·L >= R + L rows after truncation j. Rows older
    than R - 1 steps are no longer sampleable, so when truncation j + K reuses truncation j's slot,
    row j is gone. (This assumes the env never truncates an episode shorter than L.)
    Termination takes precedence: a terminated row is stored with discount 0 (whatever `discount`
    says), and a row both truncated and terminated is stored as terminated.

    n-step (n_step = n > 1; no extra storage): the transition of row t sums rows t, …, t+m-1,
    m <= n, up to and including the first that ended an episode (terminated or truncated) and
    never past the newest complete row. With d the stored gamma-free discount,

        reward   = Σ_{k<m} γ^k r[t+k]
        discount = γ^{m-1} · d[t+m-1]     (with n_step > 1, discount carries γ^{m-1}; 0 on termination)
        next_obs = the 1-step next_obs of row t+m-1 (the exact pre-reset obs if it was truncated)

    so the agents' unchanged target r + γ·discount·Q(s') is Σ_{k<m} γ^k r[t+k] + γ^m·d·Q(s[t+m]).

    Args:
        capacity: transitions kept, rounded down to a multiple of num_envs; at least 2·num_envs
            (one row per env is always the partial newest one).
        num_envs: E, envs stepped together.
        obs_dim: O.
        act_dim: A.
        batch_size: B, transitions per `sample`; at most capacity.
        episode_length: L, the env's time limit (sizes the truncation side ring).
        n_step: n, rewards summed per transition; 1 (the default) is the plain 1-step buffer.
        obs_dtype: storage of observations (and of the side ring): float32, or uint8 for pixels.

    Returns:
        `Replay(init, add, sample, size, get)`; see `Replay`. All are jittable, vmappable over the
        state (and key), and usable inside `lax.scan`. Storage is float32 but for obs (`obs_dtype`).

    Raises:
        ValueError: on a non-positive size, capacity < 2·num_envs or batch_size > capacity;
            `get`/`sample` raise at trace time if n_step > 1 and gamma is None.
    """
    _check_positive(
        capacity=capacity,
        num_envs=num_envs,
        obs_dim=obs_dim,
        act_dim=act_dim,
        batch_size=batch_size,
        episode_length=episode_length,
        n_step=n_step,
    )
    if capacity < 2 * num_envs:
        raise ValueError(
            f"capacity={capacity} must be >= 2 * num_envs = {2 * num_envs} (one row per env is partial)"
        )
    if batch_size > capacity:
        raise ValueError(f"batch_size={batch_size} must be <= capacity={capacity}")
    rows, n_envs = capacity // num_envs, num_envs
    slots = side_ring_slots(rows, episode_length)
    f32, i32 = jnp.float32, jnp.int32

    def init() -> ReplayState:
        return ReplayState(
            obs=jnp.zeros((rows, n_envs, obs_dim), obs_dtype),
            action=jnp.zeros((rows, n_envs, act_dim), f32),
            reward=jnp.zeros((rows, n_envs), f32),
            discount=jnp.zeros((rows, n_envs), f32),
            final_slot=jnp.full((rows, n_envs), -1, i32),
            final_obs=jnp.zeros((slots, n_envs, obs_dim), obs_dtype),
            final_next=jnp.zeros((n_envs,), i32),
            insert=jnp.zeros((), i32),
            filled=jnp.zeros((), i32),
        )

    def add(state: ReplayState, step: StepBatch) -> ReplayState:
        for name, shape in (
            ("obs", (n_envs, obs_dim)),
            ("action", (n_envs, act_dim)),
            ("reward", (n_envs,)),
            ("discount", (n_envs,)),
            ("next_obs", (n_envs, obs_dim)),
            ("reset_obs", (n_envs, obs_dim)),
            ("truncated", (n_envs,)),
            ("terminated", (n_envs,)),
        ):
            _check_shape(f"StepBatch.{name}", getattr(step, name), shape)
        row = state.insert
        next_row = (row + 1) % rows
        terminated = jnp.asarray(step.terminated, bool)
        truncated = jnp.asarray(step.truncated, bool) & ~terminated
        envs = jnp.arange(n_envs)
        # Non-truncated envs scatter to the out-of-range slot K and are dropped.
        write_slot = jnp.where(truncated, state.final_next, slots)
        next_obs = jnp.asarray(step.next_obs, obs_dtype)
        final_obs = state.final_obs.at[write_slot, envs].set(next_obs, mode="drop")
        row_slot = jnp.where(truncated, state.final_next, -1).astype(i32)
        final_next = jnp.where(truncated, (state.final_next + 1) % slots, state.final_next).astype(i32)

        def put(buf: jax.Array, x: jax.Array, at: jax.Array) -> jax.Array:
            return jax.lax.dynamic_update_index_in_dim(buf, jnp.asarray(x, buf.dtype), at, axis=0)

        # Writing obs at row t every time (not only on the first add) costs one [E, O] write and
        # makes the buffer independent of the caller passing reset_obs == next step's obs.
        obs = put(put(state.obs, step.obs, row), step.reset_obs, next_row)
        discount = jnp.where(terminated, 0.0, step.discount)
        return ReplayState(
            obs=obs,
            action=put(state.action, step.action, row),
            reward=put(state.reward, step.reward, row),
            discount=put(state.discount, discount, row),
            final_slot=put(state.final_slot, row_slot, row),
            final_obs=final_obs,
            final_next=final_next,
            insert=next_row.astype(i32),
            filled=jnp.minimum(state.filled + 1, rows - 1).astype(i32),
        )

    def size(state: ReplayState) -> jax.Array:
        return state.filled * n_envs

    def get(state: ReplayState, idx: jax.Array, gamma: jax.Array | float | None = None) -> Transition:
        idx = jnp.asarray(idx, i32)
        env = idx % n_envs
        oldest = (state.insert - state.filled + rows) % rows
        row = (oldest + idx // n_envs) % rows
        last = row  # n_step == 1 keeps the 1-step ops in their order (bitwise unchanged)
        if n_step > 1:
            if gamma is None:
                raise ValueError(f"n_step={n_step} needs gamma (the agents' discount), got None")
            g = jnp.asarray(gamma, f32)
            powers = jnp.stack([g**k for k in range(n_step)])  # [n]  γ^k by multiplication
            ahead = jnp.arange(n_step, dtype=i32)
            window = (row[..., None] + ahead) % rows  # [..., n]
            r, d = state.reward[window, env[..., None]], state.discount[window, env[..., None]]
            ended = (d == 0) | (state.final_slot[window, env[..., None]] >= 0)
            # Row k is summed if no earlier row ended and it is complete (age rank <= filled - 1).
            alive = (jnp.cumsum(ended, -1) - ended == 0) & ((idx // n_envs)[..., None] + ahead < state.filled)
            m = jnp.sum(alive, -1)  # >= 1 for idx in [0, size)
            last = (row + m - 1) % rows
            reward = jnp.sum(jnp.where(alive, powers * r, 0.0), -1)
            discount = powers[m - 1] * state.discount[last, env]
        slot = state.final_slot[last, env]
        next_obs = jnp.where(
            (slot >= 0)[..., None],
            state.final_obs[jnp.maximum(slot, 0), env],
            state.obs[(last + 1) % rows, env],
        )
        return Transition(
            obs=state.obs[row, env],
            action=state.action[row, env],
            reward=state.reward[row, env] if n_step == 1 else reward,
            discount=state.discount[row, env] if n_step == 1 else discount,
            next_obs=next_obs,
        )

    def sample(state: ReplayState, key: jax.Array, gamma: jax.Array | float | None = None) -> Transition:
        return get(state, jax.random.randint(key, (batch_size,), 0, size(state), dtype=i32), gamma)

    return Replay(init=init, add=add, sample=sample, size=size, get=get)
