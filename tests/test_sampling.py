"""Tests for ddpg_jax.control.sampling (MPPI, CEM) and the sampling stage of `mpc`.

Tiny pure-JAX problems, float64: a double integrator against its Riccati optimum, and a 1-D double
well where iLQR from the shallow side stays there. Problems live at module level so that tests which
share one share its compile.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_ilqg import riccati
from test_imagination import linear_env

from ddpg_jax.control import costs, mpc, sampling
from ddpg_jax.host import planner

# ---------------------------------------------------------------------------------------------
# Double integrator, quadratic cost, T = 10: the unconstrained optimum from X0 lies inside [-1, 1]

DT, T = 0.2, 10
A = np.array([[1.0, DT], [0.0, 1.0]])
B = np.array([[0.5 * DT**2], [DT]])
Q, R, QF = np.diag([1.0, 0.1]), np.array([[0.1]]), np.diag([10.0, 1.0])
X0 = np.array([0.3, 0.0])


def lq_dynamics(x, u, t):
    return jnp.asarray(A, x.dtype) @ x + jnp.asarray(B, x.dtype) @ u


def lq_cost(x, u, t):
    Qm, Rm, Qf = (jnp.asarray(a, x.dtype) for a in (Q, R, QF))
    return jnp.where(t >= T, 0.5 * x @ Qf @ x, 0.5 * x @ Qm @ x + 0.5 * u @ Rm @ u)


def lq_optimum():
    """J* = ½ x0ᵀ P_0 x0 and the optimal controls [T] (by hand: u*_0 ≈ −0.725, all |u*| < 1)."""
    K, P0 = riccati(A, B, Q, R, QF, T)
    x, us = X0, []
    for t in range(T):
        us.append(K[t] @ x)
        x = A @ x + B @ us[-1]
    return 0.5 * X0 @ P0 @ X0, np.array(us)


@pytest.mark.parametrize(
    "method, options, gap",
    # Measured (CPU, 30 iterations of 128): MPPI 0.34 % above J*, CEM 0.02 % (its σ shrinks).
    [("mppi", {"temperature": 0.01}, 0.01), ("cem", {"elites": 16}, 1e-3)],
)
def test_sampler_descends_to_the_riccati_optimum(method, options, gap):
    with jax.enable_x64(True):
        J_star, u_star = lq_optimum()
        assert np.abs(u_star).max() < 1.0  # the box does not bind: J* is the constrained optimum too
        x0, U0 = jnp.asarray(X0), jnp.zeros((T, 1))
        J0 = float(sampling.rollout_cost(lq_dynamics, lq_cost, x0, U0))
        assert J0 == pytest.approx(0.9)  # u = 0: ½·0.09·(10 + 10·1) = 0.9
        res = sampling.improve(
            lq_dynamics, lq_cost, x0, U0, jax.random.key(0), iterations=30, samples=128, std=0.3,
            method=method, **options,
        )  # fmt: skip
        history = np.asarray(res.history)
        assert history[0] <= J0 and np.all(np.diff(history) <= 0.0)  # the noise-free plan is kept
        assert float(res.cost) == history[-1]
        np.testing.assert_allclose(
            res.cost, sampling.rollout_cost(lq_dynamics, lq_cost, x0, res.U), rtol=1e-12
        )
        assert J_star <= float(res.cost) <= (1 + gap) * J_star
        np.testing.assert_allclose(res.U, u_star, atol=0.1)


def test_sampler_is_a_function_of_its_key_and_stays_in_bounds():
    with jax.enable_x64(True):
        # From 10·X0 the optimum wants |u| ≈ 7: every sample is clipped, and the plan saturates.
        x0, U0 = jnp.asarray(10 * X0), jnp.full((T, 1), 3.0)  # a warm start outside is clipped too
        run = lambda key, std: sampling.improve(
            lq_dynamics, lq_cost, x0, U0, key, iterations=3, samples=32, std=std, temperature=0.01
        )
        a, b, c = run(jax.random.key(1), 1.0), run(jax.random.key(1), 1.0), run(jax.random.key(2), 1.0)
        for f in a._fields:
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        assert not np.array_equal(a.U, c.U)
        for r in (a, c):
            assert float(jnp.abs(r.U).max()) <= 1.0 and float(jnp.abs(r.mean).max()) <= 1.0
        assert float(a.U[0, 0]) < -0.9  # pushing back from x = 3, nearly as hard as allowed
        V = sampling.perturb(jax.random.key(3), U0, 5.0, 16, -1.0, 1.0)
        assert V.shape == (16, T, 1) and float(jnp.abs(V).max()) == 1.0
        np.testing.assert_array_equal(V[0], jnp.ones((T, 1)))  # V_0: the clipped centre, no noise
        # Noise from P knots, linearly interpolated: W by hand for H = 5, P = 3; a line for P = 2.
        W = [[1, 0, 0], [0.5, 0.5, 0], [0, 1, 0], [0, 0.5, 0.5], [0, 0, 1]]
        np.testing.assert_allclose(sampling.interpolation(5, 3), W, atol=1e-12)
        V = sampling.perturb(jax.random.key(4), jnp.zeros((T, 1)), 1.0, 8, -9.0, 9.0, knots=2)
        np.testing.assert_allclose(np.diff(V, 2, axis=1), 0.0, atol=1e-12)
        assert float(jnp.abs(V[1:, 0] - V[1:, -1]).min()) > 0  # not constant


def test_mppi_weights_by_hand():
    # C = [1, 2, inf], λ = 1: w ∝ [1, e^-1, 0] = [0.7311, 0.2689, 0]
    w = sampling.mppi_weights(jnp.array([1.0, 2.0, jnp.inf]), 1.0)
    np.testing.assert_allclose(w, [1 / (1 + np.exp(-1)), np.exp(-1) / (1 + np.exp(-1)), 0.0], rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# A 1-D double well: V(x) = 4 (x⁴/4 − x²/2 + 0.3 x), shallow minimum at x ≈ 0.79 (V ≈ −0.47), deep one
# at x ≈ −1.13 (V ≈ −2.57), a ridge at x ≈ 0.34 between. From x0 = 0.6 iLQR rolls into the shallow one.

WELL_H, WELL_STEPS = 10, 20


def well_dynamics(x, u, t):
    return x + 0.5 * u


def well_cost(x, u, t):
    V = 4.0 * (x[0] ** 4 / 4 - x[0] ** 2 / 2 + 0.3 * x[0])
    return jnp.where(t >= WELL_H, 5.0 * V, V + 0.01 * u @ u)


WELL_X0 = np.array([0.6])
WELL_MPC = dict(horizon=WELL_H, steps=WELL_STEPS, iterations_per_step=2, initial_iterations=20)
WELL_SAMPLER = dict(sampling_iterations=2, samples=32, sampling_std=0.5, temperature=0.1)


def test_sampling_off_is_todays_mpc_and_sampling_escapes_its_local_minimum():
    with jax.enable_x64(True):
        x0, U0 = jnp.asarray(WELL_X0), jnp.zeros((WELL_H, 1))
        plain = mpc.mpc(well_dynamics, well_cost, x0, U0, **WELL_MPC)
        # The iLQR episode as the code before the sampler computed it (bitwise on CPU, jax 0.10.2).
        U_then = [0.3645402036761775, 0.008239990762009217, 0.00018449440345259387, 4.127750523456625e-07]
        cost_then = [1.3808728153624967, 1.3392234265615721, 1.3391926277760828, 1.3391924924012952]
        np.testing.assert_allclose(plain.U[:4, 0], U_then, rtol=1e-10, atol=1e-15)
        np.testing.assert_allclose(plain.plan_cost[:4], cost_then, rtol=1e-12)
        np.testing.assert_allclose(plain.X[-1, 0], 0.786482583182919, rtol=1e-12)
        np.testing.assert_allclose(float(plain.plan.sum()), 8.874898780099153e-08, rtol=1e-6, atol=1e-15)
        assert np.all(np.asarray(plain.iterations) == 1)
        # Sampling options without sampling_iterations change nothing (nothing of them is traced).
        off = mpc.mpc(well_dynamics, well_cost, x0, U0, **WELL_MPC, samples=8, key=jax.random.key(0))
        jax.tree.map(np.testing.assert_array_equal, off, plain)

        # Stuck in the shallow well; seeded by 2 MPPI iterations of 32, the deep one, for every key.
        assert abs(float(plain.X[-1, 0]) - 0.786) < 0.01
        for k in range(3):
            seeded = mpc.mpc(
                well_dynamics, well_cost, x0, U0, **WELL_MPC, **WELL_SAMPLER, key=jax.random.key(k)
            )
            assert abs(float(seeded.X[-1, 0]) + 1.125) < 0.01, seeded.X[:, 0]
            assert float(jnp.abs(seeded.U).max()) <= 1.0
            assert float(seeded.plan_cost[-1]) < float(plain.plan_cost[-1]) - 10.0


def test_sampling_mpc_batch_equals_solo_and_pure_sampling_needs_no_ilqr():
    with jax.enable_x64(True):
        x0 = jnp.asarray([[0.6], [-0.2], [1.5]])
        keys = jax.random.split(jax.random.key(7), 3)
        U0 = jnp.zeros((WELL_H, 1))
        pure = dict(WELL_MPC, iterations_per_step=0, initial_iterations=0)
        batch = mpc.mpc(well_dynamics, well_cost, x0, U0, **pure, **WELL_SAMPLER, key=keys)
        for i in range(3):
            solo = mpc.mpc(well_dynamics, well_cost, x0[i], U0, **pure, **WELL_SAMPLER, key=keys[i])
            jax.tree.map(
                lambda b, o, i=i: np.testing.assert_allclose(b[i], o, rtol=1e-12, atol=1e-14), batch, solo
            )
        assert np.all(np.asarray(batch.iterations) == 0) and np.all(np.asarray(batch.mu) == 0.0)
        # Every episode, the one starting beyond the shallow well included, ends in the deep one (the
        # executed controls keep some of the samples' noise: no iLQR polishes them).
        assert np.all(np.asarray(batch.X[:, -5:, 0]) < -0.5), batch.X[:, -5:, 0]
        # One key for the batch is split three ways, as documented.
        again = mpc.mpc(well_dynamics, well_cost, x0, U0, **pure, **WELL_SAMPLER, key=jax.random.key(7))
        np.testing.assert_array_equal(again.U, batch.U)


def test_an_episode_in_segments_equals_the_whole_episode_bitwise():
    """MPC in segments (`resume`, `start`, `episode_steps`): iLQR with a first solve and the sampler,
    a batch of 3 episodes; the segments' states, controls, costs and regularisers are the whole
    episode's bit for bit, and the last segment's carry is the whole episode's."""
    with jax.enable_x64(True):
        x0 = jnp.asarray([[0.6], [-0.2], [1.5]])
        keys = jax.random.split(jax.random.key(3), 3)
        U0 = jnp.zeros((WELL_H, 1))
        opts = dict(WELL_MPC, **WELL_SAMPLER, key=keys)
        whole = mpc.mpc(well_dynamics, well_cost, x0, U0, **opts)
        T, traces = WELL_STEPS, []

        def later(carry, start):  # a resumed segment of 4 steps, `start` traced: one compile for all
            traces.append(start)
            return mpc.mpc(
                well_dynamics,
                well_cost,
                None,
                None,
                **dict(opts, steps=4),
                resume=carry,
                start=start,
                episode_steps=T,
            )

        parts = [mpc.mpc(well_dynamics, well_cost, x0, U0, **dict(opts, steps=4), episode_steps=T)]
        go = jax.jit(later)
        for a in range(4, T, 4):
            parts.append(go(parts[-1].carry, a))
        carry = parts[-1].carry
        assert len(traces) == 1 and len(parts) == 5
        for f in ("U", "stage_cost", "plan_cost", "mu", "iterations", "reason"):
            joined = np.concatenate([np.asarray(getattr(q, f)) for q in parts], axis=1)
            np.testing.assert_array_equal(joined, getattr(whole, f), err_msg=f)
        X = np.concatenate(
            [np.asarray(q.X[:, :-1]) for q in parts] + [np.asarray(parts[-1].X[:, -1:])], axis=1
        )
        np.testing.assert_array_equal(X, whole.X)
        jax.tree.map(np.testing.assert_array_equal, carry, whole.carry)
        np.testing.assert_array_equal(carry.plan, whole.plan)
        np.testing.assert_array_equal(carry.x, whole.X[:, -1])
        # A segment draws the samples of its steps in the episode (seen in sampling alone, whose
        # controls keep the samples' noise): the same carry resumed as step 4 instead of 3 differs.
        pure = dict(opts, iterations_per_step=0, initial_iterations=0, steps=3)
        first = mpc.mpc(well_dynamics, well_cost, x0, U0, **pure, episode_steps=T)
        on = [
            mpc.mpc(
                well_dynamics, well_cost, None, None, **pure, resume=first.carry, start=a, episode_steps=T
            )
            for a in (3, 4)
        ]
        assert not np.array_equal(np.asarray(on[0].U), np.asarray(on[1].U))
        # Bad segment arguments are refused.
        with pytest.raises(ValueError, match="start=3"):
            mpc.mpc(well_dynamics, well_cost, x0, U0, **dict(opts, steps=3), start=3, episode_steps=T)
        with pytest.raises(ValueError, match="x0=None"):
            mpc.mpc(
                well_dynamics,
                well_cost,
                x0,
                U0,
                **dict(opts, steps=3),
                resume=carry,
                start=3,
                episode_steps=T,
            )
        with pytest.raises(ValueError, match="episode_steps=5"):
            mpc.mpc(
                well_dynamics,
                well_cost,
                None,
                None,
                **dict(opts, steps=3),
                resume=carry,
                start=3,
                episode_steps=5,
            )


def test_sampler_needs_a_key_and_valid_options():
    x0, U0 = jnp.asarray(WELL_X0), jnp.zeros((WELL_H, 1))
    with pytest.raises(ValueError, match="needs a PRNG key"):
        mpc.mpc(well_dynamics, well_cost, x0, U0, **WELL_MPC, sampling_iterations=1)
    with pytest.raises(ValueError, match="sampling_method='mpc'"):
        mpc.mpc(well_dynamics, well_cost, x0, U0, **WELL_MPC, **WELL_SAMPLER, sampling_method="mpc")
    with pytest.raises(ValueError, match="iterations_per_step=0"):
        mpc.mpc(well_dynamics, well_cost, x0, U0, **dict(WELL_MPC, iterations_per_step=0))


# ---------------------------------------------------------------------------------------------
# The planner with sampler settings


def test_plan_settings_with_a_sampler_round_trip_and_plan():
    settings = costs.PlanSettings(
        horizon_seconds=5.0,  # dt = 1: H = 5
        iterations_per_step=0,  # sampling MPC alone: no iLQR to compile
        initial_iterations=0,
        sampling_iterations=2,
        samples=16,
        sampling_std=0.5,
        temperature=0.05,
        sampling_method="cem",
        elites=4,
        sampling_reward_weight=1.0,
        sampling_cost_weight=0.5,
    )
    assert costs.PlanSettings(**settings.to_json()) == settings
    env = linear_env(8)
    a = planner.plan_returns(env, 2, jax.random.key(3), settings)
    b = planner.plan_returns(env, 2, jax.random.key(3), settings)
    np.testing.assert_array_equal(a, b)  # reproducible for a fixed key
    rand = planner.random_returns(env, 20, jax.random.key(4))
    assert a.shape == (2,) and np.all(np.isfinite(a)) and a.mean() > rand.mean()
