"""NAF (Gu et al. 2016): algebra, precision noise, the overflow guard, a discounted LQR with a
closed-form answer, probe environments through the compiled loop, and a learning threshold."""

from __future__ import annotations

import dataclasses
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from probes import Probe, ProbeSpec

from ddpg_jax import agents, naf
from ddpg_jax.config import CONFIG_KEYS, HPARAM_KEYS, Config, HParams, validate
from ddpg_jax.train import make_train
from ddpg_jax.types import Transition

TrainConfig = Config


def tiny(act_dim=3, obs_dim=4, norm="none", seed=0, scale=0.5, **kw):
    """A small NAF state whose parameters are all N(0, scale²), so V, μ and L are far from trivial."""
    cfg = TrainConfig(algo="naf", actor_hidden=(8, 8), norm=norm, **kw)
    hp = HParams(critic_lr=1e-2, critic_weight_decay=0.0, gamma=0.9, tau=0.1).as_arrays()
    spec = types.SimpleNamespace(obs_dim=obs_dim, act_dim=act_dim)
    state = naf.init(jax.random.key(seed), spec, cfg, hp)
    if scale:
        leaves, tree = jax.tree.flatten(state.net["params"])
        keys = jax.random.split(jax.random.key(seed + 100), len(leaves))
        params = tree.unflatten(
            [scale * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves, strict=True)]
        )
        state = state.replace(net={**state.net, "params": params}, target={**state.target, "params": params})
    return cfg, hp, state


def batch(n=6, obs_dim=4, act_dim=3, seed=1):
    rng = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(rng.uniform(-1, 1, s), jnp.float32)
    discount = jnp.asarray([1.0, 0.0] + [1.0] * (n - 2))
    return Transition(f(n, obs_dim), f(n, act_dim), f(n), discount, f(n, obs_dim))


def np_tril(raw, act_dim, bound=naf.LOG_DIAG_BOUND):
    raw = np.asarray(raw, np.float64)
    L = np.zeros(raw.shape[:-1] + (act_dim, act_dim))
    rows, cols = np.tril_indices(act_dim)
    L[..., rows, cols] = raw
    i = np.arange(act_dim)
    L[..., i, i] = np.exp(bound * np.tanh(L[..., i, i] / bound))
    return L


# Algebra ------------------------------------------------------------------------------------------


def test_tril_by_hand_and_against_numpy():
    # A = 2, raw = [0, 2, 0]: L = [[e^0, 0], [2, e^0]] = [[1, 0], [2, 1]], P = L Lᵀ = [[1, 2], [2, 5]].
    L = naf.tril(jnp.asarray([0.0, 2.0, 0.0]), 2)
    np.testing.assert_array_equal(np.asarray(L), [[1.0, 0.0], [2.0, 1.0]])
    # d = u − μ = [1, −1]: dᵀPd = 1 − 4 + 5 = 2, so A = −1.
    a = naf.advantage(jnp.zeros(2), L, jnp.asarray([1.0, -1.0]))
    assert float(a) == pytest.approx(-1.0, abs=1e-6)
    # A = 4, batch [5, 3] of raw vectors (10 entries each), against an independent NumPy fill.
    raw = jax.random.normal(jax.random.key(0), (5, 3, 10)) * 2.0
    np.testing.assert_allclose(np.asarray(naf.tril(raw, 4)), np_tril(raw, 4), rtol=1e-5, atol=1e-6)
    assert np.all(np.triu(np.asarray(naf.tril(raw, 4)), k=1) == 0)
    with pytest.raises(ValueError, match="needs 10"):
        naf.tril(jnp.zeros((9,)), 4)


def test_advantage_against_numpy():
    rng = np.random.default_rng(0)
    raw, mu, u = rng.normal(size=(7, 6)), rng.uniform(-1, 1, (7, 3)), rng.uniform(-1, 1, (7, 3))
    L = np_tril(raw, 3)
    P = L @ np.swapaxes(L, -1, -2)
    expected = -0.5 * np.einsum("bi,bij,bj->b", u - mu, P, u - mu)
    got = naf.advantage(
        jnp.asarray(mu, jnp.float32), naf.tril(jnp.asarray(raw, jnp.float32), 3), jnp.asarray(u)
    )
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(got) <= 0)


def test_p_is_positive_definite():
    # 2 000 random raw vectors of scale 3 (diagonals deep into the bound): every eigenvalue of P > 0.
    raw = jax.random.normal(jax.random.key(1), (2000, 10)) * 3.0
    L = np.asarray(naf.tril(raw, 4), np.float64)
    P = L @ np.swapaxes(L, -1, -2)
    eig = np.linalg.eigvalsh(P)
    assert eig.min() > 0
    np.testing.assert_allclose(P, np.swapaxes(P, -1, -2))
    # det P = Π L_ii² ≥ e^(−2·5·4): the bound on the log-diagonal bounds P away from singular.
    assert np.all(np.linalg.det(P) >= np.exp(-2 * naf.LOG_DIAG_BOUND * 4) * 0.99)


def test_q_at_mu_is_v_gradient_zero_hessian_minus_p():
    _, _, state = tiny()
    obs = jax.random.uniform(jax.random.key(2), (5, 4), minval=-1, maxval=1)
    u = jax.random.uniform(jax.random.key(3), (5, 3), minval=-1, maxval=1)

    @jax.jit
    def probe(state, obs, u):
        v, mu, L = naf.heads(state, obs)
        q1 = lambda o, a: naf.q_value(state, o, a)
        return dict(
            v=v,
            mu=mu,
            P=L @ jnp.swapaxes(L, -1, -2),
            q_mu=naf.q_value(state, obs, mu),
            value=naf.value(state, obs),
            policy=naf.policy(state, obs),
            grad_at_mu=jax.vmap(jax.grad(q1, argnums=1))(obs, mu),
            hess=jax.vmap(jax.hessian(q1, argnums=1))(obs, u),
            q_u=naf.q_value(state, obs, u),
        )

    r = jax.device_get(probe(state, obs, u))
    assert r["v"].std() > 0.1 and r["mu"].std() > 0.1  # nontrivial heads
    np.testing.assert_allclose(r["q_mu"], r["v"], rtol=0, atol=1e-6)  # Q(x, μ) = V
    np.testing.assert_allclose(r["value"], r["v"], rtol=0, atol=0)
    np.testing.assert_allclose(r["policy"], r["mu"], rtol=0, atol=0)
    np.testing.assert_allclose(r["grad_at_mu"], 0.0, atol=1e-6)  # ∇_u Q(x, μ) = 0
    # Q is exactly quadratic in u: ∇²_u Q = −P at any u, not only at μ.
    np.testing.assert_allclose(r["hess"], -r["P"], rtol=1e-5, atol=1e-5)
    assert np.all(r["q_u"] < r["v"])  # μ is the maximiser: any other action is worse


def test_init_starts_at_identity_p_and_zero_value():
    # DDPG's final-layer init U[-3e-3, 3e-3]: V ≈ 0, μ ≈ 0 and raw ≈ 0, so L ≈ I.
    _, _, state = tiny(scale=0)
    v, mu, L = naf.heads(state, jnp.ones((2, 4)))
    assert np.abs(np.asarray(v)).max() < 0.05 and np.abs(np.asarray(mu)).max() < 0.05
    np.testing.assert_allclose(np.asarray(L), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=0.05)
    assert set(state.net["params"]) == {"value", "mu", "l"}  # three separate towers


# Precision noise -----------------------------------------------------------------------------------


def test_precision_noise_covariance_is_c_times_p_inverse():
    # ε ~ N(0, σ²I) → L⁻ᵀε ~ N(0, σ²P⁻¹). 400 000 samples: the relative Frobenius error of a sample
    # covariance is ≈ √(2/n)·O(1) ≈ 0.3 %; 2 % is a safe bound that a wrong transform misses by far.
    sigma, n = 0.3, 400_000
    L = naf.tril(jnp.asarray([0.3, 1.5, -0.4, -0.8, 0.5, 0.9]), 3)
    eps = sigma * jax.random.normal(jax.random.key(4), (n, 3))
    z = np.asarray(naf.precision_noise(jnp.broadcast_to(L, (n, 3, 3)), eps), np.float64)
    Lnp = np.asarray(L, np.float64)
    target = sigma**2 * np.linalg.inv(Lnp @ Lnp.T)
    cov = np.cov(z, rowvar=False)
    rel = lambda c: np.linalg.norm(c - target) / np.linalg.norm(target)
    assert rel(cov) < 0.02
    assert np.abs(z.mean(0)).max() < 0.01 * np.sqrt(np.diag(target)).max() * 5
    # L⁻¹ε (the wrong side) has covariance σ²(LᵀL)⁻¹, far from σ²P⁻¹ for this L
    wrong = np.linalg.solve(Lnp, np.asarray(eps[:n], np.float64).T).T
    assert rel(np.cov(wrong, rowvar=False)) > 0.2
    # the triangular solve is an exact L⁻ᵀ
    np.testing.assert_allclose(z[:5], np.linalg.solve(Lnp.T, np.asarray(eps[:5]).T).T, rtol=1e-4, atol=1e-6)


def test_precision_noise_switch_threshold_from_env_steps():
    # ⌈300 / 4⌉ − ⌈100 / 4⌉ = 75 − 25 = 50 learning iterations of 5 updates: from update 250.
    cfg = TrainConfig(num_envs=4, warmup_steps=100, updates_per_step=5, naf_precision_noise_after=300)
    assert naf.precision_noise_start(cfg) == 250
    assert naf.precision_noise_start(dataclasses.replace(cfg, naf_precision_noise_after=60)) == 0
    assert naf.precision_noise_start(dataclasses.replace(cfg, naf_precision_noise_after=-1)) == -1


def with_precision_from(static, start):
    return dataclasses.replace(static, config=dataclasses.replace(static.config, precision_noise_from=start))


def test_explore_switches_to_precision_noise_at_its_step():
    _, _, state = tiny(scale=0.3, naf_precision_noise_after=0)
    state = state.replace(static=with_precision_from(state.static, 3))
    obs = jax.random.uniform(jax.random.key(5), (4, 4), minval=-1, maxval=1)
    eps = 0.05 * jax.random.normal(jax.random.key(6), (4, 3))
    _, mu, L = naf.heads(state, obs)
    explore = jax.jit(naf.explore)
    before = explore(state.replace(step=jnp.int32(2)), obs, eps)
    after = explore(state.replace(step=jnp.int32(3)), obs, eps)
    np.testing.assert_allclose(before, jnp.clip(mu + eps, -1, 1), atol=1e-6)
    np.testing.assert_allclose(after, jnp.clip(mu + naf.precision_noise(L, eps), -1, 1), atol=1e-6)
    assert np.abs(np.asarray(after - before)).max() > 1e-3
    # off (-1): the plain μ + ε at any step
    off = state.replace(static=with_precision_from(state.static, -1), step=jnp.int32(10**6))
    np.testing.assert_allclose(naf.explore(off, obs, eps), before, atol=1e-6)
    # bounds hold whatever the noise
    assert np.abs(np.asarray(naf.explore(state, obs, 100 * eps))).max() <= 1.0


# Loss, target, update ------------------------------------------------------------------------------


def test_td_target_loss_and_l2_by_hand():
    _, hp, state = tiny()
    # make the target differ from the online network: y must come from the target's V
    state = state.replace(target=jax.tree.map(lambda x: 0.8 * x, state.target))
    b = batch()
    y = naf.td_target(state, b, hp)
    v_next = naf.value(state.replace(net=state.target), b.next_obs)
    np.testing.assert_allclose(y, b.reward + 0.9 * b.discount * v_next, rtol=1e-6, atol=1e-6)
    assert float(y[1]) == float(b.reward[1])  # terminal: y = r exactly
    # no norm: training and inference mode agree, so L = mean (V + A − y)²
    params = state.net["params"]
    l0, (td, q, *_) = naf.loss(params, state, b, y, hp)
    v, mu, L = naf.heads(state, b.obs)
    expected_q = v + naf.advantage(mu, L, b.action)
    np.testing.assert_allclose(q, expected_q, rtol=1e-6, atol=1e-6)
    assert float(l0) == pytest.approx(float(jnp.mean((expected_q - y) ** 2)), rel=1e-5)
    l1, _ = naf.loss(params, state, b, y, hp._replace(critic_weight_decay=jnp.float32(0.01)))
    kernels = [w for p, w in jax.tree_util.tree_leaves_with_path(params) if p[-1].key == "kernel"]
    assert float(l1 - l0) == pytest.approx(0.01 * 0.5 * sum(float(jnp.sum(w**2)) for w in kernels), rel=1e-4)


def test_update_is_adam_step_then_soft_update():
    _, hp, state = tiny()
    b = batch()
    y = naf.td_target(state, b, hp)
    grads = jax.jit(jax.grad(lambda p: naf.loss(p, state, b, y, hp)[0]))(state.net["params"])
    new, metrics = jax.jit(naf.update)(state, b, hp)
    # Adam's first step moves each parameter by ≈ lr·sign(g) (lr = critic_lr = 1e-2)
    for n_, o, g in zip(
        *(jax.tree.leaves(t) for t in (new.net["params"], state.net["params"], grads)), strict=True
    ):
        mask = np.abs(np.asarray(g)) > 1e-4
        np.testing.assert_allclose(np.asarray(n_ - o)[mask], -1e-2 * np.sign(np.asarray(g))[mask], rtol=1e-3)
    # θ' ← 0.1·θ_new + 0.9·θ'_old
    expected = jax.tree.map(lambda t, o: 0.1 * o + 0.9 * t, state.target, new.net)
    jax.tree.map(lambda a, c: np.testing.assert_allclose(a, c, rtol=1e-6, atol=1e-7), new.target, expected)
    assert int(new.step) == 1
    assert set(metrics) >= {"losses/critic_loss", "losses/q_values", "losses/v_values", "losses/advantage"}
    assert float(metrics["losses/advantage"]) <= 0


def test_no_target_network_uses_online_network():
    _, hp, state = tiny(target_network=False)
    state = state.replace(target=jax.tree.map(lambda x: x + 1.0, state.target))
    b = batch()
    expected = b.reward + 0.9 * b.discount * naf.value(state, b.next_obs)
    np.testing.assert_allclose(naf.td_target(state, b, hp), expected, rtol=1e-6, atol=1e-6)
    new, _ = jax.jit(naf.update)(state, b, hp)
    jax.tree.map(np.testing.assert_array_equal, new.target, state.target)


def test_batch_norm_statistics_move_in_update():
    _, hp, state = tiny(norm="batch", scale=0)
    new, metrics = naf.update(state, batch(), hp)
    for head in ("value", "mu", "l"):
        assert not np.allclose(new.net["batch_stats"][head]["bn_in"]["mean"], 0.0)
    assert np.isfinite(float(metrics["losses/critic_loss"]))


def test_overflow_guard_gives_finite_loss_and_gradients():
    # Unguarded, exp(1e4) = inf in float32 and the loss would be inf/NaN.
    assert not np.isfinite(float(jnp.exp(jnp.float32(1e4))))
    raw = jnp.asarray([1e4, 0.5, -1e4])  # A = 2: diagonal entries 0 and 2
    L = naf.tril(raw, 2)
    np.testing.assert_allclose(np.diag(np.asarray(L)), [np.exp(5.0), np.exp(-5.0)], rtol=1e-5)
    # through the whole update: the L head's bias puts ±1e4 on every diagonal entry
    _, hp, state = tiny(act_dim=3)
    diag = np.flatnonzero(np.tril_indices(3)[0] == np.tril_indices(3)[1])
    for sign in (1.0, -1.0):
        params = state.net["params"]
        bias = params["l"]["out"]["bias"].at[diag].set(sign * 1e4)
        params = {**params, "l": {**params["l"], "out": {**params["l"]["out"], "bias": bias}}}
        s = state.replace(net={**state.net, "params": params}, target={**state.target, "params": params})
        b = batch()
        y = naf.td_target(s, b, hp)
        (value, _), grads = jax.value_and_grad(naf.loss, has_aux=True)(params, s, b, y, hp)
        assert np.isfinite(float(value))
        assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
        new, metrics = naf.update(s, b, hp)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(new.net))
        assert all(np.isfinite(float(m)) for m in metrics.values())
        eps = jnp.ones((6, 3))
        assert np.all(np.isfinite(np.asarray(naf.precision_noise(naf.heads(s, b.obs)[2], eps))))


def test_jit_equals_no_jit_and_traces_once():
    # Layer norm, not batch norm: a bias feeding batch norm has an exactly-zero gradient, so its float
    # noise (~1e-7, different under XLA fusion) becomes ±lr in Adam's first step — equal in law only.
    _, hp, state = tiny(norm="layer")
    b = batch()
    traces = []

    def counted(s, b, h):
        traces.append(1)
        return naf.update(s, b, h)

    jitted = jax.jit(counted)
    s1, m1 = jitted(state, b, hp)
    s1, m1 = jitted(s1, b, hp._replace(critic_lr=jnp.float32(3e-3)))  # traced lr: no retrace
    s2, m2 = naf.update(state, b, hp)
    s2, m2 = naf.update(s2, b, hp._replace(critic_lr=jnp.float32(3e-3)))
    assert len(traces) == 1
    jax.tree.map(lambda a, c: np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-6), s1.net, s2.net)
    for k in m1:
        assert float(m1[k]) == pytest.approx(float(m2[k]), rel=1e-5, abs=1e-7)


def test_registered_and_paper_defaults_are_valid_fields():
    assert agents.get("naf") is naf.AGENT and naf.AGENT.update is naf.update
    over = naf.PAPER_DEFAULTS
    assert set(over) <= set(CONFIG_KEYS) | set(HPARAM_KEYS)
    assert over["updates_per_step"] == 5 and over["actor_hidden"] == (200, 200)
    assert over["critic_lr"] in (1e-4, 1e-3, 1e-2) and over["noise_sigma"] in (0.1, 0.3, 1.0)


# Discounted LQR --------------------------------------------------------------------------------------


def riccati(A, B, Q, R, gamma):
    """S of V(x) = −xᵀSx, K of μ(x) = Kx and P of the NAF advantage for r = −(xᵀQx + uᵀRu)."""
    S = scipy.linalg.solve_discrete_are(np.sqrt(gamma) * A, np.sqrt(gamma) * B, Q, R)
    M = R + gamma * B.T @ S @ B
    # S solves S = Q + γAᵀSA − γ²AᵀSB(R + γBᵀSB)⁻¹BᵀSA
    residual = Q + gamma * A.T @ S @ A - gamma**2 * A.T @ S @ B @ np.linalg.solve(M, B.T @ S @ A) - S
    assert np.abs(residual).max() < 1e-10
    return S, -np.linalg.solve(M, gamma * B.T @ S @ A), 2 * M


LQR_GAMMA = 0.9
# Contractive enough that x' = Ax + Bu stays in the box [-1, 1]² for every x in it and u ∈ [-1, 1]
# (row sums 0.6+0.3+0.1 = 1 and 0.2+0.5+0.3 = 1), so targets never query V outside the data.
LQR_FIT = (np.array([[0.6, 0.3], [-0.2, 0.5]]), np.array([[0.1], [0.3]]), np.eye(2), np.array([[0.5]]))


def lqr_batch(key, mats, n):
    A, B, Q, R = (jnp.asarray(m, jnp.float32) for m in mats)
    x_key, u_key = jax.random.split(key)
    x = jax.random.uniform(x_key, (n, 2), minval=-1, maxval=1)
    u = jax.random.uniform(u_key, (n, 1), minval=-1, maxval=1)
    r = -(jnp.einsum("bi,ij,bj->b", x, Q, x) + jnp.einsum("bi,ij,bj->b", u, R, u))
    return Transition(x, u, r, jnp.ones(n), x @ A.T + u @ B.T)


def test_lqr_fitted_q_iteration_reaches_the_discounted_riccati_solution():
    # What is tested: NAF's own network and `update`, on (x, u) drawn uniformly from [-1, 1]³ with the
    # true dynamics and reward, i.e. fitted Q-iteration with y = r + γV'(x') from the soft-updated target
    # net, iterated 5 000 times. The fixed point is the Riccati Q: V = −xᵀSx, μ = Kx, P = 2(R + γBᵀSB).
    # V and μ are ReLU-MLP approximations (64-64) of a quadratic and a linear map on the box, so the
    # comparison is on the inner box [-0.9, 0.9]² with approximation tolerances: |V − V*| ≤ 4 % of
    # max|V*| (seen: 1.4 %), |μ − μ*| ≤ 0.03 (seen 0.007), P within 3 % (seen 0.7 %).
    S, K, P_star = riccati(*LQR_FIT, LQR_GAMMA)
    cfg = Config(algo="naf", actor_hidden=(64, 64), norm="none")
    hp = HParams(critic_lr=1e-3, critic_weight_decay=0.0, gamma=LQR_GAMMA, tau=0.01).as_arrays()
    state = naf.init(jax.random.key(0), types.SimpleNamespace(obs_dim=2, act_dim=1), cfg, hp)

    @jax.jit
    def fit(state, key):
        step = lambda s, k: naf.update(s, lqr_batch(k, LQR_FIT, 256), hp)
        return jax.lax.scan(step, state, jax.random.split(key, 5_000))

    state, metrics = fit(state, jax.random.key(1))
    assert float(jnp.mean(metrics["losses/critic_loss"][-500:])) < 1e-3
    grid = np.stack(np.meshgrid(np.linspace(-0.9, 0.9, 19), np.linspace(-0.9, 0.9, 19)), -1).reshape(-1, 2)
    v, mu, L = naf.heads(state, jnp.asarray(grid, jnp.float32))
    v_star = -np.einsum("bi,ij,bj->b", grid, S, grid)
    assert np.abs(np.asarray(v) - v_star).max() <= 0.04 * np.abs(v_star).max()
    assert np.abs(np.asarray(mu) - grid @ K.T).max() <= 0.03
    P = np.asarray(L @ jnp.swapaxes(L, -1, -2))
    np.testing.assert_allclose(P, np.broadcast_to(P_star, P.shape), rtol=0.03)


class LQRState(NamedTuple):
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array
    t: jax.Array
    key: jax.Array


class LQREnv:
    """x' = Ax + Bu, r = −(xᵀQx + uᵀRu), x₀ ~ U[-1, 1]², obs = x; a time limit of `horizon` steps
    truncates (bootstraps), so the discounted optimum is the infinite-horizon Riccati controller."""

    def __init__(self, mats, horizon=20):
        self.mats = mats
        self.A, self.B, self.Q, self.R = (jnp.asarray(m, jnp.float32) for m in mats)
        self.horizon = horizon
        self.spec = ProbeSpec("lqr", obs_dim=2, act_dim=1, episode_length=horizon)

    def reset(self, key):
        key, x_key = jax.random.split(key)
        x = jax.random.uniform(x_key, (2,), minval=-1, maxval=1)
        no = jnp.zeros((), bool)
        return LQRState(x, jnp.zeros(()), no, no, x, jnp.zeros((), jnp.int32), key)

    def step(self, state, u):
        x = state.obs
        reward = -(x @ self.Q @ x + u @ self.R @ u)
        x_next = self.A @ x + self.B @ u
        t = state.t + 1
        done = t >= self.horizon
        fresh = self.reset(state.key)
        return LQRState(
            jnp.where(done, fresh.obs, x_next),
            reward,
            jnp.zeros((), bool),
            done,
            x_next,
            jnp.where(done, 0, t),
            jnp.where(done, fresh.key, jax.random.split(state.key)[0]),
        )


def discounted_return(env, policy, x0, gamma, steps=60):
    x, total = jnp.asarray(x0, jnp.float32), 0.0
    for t in range(steps):
        u = policy(x)
        total = total + gamma**t * -(
            jnp.einsum("bi,ij,bj->b", x, env.Q, x) + jnp.einsum("bi,ij,bj->b", u, env.R, u)
        )
        x = x @ env.A.T + u @ env.B.T
    return float(jnp.mean(total))


def test_learns_the_lqr_controller_through_the_loop():
    # Learning threshold: NAF with Gaussian exploration through `make_train`, 4 000 env steps (8 envs,
    # 2 updates per step). A lightly damped system (|eig A| = 0.93) where control matters: the zero
    # policy's return is ≈ 2× the optimum's. The greedy policy must close ≥ 90 % of the gap between
    # the zero policy and the Riccati controller on 64 fixed starts in [-0.5, 0.5]² (seen: 99 %).
    mats = (np.array([[0.9, 0.3], [-0.2, 0.9]]), np.array([[0.1], [0.5]]), np.eye(2), np.array([[0.5]]))
    _, K, _ = riccati(*mats, LQR_GAMMA)
    env = LQREnv(mats)
    cfg = Config(
        env="lqr",
        algo="naf",
        total_steps=4_000,
        num_envs=8,
        batch_size=64,
        replay_capacity=8_192,
        warmup_steps=512,
        updates_per_step=2,
        actor_hidden=(64, 64),
        norm="none",
        noise="gaussian",
        eval_every=4_000,
        eval_episodes=8,
    )
    hp = HParams(
        critic_lr=1e-3, critic_weight_decay=0.0, gamma=LQR_GAMMA, tau=0.01, noise_sigma=0.3
    ).as_arrays()
    validate(cfg, hp)
    final, history = jax.jit(make_train(cfg, env).train)(jax.random.key(0), hp)
    x0 = np.asarray(jax.random.uniform(jax.random.key(5), (64, 2), minval=-0.5, maxval=0.5))
    j_naf = discounted_return(env, lambda x: naf.policy(final.agent, x), x0, LQR_GAMMA)
    j_opt = discounted_return(
        env, lambda x: jnp.clip(x @ jnp.asarray(K.T, jnp.float32), -1, 1), x0, LQR_GAMMA
    )
    j_zero = discounted_return(env, lambda x: jnp.zeros((x.shape[0], 1)), x0, LQR_GAMMA)
    assert j_zero < 1.5 * j_opt  # the task is not trivial (returns are negative)
    assert (j_naf - j_zero) / (j_opt - j_zero) >= 0.9
    assert np.isfinite(np.asarray(history["eval/episodic_return"])).all()


# Probe environments through the compiled loop ------------------------------------------------------

GAMMA = 0.9


def run_probe(env, **kw):
    base = dict(
        env="probe",
        algo="naf",
        total_steps=3_000,
        num_envs=8,
        batch_size=64,
        replay_capacity=4_096,
        warmup_steps=256,
        updates_per_step=2,
        actor_hidden=(32, 32),
        norm="none",
        noise="gaussian",
        eval_every=1_000,
        eval_episodes=4,
    )
    base.update(kw)
    cfg = TrainConfig(**base)
    hp = HParams(critic_lr=3e-3, critic_weight_decay=0.0, gamma=GAMMA, tau=0.05, noise_sigma=0.3).as_arrays()
    validate(cfg, hp)
    return jax.jit(make_train(cfg, env).train)(jax.random.key(0), hp)


def test_probe_constant_reward_gives_v_one():
    final, history = run_probe(Probe("constant"))
    # seen: 1.003
    assert float(naf.value(final.agent, jnp.zeros((1, 1)))[0]) == pytest.approx(1.0, abs=0.02)
    # the loop's Fig.-3 statistic is V(s0) for NAF
    np.testing.assert_allclose(np.asarray(history["eval/q_initial"][-1]), 1.0, atol=0.02)


def test_probe_reward_equal_to_obs_gives_v_equal_to_obs():
    final, _ = run_probe(Probe("obs"))  # seen: [1.001, -0.998]
    np.testing.assert_allclose(naf.value(final.agent, jnp.asarray([[1.0], [-1.0]])), [1.0, -1.0], atol=0.08)


def test_probe_two_steps_discount_once():
    # reward 0 then 1, terminating: V(s0) = γ·1 = 0.9, V(s1) = 1.
    final, _ = run_probe(Probe("two_step"))  # seen: [0.902, 1.001]
    np.testing.assert_allclose(naf.value(final.agent, jnp.asarray([[0.0], [1.0]])), [GAMMA, 1.0], atol=0.02)


def test_probe_truncation_bootstraps():
    # reward 1 forever, cut by a 1-step time limit: V = 1/(1 − γ) = 10.
    final, _ = run_probe(Probe("endless"), updates_per_step=8)  # seen: 9.995
    assert float(naf.value(final.agent, jnp.zeros((1, 1)))[0]) == pytest.approx(1.0 / (1.0 - GAMMA), rel=0.01)


def test_probe_bandit_optimum_curvature_and_precision_noise():
    # r = −(u − 0.5)² is exactly NAF's form: V = 0, μ = 0.5, P = 2. A second run switches precision
    # noise on from env step 1 000, i.e. from replay row ⌈1000/8⌉ = 125 (update (125 − 32)·2 = 186):
    # before it both runs act alike (same key); after it the exploration std is σ/√P = 0.3/√2.
    bandit = Probe("bandit", target=0.5)
    runs = {after: run_probe(bandit, naf_precision_noise_after=after) for after in (-1, 1_000)}
    for final, history in runs.values():
        v, mu, L = naf.heads(final.agent, jnp.zeros((1, 1)))
        assert float(mu[0, 0]) == pytest.approx(0.5, abs=0.01)  # seen: |err| < 1e-6
        assert float(v[0]) == pytest.approx(0.0, abs=0.01)
        assert float(L[0, 0, 0] ** 2) == pytest.approx(2.0, rel=0.02)
        assert float(history["eval/episodic_return"][-1]) > -1e-4
    assert runs[-1][0].agent.static.config.precision_noise_from == -1
    assert runs[1_000][0].agent.static.config.precision_noise_from == 186
    (plain, _), (shaped, _) = runs[-1], runs[1_000]
    rows = int(plain.replay.insert)  # 32 warmup + 375 learning rows, no wrap-around
    a_plain = np.asarray(plain.replay.action)[:rows, :, 0]
    a_shaped = np.asarray(shaped.replay.action)[:rows, :, 0]
    # Equal up to float rounding (the two programs differ, so XLA fuses them differently).
    np.testing.assert_allclose(a_plain[:125], a_shaped[:125], rtol=0, atol=1e-4)
    assert np.abs(a_plain[125] - a_shaped[125]).max() > 1e-2
    # std of clip(0.5 + s·z, −1, 1): 0.2877 for s = 0.3 and 0.2105 for s = 0.3/√2 (10⁶ samples);
    # 1 656 samples each here (rows 200 on, after P has converged): ±8 % covers the sampling error.
    z = np.random.default_rng(0).normal(size=10**6)
    for actions, scale in ((a_plain, 0.3), (a_shaped, 0.3 / np.sqrt(2))):
        expected = np.clip(0.5 + scale * z, -1, 1).std()
        assert actions[200:].std() == pytest.approx(expected, rel=0.08)
