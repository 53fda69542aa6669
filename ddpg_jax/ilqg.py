"""iLQR with box-constrained controls, model-predictive control, and the iLQG stochastic controller.

The solver minimises a finite-horizon cost over a control sequence by iterating

    1. linearise the dynamics and quadratise the cost around the nominal (X, U),
    2. a regularised backward pass (Riccati-like recursion) for the gains (k, K),
    3. a line search over step sizes α, all rolled out at once with `vmap`,

inside one `lax.while_loop` (Tassa, Erez, Todorov 2012, "Synthesis and stabilization of complex
behaviors through online trajectory optimization", IROS; controls limited as in Tassa, Mansard,
Todorov 2014, "Control-limited differential dynamic programming", ICRA).

Conventions (shapes for one problem; batch with `jax.vmap`):

    n: state dim, m: control dim, T: horizon (number of controls)
    dynamics(x [n], u [m], t []) -> x' [n]                    t: traced int32 in [0, T)
    cost(x [n], u [m], t []) -> []                            t == T: terminal cost, u is zeros

`t` is a traced int32 scalar: branch on it with `jnp.where` / `lax.cond`, never with Python `if`.

Derivatives (all forward mode, so they work through MJX physics whose solver iterates; reverse mode
does not, see shared/FACTS.md): `f_x = ∂f/∂x`, `f_u = ∂f/∂u` by `vmap(jacfwd)` over time; cost
gradients and exact Hessians by forward-over-forward `jacfwd(jacfwd)`. Second derivatives of the
dynamics are dropped (iLQR, not full DDP).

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

Forward pass for each α: x̂_0 = x_0, û_t = clip(U_t + α k_t + K_t (x̂_t − X_t), lower_t, upper_t),
x̂_{t+1} = f(x̂_t, û_t, t). The largest α whose actual reduction over the expected one,
z = (J − Ĵ) / (−ΔJ(α)), exceeds `accept_ratio` (default 0.1; Tassa's code uses 0) is accepted; where
−ΔJ(α) ≤ 0 any decrease is accepted.

Regulariser schedule (Tassa 2012 §II-F), with Δ₀ = `mu_factor`:
    increase (non-PD Q̃_uu in the backward pass, or no α accepted):
        Δ ← max(Δ₀, Δ·Δ₀),   μ ← max(μ_min, μ·Δ)
    decrease (a step accepted):
        Δ ← min(1/Δ₀, Δ/Δ₀), μ ← μ·Δ if μ·Δ > μ_min else 0
A backward pass that fails is retried with a larger μ until it succeeds or μ > `mu_max`.

Stopping (`Reason`): COST_CHANGE — an accepted step lowered the cost by less than `cost_tol`·|J|, or
no step was accepted while the predicted full-step reduction −ΔJ(1) was below that (rounding noise);
GRADIENT — mean_t max_i |k_t,i| / (|U_t,i| + 1) < `grad_tol` with μ ≤ 10 μ_min (Tassa's criterion);
MAX_ITERATIONS; MU_MAX — μ exceeded `mu_max` (failure). `converged` is COST_CHANGE or GRADIENT.

After the loop (with `final_backward=True`, the default) the gains are recomputed around the final
nominal, so K, k, Q_uu in the result all belong to (X, U): after a converged solve k ≈ 0.

MPC (`mpc`): one `lax.scan` over control steps; each step warm-starts `ilqr` from the previous plan
shifted by one step (and the previous μ, Δ), runs `iterations_per_step` iterations, applies U[0].

iLQG controller (`tvlg_controller`, `sample_tvlg_action`): the time-varying linear-Gaussian policy
u_t ~ N(U_t + K_t (x_t − X_t), c · Q̃_uu,t⁻¹) around the final nominal, the maximum-entropy solution
of the local quadratic model (Levine & Koltun 2013), used for NAF's imagination rollouts.

Public: `ilqr` → `ILQRResult` (`History`, `Reason`); `mpc` → `MPCResult`; `tvlg_controller` →
`TVLGController`, `tvlg_mean`, `tvlg_covariance`, `sample_tvlg_action`; building blocks `rollout`,
`linearize` → `Derivatives`, `box_qp`.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax import lax

Dynamics = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
Cost = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

_REGULARIZATIONS = ("state", "control")
_SHIFT_FILLS = ("last", "zero")
# Projected line search inside the box QP: steps 1, 1/2, …, 2^-31 tried at once (Tassa 2014 uses
# a sequential search with factor 0.6 down to 1e-22; an m-dimensional QP makes the parallel one free).
_QP_STEPS = 32
_QP_ARMIJO = 0.1


class Reason(enum.IntEnum):
    """Why `ilqr` stopped (`ILQRResult.reason`)."""

    RUNNING = 0  # never in a result
    COST_CHANGE = 1  # converged: relative cost change (actual, or predicted for a rejected step) < cost_tol
    GRADIENT = 2  # converged: feedforward k small relative to U (Tassa's gradient norm) < grad_tol
    MAX_ITERATIONS = 3  # max_iterations reached first
    MU_MAX = 4  # failed: the regulariser exceeded mu_max (no PD Q_uu or no descent)


class Derivatives(NamedTuple):
    """Linearised dynamics and quadratised cost along a trajectory (lower-case l is the cost)."""

    fx: jax.Array  # [T, n, n]   ∂f/∂x
    fu: jax.Array  # [T, n, m]   ∂f/∂u
    lx: jax.Array  # [T+1, n]    ∂l/∂x (index T: terminal cost)
    lu: jax.Array  # [T, m]
    lxx: jax.Array  # [T+1, n, n]
    lux: jax.Array  # [T, m, n]  ∂²l/∂u∂x
    luu: jax.Array  # [T, m, m]


class History(NamedTuple):
    """Per-iteration record; index 0 is the initial state, entries after the last iteration are NaN."""

    cost: jax.Array  # [max_iterations+1]  cost of the nominal after each iteration (never increases)
    mu: jax.Array  # [max_iterations+1]    regulariser after each iteration
    alpha: jax.Array  # [max_iterations+1] accepted step size (0: rejected or no step taken)


class ILQRResult(NamedTuple):
    """Result of `ilqr`. The locally optimal controller is u_t = U_t + K_t (x_t − X_t)."""

    X: jax.Array  # [T+1, n]  nominal states, X[0] = x0
    U: jax.Array  # [T, m]    nominal controls (within the bounds)
    K: jax.Array  # [T, m, n] feedback gains around (X, U); zero rows on clamped controls
    k: jax.Array  # [T, m]    feedforward correction around (X, U); ≈ 0 once converged
    cost: jax.Array  # []     total cost of (X, U)
    iterations: jax.Array  # [] int32  iterations run (backward passes, not counting retries)
    converged: jax.Array  # [] bool   reason is COST_CHANGE or GRADIENT
    reason: jax.Array  # [] int32     a `Reason`
    mu: jax.Array  # []              final regulariser (warm-start the next solve with it)
    delta: jax.Array  # []           final regulariser factor Δ
    Quu: jax.Array  # [T, m, m]      regularised Q̃_uu of the last backward pass
    Quu_chol: jax.Array  # [T, m, m] lower Cholesky factor of Q̃_uu restricted to the free controls
    #                                (identity on clamped ones); equals chol(Q̃_uu) where nothing is clamped
    free: jax.Array  # [T, m] bool   controls not clamped by the box QP
    history: History


# ----------------------------------------------------------------------------------------------
# Rollouts and derivatives


def _times(T: int) -> jax.Array:
    return jnp.arange(T, dtype=jnp.int32)


def _forward(dynamics, cost, x0, X, U, K, k, alpha, lower, upper):
    """Closed-loop rollout û_t = clip(U_t + α k_t + K_t (x̂_t − X_t)); returns (X̂ [T+1,n], Û [T,m], Ĵ [])."""
    T, m = U.shape
    dtype = x0.dtype

    def step(x, inp):
        Xt, Ut, Kt, kt, lo, hi, t = inp
        u = jnp.clip(Ut + alpha * kt + Kt @ (x - Xt), lo, hi)
        c = jnp.asarray(cost(x, u, t), dtype)
        return jnp.asarray(dynamics(x, u, t), dtype), (x, u, c)

    xT, (Xs, Us, cs) = lax.scan(step, x0, (X[:-1], U, K, k, lower, upper, _times(T)))
    J = jnp.sum(cs) + jnp.asarray(cost(xT, jnp.zeros((m,), dtype), jnp.int32(T)), dtype)
    return jnp.concatenate([Xs, xT[None]]), Us, J


@partial(jax.jit, static_argnums=(0, 1))
def rollout(dynamics: Dynamics, cost: Cost, x0: jax.Array, U: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Open-loop rollout of U [T, m] from x0 [n]: returns (X [T+1, n], total cost [])."""
    x0 = jnp.asarray(x0)
    U = jnp.asarray(U, x0.dtype)
    T, m = U.shape
    n = x0.shape[0]
    zeros = jnp.zeros((T + 1, n), x0.dtype)
    inf = jnp.full((T, m), jnp.inf, x0.dtype)
    X, _, J = _forward(
        dynamics, cost, x0, zeros, U, jnp.zeros((T, m, n), x0.dtype), jnp.zeros_like(U), 0.0, -inf, inf
    )
    return X, J


@partial(jax.jit, static_argnums=(0, 1))
def linearize(dynamics: Dynamics, cost: Cost, X: jax.Array, U: jax.Array) -> Derivatives:
    """Dynamics Jacobians and cost gradients/Hessians along (X [T+1, n], U [T, m]), forward mode only."""
    T, m = U.shape
    dtype = X.dtype
    fx, fu = jax.vmap(jax.jacfwd(dynamics, argnums=(0, 1)))(X[:-1], U, _times(T))

    def quadratize(x, u, t):
        grad = jax.jacfwd(cost, argnums=(0, 1))

        def grad_twice(x, u):
            g = grad(x, u, t)
            return g, g

        ((lxx, _), (lux, luu)), (lx, lu) = jax.jacfwd(grad_twice, argnums=(0, 1), has_aux=True)(x, u)
        return lx, lu, lxx, lux, luu

    lx, lu, lxx, lux, luu = jax.vmap(quadratize)(X[:-1], U, _times(T))
    terminal = lambda x: cost(x, jnp.zeros((m,), dtype), jnp.int32(T))
    lxT = jax.jacfwd(terminal)(X[-1])
    lxxT = jax.jacfwd(jax.jacfwd(terminal))(X[-1])
    cast = lambda a: jnp.asarray(a, dtype)
    return Derivatives(
        fx=cast(fx),
        fu=cast(fu),
        lx=cast(jnp.concatenate([lx, lxT[None]])),
        lu=cast(lu),
        lxx=cast(jnp.concatenate([lxx, lxxT[None]])),
        lux=cast(lux),
        luu=cast(luu),
    )


# ----------------------------------------------------------------------------------------------
# Box QP and backward pass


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


class _Backward(NamedTuple):
    K: jax.Array  # [T, m, n]
    k: jax.Array  # [T, m]
    Quu: jax.Array  # [T, m, m]  regularised
    chol: jax.Array  # [T, m, m]
    free: jax.Array  # [T, m]
    dV: jax.Array  # [2]  (Σ kᵀQ_u, ½ Σ kᵀQ_uu k)
    ok: jax.Array  # []


def _empty_backward(T, m, n, dtype) -> _Backward:
    return _Backward(
        K=jnp.zeros((T, m, n), dtype),
        k=jnp.zeros((T, m), dtype),
        Quu=jnp.zeros((T, m, m), dtype),
        chol=jnp.zeros((T, m, m), dtype),
        free=jnp.ones((T, m), bool),
        dV=jnp.zeros((2,), dtype),
        ok=jnp.bool_(False),
    )


def _backward(d: Derivatives, U, k_warm, mu, lower, upper, *, regularization, constrained, qp_iterations):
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
    return _Backward(K, k, Quu, L, free, jnp.sum(dV, axis=0), ok)


def _increase(mu, delta, mu_min, factor):
    delta = jnp.maximum(factor, delta * factor)
    return jnp.maximum(mu_min, mu * delta), delta


def _decrease(mu, delta, mu_min, factor):
    delta = jnp.minimum(1 / factor, delta / factor)
    return jnp.where(mu * delta > mu_min, mu * delta, 0.0).astype(mu.dtype), delta


def _backward_retry(d, U, k_warm, mu, delta, lower, upper, mu_min, mu_max, factor, **kw):
    """Backward pass, retried with μ increased until Q̃_uu is PD everywhere or μ > mu_max."""

    def body(state):
        first, _, mu, delta = state
        mu, delta = lax.cond(first, lambda: (mu, delta), lambda: _increase(mu, delta, mu_min, factor))
        bw = _backward(d, U, k_warm, mu, lower, upper, **kw)
        return jnp.bool_(False), bw._replace(ok=bw.ok & (mu <= mu_max)), mu, delta

    empty = _empty_backward(*U.shape, d.fx.shape[-1], U.dtype)
    cond = lambda s: s[0] | (~s[1].ok & (s[2] <= mu_max))
    _, bw, mu, delta = lax.while_loop(cond, body, (jnp.bool_(True), empty, mu, delta))
    return bw, mu, delta


# ----------------------------------------------------------------------------------------------
# The solver


class _Carry(NamedTuple):
    X: jax.Array
    U: jax.Array
    cost: jax.Array
    d: Derivatives
    stale: jax.Array  # [] bool: d does not belong to (X, U)
    bw: _Backward
    mu: jax.Array
    delta: jax.Array
    it: jax.Array
    reason: jax.Array
    history: History


class _Options(NamedTuple):
    """The traced solver options, each an array in the problem's dtype (see `ilqr`)."""

    cost_tol: jax.Array  # []
    grad_tol: jax.Array  # []
    mu_init: jax.Array  # []
    delta_init: jax.Array  # []
    mu_min: jax.Array  # []
    mu_max: jax.Array  # []
    mu_factor: jax.Array  # []
    accept_ratio: jax.Array  # []
    alphas: jax.Array  # [A]


def _options(dtype, *, alphas, **scalars) -> _Options:
    alphas = 10.0 ** np.linspace(0.0, -3.0, 11) if alphas is None else alphas
    alphas = jnp.asarray(alphas, dtype)
    if alphas.ndim != 1:
        raise ValueError(f"alphas must be [A], got shape {alphas.shape}")
    for name, v in scalars.items():
        if jnp.ndim(v) != 0:
            raise ValueError(f"{name} must be a scalar, got shape {jnp.shape(v)}")
    return _Options(alphas=alphas, **{name: jnp.asarray(v, dtype) for name, v in scalars.items()})


def _check_bounds(lower, upper, T, m, dtype):
    out = []
    for name, b in (("lower", lower), ("upper", upper)):
        if b is not None:
            try:
                fits = np.broadcast_shapes(jnp.shape(b), (T, m)) == (T, m)
            except ValueError:
                fits = False
            if not fits:
                raise ValueError(f"{name} has shape {jnp.shape(b)}; it must broadcast to [T, m] = {(T, m)}")
            b = jnp.asarray(b, dtype)
        out.append(b)
    return out


def _check_problem(x0, U0):
    x0, U0 = jnp.asarray(x0), jnp.asarray(U0)
    if x0.ndim != 1 or U0.ndim != 2:
        raise ValueError(
            f"ilqr solves one problem: x0 must be [n] and U0 [T, m], got {x0.shape} and {U0.shape} "
            "(vmap over a batch)"
        )
    dtype = jnp.result_type(x0, U0, jnp.float32)
    return x0.astype(dtype), U0.astype(dtype), dtype


def _check_static(max_iterations, regularization, qp_iterations):
    if regularization not in _REGULARIZATIONS:
        raise ValueError(f"regularization={regularization!r}; expected one of {_REGULARIZATIONS}")
    for name, v, low in (("max_iterations", max_iterations, 0), ("qp_iterations", qp_iterations, 1)):
        if not isinstance(v, int) or isinstance(v, bool) or v < low:
            raise ValueError(f"{name}={v!r}; expected an int >= {low}")


def ilqr(
    dynamics: Dynamics,
    cost: Cost,
    x0: jax.Array,
    U0: jax.Array,
    *,
    lower: jax.Array | float | None = -1.0,
    upper: jax.Array | float | None = 1.0,
    max_iterations: int = 100,
    cost_tol: float = 1e-6,
    grad_tol: float = 1e-4,
    mu_init: float = 0.0,
    delta_init: float = 1.0,
    mu_min: float = 1e-6,
    mu_max: float = 1e10,
    mu_factor: float = 1.6,
    alphas: jax.Array | None = None,
    accept_ratio: float = 0.1,
    regularization: str = "state",
    qp_iterations: int = 20,
    final_backward: bool = True,
) -> ILQRResult:
    """iLQR from x0 [n] with initial controls U0 [T, m] (see the module docstring for the equations).

    Compiled once per (dynamics, cost, shapes, dtype, None-ness of the bounds, max_iterations,
    regularization, qp_iterations, final_backward): define `dynamics` and `cost` once, since a new
    function object recompiles. All other options are traced and may change (or be traced under an
    outer jit / vmap) without recompiling. `vmap` over x0 (and U0) solves a batch; each member equals
    its solo solve. Works in the dtype of x0 and U0 (float32 by default; float64 when x0 is float64
    with x64 enabled).

    Args:
      dynamics: f(x [n], u [m], t [] int32) -> x' [n].
      cost: l(x [n], u [m], t [] int32) -> []; t == T is the terminal cost (u = zeros, ignored).
      x0: [n] initial state.
      U0: [T, m] initial controls (warm start); clipped into the bounds first.
      lower, upper: control bounds broadcastable to [T, m] (default the action box [-1, 1]); None on
        both sides for unconstrained controls (Cholesky solve instead of the box QP), on one side for
        a one-sided bound. lower ≤ upper is the caller's to ensure.
      max_iterations: iterations of backward pass + line search.
      cost_tol: relative cost change for COST_CHANGE.
      grad_tol: Tassa's gradient norm for GRADIENT.
      mu_init, delta_init: initial regulariser μ and factor Δ (pass a previous result's mu, delta
        to warm-start MPC).
      mu_min, mu_max, mu_factor: μ_min, μ_max and Δ₀ of the schedule (Tassa 2012: 1e-6, 1e10, 1.6).
      alphas: [A] step sizes, largest first; default 10^linspace(0, -3, 11) (Tassa 2012).
      accept_ratio: accept α when actual/expected reduction exceeds this.
      regularization: "state" (μ on V_xx, Tassa 2012) or "control" (μ on Q_uu).
      qp_iterations: projected-Newton iterations per box QP.
      final_backward: recompute the gains around the final nominal (needed for K, k, Quu to belong
        to (X, U); MPC, which only uses U, skips it).

    Returns:
      `ILQRResult`.
    """
    _check_static(max_iterations, regularization, qp_iterations)
    x0, U0, dtype = _check_problem(x0, U0)
    lower, upper = _check_bounds(lower, upper, *U0.shape, dtype)
    opts = _options(
        dtype,
        alphas=alphas,
        cost_tol=cost_tol,
        grad_tol=grad_tol,
        mu_init=mu_init,
        delta_init=delta_init,
        mu_min=mu_min,
        mu_max=mu_max,
        mu_factor=mu_factor,
        accept_ratio=accept_ratio,
    )
    return _solve(
        dynamics,
        cost,
        x0,
        U0,
        lower,
        upper,
        opts,
        max_iterations=max_iterations,
        regularization=regularization,
        qp_iterations=qp_iterations,
        final_backward=bool(final_backward),
    )


@partial(
    jax.jit,
    static_argnames=(
        "dynamics",
        "cost",
        "max_iterations",
        "regularization",
        "qp_iterations",
        "final_backward",
    ),
)
def _solve(
    dynamics,
    cost,
    x0,
    U0,
    lower,
    upper,
    opts: _Options,
    *,
    max_iterations,
    regularization,
    qp_iterations,
    final_backward,
    limit=None,
) -> ILQRResult:
    """`ilqr` on checked arguments (x0 [n], U0 [T, m] of one float dtype; bounds None or arrays).

    `limit` (a traced int ≤ max_iterations, default max_iterations) stops after that many iterations;
    the static max_iterations sizes the history. MPC uses it to run its first, longer solve through
    the same compiled solve as the per-step ones.
    """
    dtype = x0.dtype
    T, m = U0.shape
    n = x0.shape[0]
    x_shape = jax.eval_shape(dynamics, x0, U0[0], jnp.int32(0)).shape
    c_shape = jax.eval_shape(cost, x0, U0[0], jnp.int32(0)).shape
    if x_shape != (n,) or c_shape != ():
        raise ValueError(f"dynamics must return [n] = {(n,)} and cost [], got {x_shape} and {c_shape}")

    constrained = not (lower is None and upper is None)
    lower = jnp.broadcast_to(-jnp.inf if lower is None else lower, (T, m)).astype(dtype)
    upper = jnp.broadcast_to(jnp.inf if upper is None else upper, (T, m)).astype(dtype)
    alphas, mu_min, mu_max, factor = opts.alphas, opts.mu_min, opts.mu_max, opts.mu_factor
    retry = partial(
        _backward_retry,
        lower=lower,
        upper=upper,
        mu_min=mu_min,
        mu_max=mu_max,
        factor=factor,
        regularization=regularization,
        constrained=constrained,
        qp_iterations=qp_iterations,
    )
    lin = partial(linearize, dynamics, cost)
    forward = partial(_forward, dynamics, cost, x0)

    U = jnp.clip(U0, lower, upper)
    X, _, J = forward(
        jnp.zeros((T + 1, n), dtype),
        U,
        jnp.zeros((T, m, n), dtype),
        jnp.zeros_like(U),
        jnp.zeros((), dtype),
        lower,
        upper,
    )
    d = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(lin, X, U))
    nan = jnp.full((max_iterations + 1,), jnp.nan, dtype)
    history = History(nan.at[0].set(J), nan.at[0].set(opts.mu_init), nan.at[0].set(0.0))
    if limit is None:
        limit = max_iterations
        first_reason = Reason.RUNNING if max_iterations > 0 else Reason.MAX_ITERATIONS
    else:
        limit = jnp.minimum(jnp.asarray(limit, jnp.int32), max_iterations)
        first_reason = jnp.where(limit > 0, Reason.RUNNING, Reason.MAX_ITERATIONS)
    init = _Carry(
        X,
        U,
        J,
        d,
        jnp.bool_(True),
        _empty_backward(T, m, n, dtype),
        opts.mu_init,
        opts.delta_init,
        jnp.int32(0),
        jnp.asarray(first_reason, jnp.int32),
        history,
    )

    def body(c: _Carry) -> _Carry:
        d = lax.cond(c.stale, lambda: lin(c.X, c.U), lambda: c.d)
        bw, mu, delta = retry(d, c.U, c.bw.k, c.mu, c.delta)
        small_mu = mu <= 10 * mu_min
        gnorm = jnp.mean(jnp.max(jnp.abs(bw.k) / (jnp.abs(c.U) + 1), axis=-1))
        grad_done = bw.ok & (gnorm < opts.grad_tol) & small_mu
        Xs, Us, Js = jax.vmap(lambda a: forward(c.X, c.U, bw.K, bw.k, a, lower, upper))(alphas)
        expected = -(alphas * bw.dV[0] + alphas**2 * bw.dV[1])
        actual = c.cost - Js
        safe = jnp.where(expected > 0, expected, 1.0)
        good = jnp.isfinite(Js) & jnp.where(expected > 0, actual / safe > opts.accept_ratio, actual > 0)
        j = jnp.argmax(good)
        stepped = bw.ok & ~grad_done
        accepted = stepped & jnp.any(good)
        X = jnp.where(accepted, Xs[j], c.X)
        U = jnp.where(accepted, Us[j], c.U)
        J = jnp.where(accepted, Js[j], c.cost)
        mu_up, delta_up = _increase(mu, delta, mu_min, factor)
        mu_dn, delta_dn = _decrease(mu, delta, mu_min, factor)
        new_mu = jnp.where(accepted, mu_dn, jnp.where(stepped, mu_up, mu))
        new_delta = jnp.where(accepted, delta_dn, jnp.where(stepped, delta_up, delta))
        tol = opts.cost_tol * jnp.abs(c.cost)
        # A rejected step whose predicted full-step gain is below tol: no progress measurable at this
        # tolerance (for a large μ the step is a short gradient step, whose ratio → 1 unless rounding
        # dominates), so stop as converged instead of growing μ to mu_max.
        cost_done = jnp.where(accepted, actual[j] < tol, stepped & (expected[0] < tol))
        it = c.it + 1
        reason = jnp.select(
            [~bw.ok, grad_done, cost_done, new_mu > mu_max, it >= limit],
            [Reason.MU_MAX, Reason.GRADIENT, Reason.COST_CHANGE, Reason.MU_MAX, Reason.MAX_ITERATIONS],
            Reason.RUNNING,
        ).astype(jnp.int32)
        history = History(
            c.history.cost.at[it].set(J),
            c.history.mu.at[it].set(new_mu),
            c.history.alpha.at[it].set(jnp.where(accepted, alphas[j], 0.0)),
        )
        return _Carry(X, U, J, d, accepted, bw, new_mu, new_delta, it, reason, history)

    c = lax.while_loop(lambda c: c.reason == Reason.RUNNING, body, init)
    bw, mu, delta = c.bw, c.mu, c.delta
    if final_backward:
        refresh = lambda: retry(lin(c.X, c.U), c.U, c.bw.k, c.mu, c.delta)
        bw, mu, delta = lax.cond(c.stale | ~c.bw.ok, refresh, lambda: (c.bw, c.mu, c.delta))
    converged = (c.reason == Reason.COST_CHANGE) | (c.reason == Reason.GRADIENT)
    return ILQRResult(
        X=c.X,
        U=c.U,
        K=bw.K,
        k=bw.k,
        cost=c.cost,
        iterations=c.it,
        converged=converged,
        reason=c.reason,
        mu=mu,
        delta=delta,
        Quu=bw.Quu,
        Quu_chol=bw.chol,
        free=bw.free,
        history=c.history,
    )


# ----------------------------------------------------------------------------------------------
# Time-varying linear-Gaussian controller (iLQG exploration for NAF)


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


# ----------------------------------------------------------------------------------------------
# Model-predictive control


class MPCResult(NamedTuple):
    """Closed-loop MPC episode (leading batch axis [B, ...] when x0 was batched)."""

    X: jax.Array  # [steps+1, n] executed states, X[0] = x0
    U: jax.Array  # [steps, m]   executed controls
    stage_cost: jax.Array  # [steps]  cost(X_t, U_t, 0): the executed running cost for time-invariant costs
    plan_cost: jax.Array  # [steps]   predicted horizon cost of the plan each control came from
    mu: jax.Array  # [steps]          regulariser after each solve
    iterations: jax.Array  # [steps]  iterations each solve ran
    reason: jax.Array  # [steps]      `Reason` of each solve
    plan: jax.Array  # [H, m]         shifted plan after the last step (warm start to go on)


def mpc(
    dynamics: Dynamics,
    cost: Cost,
    x0: jax.Array,
    U_init: jax.Array,
    horizon: int | None = None,
    steps: int = 100,
    iterations_per_step: int = 1,
    *,
    plant: Callable[[jax.Array, jax.Array], jax.Array] | None = None,
    initial_iterations: int = 0,
    shift_fill: str = "last",
    lower: jax.Array | float | None = -1.0,
    upper: jax.Array | float | None = 1.0,
    cost_tol: float = 1e-6,
    grad_tol: float = 1e-4,
    mu_init: float = 0.0,
    mu_min: float = 1e-6,
    mu_max: float = 1e10,
    mu_factor: float = 1.6,
    alphas: jax.Array | None = None,
    accept_ratio: float = 0.1,
    regularization: str = "state",
    qp_iterations: int = 20,
) -> MPCResult:
    """Receding-horizon iLQR: at each control step warm-start from the shifted previous plan, run
    `iterations_per_step` iLQR iterations, apply the first control, and shift (Tassa et al. 2012 §IV).

    The plan is shifted by one step and its last control repeated (`shift_fill="last"`) or zeroed
    ("zero"); μ and Δ carry over between solves (back to `mu_init`, 1 after a solve that ended in
    MU_MAX). The episode is one `lax.scan` over control steps; a batch of initial states is `vmap`ped
    over (each episode equals its solo run). Compiled once per (functions, shapes, static options);
    the first solve and the per-step ones share one compiled solve (the scan's step −1), so the
    program holds the dynamics three times (rollout, linearisation, line search) plus the plant.

    Args:
      dynamics, cost: the model and cost as for `ilqr`; `t` is the time within the horizon.
      x0: [n] or a batch [B, n] of initial states.
      U_init: [H, m] initial plan (or [B, H, m] per episode), or [m] tiled over `horizon`.
      horizon: H; needed only when U_init is [m]; must match U_init otherwise.
      steps: control steps executed.
      iterations_per_step: iLQR iterations per control step (1 is Tassa's real-time setting).
      plant: x' = plant(x, u), the system actually stepped; default `dynamics(x, u, 0)`.
      initial_iterations: iterations of a first solve from U_init before the first control (0: none).
      shift_fill: "last" or "zero", how the freed last control of the shifted plan is filled.
      lower, upper, cost_tol, …, qp_iterations: as for `ilqr` (bounds must broadcast to [H, m]).

    Returns:
      `MPCResult`.
    """
    _check_static(iterations_per_step, regularization, qp_iterations)
    if shift_fill not in _SHIFT_FILLS:
        raise ValueError(f"shift_fill={shift_fill!r}; expected one of {_SHIFT_FILLS}")
    for name, v, low in (
        ("steps", steps, 1),
        ("iterations_per_step", iterations_per_step, 1),
        ("initial_iterations", initial_iterations, 0),
    ):
        if not isinstance(v, int) or isinstance(v, bool) or v < low:
            raise ValueError(f"{name}={v!r}; expected an int >= {low}")
    x0, U_init = jnp.asarray(x0), jnp.asarray(U_init)
    if x0.ndim not in (1, 2):
        raise ValueError(f"x0 must be [n] or [B, n], got shape {x0.shape}")
    batched = x0.ndim == 2
    per_episode = batched and U_init.ndim == 3
    if U_init.ndim - per_episode == 1:
        if horizon is None:
            raise ValueError(f"U_init has shape {U_init.shape} (one control): pass horizon")
        U_init = jnp.broadcast_to(U_init[..., None, :], (*U_init.shape[:-1], horizon, U_init.shape[-1]))
    elif U_init.ndim - per_episode != 2:
        raise ValueError(f"U_init must be [H, m], [B, H, m] or [m], got shape {U_init.shape}")
    if per_episode and U_init.shape[0] != x0.shape[0]:
        raise ValueError(f"x0 has {x0.shape[0]} episodes but U_init has {U_init.shape[0]}")
    if horizon is not None and U_init.shape[-2] != horizon:
        raise ValueError(f"horizon={horizon} but U_init has {U_init.shape[-2]} steps")
    dtype = jnp.result_type(x0, U_init, jnp.float32)
    x0, U_init = x0.astype(dtype), U_init.astype(dtype)
    lower, upper = _check_bounds(lower, upper, *U_init.shape[-2:], dtype)
    opts = _options(
        dtype,
        alphas=alphas,
        cost_tol=cost_tol,
        grad_tol=grad_tol,
        mu_init=mu_init,
        delta_init=1.0,
        mu_min=mu_min,
        mu_max=mu_max,
        mu_factor=mu_factor,
        accept_ratio=accept_ratio,
    )
    run = partial(
        _mpc,
        dynamics,
        cost,
        lower=lower,
        upper=upper,
        opts=opts,
        steps=steps,
        iterations_per_step=iterations_per_step,
        plant=plant,
        initial_iterations=initial_iterations,
        shift_fill=shift_fill,
        regularization=regularization,
        qp_iterations=qp_iterations,
    )
    if batched:
        return jax.vmap(run, in_axes=(0, 0 if per_episode else None))(x0, U_init)
    return run(x0, U_init)


@partial(
    jax.jit,
    static_argnames=(
        "dynamics",
        "cost",
        "steps",
        "iterations_per_step",
        "plant",
        "initial_iterations",
        "shift_fill",
        "regularization",
        "qp_iterations",
    ),
)
def _mpc(
    dynamics,
    cost,
    x0,
    U,
    *,
    lower,
    upper,
    opts: _Options,
    steps,
    iterations_per_step,
    plant,
    initial_iterations,
    shift_fill,
    regularization,
    qp_iterations,
) -> MPCResult:
    """One MPC episode on checked arguments (x0 [n], U [H, m])."""
    if plant is None:
        plant = lambda x, u: dynamics(x, u, jnp.int32(0))
    solve = partial(
        _solve,
        dynamics,
        cost,
        lower=lower,
        upper=upper,
        regularization=regularization,
        qp_iterations=qp_iterations,
        final_backward=False,
    )
    dtype = x0.dtype
    # One compiled solve serves the first solve (`initial_iterations` from U, before any control) and
    # the per-step ones: the first is step −1 of the scan, which applies no control and keeps its plan
    # unshifted. Two call sites would put every copy of the dynamics (rollout, linearisation, line
    # search) into the program twice, which for MJX physics is most of the compile time.
    first = 1 if initial_iterations > 0 else 0
    most = max(initial_iterations, iterations_per_step)

    def step(carry, i):
        x, U, mu, delta = carry
        warm = i < 0  # the first solve
        iterations = jnp.where(warm, initial_iterations, iterations_per_step)
        res = solve(
            x, U, opts=opts._replace(mu_init=mu, delta_init=delta), max_iterations=most, limit=iterations
        )
        failed = res.reason == Reason.MU_MAX  # start the next solve afresh
        mu, delta = jnp.where(failed, opts.mu_init, res.mu), jnp.where(failed, opts.delta_init, res.delta)
        u = res.U[0]
        fill = res.U[-1:] if shift_fill == "last" else jnp.zeros_like(res.U[-1:])
        x_next = jnp.where(warm, x, jnp.asarray(plant(x, u), dtype))
        U_next = jnp.where(warm, res.U, jnp.concatenate([res.U[1:], fill]))
        out = (
            x,
            u,
            jnp.asarray(cost(x, u, jnp.int32(0)), dtype),
            res.cost,
            res.mu,
            res.iterations,
            res.reason,
        )
        return (x_next, U_next, mu, delta), out

    init = (x0, U, opts.mu_init, opts.delta_init)
    (xT, plan, _, _), outs = lax.scan(step, init, jnp.arange(-first, steps, dtype=jnp.int32))
    X, U, c, pc, mus, its, reasons = (o[first:] for o in outs)
    return MPCResult(jnp.concatenate([X, xT[None]]), U, c, pc, mus, its, reasons, plan)
