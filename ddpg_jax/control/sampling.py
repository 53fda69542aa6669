"""Sampling-based trajectory optimisation: MPPI and CEM over open-loop control sequences.

Where gradients stall (contacts, indicator rewards, a plan sitting in a local minimum) a few
iterations of sampling move the plan where iLQR's local model cannot; `mpc` runs them before its
iLQR iterations at every control step. One iteration, around the centre plan M [H, m]:

    V_0 = M,   V_k = clip(M + σ W ε_k, lower, upper),   ε_k ~ N(0, I) [P, m],   k = 1 … K−1
    C_k = Σ_{t<H} l(x_t^k, V_k,t, t) + l(x_H^k, 0, H),   x_{t+1}^k = f(x_t^k, V_k,t, t),  x_0^k = x_0

then the centre moves to

    MPPI: M ← Σ_k w_k V_k,   w = softmax(−(C − min C) / λ)
          (Williams et al. 2017, "Information Theoretic MPC for Model-Based Reinforcement Learning", ICRA)
    CEM:  M ← mean of the E cheapest V_k,   σ ← their per-entry std (at least `min_std`)
          (Rubinstein & Kroese 2004, "The Cross-Entropy Method"; for MPC as in Chua et al. 2018, PETS)

with W [H, P] the identity (P = H: white noise per control step) or, with `knots` = P < H, the linear
interpolation from P evenly spaced knots (smooth noise that a plant integrating its controls does not
average away; MuJoCo MPC's samplers perturb spline knots alike).

What is returned is the best rolled-out sequence so far, (U*, J*) = argmin over all V_k seen. V_0 is
the noise-free centre, and the first centre is the warm start, so J* never exceeds the warm start's
cost and never increases across iterations (with λ → 0 and one iteration this is Howell et al.'s
2022 "predictive sampling"). The last centre is returned too (`mean`), not rolled out.

All K rollouts of an iteration are one `vmap` of a `lax.scan` over the horizon, and the iterations a
`lax.scan` over their keys: the program holds the dynamics once. Everything is jit-, vmap- and
scan-able; the result is a deterministic function of the key.

Public: `improve`, `SamplingResult`, `rollout_cost`, `perturb`, `interpolation`, `mppi_weights`,
`METHODS`.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ddpg_jax.control.derivatives import Cost, Dynamics, times

METHODS = ("mppi", "cem")


class SamplingResult(NamedTuple):
    """The outcome of `improve` from one initial state (leading batch axes under `vmap`)."""

    U: jax.Array  # [H, m]        best sequence rolled out (the warm start if nothing beat it)
    cost: jax.Array  # []         its cost J*
    history: jax.Array  # [I]     J* after each iteration (non-increasing)
    mean: jax.Array  # [H, m]     the centre the next iteration would sample around


def rollout_cost(dynamics: Dynamics, cost: Cost, x0: jax.Array, U: jax.Array) -> jax.Array:
    """Open-loop cost J = Σ_{t<H} l(x_t, U_t, t) + l(x_H, 0, H) of U [H, m] from x0 [n]; returns []."""
    H, m = U.shape
    dtype = x0.dtype

    def step(x, inp):
        u, t = inp
        return jnp.asarray(dynamics(x, u, t), dtype), jnp.asarray(cost(x, u, t), dtype)

    xH, cs = lax.scan(step, x0, (U, times(H)))
    return jnp.sum(cs) + jnp.asarray(cost(xH, jnp.zeros((m,), dtype), jnp.int32(H)), dtype)


def interpolation(H: int, knots: int) -> np.ndarray:
    """W [H, P]: row t linearly interpolates P evenly spaced knots at time t (P = 1: constant)."""
    if knots == 1:
        return np.ones((H, 1))
    pos = np.linspace(0.0, knots - 1.0, H)[:, None]  # time t in knot units
    return np.maximum(0.0, 1.0 - np.abs(pos - np.arange(knots)[None]))


def perturb(
    key: jax.Array, M: jax.Array, std: jax.Array, samples: int, lower, upper, knots: int = 0
) -> jax.Array:
    """V [K, H, m]: V_0 = clip(M), V_k = clip(M + std W ε_k) for k ≥ 1, ε_k ~ N(0, I) [P, m].

    `knots` = P in 1 … H−1 interpolates the noise from P knots (`interpolation`); 0 or ≥ H draws it
    per control step (W = I). `std` is [] or broadcasts to [H, m]; `lower`, `upper` to [H, m].
    """
    H, m = M.shape
    if 0 < knots < H:
        eps = jax.random.normal(key, (samples - 1, knots, m), M.dtype)
        eps = jnp.einsum("hp,kpm->khm", jnp.asarray(interpolation(H, knots), M.dtype), eps)
    else:
        eps = jax.random.normal(key, (samples - 1, H, m), M.dtype)
    V = jnp.concatenate([M[None], M[None] + std * eps])
    return jnp.clip(V, lower, upper)


def mppi_weights(C: jax.Array, temperature: jax.Array) -> jax.Array:
    """w [K] = softmax(−(C − min C) / λ) of costs C [K]; non-finite costs get weight 0."""
    finite = jnp.isfinite(C)
    C = jnp.where(finite, C, jnp.inf)
    z = jnp.where(finite, -(C - jnp.min(C)) / temperature, -jnp.inf)
    return jax.nn.softmax(z)


def _cem_refit(C: jax.Array, V: jax.Array, elites: int, min_std) -> tuple[jax.Array, jax.Array]:
    """Mean [H, m] and std [H, m] of the `elites` cheapest of V [K, H, m] (std at least min_std)."""
    _, idx = lax.top_k(-jnp.where(jnp.isfinite(C), C, jnp.inf), elites)
    E = V[idx]
    return jnp.mean(E, axis=0), jnp.maximum(jnp.std(E, axis=0), min_std)


@partial(jax.jit, static_argnames=("dynamics", "cost", "iterations", "samples", "method", "elites", "knots"))
def improve(
    dynamics: Dynamics,
    cost: Cost,
    x0: jax.Array,
    U: jax.Array,
    key: jax.Array,
    *,
    iterations: int,
    samples: int,
    std: jax.Array | float = 0.3,
    temperature: jax.Array | float = 0.1,
    method: str = "mppi",
    elites: int = 8,
    knots: int = 0,
    min_std: jax.Array | float = 0.05,
    lower: jax.Array | float = -1.0,
    upper: jax.Array | float = 1.0,
) -> SamplingResult:
    """`iterations` sampling iterations from the warm start U [H, m] at x0 [n] (module docstring).

    Compiled once per (dynamics, cost, shapes, dtype, iterations, samples, method, elites, knots); `std`,
    `temperature`, `min_std` and the bounds are traced. Deterministic for a given key; iteration i
    draws its noise from `split(key, iterations)[i]`.

    Args:
      dynamics: f(x [n], u [m], t [] int32) -> x' [n], as for `ilqr`.
      cost: l(x [n], u [m], t [] int32) -> []; t ≥ H is the terminal cost (u = zeros), as for `ilqr`.
      x0: [n] initial state.
      U: [H, m] warm start (clipped into the bounds), the first centre and sample 0.
      key: PRNG key.
      iterations: I ≥ 1 sampling iterations (static).
      samples: K ≥ 2 sequences rolled out per iteration, the noise-free centre included (static).
      std: σ, noise std ([] or broadcastable to [H, m]); CEM's initial std.
      temperature: λ > 0 of the MPPI weights (unused by CEM).
      method: "mppi" (softmax-weighted mean) or "cem" (elite mean and std).
      elites: E, elites of CEM (1 ≤ E ≤ K; unused by MPPI).
      knots: P, knots of the noise (0: per control step; static; see `perturb`).
      min_std: CEM's floor on the refitted std.
      lower, upper: control bounds broadcastable to [H, m].

    Returns:
      `SamplingResult`.
    """
    if method not in METHODS:
        raise ValueError(f"method={method!r}; expected one of {METHODS}")
    if iterations < 1 or samples < 2 or not 1 <= elites <= samples:
        raise ValueError(
            f"iterations={iterations}, samples={samples}, elites={elites}; expected "
            "iterations >= 1, samples >= 2 and 1 <= elites <= samples"
        )
    dtype = x0.dtype
    U = jnp.asarray(U, dtype)
    lower = jnp.broadcast_to(jnp.asarray(lower, dtype), U.shape)
    upper = jnp.broadcast_to(jnp.asarray(upper, dtype), U.shape)
    U = jnp.clip(U, lower, upper)
    std0 = jnp.broadcast_to(jnp.asarray(std, dtype), U.shape)
    costs_of = jax.vmap(partial(rollout_cost, dynamics, cost, x0))

    def iteration(carry, it_key):
        M, sigma, best_U, best_J = carry
        V = perturb(it_key, M, sigma, samples, lower, upper, knots)
        C = costs_of(V)
        C = jnp.where(jnp.isfinite(C), C, jnp.inf)
        j = jnp.argmin(C)
        better = C[j] < best_J
        best_U, best_J = jnp.where(better, V[j], best_U), jnp.where(better, C[j], best_J)
        if method == "mppi":
            w = mppi_weights(C, jnp.asarray(temperature, dtype))
            M = jnp.einsum("k,khm->hm", w, V)
        else:
            M, sigma = _cem_refit(C, V, elites, jnp.asarray(min_std, dtype))
        return (M, sigma, best_U, best_J), best_J

    init = (U, std0, U, jnp.asarray(jnp.inf, dtype))
    (M, _, best_U, best_J), history = lax.scan(iteration, init, jax.random.split(key, iterations))
    return SamplingResult(best_U, best_J, history, M)
