"""The iLQG stochastic controller: the time-varying linear-Gaussian policy of an iLQR solution.

iLQG controller (`tvlg_controller`, `sample_tvlg_action`): the time-varying linear-Gaussian policy
u_t ~ N(U_t + K_t (x_t − X_t), c · Q̃_uu,t⁻¹) around the final nominal, the maximum-entropy solution
of the local quadratic model (Levine & Koltun 2013), used for NAF's imagination rollouts.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from ddpg_jax.control.ilqr import ILQRResult


class TVLGController(NamedTuple):
    """u_t ~ N(U_t + K_t (x − X_t), c · Σ_t) with Σ_t = Q̃_uu,t⁻¹ = (L_t L_tᵀ)⁻¹."""

    X: jax.Array  # [T+1, n] nominal states
    U: jax.Array  # [T, m]   mean feedforward controls
    K: jax.Array  # [T, m, n] feedback gains
    chol: jax.Array  # [T, m, m] L_t, lower Cholesky factor of the precision Q̃_uu,t


def tvlg_controller(res: ILQRResult, *, feedforward: bool = False) -> TVLGController:
    """The time-varying linear-Gaussian controller around the result's final nominal.

    Convention: u_t = U_t + K_t (x_t − X_t) with (X, U) the solver's final nominal and K the gains of
    the backward pass around it (`final_backward=True`). With `feedforward=True` the mean becomes
    U_t + k_t + K_t (x_t − X_t): k is then the next full Newton step, not line-searched; after a
    converged solve k ≈ 0 and the two agree. The precision is the regularised Q̃_uu (μ ≈ 0 after
    convergence) restricted to the controls the box QP left free, identity on clamped ones.
    """
    U = res.U + res.k if feedforward else res.U
    return TVLGController(res.X, U, res.K, res.Quu_chol)


def tvlg_mean(ctrl: TVLGController, t: jax.Array, x: jax.Array) -> jax.Array:
    """Mean action [m] at step t for state x [n]: U_t + K_t (x − X_t) (not clipped)."""
    return ctrl.U[t] + ctrl.K[t] @ (x - ctrl.X[t])


def tvlg_covariance(ctrl: TVLGController, t: jax.Array, c: float = 1.0) -> jax.Array:
    """Action covariance [m, m] at step t: c · (L_t L_tᵀ)⁻¹ = c · Q̃_uu,t⁻¹."""
    L = ctrl.chol[t]
    return c * jsl.cho_solve((L, True), jnp.eye(L.shape[0], dtype=L.dtype))


def sample_tvlg_action(ctrl: TVLGController, t: jax.Array, x: jax.Array, key: jax.Array, c: float = 1.0):
    """Sample u [m] ~ N(tvlg_mean, c · Q̃_uu,t⁻¹) (not clipped: clip to the action bounds yourself).

    With Q̃_uu = L Lᵀ and z ~ N(0, I): u = mean + √c · L⁻ᵀ z, whose covariance is c (L Lᵀ)⁻¹.
    """
    L = ctrl.chol[t]
    z = jax.random.normal(key, (L.shape[0],), L.dtype)
    noise = jsl.solve_triangular(L, z, lower=True, trans="T")
    return tvlg_mean(ctrl, t, x) + jnp.sqrt(jnp.asarray(c, L.dtype)) * noise
