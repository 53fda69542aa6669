"""Time-varying linear-Gaussian dynamics fitted from episodes (Gu et al. 2016, arXiv 1603.00748, §5).

The TVLG model is refitted every few episodes from the N episodes of the latest batch (N parallel
envs = N episodes); iLQG plans on it and model-based NAF imagines rollouts under it ("NAF + iLQG,
TVLG"). The neural-network alternative (the paper's "-NN") is `control.nn_model`.

TVLG fit (`fit_tvlg`). At each step t the N samples z_i = [x_t; u_t; x_{t+1}]_i ∈ R^d, d = 2n + m,
give the empirical mean z̄ and (biased) covariance S = (1/N) Σ_i (z_i − z̄)(z_i − z̄)ᵀ. A prior
N(μ₀, Σ₀) with covariance weight w (`prior_weight`) and mean weight κ (`prior_mean_weight`), both in
pseudo-episodes against the N real ones, gives the posterior joint moments

    μ = (N z̄ + κ μ₀) / (N + κ)
    Σ = (N S + w Σ₀ + (N κ / (N + κ)) (z̄ − μ₀)(z̄ − μ₀)ᵀ) / (N + w)

— the normal-inverse-Wishart posterior with κ₀ = κ, Ψ = w Σ₀ and ν₀ chosen so that the divisor is
N + w (Murphy 2007, "Conjugate Bayesian analysis of the Gaussian distribution"). κ = w is the
full NIW: the moments of the mixture (N/(N+w))·empirical + (w/(N+w))·prior. κ = 0 (the default) is
an inverse-Wishart prior on the covariance with a flat prior on the mean, μ = z̄, Σ = (N S + w Σ₀)/(N + w):
the prior then shapes only the slopes, as a matrix-normal prior on F centred on the prior's
regression Σ₀,yz Σ₀,zz⁻¹, and does not tilt them to explain the gap between the local mean and the
pooled one (in the measurements below κ = w is never better). w = κ = 0 is the plain fit. Then the ridge is
added to the conditioning block, Σ_zz ← Σ_zz + ridge·I with z = [x; u] (never to the x_{t+1} block):

    F_t = Σ_yz Σ_zz⁻¹,   f_t = μ_y − F_t μ_z,   Σ_t = Σ_yy − Σ_yz Σ_zz⁻¹ Σ_zy    (y = x_{t+1}),

so x_{t+1} ~ N(F_t [x_t; u_t] + f_t, Σ_t). Σ_t is a Schur complement of a PSD matrix with a ridged
block, hence PSD (symmetrised). Without prior and with ridge → 0 this is least squares per t, and Σ_t
the ML residual covariance (divisor N, biased low by (n + m + 1)/N).

The prior (`fit_prior`) is a Gaussian mixture over all (x_t, u_t, x_{t+1}) tuples of recent data
pooled over time (Levine & Abbeel 2014, "Learning neural network policies with guided policy search
under unknown dynamics", §3.1): `components=1` is the pooled Gaussian in closed form, more components
are fitted by EM. At step t the mixture is collapsed to one Gaussian with the component weights
π_k = mean_i p(k | z_i,t) of that step's samples: μ₀ = Σ_k π_k μ_k and
Σ₀ = Σ_k π_k (Σ_k + (μ_k − μ₀)(μ_k − μ₀)ᵀ), which then enter the formulas above.

Ridge vs prior, measured on linear and nonlinear test systems (the tables are in
benchmarks/RESULTS.md, "TVLG fit: ridge vs prior"): below N = n + m + 1 ridge alone only keeps the
fit finite; the pooled prior wins by 10–15× on a discretised physical system, whose F_t ≈ I + dt·J_t
stay close to their pooled average, and costs nothing at N = 50; the EM mixture did not beat one
Gaussian. Defaults: ridge 1e-6 (a numerical guard), prior_weight 1, prior_mean_weight 0 — pass a
prior whenever N is near or below n + m + 1.

Public: `TVLG`, `fit_tvlg`, `predict`, `sample`, `as_dynamics`, `log_likelihood`; `Prior`,
`fit_prior`.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import lax

from ddpg_jax.control.derivatives import Dynamics

# ----------------------------------------------------------------------------------------------
# Time-varying linear-Gaussian model


class TVLG(NamedTuple):
    """x_{t+1} ~ N(F_t [x_t; u_t] + f_t, cov_t), t = 0 … T−1."""

    F: jax.Array  # [T, n, n+m]  [A_t, B_t]
    f: jax.Array  # [T, n]       offset
    cov: jax.Array  # [T, n, n]  noise covariance (PSD)


class Prior(NamedTuple):
    """Gaussian mixture over joint tuples z = [x_t; u_t; x_{t+1}] (K = 1: one Gaussian)."""

    log_weights: jax.Array  # [K]       normalised: logsumexp = 0
    means: jax.Array  # [K, d]          d = 2n + m
    covs: jax.Array  # [K, d, d]


def _sym(a: jax.Array) -> jax.Array:
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def _joint(X: jax.Array, U: jax.Array) -> jax.Array:
    """[..., T+1, n], [..., T, m] -> z [..., T, 2n+m] = [x_t; u_t; x_{t+1}]."""
    return jnp.concatenate([X[..., :-1, :], U, X[..., 1:, :]], axis=-1)


def _check_data(X, U, name: str) -> tuple[jax.Array, jax.Array]:
    X, U = jnp.asarray(X), jnp.asarray(U)
    if X.ndim < 2 or U.ndim != X.ndim:
        raise ValueError(f"{name}: X must be [..., T+1, n] and U [..., T, m], got {X.shape} and {U.shape}")
    if X.shape[:-2] != U.shape[:-2] or X.shape[-2] != U.shape[-2] + 1:
        raise ValueError(f"{name}: X {X.shape} and U {U.shape} disagree; expected [..., T+1, n], [..., T, m]")
    dtype = jnp.result_type(X, U, jnp.float32)
    return X.astype(dtype), U.astype(dtype)


def _moments(Z: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean [d] and biased covariance [d, d] (divisor N) of Z [N, d]."""
    mean = jnp.mean(Z, axis=0)
    D = Z - mean
    return mean, _sym(D.T @ D / Z.shape[0])


def _gmm_logpdf(Z: jax.Array, prior: Prior) -> jax.Array:
    """log π_k + log N(z_i | μ_k, Σ_k): [N, K]."""
    d = Z.shape[-1]
    L = jnp.linalg.cholesky(prior.covs)  # [K, d, d]

    def component(Lk, mk):
        r = jsl.solve_triangular(Lk, (Z - mk).T, lower=True)  # [d, N]
        logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(Lk)))
        return -0.5 * (jnp.sum(r**2, axis=0) + logdet + d * jnp.log(2.0 * jnp.pi))

    return jax.vmap(component, out_axes=1)(L, prior.means) + prior.log_weights


def _collapse(prior: Prior, Z: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The mixture moment-matched to one Gaussian, components weighted by Z's mean responsibilities."""
    if prior.means.shape[0] == 1:
        return prior.means[0], prior.covs[0]
    resp = jax.nn.softmax(_gmm_logpdf(Z, prior), axis=-1)  # [N, K]
    pi = jnp.mean(resp, axis=0)
    mu0 = pi @ prior.means
    D = prior.means - mu0
    return mu0, _sym(jnp.einsum("k,kij->ij", pi, prior.covs) + (pi[:, None] * D).T @ D)


def _fit_step(Zt, prior, prior_weight, prior_mean_weight, ridge, n, m):
    """Posterior moments and conditioning at one time step (equations in the module docstring)."""
    N = Zt.shape[0]
    mu, S = _moments(Zt)
    if prior is not None:
        mu0, S0 = _collapse(prior, Zt)
        w = jnp.asarray(prior_weight, Zt.dtype)
        kappa = jnp.asarray(prior_mean_weight, Zt.dtype)
        D = mu - mu0
        S = (N * S + w * S0 + (N * kappa / (N + kappa)) * jnp.outer(D, D)) / (N + w)
        mu = (N * mu + kappa * mu0) / (N + kappa)
    p = n + m
    Szz = S[:p, :p] + jnp.asarray(ridge, Zt.dtype) * jnp.eye(p, dtype=Zt.dtype)
    Syz = S[p:, :p]
    L = jnp.linalg.cholesky(Szz)
    F = jsl.cho_solve((L, True), Syz.T).T  # Σ_yz Σ_zz⁻¹
    f = mu[p:] - F @ mu[:p]
    cov = _sym(S[p:, p:] - F @ Syz.T)
    return F, f, cov


@jax.jit
def _fit_tvlg(X, U, ridge, prior, prior_weight, prior_mean_weight):
    n, m = X.shape[-1], U.shape[-1]
    Z = jnp.swapaxes(_joint(X, U), 0, 1)  # [T, N, d]
    F, f, cov = jax.vmap(lambda Zt: _fit_step(Zt, prior, prior_weight, prior_mean_weight, ridge, n, m))(Z)
    return TVLG(F, f, cov)


def fit_tvlg(
    X: jax.Array,
    U: jax.Array,
    *,
    ridge: float | jax.Array = 1e-6,
    prior: Prior | None = None,
    prior_weight: float | jax.Array = 1.0,
    prior_mean_weight: float | jax.Array = 0.0,
) -> TVLG:
    """Fit x_{t+1} ~ N(F_t [x_t; u_t] + f_t, Σ_t) at every step from N episodes.

    Args:
      X: [N, T+1, n] states of N episodes (N may be 1 with a prior, or with ridge > 0).
      U: [N, T, m] controls.
      ridge: added to the [x; u] block of the joint covariance before conditioning (absolute, in the
        data's units²); traced.
      prior: a `Prior` from `fit_prior` (None: the empirical moments alone).
      prior_weight: w, the prior covariance's weight in pseudo-episodes against the N real ones; traced.
      prior_mean_weight: κ, the prior mean's weight (0: the local mean, the default; = w: the full
        normal-inverse-Wishart posterior); traced.

    Returns:
      `TVLG` (F [T, n, n+m], f [T, n], cov [T, n, n]) in the dtype of the data. Jitted; `vmap` over
      data sets (and ridge / the weights) works, and new values never recompile.
    """
    X, U = _check_data(X, U, "fit_tvlg")
    if X.ndim != 3:
        raise ValueError(f"fit_tvlg: X must be [N, T+1, n] and U [N, T, m], got {X.shape} and {U.shape}")
    if prior is not None:
        d = 2 * X.shape[-1] + U.shape[-1]
        if prior.means.shape[-1] != d:
            raise ValueError(f"fit_tvlg: prior is over d={prior.means.shape[-1]} but the data have 2n+m={d}")
        prior = jax.tree.map(lambda a: jnp.asarray(a, X.dtype), prior)
    return _fit_tvlg(X, U, ridge, prior, prior_weight, prior_mean_weight)


def predict(tvlg: TVLG, x: jax.Array, u: jax.Array, t: jax.Array) -> jax.Array:
    """Mean next state [n]: F_t [x; u] + f_t."""
    return tvlg.F[t] @ jnp.concatenate([x, u]) + tvlg.f[t]


def _cov_sqrt(cov: jax.Array) -> jax.Array:
    """A square root R with R Rᵀ = cov for a PSD (possibly singular) cov (eigendecomposition)."""
    lam, V = jnp.linalg.eigh(cov)
    return V * jnp.sqrt(jnp.maximum(lam, 0.0))


def sample(tvlg: TVLG, x: jax.Array, u: jax.Array, t: jax.Array, key: jax.Array) -> jax.Array:
    """x' [n] ~ N(F_t [x; u] + f_t, Σ_t) (Σ_t may be singular)."""
    z = jax.random.normal(key, tvlg.f.shape[-1:], tvlg.f.dtype)
    return predict(tvlg, x, u, t) + _cov_sqrt(tvlg.cov[t]) @ z


def log_likelihood(tvlg: TVLG, x: jax.Array, u: jax.Array, x_next: jax.Array, t: jax.Array, jitter=1e-8):
    """log N(x_next | F_t [x; u] + f_t, Σ_t + jitter·I): a held-out score for choosing ridge / prior."""
    n = x_next.shape[-1]
    L = jnp.linalg.cholesky(tvlg.cov[t] + jitter * jnp.eye(n, dtype=tvlg.cov.dtype))
    r = jsl.solve_triangular(L, x_next - predict(tvlg, x, u, t), lower=True)
    return -0.5 * (r @ r + n * jnp.log(2.0 * jnp.pi)) - jnp.sum(jnp.log(jnp.diagonal(L)))


def as_dynamics(tvlg: TVLG, offset: jax.Array | int = 0) -> Dynamics:
    """The mean model as `dynamics(x, u, t) -> x'` for `ilqg.ilqr` / `ilqg.mpc`: step t uses F_{offset+t}
    (clipped to T−1), so an MPC horizon can start mid-episode.

    Each call makes a new function, and `ilqr` compiles per function object: call `ilqr` inside your
    own `jax.jit` that takes the `TVLG` as an argument, which then compiles once for every refit.
    """
    T = tvlg.f.shape[0]

    def dynamics(x, u, t):
        return predict(tvlg, x, u, jnp.clip(offset + t, 0, T - 1))

    return dynamics


# ----------------------------------------------------------------------------------------------
# Prior: Gaussian mixture over pooled tuples


@partial(jax.jit, static_argnames=("components", "iterations"))
def _fit_gmm(Z, key, reg, *, components, iterations):
    M, d = Z.shape
    eye = jnp.eye(d, dtype=Z.dtype)
    mean, cov = _moments(Z)
    cov = cov + reg * eye
    if components == 1:
        return Prior(jnp.zeros((1,), Z.dtype), mean[None], cov[None])
    # Start: K distinct data points as means, the pooled covariance for each, equal weights.
    idx = jax.random.choice(key, M, (components,), replace=False)
    init = Prior(
        jnp.full((components,), -jnp.log(components), Z.dtype),
        Z[idx],
        jnp.broadcast_to(cov, (components, d, d)),
    )

    def em(prior, _):
        resp = jax.nn.softmax(_gmm_logpdf(Z, prior), axis=-1)  # [M, K]
        # One pseudo-point at the pooled moments per component keeps empty components well posed.
        Nk = jnp.sum(resp, axis=0) + 1.0
        means = (resp.T @ Z + mean) / Nk[:, None]

        def scatter(r, mk):
            D = Z - mk
            return (r[:, None] * D).T @ D

        covs = (jax.vmap(scatter, in_axes=(1, 0))(resp, means) + cov) / Nk[:, None, None]
        logw = jnp.log(Nk) - jnp.log(jnp.sum(Nk))
        return Prior(logw, means, _sym(covs) + reg * eye), None

    prior, _ = lax.scan(em, init, None, iterations)
    return prior


def fit_prior(
    X: jax.Array,
    U: jax.Array,
    *,
    components: int = 1,
    key: jax.Array | None = None,
    iterations: int = 20,
    reg: float = 1e-6,
) -> Prior:
    """Gaussian mixture over all (x_t, u_t, x_{t+1}) of X [..., T+1, n], U [..., T, m], pooled over time
    and episodes (concatenate recent batches along the leading axis).

    Args:
      components: K (static). 1: the pooled Gaussian in closed form; > 1: `iterations` EM steps
        from K random tuples (needs `key`), each component's statistics regularised by one pseudo-tuple
        at the pooled moments.
      reg: added to every component covariance's diagonal.

    Returns:
      `Prior` (log_weights [K], means [K, d], covs [K, d, d]).
    """
    X, U = _check_data(X, U, "fit_prior")
    if not isinstance(components, int) or isinstance(components, bool) or components < 1:
        raise ValueError(f"fit_prior: components={components!r}; expected an int >= 1")
    if not isinstance(iterations, int) or isinstance(iterations, bool) or iterations < 0:
        raise ValueError(f"fit_prior: iterations={iterations!r}; expected an int >= 0")
    Z = _joint(X, U).reshape(-1, 2 * X.shape[-1] + U.shape[-1])
    if components > Z.shape[0]:
        raise ValueError(f"fit_prior: components={components} exceeds the {Z.shape[0]} tuples given")
    if components > 1 and key is None:
        raise ValueError("fit_prior: components > 1 needs a key for the EM initialisation")
    if key is None:
        key = jax.random.key(0)  # unused by the closed form
    return _fit_gmm(Z, key, jnp.asarray(reg, Z.dtype), components=components, iterations=iterations)
