"""Model-based NAF (Gu et al. 2016, Alg. 2): imagination under the fitted TVLG model inside the loop.

A linear-Gaussian test env (noise-free, so the TVLG fit is exact): x = [p (2), k] with k the step
counter, p' = A p + B u + c(k), c(k) = C·[sin k, cos k] (time-varying through k only), k' = k + 1,
reward −(|p|² + 0.1|u|²), obs = [p, k / T]. The fitted model then equals the true one, so imagined
transitions must equal real ones — including the offset c(t) of the right time index.

iLQG on the fitted model of a linear system equals iLQG on the true one offline in
tests/test_dynamics.py::test_ilqr_on_fitted_model_equals_true; here the in-loop controller is compared.

The "-NN" variant (model="nn") runs with model-guided exploration (iLQG on the true env.model) in one
compiled program, `nn_run`, which three tests read: the NN model and its imagination, the
controller's episodes in the real replay, and resume from a checkpoint of the whole carry.
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddpg_jax import ilqg
from ddpg_jax.config import Config, ConfigError, HParams, MBConfig
from ddpg_jax.host import rundir
from ddpg_jax.host.checkpoint import Checkpointer
from ddpg_jax.host.overrides import apply_sets
from ddpg_jax.model_based import make_model_nn, make_train_mb
from ddpg_jax.replay import make_flat_replay
from ddpg_jax.train import make_train
from envs.core import Env, EnvSpec, make_model

A = np.array([[0.9, 0.1], [0.0, 0.9]], np.float32)
B = np.array([[0.5, 0.0], [0.1, 0.4]], np.float32)


def linear_env(T: int, offset: float = 0.0) -> Env:
    a, b = jnp.asarray(A), jnp.asarray(B)

    def init(key):
        return jnp.concatenate([jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0), jnp.zeros((1,))])

    def observe(x):
        return jnp.concatenate([x[:2], x[2:] / T])

    def transition(x, u):
        p, k = x[:2], x[2]
        c = offset * jnp.stack([jnp.sin(k), jnp.cos(k)])
        x1 = jnp.concatenate([a @ p + b @ u + c, (k + 1.0)[None]])
        r = -(p @ p + 0.1 * u @ u)
        return x1, r, observe(x1), jnp.zeros((), bool)

    model = make_model(3, 2, init, transition, observe, lambda x: jnp.zeros((), bool))
    spec = EnvSpec(name="linear", obs_dim=3, act_dim=2, episode_length=T, dt=1.0, source="test")
    return Env(spec, model)


def base_cfg(T: int, **kw) -> Config:
    base = dict(
        env="linear",
        algo="naf",
        num_envs=8,
        batch_size=64,
        replay_capacity=8_192,
        warmup_steps=2 * 8 * T,  # two episode batches
        updates_per_step=1,
        actor_hidden=(32, 32),
        norm="none",
        noise="gaussian",
        eval_every=8 * 2 * T,  # a chunk is two episode batches
        eval_episodes=8,
    )
    base.update(kw)
    return Config(**base)


HP = HParams(critic_lr=3e-3, critic_weight_decay=0.0, gamma=0.9, tau=0.05, noise_sigma=0.3).as_arrays()

# One compiled run for the in-loop checks: T = 10, 2 warmup batches (16 episodes), one chunk of 20
# iterations; imagination stops once 24 episodes have ended, i.e. after learning iteration 9 (the
# 10th ends the third batch), so it is on for exactly 9 iterations.
T_SHORT, ELL = 10, 8  # K·l = 64 = batch_size: R_f holds a minibatch from the first imagination on


@pytest.fixture(scope="module")
def short_run():
    env = linear_env(T_SHORT, offset=0.3)
    cfg = base_cfg(T_SHORT, total_steps=8 * 4 * T_SHORT)
    mbcfg = MBConfig(
        imagination_steps=ELL,
        imagination_every=1,
        imagination_episodes=24,
        imagination_capacity=4096,
        ilqg_exploration=True,
    )
    trainer = make_train_mb(cfg, mbcfg, env)
    state = jax.jit(trainer.warmup)(jax.jit(trainer.init)(jax.random.key(0), HP), HP)
    assert int(state.ext.refits) == 2
    warm = state
    state, metrics = jax.jit(trainer.chunk)(state, HP)
    return env, cfg, mbcfg, warm, state, metrics


def test_fitted_model_is_true_model_at_each_time_index(short_run):
    _, _, _, _, state, _ = short_run
    tv = state.ext.tvlg
    F = np.asarray(tv.F)
    np.testing.assert_allclose(F[:, :2, :2], np.broadcast_to(A, (T_SHORT, 2, 2)), atol=2e-3)
    np.testing.assert_allclose(F[:, :2, 3:], np.broadcast_to(B, (T_SHORT, 2, 2)), atol=2e-3)
    t = np.arange(T_SHORT)
    # f_t carries the offset of time index t (k = t in every episode: the constant k column adds 0).
    np.testing.assert_allclose(np.asarray(tv.f)[:, :2], 0.3 * np.stack([np.sin(t), np.cos(t)], 1), atol=2e-3)
    np.testing.assert_allclose(np.asarray(tv.f)[:, 2] + F[:, 2, 2] * t, t + 1, atol=2e-3)
    # B_old holds the states by time index: k = t everywhere, and the last refit's batch ended at T.
    np.testing.assert_allclose(
        np.asarray(state.ext.X_old)[:, :, 2],
        np.broadcast_to(np.arange(T_SHORT + 1)[:, None], (T_SHORT + 1, 8)),
    )


def test_imagined_transitions_equal_real_ones(short_run):
    env, _, _, _, state, _ = short_run
    mb = state.ext
    n = int(mb.imagined_added)
    assert n == 9 * 8 * ELL  # 9 iterations on, K = m·E = 8 rollouts of l steps each
    items = make_flat_replay(4096, 64, obs_dim=3, act_dim=2).get(mb.fictional, jnp.arange(n))
    obs = np.asarray(items.obs)
    x = np.concatenate([obs[:, :2], obs[:, 2:] * T_SHORT], axis=1)
    k = x[:, 2]
    np.testing.assert_allclose(k, np.round(k), atol=1e-4)  # start states come with integer time indices
    assert k.min() >= 0 and k.max() <= T_SHORT - 1
    x1, r, obs1, _ = jax.vmap(env.model.transition)(jnp.asarray(x), items.action)
    np.testing.assert_allclose(items.next_obs, obs1, atol=2e-3)
    np.testing.assert_allclose(items.reward, r, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(items.discount, 1.0)
    # Rollouts: within each batch the l steps chain (step j's next_obs is step j+1's obs).
    last = items.obs.reshape(9, ELL, 8, 3)
    nxt = items.next_obs.reshape(9, ELL, 8, 3)
    np.testing.assert_allclose(last[:, 1:], nxt[:, :-1], atol=1e-6)
    # With a wrong time index the offsets differ by ≈ 0.3·|Δ(sin, cos)| ≫ the tolerance.
    wrong = jax.vmap(env.model.transition)(jnp.asarray(x + np.array([0, 0, 1.0], np.float32)), items.action)[
        2
    ]
    assert float(jnp.max(jnp.abs(wrong[:, :2] - items.next_obs[:, :2]))) > 0.05


def test_update_ratio_is_l_to_one(short_run):
    _, cfg, mbcfg, warm, state, metrics = short_run
    I = cfg.updates_per_step  # noqa: E741
    iters = cfg.steps_per_chunk
    assert iters == 20
    assert int(warm.ext.real_updates) == 0 and int(warm.ext.imagined_updates) == 0
    assert int(state.ext.real_updates) == I * iters
    assert int(state.ext.imagined_updates) == I * ELL * 9  # I·l per iteration while imagination is on
    assert int(state.agent.step) == I * iters + I * ELL * 9
    assert float(metrics["imagination/on"]) == pytest.approx(9 / 20)
    assert float(metrics["health/episodes_aligned"]) == 1.0
    assert int(state.ext.episodes) == 32


def test_in_loop_ilqg_on_fitted_equals_true_model(short_run):
    env, _, _, _, state, _ = short_run
    mb = state.ext
    T = T_SHORT

    def cost(x, u, t):
        return jnp.where(t == T, 0.0, -env.model.reward(x, jnp.clip(u, -1.0, 1.0)))

    x0 = jnp.mean(mb.X_old[0], axis=0)
    U0 = jnp.clip(jnp.mean(mb.U_old, axis=1), -1.0, 1.0)
    ref = ilqg.ilqr(lambda x, u, t: env.model.dynamics(x, u), cost, x0, U0, max_iterations=1)
    np.testing.assert_allclose(mb.ctrl.U, ref.U, atol=5e-3)
    np.testing.assert_allclose(mb.ctrl.K[..., :2], ref.K[..., :2], atol=5e-3)
    np.testing.assert_allclose(mb.ctrl.X, ref.X, atol=5e-3)
    assert 0 < int(np.sum(mb.use_ilqg)) < 8  # p = 0.5 of 8 envs, fixed seed
    assert float(short_run[5]["mb/controller_finite"]) == 1.0


def test_a_failed_ilqg_step_is_not_followed():
    """Controls that do nothing (B = 0) under a cost concave in u (reward +|u|²): Q̃_uu = −2I + μ·fᵤᵀfᵤ
    with fᵤ ≈ 0 never turns positive definite, so the in-loop iLQG step ends at μ_max with NaN gains.
    With p = 0 every env would follow that controller; none may (a NaN action reaches the physics,
    the replay and then the parameters: seen on cartpole_swingup, where every episode then ended at
    once and each step refitted). The batch is the policy's, and the metrics say why."""
    T = T_SHORT

    def init(key):
        return jnp.concatenate([jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0), jnp.zeros((1,))])

    def observe(x):
        return jnp.concatenate([x[:2], x[2:] / T])

    def transition(x, u):
        x1 = jnp.concatenate([jnp.asarray(A) @ x[:2], (x[2] + 1.0)[None]])
        return x1, u @ u - x[:2] @ x[:2], observe(x1), jnp.zeros((), bool)

    model = make_model(3, 2, init, transition, observe, lambda x: jnp.zeros((), bool))
    env = Env(EnvSpec(name="inert", obs_dim=3, act_dim=2, episode_length=T, dt=1.0, source="test"), model)
    cfg = base_cfg(T, total_steps=8 * 4 * T)
    trainer = make_train_mb(cfg, MBConfig(imagination_steps=2, ilqg_exploration=True), env)
    hp = HP._replace(mb_policy_prob=jnp.float32(0.0))
    state = jax.jit(trainer.warmup)(jax.jit(trainer.init)(jax.random.key(0), hp), hp)
    state, metrics = jax.jit(trainer.chunk)(state, hp)
    assert int(state.ext.refits) == 4 and not np.all(np.isfinite(np.asarray(state.ext.ctrl.K)))
    # The chunk's two batches: the first under warmup's unplanned (zero, finite) controller, which
    # nobody follows; the second under refit 3's NaN one, which all 8 envs would follow at p = 0.
    assert float(metrics["mb/controller_finite"]) == 0.5 and float(metrics["mb/ilqg_fraction"]) == 0.0
    assert not np.any(state.ext.use_ilqg)
    assert float(metrics["health/params_finite"]) == 1.0
    for leaf in jax.tree.leaves((state.replay, state.ext.X, state.ext.U, state.env.physics)):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))


def test_refuses_terminating_and_misconfigured(tmp_path):
    env = linear_env(10)
    cfg = base_cfg(10)
    term = dataclasses.replace(env, spec=dataclasses.replace(env.spec, name="brax/hopper", source="brax"))
    with pytest.raises(ConfigError, match="terminates"):
        make_train_mb(cfg, MBConfig(), term)
    with pytest.raises(ConfigError, match="algo=naf"):
        make_train_mb(dataclasses.replace(cfg, algo="ddpg"), MBConfig(), env)
    with pytest.raises(ConfigError, match="imagination_steps"):
        make_train_mb(cfg, MBConfig(imagination_steps=11), env)
    cfg2, hp, mb = apply_sets(
        cfg, HParams(), MBConfig(), ["imagination_steps=5", "tau=0.1", "ilqg-exploration=on"]
    )
    assert mb.imagination_steps == 5 and mb.ilqg_exploration and hp.tau == 0.1 and cfg2 == cfg
    _, hp, mb = apply_sets(
        cfg,
        HParams(),
        MBConfig(),
        ["model=nn", "nn_width=64", "mb-nn-lr=3e-4", "nn_updates=4", "nn_capacity=1e5"],
    )
    assert (mb.model, mb.nn_width, hp.mb_nn_lr, mb.nn_updates, mb.nn_capacity) == ("nn", 64, 3e-4, 4, 100_000)
    with pytest.raises(
        ConfigError, match="imagination_steps=5: a model-based option; it needs --model-based"
    ):
        apply_sets(cfg, HParams(), None, ["imagination_steps=5"])
    with pytest.raises(ConfigError, match="model='mlp'"):
        make_train_mb(cfg, MBConfig(model="mlp"), env)
    with pytest.raises(ConfigError, match="deterministic"):
        make_train_mb(cfg, MBConfig(model="nn", imagination_sample=True), env)
    with pytest.raises(ConfigError, match="nn_capacity=32 must hold batch_size=64"):
        make_train_mb(cfg, MBConfig(model="nn", nn_capacity=32), env)
    with pytest.raises(ConfigError, match="nn_width=0"):
        make_train_mb(cfg, MBConfig(model="nn", nn_width=0), env)
    with pytest.raises(ConfigError, match="ilqg_cost='quadratic'"):
        make_train_mb(cfg, MBConfig(ilqg_cost="quadratic"), env)
    from ddpg_jax.config import validate

    run = tmp_path / "run"
    run.mkdir()
    rundir.write_config(run, cfg, HParams(), 0, mb=MBConfig())
    record = json.loads((run / "config.json").read_text())
    record["model_based"]["policy_prob"] = 0.5  # a record from before p became HParams.mb_policy_prob
    (run / "config.json").write_text(json.dumps(record))
    with pytest.raises(ConfigError, match=r"model-based options \['policy_prob'\] are not MBConfig fields"):
        rundir.read_config(run)
    with pytest.raises(ConfigError, match=r"mb_policy_prob=1.5; must be in \[0, 1\]"):
        validate(cfg, HP._replace(mb_policy_prob=1.5))


def test_imagination_learns_at_least_as_fast_per_episode():
    """LQ task, 3 seeds: after 2 warmup + 4 learning episode batches (48 episodes), NAF + imagination's
    mean eval return beats plain NAF's by at least 2 (same seeds, same real updates; measured on CPU:
    plain −7.0, with imagination −1.1; the optimum is ≈ −1)."""
    T = 20
    env = linear_env(T)
    cfg = base_cfg(T, total_steps=8 * 6 * T, eval_every=8 * 2 * T)
    mbcfg = MBConfig(imagination_steps=5, imagination_capacity=8192)
    keys = jax.random.split(jax.random.key(1), 3)
    _, plain = jax.jit(jax.vmap(make_train(cfg, env).train, in_axes=(0, None)))(keys, HP)
    _, mb = jax.jit(jax.vmap(make_train_mb(cfg, mbcfg, env).train, in_axes=(0, None)))(keys, HP)
    plain_ret = np.asarray(plain["eval/episodic_return"])  # [seeds, chunks]
    mb_ret = np.asarray(mb["eval/episodic_return"])
    print("plain", plain_ret.mean(0), "mb", mb_ret.mean(0))
    assert mb_ret.mean(0)[0] >= plain_ret.mean(0)[0] + 2.0
    assert np.all(np.isfinite(mb_ret))


# ---------------------------------------------------------------------------------------------------
# The -NN variant with model-guided exploration, and resume

T_NN, CHUNKS_NN, WARMUP_BATCHES = 10, 4, 2
NN_CFG = MBConfig(
    model="nn",
    nn_width=32,
    nn_updates=8,
    nn_capacity=2048,
    imagination_steps=5,
    imagination_capacity=4096,
    ilqg_exploration=True,
    ilqg_model="true",
    ilqg_noise_scale=0.0,  # the controller's mean action: its transitions can be recognised exactly
)


NN_HP = HP._replace(mb_nn_lr=jnp.float32(3e-3))


@pytest.fixture(scope="module")
def nn_run():
    """Linear env (offset 0: time-invariant, so one global model fits it), T = 10, 8 envs; warmup =
    2 episode batches, then 4 chunks of one batch each. Every state after warmup and each chunk is
    kept (states[c] after c chunks), with each chunk's metrics (chunk + evaluation)."""
    env = linear_env(T_NN)
    cfg = base_cfg(T_NN, total_steps=8 * (WARMUP_BATCHES + CHUNKS_NN) * T_NN, eval_every=8 * T_NN)
    trainer = make_train_mb(cfg, NN_CFG, env)

    def one_chunk(state, hp):
        state, metrics = trainer.chunk(state, hp)
        state, evaluation = trainer.evaluate(state, hp)
        return state, {**metrics, **evaluation}

    start = jax.jit(lambda key, hp: trainer.warmup(trainer.init(key, hp), hp))
    step = jax.jit(one_chunk)
    states, metrics = [start(jax.random.key(5), NN_HP)], []
    for _ in range(CHUNKS_NN):
        state, m = step(states[-1], NN_HP)
        states.append(state)
        metrics.append(jax.device_get(m))
    return env, cfg, trainer, step, states, metrics


def test_nn_model_trains_online_and_drives_imagination(nn_run):
    """The NN trains in the loop (its loss falls), D holds the real transitions, and the imagined
    transitions follow the true dynamics to within the model's error.

    Measured (CPU, seed 5): losses/model_loss per chunk 0.0051 → 0.0029 → 0.0019 → 0.0013 (standardised
    residual MSE; predicting the mean residual scores 1); imagined next positions err by 0.10 of
    the positions' one-step change (RMS). Asserted: the loss halves from chunk 1 to chunk 4 and ends
    below 0.01; the imagined error ratio is below 0.2; on fresh states and actions the final model's
    position error is below 0.05 (the one-step residual's RMS is 0.27).
    """
    env, cfg, _, _, states, metrics = nn_run
    dynamics_of = jax.jit(jax.vmap(env.model.dynamics))  # one compile for the checks below
    for m in metrics:
        for k, v in m.items():
            assert np.all(np.isfinite(v)), k
        assert m["health/params_finite"] == 1.0
    loss = [float(m["losses/model_loss"]) for m in metrics]
    print("model loss per chunk", loss)
    assert loss[-1] < loss[0] / 2 and loss[-1] < 0.01
    mb = states[-1].ext
    # Adam steps: 8 per iteration from the first iteration D holds a minibatch of 64, i.e. from warmup
    # iteration 8 (8 envs × 8) — 13 of the 20 warmup iterations — then all 40 learning iterations.
    assert int(mb.nn_updates) == 8 * (13 + 40) == int(metrics[-1]["mb/nn_updates"])
    # D: every real transition (x, u, x'), 8 envs × 60 iterations, episode ends included.
    d = mb.data
    assert int(d.filled) == 8 * 60
    x, u, x1 = (np.asarray(a[:480]) for a in (d.data.x, d.data.u, d.data.x_next))
    np.testing.assert_allclose(x1, dynamics_of(x, u), atol=1e-6)
    assert np.all(x[:, 2] == np.tile(np.repeat(np.arange(T_NN), 8), 6))  # time-major rows, k = t
    # Imagination ran on the NN: every learning iteration adds K·l = 8·5 transitions.
    n = int(mb.imagined_added)
    assert n == 40 * 8 * 5
    items = make_flat_replay(4096, 64, obs_dim=3, act_dim=2).get(mb.fictional, jnp.arange(n))
    xo = jnp.concatenate([items.obs[:, :2], items.obs[:, 2:] * T_NN], axis=1)
    true_next = jax.vmap(env.model.observe)(dynamics_of(xo, items.action))
    err = jnp.sqrt(jnp.mean(jnp.square(items.next_obs - true_next)[:, :2]))
    change = jnp.sqrt(jnp.mean(jnp.square(true_next - items.obs)[:, :2]))
    print("imagined error / change", float(err / change))
    assert float(err / change) < 0.2
    # A held-out check of the final model against the true dynamics, on fresh states and actions.
    model = make_model_nn(env, NN_CFG)
    rng = np.random.default_rng(0)
    xs = np.concatenate([rng.uniform(-1, 1, (256, 2)), rng.integers(0, T_NN, (256, 1))], 1).astype(np.float32)
    us = rng.uniform(-1, 1, (256, 2)).astype(np.float32)
    pred, truth = jax.jit(model.apply)(mb.nn, xs, us), dynamics_of(xs, us)
    np.testing.assert_allclose(pred[:, 2], truth[:, 2], atol=1e-3)  # k' = k + 1: a constant residual
    assert float(jnp.sqrt(jnp.mean(jnp.square(pred - truth)[:, :2]))) < 0.05  # residual RMS ≈ 0.27


def test_model_guided_exploration_follows_true_model_ilqg(nn_run):
    """ilqg_model="true": after each refit, one iLQG iteration on env.model gives the controller; the
    envs drawn to follow it (p = 0.5) act with its mean U_t + K_t (x − X_t) for the whole episode.
    Warmup plans nothing, so the first learning batch has no followers; the other three do.

    Checked in the real replay R: in each learning batch exactly (followers × T) transitions carry
    the controller's action, all of them the followers'. On this linear-quadratic task one iLQG
    iteration from any U0 is the exact LQ solution (Newton on a quadratic), so followers should
    score close to the optimum (≈ −1 from x0 ~ U[−1, 1]²: E|p0|² = 2/3 is the first step's cost).
    Measured (CPU, seed 5): followers −0.99 on average over the 3 batches, the NAF policy's episodes
    −5.3, the random warm-up episodes −7.4. Asserted: followers above −2, above the policy's, and
    above the random episodes' by more than 3.
    """
    _, _, _, _, states, _ = nn_run
    warm_rows = WARMUP_BATCHES * T_NN
    assert not np.any(states[0].ext.use_ilqg)
    followed, policy = [], []
    for c in range(1, CHUNKS_NN):
        ctrl, follow = states[c].ext.ctrl, np.asarray(states[c].ext.use_ilqg)
        assert 0 < follow.sum() < 8
        replay = states[c + 1].replay
        rows = slice(warm_rows + c * T_NN, warm_rows + (c + 1) * T_NN)
        obs, act, rew = (np.asarray(a[rows]) for a in (replay.obs, replay.action, replay.reward))
        t = np.broadcast_to(np.arange(T_NN, dtype=np.float32)[:, None, None], (T_NN, 8, 1))
        x = np.concatenate([obs[..., :2], t], axis=-1)  # the physics state: obs = [p, k/T], k = t
        mean = np.asarray(ctrl.U)[:, None] + np.einsum(
            "tij,tej->tei", np.asarray(ctrl.K), x - np.asarray(ctrl.X)[:T_NN, None]
        )
        match = np.all(np.abs(act - np.clip(mean, -1.0, 1.0)) < 1e-5, axis=-1)  # [T, E]
        assert match.sum() == follow.sum() * T_NN
        assert np.all(match[:, follow]) and not np.any(match[:, ~follow])
        ret = rew.sum(0)
        followed += ret[follow].tolist()
        policy += ret[~follow].tolist()
    random = np.asarray(states[0].replay.reward[:warm_rows]).reshape(WARMUP_BATCHES, T_NN, 8).sum(1)
    print("returns: iLQG", np.mean(followed), "policy", np.mean(policy), "random", random.mean())
    assert np.mean(followed) > -2.0
    assert np.mean(followed) > np.mean(policy) and np.mean(followed) > random.mean() + 3.0


def test_resume_from_checkpoint_equals_uninterrupted(nn_run, tmp_path):
    """Checkpoint after 2 chunks (orbax, `ddpg_jax.checkpoint`), restore onto the abstract carry,
    run 2 more: every chunk metric and every carry leaf — NN weights, its Adam state, D, R_f, the
    controller, keys — is bitwise equal to the uninterrupted run's (CPU)."""
    _, _, trainer, step, states, metrics = nn_run
    k = CHUNKS_NN // 2

    def leaves(tree):
        return [
            np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
            for x in jax.tree.leaves(tree)
        ]

    def uncommitted(tree):
        # orbax restores arrays committed to a device, jit outputs are not: the same program would
        # compile a second time for them. A host round trip gives the uncommitted kind back.
        def one(x):
            if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
                return jax.random.wrap_key_data(jnp.asarray(np.asarray(jax.random.key_data(x))))
            return jnp.asarray(np.asarray(x))

        return jax.tree.map(one, tree)

    ckpt = Checkpointer(tmp_path, keep=1)
    try:
        ckpt.save(k, states[k], {"chunks_done": k})
        ckpt.wait()
        abstract = jax.eval_shape(trainer.init, jax.random.key(0), NN_HP)
        state, meta = ckpt.restore(abstract)
    finally:
        ckpt.close()
    state = uncommitted(state)
    assert meta["chunks_done"] == k
    assert jax.tree.structure(state) == jax.tree.structure(states[k])
    for a, b in zip(leaves(state), leaves(states[k]), strict=True):
        np.testing.assert_array_equal(a, b)
    for c in range(k, CHUNKS_NN):
        state, m = step(state, NN_HP)
        m = jax.device_get(m)
        assert m.keys() == metrics[c].keys()
        for key in m:
            np.testing.assert_array_equal(m[key], metrics[c][key], err_msg=key)
    for a, b in zip(leaves(state), leaves(states[-1]), strict=True):
        np.testing.assert_array_equal(a, b)
    # The run record's options (config.json's "model_based") rebuild the same MBConfig.
    assert MBConfig(**json.loads(json.dumps(NN_CFG.to_dict()))) == NN_CFG


# `ddpg-jax sweep --model-based`: seeds × a static grid over MBConfig keys, and resume -----------------

T_SWEEP = 10
SWEEP_SETS = [
    "num_envs=8",
    "batch_size=64",
    "replay_capacity=4096",
    f"warmup_steps={2 * 8 * T_SWEEP}",
    "updates_per_step=1",
    "actor_hidden=32,32",
    "norm=none",
    "noise=gaussian",
    f"eval_every={2 * 8 * T_SWEEP}",
    "eval_episodes=4",
    f"total_steps={6 * 8 * T_SWEEP}",  # warmup and two chunks of two episode batches each
    "imagination_steps=4",
    "imagination_capacity=2048",
    "ilqg_exploration=true",
]


def test_model_based_sweep_grid_over_static_and_traced_keys_and_resume(tmp_path, monkeypatch):
    import ddpg_jax.host.driver
    from ddpg_jax.host import sweep

    monkeypatch.setattr(ddpg_jax.host.driver, "make_env", lambda cfg: linear_env(T_SWEEP))
    result = sweep.run_sweep(
        env="linear",
        algo="naf",
        preset="fast",
        seeds=2,
        model_based=True,
        sets=SWEEP_SETS,
        grid=["imagination_steps=2,4", "mb_policy_prob=0.0,1.0"],
        out=tmp_path / "s",
        progress=False,
    )
    # imagination_steps is static (a compile per value), p is traced (vmapped with the seeds)
    assert result["runs"] == 8 and result["groups"] == 2
    record = json.loads((tmp_path / "s" / "sweep.json").read_text())
    assert [len(g["runs"]) for g in record["groups"]] == [4, 4]
    for entry in result["index"]:
        run = tmp_path / "s" / entry["dir"]
        config = json.loads((run / "config.json").read_text())
        ell, p = config["model_based"]["imagination_steps"], config["hparams"]["mb_policy_prob"]
        assert entry["label"] == f"imagination_steps={ell}_mb_policy_prob={p}"
        last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
        # I·l imagined minibatches for every I real ones once R_f holds a batch: K·l = 8·l rollout
        # transitions per iteration fill 64 after ceil(8 / l) iterations.
        assert last["mb/imagined_updates"] == ell * (last["mb/real_updates"] - math.ceil(8 / ell) + 1)
        # iLQG drives every episode of the second chunk at p = 0 (the first learning batch follows the
        # policy: warmup runs no iLQG) and none at p = 1.
        assert last["mb/ilqg_fraction"] == (1.0 if p == 0.0 else 0.0)
    # resume rebuilds the model-based programs from config.json and continues both groups
    resumed = sweep.resume(tmp_path / "s", total_steps=8 * 8 * T_SWEEP, progress=False)
    assert resumed["sweep"] and len(resumed["summaries"]) == 8
    for entry in result["index"]:
        text = (tmp_path / "s" / entry["dir"] / "metrics.jsonl").read_text()
        assert json.loads(text.splitlines()[-1])["step"] == 8 * 8 * T_SWEEP


@pytest.mark.parametrize("grid", ["imagination_steps=2,4", "mb_policy_prob=0.0,1.0"])
def test_model_based_keys_need_model_based(tmp_path, grid):
    from ddpg_jax.host import sweep

    with pytest.raises(ConfigError, match="a model-based option; it needs --model-based"):
        sweep.run_sweep(env="linear", algo="naf", preset="fast", seeds=4, grid=[grid], out=tmp_path / "s")
    assert not (tmp_path / "s").exists()
