"""iLQR with box-constrained controls (Tassa et al. 2012, 2014): the solver.

The solver minimises a finite-horizon cost over a control sequence by iterating

    1. linearise the dynamics and quadratise the cost around the nominal (X, U),
    2. a regularised backward pass (Riccati-like recursion) for the gains (k, K),
    3. a line search over step sizes α, all rolled out at once with `vmap`,

inside one `lax.while_loop` (Tassa, Erez, Todorov 2012, "Synthesis and stabilization of complex
behaviors through online trajectory optimization", IROS; controls limited as in Tassa, Mansard,
Todorov 2014, "Control-limited differential dynamic programming", ICRA).

Forward pass for each α: x̂_0 = x_0, û_t = clip(U_t + α k_t + K_t (x̂_t − X_t), lower_t, upper_t),
x̂_{t+1} = f(x̂_t, û_t, t). The largest α whose actual reduction over the expected one,
z = (J − Ĵ) / (−ΔJ(α)), exceeds `accept_ratio` (default 0.1; Tassa's code uses 0) is accepted; where
−ΔJ(α) ≤ 0 any decrease is accepted.

Stopping (`Reason`): COST_CHANGE — an accepted step lowered the cost by less than `cost_tol`·|J|, or
no step was accepted while the predicted full-step reduction −ΔJ(1) was below that (rounding noise);
GRADIENT — mean_t max_i |k_t,i| / (|U_t,i| + 1) < `grad_tol` with μ ≤ 10 μ_min (Tassa's criterion);
MAX_ITERATIONS; MU_MAX — μ exceeded `mu_max` (failure). `converged` is COST_CHANGE or GRADIENT.

After the loop (with `final_backward=True`, the default) the gains are recomputed around the final
nominal, so K, k, Q_uu in the result all belong to (X, U): after a converged solve k ≈ 0.

The pieces: `derivatives` (rollouts, `linearize`), `backward` (the backward pass and the box QP);
`mpc` runs this solver in a receding horizon and `controller` turns a result into the iLQG policy.
"""

from __future__ import annotations

import enum
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ddpg_jax.control.backward import (
    Backward,
    backward_retry,
    decrease_mu,
    empty_backward,
    increase_mu,
)
from ddpg_jax.control.derivatives import Cost, Derivatives, Dynamics, forward, linearize

REGULARIZATIONS = ("state", "control")


class Reason(enum.IntEnum):
    """Why `ilqr` stopped (`ILQRResult.reason`)."""

    RUNNING = 0  # never in a result
    COST_CHANGE = 1  # converged: relative cost change (actual, or predicted for a rejected step) < cost_tol
    GRADIENT = 2  # converged: feedforward k small relative to U (Tassa's gradient norm) < grad_tol
    MAX_ITERATIONS = 3  # max_iterations reached first
    MU_MAX = 4  # failed: the regulariser exceeded mu_max (no PD Q_uu or no descent)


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


class _Carry(NamedTuple):
    X: jax.Array
    U: jax.Array
    cost: jax.Array
    d: Derivatives
    stale: jax.Array  # [] bool: d does not belong to (X, U)
    bw: Backward
    mu: jax.Array
    delta: jax.Array
    it: jax.Array
    reason: jax.Array
    history: History


class Options(NamedTuple):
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


OPTION_DEFAULTS = {
    "cost_tol": 1e-6,
    "grad_tol": 1e-4,
    "mu_init": 0.0,
    "delta_init": 1.0,
    "mu_min": 1e-6,
    "mu_max": 1e10,
    "mu_factor": 1.6,
    "accept_ratio": 0.1,
}
"""`ilqr`'s traced options and their defaults (Tassa 2012's schedule; `mpc` takes the same)."""


def make_options(dtype, *, alphas=None, **scalars) -> Options:
    """`Options` in `dtype` from the given values and `OPTION_DEFAULTS` (TypeError for other names)."""
    unknown = sorted(set(scalars) - set(OPTION_DEFAULTS))
    if unknown:
        raise TypeError(f"unknown solver options {unknown}; expected {sorted(OPTION_DEFAULTS)} or alphas")
    scalars = {**OPTION_DEFAULTS, **scalars}
    alphas = 10.0 ** np.linspace(0.0, -3.0, 11) if alphas is None else alphas
    alphas = jnp.asarray(alphas, dtype)
    if alphas.ndim != 1:
        raise ValueError(f"alphas must be [A], got shape {alphas.shape}")
    for name, v in scalars.items():
        if jnp.ndim(v) != 0:
            raise ValueError(f"{name} must be a scalar, got shape {jnp.shape(v)}")
    return Options(alphas=alphas, **{name: jnp.asarray(v, dtype) for name, v in scalars.items()})


def check_bounds(lower, upper, T, m, dtype):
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


def check_static(max_iterations, regularization, qp_iterations):
    if regularization not in REGULARIZATIONS:
        raise ValueError(f"regularization={regularization!r}; expected one of {REGULARIZATIONS}")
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
    check_static(max_iterations, regularization, qp_iterations)
    x0, U0, dtype = _check_problem(x0, U0)
    lower, upper = check_bounds(lower, upper, *U0.shape, dtype)
    opts = make_options(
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
    return solve(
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
def solve(
    dynamics,
    cost,
    x0,
    U0,
    lower,
    upper,
    opts: Options,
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
        backward_retry,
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
    roll = partial(forward, dynamics, cost, x0)

    U = jnp.clip(U0, lower, upper)
    X, _, J = roll(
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
        empty_backward(T, m, n, dtype),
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
        Xs, Us, Js = jax.vmap(lambda a: roll(c.X, c.U, bw.K, bw.k, a, lower, upper))(alphas)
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
        mu_up, delta_up = increase_mu(mu, delta, mu_min, factor)
        mu_dn, delta_dn = decrease_mu(mu, delta, mu_min, factor)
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
