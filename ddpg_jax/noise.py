"""Exploration noise as pure `(init, sample, reset)` triples with per-env state in the carry.

Scales are traced: `NoiseParams(sigma, theta)` is an argument of `sample`, not closed over, so a
sweep vmaps over it without recompiling. Static choices (the kind, act_dim, dt) are bound by the
factory. In the trainer, per env step:

    eps, noise_state = noise.sample(noise_state, noise_key, NoiseParams(hp.sigma, hp.theta))
    action = clip(policy(obs) + eps, -1, 1)
    ... env.step ...
    noise_state = noise.reset(noise_state, terminated | truncated, key)   # fresh process per episode

With `sigma_range=(lo, hi)` every env has its own scale σ_e ~ U[lo, hi], drawn at `init` and again
whenever its episode ends, which replaces `params.sigma` (FastTD3's per-env exploration, Seo et al.
2025): `init` and `reset` then need a key.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

KINDS = ("ou", "gaussian", "none")


class NoiseParams(NamedTuple):
    """Traced noise scales; each `[]` or `[A]` (broadcast over envs and action dimensions)."""

    sigma: jax.Array  # scale: OU diffusion σ, or the Gaussian std
    theta: jax.Array  # OU mean-reversion rate θ; unused by "gaussian" and "none"


class NoiseState(NamedTuple):
    """Per-env process state (all zeros for the stateless kinds)."""

    x: jax.Array  # [E, A]


class ScaledNoiseState(NamedTuple):
    """`NoiseState` with per-env scales (`sigma_range`): a type of its own, so that the state
    without them keeps its structure (and old checkpoints theirs)."""

    x: jax.Array  # [E, A]
    scale: jax.Array  # [E] each env's σ, in place of params.sigma


class Noise(NamedTuple):
    """Pure functions of one noise process.

    Attributes:
        init: `(num_envs, key=None) -> NoiseState`, zeros `[E, A]` (and scales drawn with `key`).
        sample: `(state, key, NoiseParams) -> (noise [E, A], new state)`.
        reset: `(state, done [E] bool, key=None) -> state` with the `done` envs' process zeroed
            (and their scales drawn again with `key`).
    """

    init: Callable[..., NoiseState]
    sample: Callable[[NoiseState, jax.Array, NoiseParams], tuple[jax.Array, NoiseState]]
    reset: Callable[..., NoiseState]


def noise_params(sigma: float = 0.2, theta: float = 0.15) -> NoiseParams:
    """`NoiseParams` as float32 arrays; defaults are Lillicrap et al. (2015) §7: σ = 0.2, θ = 0.15."""
    return NoiseParams(sigma=jnp.asarray(sigma, jnp.float32), theta=jnp.asarray(theta, jnp.float32))


def _check_act_dim(act_dim: int) -> None:
    if isinstance(act_dim, bool) or not isinstance(act_dim, int) or act_dim <= 0:
        raise ValueError(f"act_dim={act_dim!r} must be a positive int")


def _make(
    act_dim: int,
    step: Callable[[NoiseState, jax.Array, NoiseParams], jax.Array],
    stateful: bool,
    sigma_range: tuple[float, float] | None = None,
):
    _check_act_dim(act_dim)
    if sigma_range is not None and not (0 <= sigma_range[0] <= sigma_range[1]):
        raise ValueError(f"sigma_range={sigma_range!r} must be (lo, hi) with 0 <= lo <= hi")

    def draw(key: jax.Array | None, num_envs: int) -> jax.Array:
        if key is None:
            raise ValueError("noise with sigma_range needs a key at init and reset")
        return jax.random.uniform(key, (num_envs,), jnp.float32, *sigma_range)

    def init(num_envs: int, key: jax.Array | None = None) -> NoiseState | ScaledNoiseState:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs <= 0:
            raise ValueError(f"num_envs={num_envs!r} must be a positive int")
        x = jnp.zeros((num_envs, act_dim), jnp.float32)
        return NoiseState(x=x) if sigma_range is None else ScaledNoiseState(x, draw(key, num_envs))

    def sample(state: NoiseState, key: jax.Array, params: NoiseParams) -> tuple[jax.Array, NoiseState]:
        if isinstance(state, ScaledNoiseState):
            params = params._replace(sigma=state.scale[:, None])
        noise = step(state, key, params)
        return noise, (state._replace(x=noise) if stateful else state)

    def reset(state: NoiseState, done: jax.Array, key: jax.Array | None = None) -> NoiseState:
        done = jnp.asarray(done, bool)
        if done.shape != state.x.shape[:1]:
            raise ValueError(f"done has shape {done.shape}, expected {state.x.shape[:1]}")
        x = jnp.where(done[:, None], jnp.zeros_like(state.x), state.x)
        if not isinstance(state, ScaledNoiseState):
            return NoiseState(x=x)
        return ScaledNoiseState(x, jnp.where(done, draw(key, done.shape[0]), state.scale))

    return Noise(init=init, sample=sample, reset=reset)


def ornstein_uhlenbeck(
    act_dim: int, dt: float = 1.0, sigma_range: tuple[float, float] | None = None
) -> Noise:
    """Ornstein-Uhlenbeck noise, Euler-Maruyama discretised, mean μ = 0 (Lillicrap et al. 2015 §7).

        x' = x + θ(μ − x)·dt + σ·√dt·ε,   ε ~ N(0, I)

    The sample is x' (which is also the new state). It is AR(1) with coefficient a = 1 − θ·dt, so
    lag-1 autocorrelation a and stationary variance σ²·dt / (1 − a²); for dt = 1 that is
    σ² / (1 − (1 − θ)²), e.g. 0.04 / 0.2775 ≈ 0.144 (std ≈ 0.38) at the paper's θ = 0.15, σ = 0.2.
    The process starts from 0 and `reset` returns an env to 0.

    Args:
        act_dim: A.
        dt: static time step of the discretisation (the paper's process uses 1 per env step).
        sigma_range: (lo, hi): per-env σ_e ~ U[lo, hi] in place of `params.sigma` (module docstring).

    Returns:
        `Noise(init, sample, reset)`; `sample` reads `params.sigma` and `params.theta`.
    """
    if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt={dt!r} must be a positive finite float")
    sqrt_dt = math.sqrt(dt)

    def step(state: NoiseState, key: jax.Array, params: NoiseParams) -> jax.Array:
        x = state.x
        eps = jax.random.normal(key, x.shape, x.dtype)
        sigma, theta = (jnp.asarray(p, x.dtype) for p in params)
        return x - theta * x * dt + sigma * sqrt_dt * eps

    return _make(act_dim, step, stateful=True, sigma_range=sigma_range)


def gaussian(act_dim: int, sigma_range: tuple[float, float] | None = None) -> Noise:
    """Uncorrelated Gaussian noise σ·ε, ε ~ N(0, I), as in TD3 (Fujimoto et al. 2018 §6). Stateless.

    Args:
        act_dim: A.
        sigma_range: (lo, hi): per-env σ_e ~ U[lo, hi] in place of `params.sigma` (module docstring).

    Returns:
        `Noise(init, sample, reset)`; `sample` reads `params.sigma` only and returns the state unchanged.
    """

    def step(state: NoiseState, key: jax.Array, params: NoiseParams) -> jax.Array:
        eps = jax.random.normal(key, state.x.shape, state.x.dtype)
        return jnp.asarray(params.sigma, state.x.dtype) * eps

    return _make(act_dim, step, stateful=False, sigma_range=sigma_range)


def zero(act_dim: int) -> Noise:
    """No exploration noise: `sample` returns zeros `[E, A]` (evaluation, or pure iLQG data)."""
    return _make(act_dim, lambda state, key, params: jnp.zeros_like(state.x), stateful=False)


def make_noise(
    kind: str, act_dim: int, *, dt: float = 1.0, sigma_range: tuple[float, float] | None = None
) -> Noise:
    """The noise process named `kind`: "ou" (`ornstein_uhlenbeck`), "gaussian" or "none" (`zero`);
    `sigma_range=(lo, hi)`: per-env scales σ_e ~ U[lo, hi] redrawn at each episode's end.

    Raises:
        ValueError: for any other kind, a non-positive act_dim, a bad dt or sigma_range, or a
            sigma_range with "none".
    """
    if kind == "ou":
        return ornstein_uhlenbeck(act_dim, dt=dt, sigma_range=sigma_range)
    if kind == "gaussian":
        return gaussian(act_dim, sigma_range=sigma_range)
    if kind == "none" and sigma_range is not None:
        raise ValueError("sigma_range needs a noise with a scale (ou or gaussian), not 'none'")
    if kind == "none":
        return zero(act_dim)
    raise ValueError(f"unknown noise kind {kind!r}; expected one of {', '.join(map(repr, KINDS))}")
