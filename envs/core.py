"""The task interface: `EnvSpec`, `EnvState`, the `Model` view and the auto-resetting `Env`.

Every backend (Playground, Brax, own MJCF) supplies one `Model`: pure functions on a flat state
vector `x [n]`. `Env.step` is `Model.autoreset` (the backend's `transition` fused with the reset)
plus bookkeeping, so the environment and the model agree by construction — a planner or a
fitted-dynamics learner sees exactly the dynamics and reward that the agent is trained on
(`tests/test_envs.py` checks it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

Transition = Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array, jax.Array, jax.Array]]


class Stepped(NamedTuple):
    """One control step followed, when it ends the episode, by a reset (`Model.autoreset`)."""

    x: jax.Array  # [n] state the step reached
    reward: jax.Array  # []
    obs: jax.Array  # [O] observe(x)
    terminated: jax.Array  # [] bool, terminated(x)
    next_x: jax.Array  # [n] x, or init(reset_key) when terminated or truncating
    next_obs: jax.Array  # [O] observe(next_x)


AutoReset = Callable[[jax.Array, jax.Array, jax.Array, jax.Array], Stepped]


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """Static description of a task; everything here is a Python scalar."""

    name: str
    obs_dim: int
    act_dim: int
    episode_length: int  # env.step calls per episode before truncation
    dt: float  # seconds of simulated time per env.step (control step incl. action repeat)
    action_low: float = -1.0
    action_high: float = 1.0
    source: str = "mjcf"  # "playground" | "brax" | "mjcf"
    obs_dtype: str = "float32"  # "uint8" for pixels
    image_shape: tuple[int, ...] = ()  # (H, W, C) when obs [O] is an image flattened, O = H·W·C


class EnvState(NamedTuple):
    """State of one environment; every leaf is an array, so it vmaps and scans as is."""

    obs: jax.Array  # [O] spec.obs_dtype  observation to act on (after auto-reset: the new episode's first)
    reward: jax.Array  # []  float32  reward of the step just taken (0 after reset)
    terminated: jax.Array  # []  bool  the step just taken ended the episode (no bootstrap)
    truncated: jax.Array  # []  bool  the step just taken hit the time limit and did not terminate
    final_obs: jax.Array  # [O] spec.obs_dtype  observation the step reached, before any auto-reset
    t: jax.Array  # []  int32  steps taken in the current episode
    key: jax.Array  # PRNG key for the next auto-reset
    physics: Any  # backend state: the flat model state x [n]


@dataclasses.dataclass(frozen=True)
class Model:
    """Pure-function view of a task over a flat state `x [n]` (for iLQG and fitted dynamics).

    All functions are jittable, vmappable and differentiable with `jax.jacfwd` (reverse mode fails
    through MJX's iterative solver). Actions `u [m]` are clipped to [-1, 1] inside.

    Attributes:
        state_dim: n, size of x.
        act_dim: m, size of u.
        init: `init(key) -> x [n]`, the task's initial-state distribution (same as `Env.reset`).
        dynamics: `dynamics(x, u) -> x' [n]`, one control step (action repeat and substeps incl.).
        reward: `reward(x, u) -> r []`, the reward `Env.step` reports for taking u in x.
        observe: `observe(x) -> obs [O]`.
        terminated: `terminated(x) -> bool []`, whether reaching x ends the episode.
        transition: `transition(x, u) -> (x', r, observe(x'), terminated(x'))` in one pass; the
            other functions are projections of it.
        autoreset: `autoreset(x, u, reset_key, truncating) -> Stepped`, `transition` plus the
            reset `Env.step` needs; backends fuse the two so the compiled step holds one copy of
            the physics' forward pass. Same numbers as `transition` and `init`/`observe`.
    """

    state_dim: int
    act_dim: int
    init: Callable[[jax.Array], jax.Array]
    dynamics: Callable[[jax.Array, jax.Array], jax.Array]
    reward: Callable[[jax.Array, jax.Array], jax.Array]
    observe: Callable[[jax.Array], jax.Array]
    terminated: Callable[[jax.Array], jax.Array]
    transition: Transition
    autoreset: AutoReset


def make_model(
    state_dim: int,
    act_dim: int,
    init: Callable[[jax.Array], jax.Array],
    transition: Transition,
    observe: Callable[[jax.Array], jax.Array],
    terminated: Callable[[jax.Array], jax.Array],
    autoreset: AutoReset | None = None,
) -> Model:
    """Builds a `Model` whose `dynamics` and `reward` are projections of `transition`.

    `transition(x, u)` must return `(x', r, observe(x'), terminated(x'))`. `autoreset` defaults to
    `transition` then `gated_reset`. The action-shape check and the clip of u to [-1, 1] are added
    here, once for every backend.
    """

    def checked(x, u):
        check_action(u, act_dim)
        return transition(x, jnp.clip(u, -1.0, 1.0))

    def default_autoreset(x, u, reset_key, truncating):
        x1, reward, obs1, term = transition(x, u)
        next_x, next_obs = gated_reset(
            term | truncating, lambda key: _init_observed(init, observe, key), (x1, obs1), reset_key
        )
        return Stepped(x1, reward, obs1, term, next_x, next_obs)

    fused = default_autoreset if autoreset is None else autoreset

    def checked_autoreset(x, u, reset_key, truncating):
        check_action(u, act_dim)
        return fused(x, jnp.clip(u, -1.0, 1.0), reset_key, truncating)

    return Model(
        state_dim=state_dim,
        act_dim=act_dim,
        init=init,
        dynamics=lambda x, u: checked(x, u)[0],
        reward=lambda x, u: checked(x, u)[1],
        observe=observe,
        terminated=terminated,
        transition=checked,
        autoreset=checked_autoreset,
    )


def _init_observed(init, observe, key):
    x0 = init(key)
    return x0, observe(x0)


def gated_reset(done: jax.Array, reset: Callable[..., Any], current: Any, *operands: Any) -> Any:
    """`reset(*operands)` where `done`, else `current`, evaluating `reset` only when needed.

    A `while_loop` of trip count 0 or 1 rather than `jnp.where` over both branches: under `vmap` the
    loop runs only while some batch element is done, so a costly reset (one that runs physics) is
    paid on the steps that end episodes, not on every step. The operands pass through an
    `optimization_barrier` with the loop's carry: otherwise the reset, a function of loop-invariant
    inputs alone, is hoisted out of the batched loop by XLA and runs on every step (measured on the
    CPU: a vmapped reset behind an all-false `done` cost as much as the reset itself). The MJX
    tasks fuse theirs into the step's own loop instead (`physics.Physics.advance`).
    """

    def body(carry):
        _, current, operands = jax.lax.optimization_barrier(carry)
        return jnp.zeros((), bool), reset(*operands), operands

    return jax.lax.while_loop(lambda carry: carry[0], body, (done, current, operands))[1]


def check_action(action: jax.Array, act_dim: int) -> None:
    """Raises at trace time unless `action.shape == (act_dim,)` (no silent broadcasting)."""
    shape = tuple(jnp.shape(action))
    if shape != (act_dim,):
        raise ValueError(
            f"action must have shape ({act_dim},) for one environment, got {shape}; "
            "batch with jax.vmap(env.step)"
        )


@dataclasses.dataclass(frozen=True)
class Env:
    """An auto-resetting environment over a `Model`; `reset` and `step` are pure and vmappable.

    `physics` is the task's `envs.physics.Physics` (its MJX model and the layout of x) where the
    backend has one (Playground, own MJCF), for the renderer (`envs.render`); None for Brax.
    """

    spec: EnvSpec
    model: Model
    physics: Any = dataclasses.field(default=None, compare=False)

    def reset(self, key: jax.Array) -> EnvState:
        """Starts an episode: `x = model.init(init_key)`, `obs = model.observe(x)`, t = 0."""
        init_key, next_key = jax.random.split(key)
        x = self.model.init(init_key)
        obs = self.model.observe(x).astype(self.spec.obs_dtype)
        return EnvState(
            obs=obs,
            reward=jnp.zeros((), jnp.float32),
            terminated=jnp.zeros((), bool),
            truncated=jnp.zeros((), bool),
            final_obs=obs,
            t=jnp.zeros((), jnp.int32),
            key=next_key,
            physics=x,
        )

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """Takes one control step; on termination or time limit, starts a fresh episode.

        `reward`, `terminated`, `truncated` and `final_obs` describe the step taken; `obs`, `t`,
        `key` and `physics` belong to the new episode when the step ended one. The reset consumes
        `split(state.key)[0]`; the state's key advances only when a reset happens.
        """
        check_action(action, self.spec.act_dim)
        reset_key, carry_key = jax.random.split(state.key)
        t1 = state.t + 1
        truncating = t1 >= self.spec.episode_length
        out = self.model.autoreset(state.physics, action, reset_key, truncating)
        terminated = jnp.asarray(out.terminated, bool)
        done = terminated | truncating
        return EnvState(
            obs=out.next_obs.astype(self.spec.obs_dtype),
            reward=jnp.asarray(out.reward, jnp.float32),
            terminated=terminated,
            truncated=truncating & ~terminated,
            final_obs=out.obs.astype(self.spec.obs_dtype),
            t=jnp.where(done, 0, t1).astype(jnp.int32),
            key=jnp.where(done, carry_key, state.key),
            physics=out.next_x,
        )

    def describe(self) -> str:
        """One line for `ddpg-jax envs`: name, sizes, episode length and control step."""
        s = self.spec
        return (
            f"{s.name:<40} obs {s.obs_dim:>3}  act {s.act_dim:>2}  episode {s.episode_length:>5}  "
            f"dt {s.dt:.4g}s  state {self.model.state_dim:>3}  [{s.source}]"
        )
