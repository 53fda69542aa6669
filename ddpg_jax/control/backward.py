"""The regularised backward pass of iLQR and the box-constrained QP it solves per step.

Backward pass, t = T-1 … 0, from V_x = l_x(T), V_xx = l_xx(T) (primes mean "at t+1"):

    Q_x  = l_x  + f_xᵀ V'_x              Q_u  = l_u  + f_uᵀ V'_x
    Q_xx = l_xx + f_xᵀ V'_xx f_x         Q_ux = l_ux + f_uᵀ V'_xx f_x
    Q_uu = l_uu + f_uᵀ V'_xx f_u

Regularisation (`regularization="state"`, the default, Tassa 2012 eq. 10): μ is added to V'_xx in
the two terms that produce the gains only,

    Q̃_uu = l_uu + f_uᵀ (V'_xx + μI) f_u      Q̃_ux = l_ux + f_uᵀ (V'_xx + μI) f_x,

which penalises deviations of the *state* trajectory and so is independent of how controls are
scaled. `regularization="control"` uses Q̃_uu = Q_uu + μI, Q̃_ux = Q_ux instead (Levenberg-Marquardt
on Q_uu); prefer it when some control has no effect on the next state (f_u rank-deficient), where
the state-space term cannot make Q̃_uu positive definite.

Unconstrained gains: k = −Q̃_uu⁻¹ Q_u, K = −Q̃_uu⁻¹ Q̃_ux. With bounds, k solves the box QP

    min_δu ½ δuᵀ Q̃_uu δu + Q_uᵀ δu   s.t.  lower_t − U_t ≤ δu ≤ upper_t − U_t

by projected Newton (Tassa 2014, Alg. 1), warm-started from the previous iteration's k; on the
clamped dimensions (at a bound with the gradient pushing outwards) the rows of K are zero and on the
free ones K_f = −(Q̃_uu)_ff⁻¹ (Q̃_ux)_f. The value update uses the unregularised Q (Tassa 2012 eq. 11):

    V_x  = Q_x  + Kᵀ Q_uu k + Kᵀ Q_u  + Q_uxᵀ k
    V_xx = Q_xx + Kᵀ Q_uu K + Kᵀ Q_ux + Q_uxᵀ K           (symmetrised)
    ΔJ(α) = α Σ_t kᵀ Q_u + α²/2 Σ_t kᵀ Q_uu k              (expected change of the cost)

Regulariser schedule (Tassa 2012 §II-F), with Δ₀ = `mu_factor`:
    increase (non-PD Q̃_uu in the backward pass, or no α accepted):
        Δ ← max(Δ₀, Δ·Δ₀),   μ ← max(μ_min, μ·Δ)
    decrease (a step accepted):
        Δ ← min(1/Δ₀, Δ/Δ₀), μ ← μ·Δ if μ·Δ > μ_min else 0
A backward pass that fails is retried with a larger μ until it succeeds or μ > `mu_max`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import lax

from ddpg_jax.control.derivatives import Derivatives

# Projected line search inside the box QP: steps 1, 1/2, …, 2^-31 tried at once (Tassa 2014 uses
# a sequential search with factor 0.6 down to 1e-22; an m-dimensional QP makes the parallel one free).
_QP_STEPS = 32
_QP_ARMIJO = 0.1


def _sym(a):
    return 0.5 * (a + a.T)


def _masked_chol(H, free):
    """Cholesky of H on the free block, identity on the clamped dims (NaN when that block is not PD)."""
    both = free[:, None] & free[None, :]
    M = jnp.where(both, H, 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0).astype(H.dtype))
    return jnp.linalg.cholesky(M)


def _clamped(x, grad, lower, upper):
    return ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))


def box_qp(H, g, lower, upper, x0, iterations: int = 20):
    """Projected Newton for min ½xᵀHx + gᵀx s.t. lower ≤ x ≤ upper (Tassa, Mansard, Todorov 2014, Alg. 1).

    Each iteration: gradient ∇ = g + Hx; clamped set c = {x_i at a bound with ∇_i pushing out}; Newton
    step on the free set f with x_c held, Δx_f = −H_ff⁻¹ (g + H x_c)_f − x_f; projected Armijo line
    search over 1, 1/2, …; stop when all dims are clamped, the free gradient or the relative improvement
    is tiny, there is no descent direction, or after `iterations`.

    Args:
      H: [m, m] symmetric Hessian. g: [m]. lower, upper: [m] (±inf allowed; lower ≤ 0 ≤ upper is not
        required). x0: [m] warm start (clipped into the box).

    Returns:
      x [m], free [m] bool (not clamped at x), chol [m, m] (`_masked_chol(H, free)`), ok [] bool
      (False when a free block met on the way was not positive definite).
    """
    dtype = g.dtype
    eps = jnp.finfo(dtype).eps
    steps = 0.5 ** jnp.arange(_QP_STEPS, dtype=dtype)
    value = lambda x: 0.5 * x @ H @ x + g @ x

    def body(state):
        x, i, _, ok = state
        grad = g + H @ x
        clamped = _clamped(x, grad, lower, upper)
        free = ~clamped
        L = _masked_chol(H, free)
        pd = jnp.all(jnp.isfinite(L))
        grad_c = g + H @ jnp.where(clamped, x, 0.0)
        newton = -jsl.cho_solve((L, True), jnp.where(free, grad_c, 0.0))
        search = jnp.where(free, newton - x, 0.0)
        sdotg = search @ grad
        v = value(x)
        xs = jnp.clip(x + steps[:, None] * search, lower, upper)  # [S, m]
        vs = jax.vmap(value)(xs)
        armijo = (vs - v) / (steps * sdotg) >= _QP_ARMIJO
        j = jnp.argmax(armijo)
        gnorm = jnp.linalg.norm(jnp.where(free, grad, 0.0))
        stop = ~jnp.any(free) | ~pd | (sdotg >= 0) | ~jnp.any(armijo) | (gnorm <= 10 * eps * (1 + jnp.abs(v)))
        x_new = jnp.where(stop, x, xs[j])
        tiny = (v - vs[j]) <= 10 * eps * jnp.abs(v)
        return x_new, i + 1, stop | tiny, ok & pd

    x0 = jnp.clip(x0, lower, upper)
    init = (x0, jnp.int32(0), jnp.bool_(False), jnp.bool_(True))
    x, _, _, ok = lax.while_loop(lambda s: ~s[2] & (s[1] < iterations), body, init)
    free = ~_clamped(x, g + H @ x, lower, upper)
    L = _masked_chol(H, free)
    return x, free, L, ok & jnp.all(jnp.isfinite(L))


class Backward(NamedTuple):
    K: jax.Array  # [T, m, n]
    k: jax.Array  # [T, m]
    Quu: jax.Array  # [T, m, m]  regularised
    chol: jax.Array  # [T, m, m]
    free: jax.Array  # [T, m]
    dV: jax.Array  # [2]  (Σ kᵀQ_u, ½ Σ kᵀQ_uu k)
    ok: jax.Array  # []


def empty_backward(T, m, n, dtype) -> Backward:
    return Backward(
        K=jnp.zeros((T, m, n), dtype),
        k=jnp.zeros((T, m), dtype),
        Quu=jnp.zeros((T, m, m), dtype),
        chol=jnp.zeros((T, m, m), dtype),
        free=jnp.ones((T, m), bool),
        dV=jnp.zeros((2,), dtype),
        ok=jnp.bool_(False),
    )


def backward(d: Derivatives, U, k_warm, mu, lower, upper, *, regularization, constrained, qp_iterations):
    """One backward pass at regulariser mu (equations in the module docstring)."""
    m = U.shape[1]

    def step(carry, inp):
        Vx, Vxx = carry
        fx, fu, lx, lu, lxx, lux, luu, u, kw, lo, hi = inp
        Qx = lx + fx.T @ Vx
        Qu = lu + fu.T @ Vx
        Qxx = lxx + fx.T @ Vxx @ fx
        Qux = lux + fu.T @ Vxx @ fx
        Quu = _sym(luu + fu.T @ Vxx @ fu)
        if regularization == "state":
            Quu_r = Quu + mu * _sym(fu.T @ fu)
            Qux_r = Qux + mu * fu.T @ fx
        else:
            Quu_r = Quu + mu * jnp.eye(m, dtype=Quu.dtype)
            Qux_r = Qux
        if constrained:
            k, free, L, ok = box_qp(Quu_r, Qu, lo - u, hi - u, kw, qp_iterations)
        else:
            L = jnp.linalg.cholesky(Quu_r)
            free = jnp.ones((m,), bool)
            ok = jnp.all(jnp.isfinite(L))
            k = -jsl.cho_solve((L, True), Qu)
        K = jnp.where(free[:, None], -jsl.cho_solve((L, True), jnp.where(free[:, None], Qux_r, 0.0)), 0.0)
        Vx = Qx + K.T @ Quu @ k + K.T @ Qu + Qux.T @ k
        Vxx = _sym(Qxx + K.T @ Quu @ K + K.T @ Qux + Qux.T @ K)
        dV = jnp.stack([k @ Qu, 0.5 * k @ Quu @ k])
        return (Vx, Vxx), (K, k, Quu_r, L, free, ok, dV)

    xs = (d.fx, d.fu, d.lx[:-1], d.lu, d.lxx[:-1], d.lux, d.luu, U, k_warm, lower, upper)
    _, (K, k, Quu, L, free, ok, dV) = lax.scan(step, (d.lx[-1], d.lxx[-1]), xs, reverse=True)
    ok = jnp.all(ok) & jnp.all(jnp.isfinite(K)) & jnp.all(jnp.isfinite(k)) & jnp.all(jnp.isfinite(dV))
    return Backward(K, k, Quu, L, free, jnp.sum(dV, axis=0), ok)


def increase_mu(mu, delta, mu_min, factor):
    delta = jnp.maximum(factor, delta * factor)
    return jnp.maximum(mu_min, mu * delta), delta


def decrease_mu(mu, delta, mu_min, factor):
    delta = jnp.minimum(1 / factor, delta / factor)
    return jnp.where(mu * delta > mu_min, mu * delta, 0.0).astype(mu.dtype), delta


def backward_retry(d, U, k_warm, mu, delta, lower, upper, mu_min, mu_max, factor, **kw):
    """Backward pass, retried with μ increased until Q̃_uu is PD everywhere or μ > mu_max."""

    def body(state):
        first, _, mu, delta = state
        mu, delta = lax.cond(first, lambda: (mu, delta), lambda: increase_mu(mu, delta, mu_min, factor))
        bw = backward(d, U, k_warm, mu, lower, upper, **kw)
        return jnp.bool_(False), bw._replace(ok=bw.ok & (mu <= mu_max)), mu, delta

    empty = empty_backward(*U.shape, d.fx.shape[-1], U.dtype)
    cond = lambda s: s[0] | (~s[1].ok & (s[2] <= mu_max))
    _, bw, mu, delta = lax.while_loop(cond, body, (jnp.bool_(True), empty, mu, delta))
    return bw, mu, delta
