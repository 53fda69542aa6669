"""Tests for ddpg_jax.dynamics: TVLG recovery at the 1/√N rate, small-N regularisation, the prior's
w → 0 limit, iLQG on a fitted model, GMM prior, sampling, and the NN model.

Data come from a known time-varying linear-Gaussian system with exploration controls independent of
the state, u_t ~ N(ū_t, σ_u² I), so the regressor moments Σ_zz,t = blockdiag(Σ_x,t, σ_u² I) are known
in closed form and the estimation error has a closed-form scale.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.stats import multivariate_normal

from ddpg_jax import dynamics, ilqg
from ddpg_jax.control import tvlg

N_X, N_U, T_SYS = 3, 2, 5
P = N_X + N_U
SIGMA_U = 0.7


def make_system(T=T_SYS, noise=0.05, seed=0):
    """A_t, B_t, c_t drifting over t; W_t diagonal with per-step scales."""
    rng = np.random.default_rng(seed)
    A0 = rng.normal(size=(N_X, N_X))
    A0 *= 0.8 / np.linalg.norm(A0, 2)
    A1 = rng.normal(size=(N_X, N_X))
    A1 *= 0.15 / np.linalg.norm(A1, 2)
    B0, B1 = rng.normal(size=(N_X, N_U)), 0.3 * rng.normal(size=(N_X, N_U))
    s = np.sin(2 * np.pi * np.arange(T) / T)
    A = A0 + s[:, None, None] * A1
    B = B0 + s[:, None, None] * B1
    c = 0.5 * np.cos(2 * np.pi * np.arange(T) / T)[:, None] * rng.normal(size=N_X)
    W = np.stack([np.diag(noise**2 * (1.0 + 0.5 * np.sin(t + np.arange(N_X)))) for t in range(T)])
    u_bar = 0.3 * np.sin(0.7 * np.arange(T))[:, None] * np.ones(N_U)
    return A, B, c, W, u_bar


def rollout(system, N, seed):
    A, B, c, W, u_bar = system
    T = A.shape[0]
    rng = np.random.default_rng(seed)
    X = np.zeros((N, T + 1, N_X))
    U = u_bar + SIGMA_U * rng.normal(size=(N, T, N_U))
    X[:, 0] = 0.5 * rng.normal(size=(N, N_X))
    for t in range(T):
        w = rng.normal(size=(N, N_X)) * np.sqrt(np.diag(W[t]))
        X[:, t + 1] = X[:, t] @ A[t].T + U[:, t] @ B[t].T + c[t] + w
    return X, U


def regressor_moments(system):
    """Exact mean [T, P] and covariance [T, P, P] of z_t = [x_t; u_t]."""
    A, B, c, W, u_bar = system
    mx, Sx = np.zeros(N_X), 0.25 * np.eye(N_X)
    means, covs = [], []
    for t in range(A.shape[0]):
        means.append(np.concatenate([mx, u_bar[t]]))
        covs.append(np.block([[Sx, np.zeros((N_X, N_U))], [np.zeros((N_U, N_X)), SIGMA_U**2 * np.eye(N_U)]]))
        mx = A[t] @ mx + B[t] @ u_bar[t] + c[t]
        Sx = A[t] @ Sx @ A[t].T + SIGMA_U**2 * B[t] @ B[t].T + W[t]
    return np.array(means), np.array(covs)


def rms(a):
    return float(np.sqrt(np.mean(np.square(a))))


SYSTEM = make_system()
F_TRUE = np.concatenate([SYSTEM[0], SYSTEM[1]], axis=-1)  # [T, n, n+m]


def test_recovers_at_one_over_sqrt_n():
    """RMS errors of F, f, Σ against the closed-form sampling standard errors, at N = 50, 500, 5000.

    Least squares: Var(F̂_t,ij) ≈ W_t,ii (Σ_zz,t⁻¹)_jj / N and Var(f̂_t,i) ≈ W_t,ii (1 + μ_zᵀ Σ_zz⁻¹ μ_z) / N;
    the ML noise covariance (divisor N) has Var(Σ̂_ij) ≈ (W_ii W_jj + W_ij²) / N and bias −(P+1)/N · W.
    Measured error / predicted at N = 50, 500, 5000: F 1.02 0.89 1.05, f 0.89 1.05 1.09, Σ 0.96 1.00 1.12
    (75, 15 and 45 entries, so ±10–20 % sampling spread); RMS(F̂ − F) = 0.0145, 0.0040, 0.0015.
    Asserted: every ratio in [0.6, 1.5], each tenfold N shrinks the error by 2–5 (√10 ≈ 3.2), and
    RMS(F̂ − F) < 3e-3 at N = 5000.
    """
    A, B, c, W, u_bar = SYSTEM
    mz, Sz = regressor_moments(SYSTEM)
    Szz_inv = np.linalg.inv(Sz)
    Wd = np.diagonal(W, axis1=1, axis2=2)  # [T, n]
    f_true = c
    ratios = {"F": [], "f": [], "cov": []}
    errors = {"F": [], "f": [], "cov": []}
    for N in (50, 500, 5000):
        X, U = rollout(SYSTEM, N, seed=N)
        tv = dynamics.fit_tvlg(X, U)
        assert (
            tv.F.shape == (T_SYS, N_X, P) and tv.f.shape == (T_SYS, N_X) and tv.cov.shape == (T_SYS, N_X, N_X)
        )
        se_F = np.sqrt(np.mean(Wd[:, :, None] * np.diagonal(Szz_inv, axis1=1, axis2=2)[:, None, :] / N))
        lever = 1.0 + np.einsum("ti,tij,tj->t", mz, Szz_inv, mz)
        se_f = np.sqrt(np.mean(Wd * lever[:, None] / N))
        var_cov = (Wd[:, :, None] * Wd[:, None, :] + W**2) / N
        bias_cov = -(P + 1) / N * W
        se_cov = np.sqrt(np.mean(var_cov + bias_cov**2))
        for name, err, se in (
            ("F", rms(tv.F - F_TRUE), se_F),
            ("f", rms(tv.f - f_true), se_f),
            ("cov", rms(tv.cov - W), se_cov),
        ):
            errors[name].append(err)
            ratios[name].append(err / se)
    for name in ratios:
        np.testing.assert_array_less(0.6, ratios[name], err_msg=name)
        np.testing.assert_array_less(ratios[name], 1.5, err_msg=name)
        # Each tenfold N shrinks the error by about √10 ≈ 3.2.
        shrink = np.array(errors[name][:-1]) / np.array(errors[name][1:])
        np.testing.assert_array_less(2.0, shrink, err_msg=name)
        np.testing.assert_array_less(shrink, 5.0, err_msg=name)
    # Absolute scale at N = 5000 (se_F ≈ 1e-3 here).
    assert errors["F"][-1] < 3e-3


def test_small_n_bounded_with_ridge_and_prior():
    """N = 3 < n + m + 1 = 6: the joint covariance is rank 2, yet both fits are finite, Σ is PSD and F
    is within the scale of the truth; the pooled prior (over 3 × 20 tuples) is closer.

    Measured mean RMS(F̂ − F) over 8 data sets (RMS of the true F: 0.554): ridge 1e-6 → 0.432 (a
    minimum-norm interpolant: hardly better than F = 0), prior (K = 1, w = 1) → 0.102.
    Asserted: ridge < RMS(F) and prior < 0.2 and < ridge / 2.
    """
    system = make_system(T=20)
    F_true = np.concatenate([system[0], system[1]], axis=-1)
    errs_ridge, errs_prior = [], []
    for seed in range(8):
        X, U = rollout(system, 3, seed=100 + seed)
        for tv, errs in (
            (dynamics.fit_tvlg(X, U), errs_ridge),
            (dynamics.fit_tvlg(X, U, prior=dynamics.fit_prior(X, U), prior_weight=1.0), errs_prior),
        ):
            for a in tv:
                assert np.all(np.isfinite(a))
            assert np.linalg.eigvalsh(np.asarray(tv.cov)).min() > -1e-6
            errs.append(rms(tv.F - F_true))
    assert np.mean(errs_ridge) < rms(F_true)
    assert np.mean(errs_prior) < 0.2
    assert np.mean(errs_prior) < np.mean(errs_ridge) / 2
    # One episode: ridge alone gives F = 0 (no spread to regress on) and f = the observed x_{t+1}.
    X, U = rollout(system, 1, seed=0)
    tv = dynamics.fit_tvlg(X, U)
    np.testing.assert_allclose(tv.F, 0.0, atol=1e-6)
    np.testing.assert_allclose(tv.f, X[0, 1:], atol=1e-5)


def test_prior_weight_to_zero_gives_plain_fit():
    X, U = rollout(SYSTEM, 50, seed=1)
    with jax.enable_x64(True):
        X, U = jnp.asarray(X), jnp.asarray(U)
        plain = dynamics.fit_tvlg(X, U)
        prior = dynamics.fit_prior(X, U)
        for kappa in (0.0, None):  # κ = 0 (the default) and the full NIW, κ = w
            diffs = []
            for w in (1.0, 1e-1, 1e-2, 1e-3):
                tv = dynamics.fit_tvlg(
                    X, U, prior=prior, prior_weight=w, prior_mean_weight=w if kappa is None else 0.0
                )
                diffs.append(max(float(jnp.abs(a - b).max()) for a, b in zip(tv, plain, strict=True)))
            # First order in w: each tenfold smaller weight moves the fit ~10× closer.
            np.testing.assert_allclose(np.array(diffs[:-1]) / np.array(diffs[1:]), 10.0, rtol=0.2)
            assert diffs[0] > 1e-3  # the prior does change the fit at w = 1
            tv0 = dynamics.fit_tvlg(X, U, prior=prior, prior_weight=0.0, prior_mean_weight=0.0)
            for a, b in zip(tv0, plain, strict=True):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_posterior_formulas_against_numpy():
    """One step by hand: μ = (N z̄ + κ μ₀)/(N + κ), Σ = (N S + w Σ₀ + Nκ/(N+κ) DDᵀ)/(N + w), then condition."""
    X, U = rollout(SYSTEM, 4, seed=2)
    rng = np.random.default_rng(3)
    d = 2 * N_X + N_U
    mu0 = rng.normal(size=d)
    G = rng.normal(size=(d, d))
    S0 = G @ G.T / d + np.eye(d)
    w, kappa, ridge = 2.5, 1.5, 1e-3
    with jax.enable_x64(True):
        prior = dynamics.Prior(jnp.zeros(1), jnp.asarray(mu0[None]), jnp.asarray(S0[None]))
        tv = dynamics.fit_tvlg(
            jnp.asarray(X), jnp.asarray(U), prior=prior, prior_weight=w, prior_mean_weight=kappa, ridge=ridge
        )
    t = 3
    Z = np.concatenate([X[:, t], U[:, t], X[:, t + 1]], axis=-1)
    N = Z.shape[0]
    zbar = Z.mean(0)
    S = np.cov(Z.T, bias=True)
    D = zbar - mu0
    mu = (N * zbar + kappa * mu0) / (N + kappa)
    Sig = (N * S + w * S0 + N * kappa / (N + kappa) * np.outer(D, D)) / (N + w)
    Szz = Sig[:P, :P] + ridge * np.eye(P)
    F = Sig[P:, :P] @ np.linalg.inv(Szz)
    np.testing.assert_allclose(tv.F[t], F, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tv.f[t], mu[P:] - F @ mu[:P], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tv.cov[t], Sig[P:, P:] - F @ Sig[:P, P:], rtol=1e-9, atol=1e-12)


def test_vmap_matches_single_fits():
    data = [rollout(SYSTEM, 20, seed=s) for s in range(3)]
    Xs = jnp.asarray(np.stack([x for x, _ in data]), jnp.float32)
    Us = jnp.asarray(np.stack([u for _, u in data]), jnp.float32)
    ridges = jnp.array([1e-6, 1e-3, 1e-1], jnp.float32)
    batched = jax.vmap(lambda X, U, r: dynamics.fit_tvlg(X, U, ridge=r))(Xs, Us, ridges)
    for i in range(3):
        single = dynamics.fit_tvlg(Xs[i], Us[i], ridge=ridges[i])
        for a, b in zip(batched, single, strict=True):
            np.testing.assert_allclose(a[i], b, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="disagree"):
        dynamics.fit_tvlg(Xs[0], Us[0, :, :-1])
    with pytest.raises(ValueError, match="components"):
        dynamics.fit_prior(Xs[0], Us[0], components=2)  # no key


def test_predict_sample_log_likelihood():
    X, U = rollout(SYSTEM, 200, seed=4)
    tv = dynamics.fit_tvlg(jnp.asarray(X, jnp.float32), jnp.asarray(U, jnp.float32))
    # A singular covariance at t = 3 still samples, with noise only along its range.
    tv = tv._replace(cov=tv.cov.at[3].set(jnp.diag(jnp.array([1e-2, 0.0, 0.0]))))
    x, u = jnp.asarray(X[0, 2], jnp.float32), jnp.asarray(U[0, 2], jnp.float32)
    keys = jax.random.split(jax.random.key(0), 10000)

    @jax.jit
    def probe(tv, x, u, keys):
        t = jnp.int32(2)
        xs = jax.vmap(lambda k: dynamics.sample(tv, x, u, t, k))(keys)
        ll = dynamics.log_likelihood(tv, x, u, xs[0], t, jitter=0.0)
        singular = dynamics.sample(tv, x, u, jnp.int32(3), keys[0])
        return dynamics.predict(tv, x, u, t), xs, ll, singular

    mean, xs, ll, x3 = probe(tv, x, u, keys)
    np.testing.assert_allclose(mean, tv.F[2] @ np.concatenate([x, u]) + tv.f[2], rtol=1e-5, atol=1e-6)
    # Mean within ~5 standard errors (σ ≤ 0.06/√10⁴ = 6e-4); covariance within ~5 (√(2/10⁴) = 1.4 %).
    np.testing.assert_allclose(xs.mean(0), mean, atol=3e-3)
    np.testing.assert_allclose(np.cov(np.asarray(xs).T), tv.cov[2], rtol=0.07, atol=2e-5)
    np.testing.assert_allclose(ll, multivariate_normal.logpdf(xs[0], mean, tv.cov[2]), rtol=1e-4)
    mean3 = tv.F[3] @ np.concatenate([x, u]) + tv.f[3]
    assert np.all(np.isfinite(x3)) and np.allclose(x3[1:], mean3[1:], atol=1e-5)
    assert abs(x3[0] - mean3[0]) > 1e-4  # noise in the one direction of nonzero variance


def test_gmm_prior_em():
    """K=1 is the pooled Gaussian; K=2 EM separates a two-cluster mixture of tuples (weights 0.3, 0.7)."""
    X, U = rollout(SYSTEM, 30, seed=5)
    p1 = dynamics.fit_prior(X, U)
    Z = np.concatenate([X[:, :-1], U, X[:, 1:]], axis=-1).reshape(-1, 2 * N_X + N_U)
    np.testing.assert_allclose(p1.means[0], Z.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(p1.covs[0], np.cov(Z.T, bias=True) + 1e-6 * np.eye(Z.shape[1]), atol=1e-5)

    rng = np.random.default_rng(6)
    d = 2 * N_X + N_U
    centres = np.stack([np.full(d, -2.0), np.full(d, 2.0)])
    labels = rng.random(2000) < 0.3
    Zc = np.where(labels[:, None], centres[0], centres[1]) + 0.5 * rng.normal(size=(2000, d))
    Xc = np.stack([Zc[:, :N_X], Zc[:, N_X + N_U :]], axis=1)  # [M, 2, n]: one step each
    Uc = Zc[:, None, N_X : N_X + N_U]
    p2 = dynamics.fit_prior(Xc, Uc, components=2, key=jax.random.key(1))
    order = np.argsort(np.asarray(p2.means[:, 0]))
    np.testing.assert_allclose(np.exp(p2.log_weights)[order], [0.3, 0.7], atol=0.03)
    np.testing.assert_allclose(p2.means[order], centres, atol=0.1)
    np.testing.assert_allclose(p2.covs[order], np.broadcast_to(0.25 * np.eye(d), (2, d, d)), atol=0.05)
    # Collapsed at a time step whose samples lie in cluster 0: the prior is that component.
    mu0, S0 = tvlg._collapse(p2, jnp.asarray(Zc[labels][:10], jnp.float32))
    np.testing.assert_allclose(mu0, centres[0], atol=0.1)


# ---------------------------------------------------------------------------------------------
# iLQG on the fitted model of a noise-free linear system equals iLQG on the true one

T_LQ = 10
LQ_SYSTEM = make_system(T=T_LQ, noise=0.0, seed=7)
LQ_Q, LQ_R = np.diag([1.0, 2.0, 0.5]), 0.1 * np.eye(N_U)
TRACES = {"fitted": 0}


def true_dynamics(x, u, t):
    A, B, c = (jnp.asarray(a, x.dtype) for a in LQ_SYSTEM[:3])
    return A[t] @ x + B[t] @ u + c[t]


def lq_cost(x, u, t):
    Q, R = jnp.asarray(LQ_Q, x.dtype), jnp.asarray(LQ_R, x.dtype)
    return jnp.where(t == T_LQ, 5.0 * x @ Q @ x, x @ Q @ x + u @ R @ u)


@jax.jit
def plan_on_fit(tvlg, x0, U0):
    TRACES["fitted"] += 1
    return ilqg.ilqr(dynamics.as_dynamics(tvlg), lq_cost, x0, U0, lower=None, upper=None)


def test_ilqr_on_fitted_model_equals_true():
    X, U = rollout(LQ_SYSTEM, 40, seed=8)
    with jax.enable_x64(True):
        tv = dynamics.fit_tvlg(jnp.asarray(X), jnp.asarray(U), ridge=1e-12)
        F_true = np.concatenate([LQ_SYSTEM[0], LQ_SYSTEM[1]], axis=-1)
        np.testing.assert_allclose(tv.F, F_true, atol=1e-8)
        np.testing.assert_allclose(tv.cov, 0.0, atol=1e-10)
        x0, U0 = jnp.array([1.0, -0.5, 0.3]), jnp.zeros((T_LQ, N_U))
        # The true system is itself a TVLG: planning on it through the same compiled planner is iLQG
        # on the true model (as_dynamics equals the true dynamics function, checked below).
        exact = dynamics.TVLG(jnp.asarray(F_true), jnp.asarray(LQ_SYSTEM[2]), jnp.zeros((T_LQ, N_X, N_X)))
        ref = plan_on_fit(exact, x0, U0)
        res = plan_on_fit(tv, x0, U0)
        assert bool(ref.converged) and bool(res.converged)
        np.testing.assert_allclose(res.K, ref.K, atol=1e-6)
        np.testing.assert_allclose(res.U, ref.U, atol=1e-6)
        np.testing.assert_allclose(res.cost, ref.cost, rtol=1e-8)
        # The reference is the optimum of the true problem: its cost is the true rollout's, and one more
        # iteration on the true dynamics cannot improve it.
        _, J = ilqg.rollout(true_dynamics, lq_cost, x0, ref.U)
        np.testing.assert_allclose(ref.cost, J, rtol=1e-10)
        assert float(jnp.abs(ref.k).max()) < 1e-6
        # Two fits, one trace: the planner is compiled once per shapes, not per model.
        assert TRACES["fitted"] == 1
        dyn = dynamics.as_dynamics(tv)
        dyn4 = dynamics.as_dynamics(tv, offset=4)  # a plan starting at step 4 uses F_4, F_5, …
        u = jnp.array([0.3, -0.2])
        for t in range(T_LQ):
            np.testing.assert_allclose(
                dyn(x0, u, jnp.int32(t)), true_dynamics(x0, u, jnp.int32(t)), atol=1e-8
            )
        np.testing.assert_allclose(dyn4(x0, u, jnp.int32(1)), true_dynamics(x0, u, jnp.int32(5)), atol=1e-8)


# ---------------------------------------------------------------------------------------------
# Neural-network model


def test_nn_model_fits_nonlinear_map():
    """x' = x + 0.3 [sin(2 x₀) + u₀, x₀ x₁ − 0.5 u₁]: the residual MSE drops more than 10× in 300 Adam
    steps of batch 128 (measured: 0.198 → 0.0020, 100×), with the default (200, 200) network."""
    model = dynamics.make_nn_model(2, 2)
    rng = np.random.default_rng(9)
    x = rng.uniform(-1.5, 1.5, size=(2048, 2)).astype(np.float32)
    u = rng.uniform(-1.0, 1.0, size=(2048, 2)).astype(np.float32)
    x_next = x + 0.3 * np.stack([np.sin(2 * x[:, 0]) + u[:, 0], x[:, 0] * x[:, 1] - 0.5 * u[:, 1]], -1)
    params = model.init(jax.random.key(0))
    opt_state = model.opt_init(params)
    loss = jax.jit(model.loss)
    loss0 = float(loss(params, (x, u, x_next)))

    data = jnp.asarray(np.concatenate([x, u, x_next], -1))

    @jax.jit
    def train(params, opt_state):
        def step(carry, idx):
            params, opt_state = carry
            xb, ub, xnb = jnp.split(data[idx], 3, axis=-1)
            params, opt_state, loss = model.fit_step(params, opt_state, xb, ub, xnb)
            return (params, opt_state), loss

        idx = jax.random.randint(jax.random.key(1), (300, 128), 0, 2048)
        return jax.lax.scan(step, (params, opt_state), idx)

    (params, opt_state), _ = train(params, opt_state)
    loss1 = float(loss(params, (x, u, x_next)))
    print(f"NN loss {loss0:.4f} -> {loss1:.5f}")
    assert loss1 < loss0 / 10
    pred = jax.jit(model.apply)(params, x, u)
    assert pred.shape == (2048, 2) and rms(pred - x_next) < 0.05  # residuals have RMS ≈ 0.3
    # Normalisation statistics are data-set constants: training leaves them alone; the learning rate
    # lives in the optimiser state, where it can be traced.
    p_norm = model.normalize(params, x, u, x_next)
    np.testing.assert_allclose(p_norm.out_std, np.std(x_next - x, 0) + 1e-6, rtol=1e-4)
    p2, _, _ = jax.jit(model.fit_step)(p_norm, model.opt_init(p_norm), x[:128], u[:128], x_next[:128])
    for a, b in zip(p2[1:], p_norm[1:], strict=True):
        np.testing.assert_array_equal(a, b)
    assert float(opt_state.hyperparams["learning_rate"]) == pytest.approx(1e-3)


def test_nn_renormalize_keeps_predictions_and_weights_select_rows():
    """Weighted statistics equal those of the selected rows; `renormalize` sets them and leaves the
    model's predictions unchanged (an exact affine reparameterisation of the first and last layers),
    while plain `normalize` moves them; a dimension constant in the old data is set plainly."""
    model = dynamics.make_nn_model(3, 2, (16, 16))
    rng = np.random.default_rng(10)
    x = rng.normal(size=(256, 3)).astype(np.float32) * np.array([1.0, 5.0, 0.0], np.float32)  # x₂ ≡ 0
    u = rng.uniform(-1, 1, size=(256, 2)).astype(np.float32)
    x_next = x + 0.1 * np.tanh(
        x @ rng.normal(size=(3, 3)).astype(np.float32) + u @ np.ones((2, 3), np.float32)
    )
    # Old statistics from the first 64 rows (x₂ constant there), new from all 256 with x₂ spread.
    params = model.normalize(model.init(jax.random.key(2)), x[:64], u[:64], x_next[:64])
    x2 = x.copy()
    x2[64:, 2] = rng.normal(size=192)
    keep = np.arange(256) < 100
    weighted = model.normalize(params, x2, u, x_next, weights=keep)
    plain = model.normalize(params, x2[:100], u[:100], x_next[:100])
    for a, b in zip(weighted[1:], plain[1:], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # No weight at all: nothing to standardise on, the parameters stay as they were.
    none = model.normalize(params, x2, u, x_next, weights=np.zeros(256))
    for a, b in zip(jax.tree.leaves(none), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(a, b)

    new = jax.jit(model.renormalize)(params, x2, u, x_next)
    np.testing.assert_allclose(new.in_std[:2], np.std(np.concatenate([x2, u], 1), 0)[:2] + 1e-6, rtol=1e-4)
    xs = x[:64]  # x₂ = 0, the old data's constant: where the old model was defined
    before, after = model.apply(params, xs, u[:64]), model.apply(new, xs, u[:64])
    np.testing.assert_allclose(after, before, rtol=1e-4, atol=1e-5)
    moved = model.apply(model.normalize(params, x2, u, x_next), xs, u[:64])
    assert float(jnp.max(jnp.abs(moved - before))) > 1e-2  # plain re-standardisation changes the model
    # The x₂ column was constant (std 1e-6): its rows are kept, not multiplied by s'/s ≈ 10⁶.
    first = lambda p: p.net["Dense_0"]["kernel"]  # noqa: E731
    np.testing.assert_array_equal(first(new)[2], first(params)[2])
    # As ilqr dynamics: the same prediction, and jacfwd gives the local linearisation.
    dyn = dynamics.nn_dynamics(model, new)
    np.testing.assert_allclose(dyn(xs[0], u[0], jnp.int32(3)), after[0], rtol=1e-6, atol=1e-6)
    J = jax.jacfwd(dyn, argnums=(0, 1))(xs[0], u[0], jnp.int32(0))
    h = 1e-2
    fd = (dyn(xs[0], u[0] + h * jnp.eye(2)[0], 0) - dyn(xs[0], u[0] - h * jnp.eye(2)[0], 0)) / (2 * h)
    np.testing.assert_allclose(J[1][:, 0], fd, rtol=2e-2, atol=2e-4)
