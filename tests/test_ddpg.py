"""DDPG/TD3 update kernel against hand-computed values on tiny networks."""

from __future__ import annotations

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddpg_jax import ddpg
from ddpg_jax.config import Config, HParams
from ddpg_jax.host.driver import program_width
from ddpg_jax.types import Transition

SPEC = types.SimpleNamespace(obs_dim=2, act_dim=1)


def tiny(norm="none", **kw):
    cfg = Config(actor_hidden=(3,), critic_hidden=(3, 2), norm=norm, **kw)
    hp = HParams(actor_lr=1e-3, critic_lr=1e-2, critic_weight_decay=0.0, gamma=0.9, tau=0.1).as_arrays()
    return cfg, hp, ddpg.init(jax.random.key(0), SPEC, cfg, hp)


def batch(n=4, seed=1):
    rng = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(rng.uniform(-1, 1, s), jnp.float32)
    return Transition(f(n, 2), f(n, 1), f(n), jnp.asarray([1.0, 0.0, 1.0, 1.0][:n]), f(n, 2))


def np_actor(p, obs):
    h = np.maximum(obs @ p["dense_0"]["kernel"] + p["dense_0"]["bias"], 0)
    return np.tanh(h @ p["out"]["kernel"] + p["out"]["bias"])


def np_critic(p, obs, act):
    h = np.maximum(obs @ p["dense_0"]["kernel"] + p["dense_0"]["bias"], 0)
    h = np.concatenate([h, act], -1)
    h = np.maximum(h @ p["dense_1"]["kernel"] + p["dense_1"]["bias"], 0)
    return (h @ p["out"]["kernel"] + p["out"]["bias"])[..., 0]


def to_np(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


def test_init_ranges_follow_the_paper():
    # Final layers U[-3e-3, 3e-3]; others U[-1/sqrt(fan_in), 1/sqrt(fan_in)].
    _, _, state = tiny()
    actor = state.actor["params"]
    assert np.abs(actor["out"]["kernel"]).max() <= 3e-3
    assert np.abs(actor["dense_0"]["kernel"]).max() <= 1 / np.sqrt(2)
    critic = state.critic["params"]
    assert np.abs(critic["dense_1"]["kernel"]).max() <= 1 / np.sqrt(3 + 1)  # fan-in 3 hidden + 1 action
    assert np.abs(critic["out"]["bias"]).max() <= 3e-3


def test_critic_target_matches_numpy():
    # y = r + γ·d·Q'(s', μ'(s')), with the targets equal to the online networks at init.
    _, hp, state = tiny()
    b = batch()
    y = ddpg.critic_target(state, b, hp, jax.random.key(0))
    a_next = np_actor(to_np(state.actor_target["params"]), np.asarray(b.next_obs, np.float64))
    critic_t = jax.tree.map(lambda x: x[0], to_np(state.critic_target["params"]))
    q_next = np_critic(critic_t, np.asarray(b.next_obs, np.float64), a_next)
    expected = np.asarray(b.reward) + 0.9 * np.asarray(b.discount) * q_next
    np.testing.assert_allclose(np.asarray(y), expected, rtol=1e-5, atol=1e-6)
    # the terminal sample (discount 0) has y = r exactly
    assert float(y[1]) == pytest.approx(float(b.reward[1]), abs=0)


def test_l2_term_is_half_lambda_sum_of_squared_kernels():
    _, hp, state = tiny()
    b = batch()
    y = jnp.zeros(4)
    params = state.critic["params"]
    l0, _ = ddpg.critic_loss(params, state, b, y, hp._replace(critic_weight_decay=jnp.float32(0.0)))
    l1, _ = ddpg.critic_loss(params, state, b, y, hp._replace(critic_weight_decay=jnp.float32(0.01)))
    p = to_np(params)
    by_hand = 0.5 * sum(np.sum(p[k]["kernel"] ** 2) for k in ("dense_0", "dense_1", "out"))
    assert float(l1 - l0) == pytest.approx(0.01 * by_hand, rel=1e-4)
    # with y = 0 and no decay the loss is mean(Q²)
    q = np_critic(
        jax.tree.map(lambda x: x[0], p), np.asarray(b.obs, np.float64), np.asarray(b.action, np.float64)
    )
    assert float(l0) == pytest.approx(float(np.mean(q**2)), rel=1e-4)


def test_soft_update_is_tau_online_plus_one_minus_tau_target():
    _, hp, state = tiny()
    old_target = to_np(state.critic_target["params"])
    new, _ = ddpg.update(state, batch(), hp)
    online = to_np(new.critic["params"])
    expected = jax.tree.map(lambda o, t: 0.1 * o + 0.9 * t, online, old_target)
    got = to_np(new.critic_target["params"])
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-8), got, expected)
    # and the online critic actually moved
    moved = jax.tree.map(lambda a, b: np.abs(a - b).max(), online, old_target)
    assert max(jax.tree.leaves(moved)) > 1e-4


def test_critic_step_is_one_adam_step_on_the_td_loss():
    # Adam's first step moves every parameter by lr·g/(|g| + eps') ≈ lr·sign(g).
    _, hp, state = tiny()
    b = batch()
    y = ddpg.critic_target(state, b, hp, jax.random.key(0))
    grads = jax.grad(lambda p: ddpg.critic_loss(p, state, b, y, hp)[0])(state.critic["params"])
    new, _ = ddpg.update(state, b, hp)
    step = jax.tree.map(lambda n, o: np.asarray(n - o), new.critic["params"], state.critic["params"])
    for s, g in zip(jax.tree.leaves(step), jax.tree.leaves(grads), strict=True):
        g = np.asarray(g)
        mask = np.abs(g) > 1e-4
        np.testing.assert_allclose(s[mask], -1e-2 * np.sign(g[mask]), rtol=1e-3)


def test_actor_preactivation_penalty_is_lambda_mean_squared_z():
    # J = −mean_B Q(s, tanh z) + λ·mean_B z² and ∂J/∂b_out − ∂J(λ=0)/∂b_out = 2λ·mean_B z, z the
    # pre-tanh output (act_dim 1). A saturated actor (b_out + 20) gets nothing from the critic
    # through tanh, only the penalty's pull back.
    _, hp, state = tiny()
    b = batch()
    params = state.actor["params"]
    saturated = {**params, "out": {**params["out"], "bias": params["out"]["bias"] + 20.0}}
    critic = to_np(jax.tree.map(lambda x: x[0], state.critic["params"]))
    lam = 3.0

    def loss(p, lam):
        return ddpg.actor_loss(p, state, state.critic, b, hp._replace(actor_preact_l2=lam))[0]

    for p in (params, saturated):
        p_np, obs = to_np(p), to_np(b.obs)
        z = np.maximum(obs @ p_np["dense_0"]["kernel"] + p_np["dense_0"]["bias"], 0) @ p_np["out"]["kernel"]
        z = z + p_np["out"]["bias"]
        want = -np.mean(np_critic(critic, obs, np.tanh(z))) + lam * np.mean(z[:, 0] ** 2)
        np.testing.assert_allclose(float(loss(p, lam)), want, rtol=1e-5)
        g0, g = (float(jax.grad(loss)(p, x)["out"]["bias"][0]) for x in (0.0, lam))
        np.testing.assert_allclose(g - g0, 2 * lam * np.mean(z), rtol=1e-4)
    assert abs(g0) < 1e-9 and g > 2 * lam * 19


def test_batch_norm_train_vs_eval_mode():
    cfg, hp, state = tiny(norm="batch")
    actor = state.static.actor
    obs = jnp.asarray([[1.0, 2.0], [3.0, -2.0], [5.0, 0.0]])
    # eval mode at init: running mean 0, var 1 → the input layer is x / sqrt(1 + eps)
    bound = actor.bind(state.actor)
    eval_out = actor.apply(state.actor, obs, train=False)
    train_out, updates = actor.apply(state.actor, obs, train=True, mutable=["batch_stats"])
    assert not np.allclose(np.asarray(eval_out), np.asarray(train_out))
    # running mean after one train-mode call: 0.99·0 + 0.01·batch mean (momentum 0.99)
    mean = np.asarray(updates["batch_stats"]["bn_in"]["mean"])
    np.testing.assert_allclose(mean, 0.01 * np.array([3.0, 0.0]), rtol=1e-5)
    var = np.asarray(updates["batch_stats"]["bn_in"]["var"])
    np.testing.assert_allclose(var, 0.99 * 1.0 + 0.01 * np.var(np.asarray(obs), axis=0), rtol=1e-5)
    del bound
    # the update changes the actor's and the state-path critic statistics
    new, _ = ddpg.update(state, batch(), hp)
    assert not np.allclose(new.actor["batch_stats"]["bn_in"]["mean"], 0.0)
    assert not np.allclose(new.critic["batch_stats"]["bn_in"]["mean"], 0.0)


def test_jit_equals_no_jit_and_traces_once():
    _, hp, state = tiny()
    b = batch()
    traces = []

    def counted(s, b, h):
        traces.append(1)
        return ddpg.update(s, b, h)

    jitted = jax.jit(counted)
    s1, m1 = jitted(state, b, hp)
    s1, m1 = jitted(s1, b, hp)
    s2, m2 = ddpg.update(state, b, hp)
    s2, m2 = ddpg.update(s2, b, hp)
    assert len(traces) == 1
    jax.tree.map(lambda a, c: np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-6), s1.critic, s2.critic)
    assert float(m1["losses/critic_loss"]) == pytest.approx(float(m2["losses/critic_loss"]), rel=1e-5)


def test_no_target_network_uses_online_networks():
    cfg, hp, state = tiny(target_network=False)
    assert not state.static.config.target_network
    # perturb the stored targets: with the ablation they must not matter
    state = state.replace(critic_target=jax.tree.map(lambda x: x + 1.0, state.critic_target))
    b = batch()
    y = ddpg.critic_target(state, b, hp, jax.random.key(0))
    critic = jax.tree.map(lambda x: x[0], to_np(state.critic["params"]))
    a_next = np_actor(to_np(state.actor["params"]), np.asarray(b.next_obs, np.float64))
    expected = np.asarray(b.reward) + 0.9 * np.asarray(b.discount) * np_critic(
        critic, np.asarray(b.next_obs), a_next
    )
    np.testing.assert_allclose(np.asarray(y), expected, rtol=1e-5, atol=1e-6)


def test_td3_twin_min_smoothing_and_delay():
    cfg, hp, state = tiny(twin_critics=True, policy_delay=2, target_smoothing=True)
    assert jax.tree.leaves(state.critic)[0].shape[0] == 2
    b = batch()
    y = ddpg.critic_target(state, b, hp, jax.random.key(3))
    # the target is the min over the two critics at a smoothed action (noise clipped at 0.5)
    a_next = np_actor(to_np(state.actor_target["params"]), np.asarray(b.next_obs, np.float64))
    eps = np.clip(np.asarray(jax.random.normal(jax.random.key(3), a_next.shape)) * 0.2, -0.5, 0.5)
    a_s = np.clip(a_next + eps, -1, 1)
    qs = [
        np_critic(
            jax.tree.map(lambda x, i=i: x[i], to_np(state.critic_target["params"])),
            np.asarray(b.next_obs),
            a_s,
        )
        for i in range(2)
    ]
    expected = np.asarray(b.reward) + 0.9 * np.asarray(b.discount) * np.minimum(*qs)
    np.testing.assert_allclose(np.asarray(y), expected, rtol=1e-5, atol=1e-6)
    # delay 2: the actor stays put on update 1 and moves on update 2
    s1, m1 = ddpg.update(state, b, hp)
    assert float(m1["losses/actor_updated"]) == 0.0
    np.testing.assert_array_equal(s1.actor["params"]["out"]["kernel"], state.actor["params"]["out"]["kernel"])
    s2, m2 = ddpg.update(s1, b, hp)
    assert float(m2["losses/actor_updated"]) == 1.0
    assert not np.array_equal(s2.actor["params"]["out"]["kernel"], s1.actor["params"]["out"]["kernel"])


def test_key_advances_on_every_update():
    _, hp, state = tiny()
    s1, _ = ddpg.update(state, batch(), hp)
    s2, _ = ddpg.update(s1, batch(), hp)
    k0, k1, k2 = (np.asarray(jax.random.key_data(s.key)) for s in (state, s1, s2))
    assert not np.array_equal(k0, k1) and not np.array_equal(k1, k2)
    assert int(s2.step) == 2


def test_learning_rates_are_traced_not_static():
    # Changing the learning rate must change the step without recompiling.
    _, hp, state = tiny()
    b = batch()
    traces = []
    f = jax.jit(lambda s, h: (traces.append(1), ddpg.update(s, b, h))[1])
    a, _ = f(state, hp)
    c, _ = f(state, hp._replace(critic_lr=jnp.float32(1e-3)))
    assert len(traces) == 1
    d_a = np.abs(np.asarray(a.critic["params"]["out"]["bias"] - state.critic["params"]["out"]["bias"])).max()
    d_c = np.abs(np.asarray(c.critic["params"]["out"]["bias"] - state.critic["params"]["out"]["bias"])).max()
    assert d_a == pytest.approx(10 * d_c, rel=1e-3)


def test_vmap_over_hparams_equals_separate_calls():
    _, hp, state = tiny()
    b = batch()
    taus = jnp.asarray([0.1, 0.5])
    hps = jax.tree.map(lambda x: jnp.broadcast_to(x, (2,)), hp)._replace(tau=taus)
    out, _ = jax.vmap(ddpg.update, in_axes=(None, None, 0))(state, b, hps)
    for i, tau in enumerate([0.1, 0.5]):
        solo, _ = ddpg.update(state, b, hp._replace(tau=jnp.float32(tau)))
        np.testing.assert_allclose(
            out.critic_target["params"]["out"]["kernel"][i],
            solo.critic_target["params"]["out"]["kernel"],
            rtol=1e-5,
            atol=1e-7,
        )


def test_config_dataclass_is_hashable():
    cfg, _, _ = tiny()
    assert hash(cfg) == hash(dataclasses.replace(cfg))


@pytest.mark.parametrize("algo, norm", [("ddpg", "none"), ("td3", "none"), ("ddpg", "layer")])
def test_scanned_updates_inside_a_vmap_are_bitwise_equal_to_the_solo_run(algo, norm):
    """Seed k inside a width-3 vmap gives the bits of seed k alone, run as `run.drive` runs it: a
    program of `run.program_width(1)` runs (on CPU two: the run and a discarded copy), with the XLA
    flags of `ddpg_jax.host.xla_flags` (set by conftest as by the CLI). 4 scanned Adam updates: the pattern
    where XLA's CPU fusion emitters differed in the last bits before those flags, and where a width-1
    program (its run axis simplified away) still differs with layer norm or twin critics."""
    extra = dict(twin_critics=True, policy_delay=2, target_smoothing=True) if algo == "td3" else {}
    cfg = Config(actor_hidden=(64, 64), critic_hidden=(64, 64), norm=norm, batch_size=32, **extra)
    hp = HParams(actor_lr=1e-3, critic_lr=1e-3, critic_weight_decay=0.0, gamma=0.99, tau=0.01).as_arrays()
    spec = types.SimpleNamespace(obs_dim=5, act_dim=2)

    def run(key):
        state = ddpg.init(key, spec, cfg, hp)
        ks = jax.random.split(key, 5)
        n = 4 * 32
        batches = Transition(
            jax.random.normal(ks[0], (n, 5)),
            jax.random.uniform(ks[1], (n, 2), minval=-1, maxval=1),
            jax.random.normal(ks[2], (n,)),
            jnp.ones((n,)),
            jax.random.normal(ks[3], (n, 5)),
        )
        batches = jax.tree.map(lambda x: x.reshape(4, 32, *x.shape[1:]), batches)
        return jax.lax.scan(lambda s, b: ddpg.update(s, b, hp), state, batches)

    keys = jax.random.split(jax.random.key(3), 3)
    wide = jax.jit(jax.vmap(run))(keys)
    solo = jax.jit(jax.vmap(run))(keys[jnp.ones((program_width(1),), jnp.int32)])  # seed 1 (and copies)
    plain = lambda t: [
        np.asarray(x) for x in jax.tree.leaves(t) if not jnp.issubdtype(x.dtype, jax.dtypes.extended)
    ]
    for a, b in zip(
        plain(jax.tree.map(lambda x: x[1], wide)), plain(jax.tree.map(lambda x: x[0], solo)), strict=True
    ):
        np.testing.assert_array_equal(a, b)
