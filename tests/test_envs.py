"""Tests for `envs`: registry, auto-reset, vmap equivalence, the Model view, derivatives.

Compiling MJX programs is nearly all of the cost (5-90 s per task and program on this loaded
2-core CPU), so compiled programs are shared between tests and kept few:

- COMPILED tasks (contact-free short ids and brax/inverted_pendulum) run 8 vmapped envs for 50
  random steps; pendulum and inverted_pendulum also run unbatched (vmap == single); pendulum,
  cartpole and reacher check the Model view; pendulum and cartpole check jacfwd against finite
  differences in float64.
- OPT_IN tasks (the other short ids and brax/halfcheetah, brax/hopper: contacts, or the same
  physics as a COMPILED task) are traced with `jax.eval_shape` of `step` by default; their
  compiled runs (~15-90 s each, ~8 minutes together) are skipped, with the reason in pytest's
  summary, unless ENVS_HEAVY_TESTS=1.
- The Playground tasks no short id covers are traced through `jax.eval_shape` of `reset`.
"""

from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import registry

STEPS = 50
BATCH = 8
COMPILED = ["pendulum_swingup", "cartpole_swingup", "reacher_easy", "brax/inverted_pendulum"]
OPT_IN = [n for n in registry.SHORT_IDS if n not in COMPILED] + ["brax/halfcheetah", "brax/hopper"]
# Traced by default: the opt-in tasks but brax/halfcheetah (brax/hopper takes the same Brax path).
TRACED = [n for n in OPT_IN if n != "brax/halfcheetah"]
RUN_OPT_IN = os.environ.get("ENVS_HEAVY_TESTS") == "1"


def _param(name):
    if name not in OPT_IN:
        return name
    reason = f"{name}: compiled run opt-in (MJX compile ~15-90 s); ENVS_HEAVY_TESTS=1 runs it"
    return pytest.param(name, marks=pytest.mark.skipif(not RUN_OPT_IN, reason=reason))


# Contact-rich tasks: their float32 trajectories are sensitive to rounding (see the tests).
CONTACT = {"cheetah_run", "walker_walk", "hopper_stand", "finger_spin", "brax/halfcheetah", "brax/hopper"}


def _scale(reference, *, components=True):
    """Scale of each component (last axis) of `reference` over all other axes, or of all of it;
    floored at 1e-3."""
    reference = np.abs(np.asarray(reference))
    axes = tuple(range(reference.ndim - 1)) if components else None
    return reference.max(axis=axes) + 1e-3


def _assert_close(actual, expected, scale, tol, what):
    worst = float((np.abs(np.asarray(actual) - np.asarray(expected)) / scale).max())
    assert worst <= tol, f"{what}: differ by {worst:.1e} of scale (allowed {tol:.0e})"


@functools.cache
def _compiled(env):
    """Jitted (vmapped reset, vmapped step, reset, step) of an env, shared between tests (a fresh
    `jax.jit(jax.vmap(...))` wrapper would compile again)."""
    return (jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step)), jax.jit(env.reset), jax.jit(env.step))


@functools.cache
def _rollout(name, *, batched):
    """(first states [B], states after each of STEPS uniform random actions [B, STEPS],
    actions [B, STEPS, A]) for B = BATCH envs: one vmapped program (`batched`) or B runs of the
    unbatched one. Cached: compiling reset and step is most of this file's cost."""
    env = envs.make(name)
    vreset, vstep, reset, step = _compiled(env)
    keys = jax.random.split(jax.random.key(7), BATCH)
    reset_keys, act_keys = jax.vmap(jax.random.split, out_axes=1)(keys)
    shape = (STEPS, env.spec.act_dim)
    actions = jax.vmap(lambda k: jax.random.uniform(k, shape, minval=-1.0, maxval=1.0))(act_keys)

    def run(reset, step, reset_key, actions):
        state = first = reset(reset_key)
        states = []
        for t in range(STEPS):
            state = step(state, actions[t])
            states.append(state)
        return first, jax.tree.map(lambda *xs: jnp.stack(xs), *states)

    if batched:
        first, states = run(vreset, vstep, reset_keys, jnp.swapaxes(actions, 0, 1))
        states = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), states)  # [B, T, ...]
    else:
        outs = [run(reset, step, reset_keys[i], actions[i]) for i in range(BATCH)]
        first, states = jax.tree.map(lambda *xs: jnp.stack(xs), *outs)
    return first, states, actions


@functools.cache
def _checker(model):
    """One compiled program per model: `(x, u, key) -> (x', r, observe(x'), terminated(x'),
    init(key), observe(init(key)))`. (x', r, terminated) come from `transition`: `dynamics` and
    `reward` are its projections for every backend, checked once on pendulum below. `observe` is
    vmapped over both states so that it compiles once."""

    def check(x, u, key):
        x1, r, _, term = model.transition(x, u)
        x0 = model.init(key)
        obs1, obs0 = jax.vmap(model.observe)(jnp.stack([x1, x0]))
        return x1, r, obs1, term, x0, obs0

    return jax.jit(check)


# ----------------------------------------------------------------------------------------------
# Registry


def test_names_lists_short_ids_all_playground_tasks_and_brax():
    from mujoco_playground import dm_control_suite

    names = envs.names()
    assert names == sorted(names)
    assert set(registry.SHORT_IDS) <= set(names)
    playground = [n.removeprefix("playground/") for n in names if n.startswith("playground/")]
    assert sorted(playground) == sorted(dm_control_suite.ALL_ENVS) and len(playground) == 25
    brax = {n.removeprefix("brax/") for n in names if n.startswith("brax/")}
    assert {"ant", "halfcheetah", "hopper", "inverted_pendulum", "walker2d"} <= brax
    assert "swimmer" not in brax
    assert set(registry.SHORT_IDS.values()) <= set(playground)


def test_unknown_name_suggests_close_matches():
    with pytest.raises(ValueError, match="unknown task 'cartpol_swingup'; did you mean: .*cartpole_swingup"):
        envs.make("cartpol_swingup")
    with pytest.raises(ValueError, match="playground/CheetahRun"):
        envs.make("playground/CheetahRn")


def test_brax_swimmer_is_refused_with_reason():
    with pytest.raises(ValueError, match="a_min"):
        envs.make("brax/swimmer")


def test_bad_overrides_raise():
    with pytest.raises(ValueError, match="episode_lenght.*allowed: .*episode_length"):
        envs.make("pendulum_swingup", episode_lenght=5)
    with pytest.raises(ValueError, match="impl='jax'"):
        envs.make("pendulum_swingup", impl="warp")
    with pytest.raises(ValueError, match="allowed: .*terminate_when_unhealthy"):
        envs.make("brax/hopper", no_such_option=1)
    with pytest.raises(ValueError, match="positive int"):
        envs.make("pendulum_swingup", episode_length=0)


def test_make_caches_and_shares_the_model_across_episode_lengths():
    env = envs.make("pendulum_swingup")
    assert envs.make("pendulum_swingup") is env
    short = envs.make("pendulum_swingup", episode_length=5)
    assert short is not env and short.spec.episode_length == 5 and env.spec.episode_length == 1000
    assert short.model is env.model and envs.make("pendulum_swingup", episode_length=5) is short


def test_uncovered_playground_tasks_trace_with_spec_shapes():
    # Traced, not compiled: the 15 tasks no short id covers (the others are checked below).
    from mujoco_playground import dm_control_suite

    covered = set(registry.SHORT_IDS.values())
    key = jax.random.key(0)
    for task in [t for t in dm_control_suite.ALL_ENVS if t not in covered]:
        env = envs.make(f"playground/{task}")
        state = jax.eval_shape(env.reset, key)
        assert state.obs.shape == (env.spec.obs_dim,) and state.obs.dtype == jnp.float32, task
        assert state.physics.shape == (env.model.state_dim,), task
        assert env.spec.source == "playground" and env.spec.dt > 0 and env.spec.episode_length == 1000
        assert task in env.describe() and f"act {env.spec.act_dim:>2}" in env.describe()


@pytest.mark.parametrize("name", TRACED)
def test_opt_in_tasks_step_traces_with_spec_shapes(name):
    # The default run's check of the tasks whose compiled runs are opt-in: step (which holds the
    # auto-reset, so init and observe too) traced, not compiled, gives the spec's shapes.
    env = envs.make(name)
    sds = jax.ShapeDtypeStruct
    state = envs.EnvState(  # abstract: tracing reset too would add its own forward pass
        obs=sds((env.spec.obs_dim,), jnp.float32),
        reward=sds((), jnp.float32),
        terminated=sds((), jnp.bool_),
        truncated=sds((), jnp.bool_),
        final_obs=sds((env.spec.obs_dim,), jnp.float32),
        t=sds((), jnp.int32),
        key=jax.eval_shape(jax.random.key, 0),
        physics=sds((env.model.state_dim,), jnp.float32),
    )
    out = jax.eval_shape(env.step, state, sds((env.spec.act_dim,), jnp.float32))
    assert out.obs.shape == out.final_obs.shape == (env.spec.obs_dim,), name
    assert out.physics.shape == (env.model.state_dim,)
    assert out.reward.shape == () and out.reward.dtype == jnp.float32
    assert out.terminated.dtype == out.truncated.dtype == jnp.bool_ and out.t.dtype == jnp.int32


def test_known_specs():
    # DM Control sizes (dm_control's suite; Playground's observations): obs, act, dt, state.
    expected = {
        "pendulum_swingup": (3, 1, 0.02, 2),  # obs [xz, zz, θ̇]; x = [θ, θ̇]
        "cartpole_swingup": (5, 1, 0.01, 4),  # obs [cart, cos θ, sin θ, v, θ̇]; x = [qpos 2, qvel 2]
        "reacher_easy": (6, 2, 0.02, 7),  # x = [qpos 2, qvel 2, target mocap xyz 3]
        "cheetah_run": (17, 6, 0.01, 27),  # x = [qpos 9, qvel 9, qacc_warmstart 9]
        "hopper_stand": (15, 4, 0.02, 25),  # x = [qpos 7, qvel 7, ctrl 4 (touch), qacc_warmstart 7]
        "walker_walk": (24, 6, 0.025, 27),  # x = [qpos 9, qvel 9, qacc_warmstart 9]
    }
    for name, (obs, act, dt, n) in expected.items():
        env = envs.make(name)
        assert (env.spec.obs_dim, env.spec.act_dim, env.model.state_dim) == (obs, act, n), name
        assert env.spec.dt == pytest.approx(dt) and env.spec.name == name
    brax = envs.make("brax/hopper")  # 4 frames of 0.002 s; obs = [q[1:], qd]; x = [q, qd, warmstart]
    sizes = (brax.spec.obs_dim, brax.spec.act_dim, brax.model.state_dim, brax.spec.source)
    assert sizes == (11, 3, 18, "brax")
    assert brax.spec.dt == pytest.approx(0.008) and brax.spec.episode_length == 1000


# ----------------------------------------------------------------------------------------------
# Rollouts: shapes, finiteness, vmap == single


@pytest.mark.parametrize("name", [_param(n) for n in COMPILED + OPT_IN])
def test_batched_rollout_shapes_and_finite(name):
    env = envs.make(name)
    first, states, actions = _rollout(name, batched=True)
    O, n = env.spec.obs_dim, env.model.state_dim
    assert first.obs.shape == (BATCH, O) and first.physics.shape == (BATCH, n)
    assert states.obs.shape == (BATCH, STEPS, O) and states.final_obs.shape == (BATCH, STEPS, O)
    assert states.reward.shape == (BATCH, STEPS) and states.reward.dtype == jnp.float32
    assert states.terminated.dtype == jnp.bool_ and states.t.dtype == jnp.int32
    for leaf in (states.obs, states.final_obs, states.reward, states.physics):
        assert bool(jnp.all(jnp.isfinite(leaf))), name
    assert not bool(jnp.any(states.truncated))  # 50 steps < episode_length
    if name.startswith("brax/"):  # reset only on termination: t counts up from the last reset
        prev_t = jnp.concatenate([jnp.zeros((BATCH, 1), jnp.int32), states.t[:, :-1]], axis=1)
        assert bool(jnp.all(states.t == jnp.where(states.terminated, 0, prev_t + 1)))
    else:  # DM Control: rewards in [0, 1] per control step, no termination on finite states
        assert bool(jnp.all((states.reward >= 0.0) & (states.reward <= 1.0))), name
        assert not bool(jnp.any(states.terminated))
        assert bool(jnp.all(states.t == jnp.arange(1, STEPS + 1)))
        assert bool(jnp.all(states.obs == states.final_obs))
    # the 8 envs start from different states and move
    assert float(jnp.std(first.physics, axis=0).max()) > 0.0
    assert float(jnp.abs(states.physics[:, -1] - first.physics).max()) > 0.0


@pytest.mark.parametrize(
    "name", ["pendulum_swingup", "brax/inverted_pendulum", _param("cheetah_run"), _param("hopper_stand")]
)
def test_vmapped_rollout_equals_single_rollouts(name):
    # Vectorised and scalar XLA code round float32 differently. Without contacts the runs agree to
    # ~1e-7 of each component's scale after 50 steps; contacts (a 2-4 iteration solver) amplify
    # the rounding to 1e-3 of scale (cheetah obs), so those are held to 1e-2: still far below the
    # O(1) error of a mixed-up or shifted batch. Flags, counters and keys must match exactly.
    first_b, states_b, _ = _rollout(name, batched=True)
    first_s, states_s, _ = _rollout(name, batched=False)
    tol = 1e-2 if name in CONTACT else 1e-5
    for b, s in ((first_b, first_s), (states_b, states_s)):
        np.testing.assert_array_equal(b.t, s.t)
        np.testing.assert_array_equal(b.terminated, s.terminated)
        np.testing.assert_array_equal(b.truncated, s.truncated)
        np.testing.assert_array_equal(jax.random.key_data(b.key), jax.random.key_data(s.key))
        for field in ("obs", "final_obs", "reward", "physics"):
            bv, sv = getattr(b, field), getattr(s, field)
            scale = _scale(sv, components=field != "reward")
            _assert_close(bv, sv, scale, tol, f"{name}.{field} batched vs single")


def test_brax_termination_resets():
    # inverted_pendulum terminates when |hinge angle| = |obs[1]| > 0.2 (Brax's own step); random
    # actions tip it within 50 steps. Its reset draws q within ±0.01 of upright.
    first, states, _ = _rollout("brax/inverted_pendulum", batched=True)
    term = np.asarray(states.terminated)
    assert np.all(term.any(axis=1))  # every env fell at least once
    final_angle = np.abs(np.asarray(states.final_obs[..., 1]))
    assert np.all(final_angle[term] > 0.2) and np.all(final_angle[~term] <= 0.2)
    assert np.all(np.abs(np.asarray(states.obs[..., 1]))[term] <= 0.01 + 1e-6)
    np.testing.assert_array_equal(states.obs[~term], states.final_obs[~term])
    assert not np.any(np.asarray(states.truncated))


# ----------------------------------------------------------------------------------------------
# Auto-reset and truncation


def test_truncation_and_auto_reset_on_short_episode():
    env = envs.make("pendulum_swingup", episode_length=5)
    check = _checker(env.model)  # shared with the default pendulum: same model
    _, _, reset, step = _compiled(env)
    state = reset(jax.random.key(3))
    action = jnp.array([0.5])
    keys_before, states = [], []
    for _ in range(12):
        keys_before.append(state.key)
        state = step(state, action)
        states.append(state)
    ts = [int(s.t) for s in states]
    assert ts == [1, 2, 3, 4, 0, 1, 2, 3, 4, 0, 1, 2]
    truncated = [bool(s.truncated) for s in states]
    assert truncated == [t == 0 for t in ts]
    assert not any(bool(s.terminated) for s in states)
    for i, s in enumerate(states):
        if truncated[i]:
            reset_key, carry_key = jax.random.split(keys_before[i])
            x1, r, obs1, _, x0, obs0 = check(states[i - 1].physics, action, reset_key)
            np.testing.assert_array_equal(s.physics, x0)  # the fresh episode init(reset_key)
            np.testing.assert_allclose(s.obs, obs0, rtol=1e-6, atol=1e-6)
            np.testing.assert_array_equal(jax.random.key_data(s.key), jax.random.key_data(carry_key))
            # final_obs and reward are the 5th step's, not the reset's
            np.testing.assert_allclose(s.final_obs, obs1, rtol=1e-5, atol=1e-6)
            assert float(jnp.abs(s.final_obs - s.obs).max()) > 1e-3
            np.testing.assert_allclose(s.reward, r, rtol=1e-5, atol=1e-6)
        else:
            np.testing.assert_array_equal(s.obs, s.final_obs)
            np.testing.assert_array_equal(jax.random.key_data(s.key), jax.random.key_data(keys_before[i]))


def test_reset_state_fields():
    env = envs.make("pendulum_swingup")
    s = _compiled(env)[2](jax.random.key(0))
    assert float(s.reward) == 0.0 and not bool(s.terminated) and not bool(s.truncated) and int(s.t) == 0
    np.testing.assert_array_equal(s.obs, s.final_obs)
    # pendulum obs = [xz, zz, θ̇] of the pole frame: a unit vector and a zero velocity at reset
    assert float(jnp.linalg.norm(s.obs[:2])) == pytest.approx(1.0, abs=1e-6) and float(s.obs[2]) == 0.0
    # legacy uint32 keys work too
    assert jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape == (3,)


# ----------------------------------------------------------------------------------------------
# Actions


def test_bad_action_shapes_raise():
    env = envs.make("reacher_easy")
    state = jax.eval_shape(env.reset, jax.random.key(0))
    for bad in (jnp.zeros(3), jnp.zeros((1, 2)), jnp.zeros(())):
        with pytest.raises(ValueError, match=r"shape \(2,\).*got"):
            jax.eval_shape(env.step, state, bad)
        with pytest.raises(ValueError, match=r"shape \(2,\)"):
            jax.eval_shape(env.model.dynamics, state.physics, bad)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):  # a batch needs vmap
        jax.eval_shape(env.step, state, jnp.zeros((8, 2)))


def test_actions_clipped_and_dynamics_reward_are_projections():
    model = envs.make("pendulum_swingup").model
    f = jax.jit(lambda x, u: (model.transition(x, u), model.dynamics(x, u), model.reward(x, u)))
    x = jnp.array([1.0, 0.3])
    for big, edge in ((7.0, 1.0), (-3.0, -1.0)):
        for a, b in zip(
            jax.tree.leaves(f(x, jnp.array([big]))), jax.tree.leaves(f(x, jnp.array([edge]))), strict=True
        ):
            np.testing.assert_array_equal(a, b)
    (x1, r, _, _), dyn, rew = f(x, jnp.array([0.4]))
    np.testing.assert_array_equal(dyn, x1)
    np.testing.assert_array_equal(rew, r)
    push, pull = f(x, jnp.array([1.0]))[1], f(x, jnp.array([-1.0]))[1]
    assert float(jnp.abs(push - pull).max()) > 1e-4


# ----------------------------------------------------------------------------------------------
# Model view == env.step


@pytest.mark.parametrize(
    "name",
    ["pendulum_swingup", "cartpole_swingup", "reacher_easy", _param("cheetah_run"), _param("hopper_stand")],
)
def test_model_agrees_with_env_step(name):
    # The functions a planner calls reproduce what the agent saw, one step at a time from the
    # env's states (env.step runs Model.autoreset, which shares Physics.advance with
    # Model.transition). The env ran batched and the model runs unbatched: in contact tasks the
    # two programs' float32 rounding differs by ~1e-5 of a component's scale in one step.
    env = envs.make(name)
    check = _checker(env.model)
    first, states, actions = _rollout(name, batched=True)
    tol = 1e-4 if name in CONTACT else 1e-5
    key = jax.random.key(11)
    for b in (0, 5):
        for t in range(3):
            x = first.physics[b] if t == 0 else states.physics[b, t - 1]
            x1, r, obs1, term1, _, _ = check(x, actions[b, t], key)
            _assert_close(x1, states.physics[b, t], _scale(states.physics), tol, f"{name} x'")
            _assert_close(
                r, states.reward[b, t], _scale(states.reward, components=False), tol, f"{name} reward"
            )
            _assert_close(obs1, states.obs[b, t], _scale(states.obs), tol, f"{name} obs")
            assert not bool(term1)
    # init has env.reset's distribution: reset(key) starts from init(split(key)[0])
    *_, x0, obs0 = check(first.physics[0], actions[0, 0], jax.random.split(key)[0])
    reset = _compiled(env)[0](key[None])  # the batched rollout's compiled reset
    _assert_close(reset.physics[0], x0, _scale(first.physics), tol, f"{name} init")
    _assert_close(reset.obs[0], obs0, _scale(first.obs), tol, f"{name} reset obs")


# ----------------------------------------------------------------------------------------------
# Derivatives: jacfwd == central finite differences (float64)


@pytest.mark.parametrize("name", ["pendulum_swingup", "cartpole_swingup"])
def test_jacfwd_matches_finite_differences(name):
    # float64 end to end: the model is loaded under x64, so MJX's constants are float64 too. With
    # eps = 1e-6 the central difference's truncation error is O(eps²·|f'''|) ~ 1e-12 and its
    # round-off O(1e-16/eps) ~ 1e-10, so agreement to 1e-6 of the Jacobian's scale is loose for
    # smooth dynamics and tight enough to catch a wrong derivative. Neither task has a contact, and
    # cartpole's slider limit is inactive at this state, so the step is smooth there.
    with jax.enable_x64(True):
        model = envs.make(name).model
        n = model.state_dim  # pendulum [θ, θ̇]; cartpole [cart, θ, cart velocity, θ̇]
        x = jax.random.uniform(jax.random.key(6), (n,), jnp.float64, minval=-0.5, maxval=0.5)
        u = jnp.full((model.act_dim,), 0.3, jnp.float64)
        assert x.dtype == jnp.float64
        xu = jnp.concatenate([x, u])
        f = lambda z: model.dynamics(z[:n], z[n:])
        # one program: the Jacobian, and f itself as aux for the finite differences
        jac_and_f = jax.jit(jax.jacfwd(lambda z: (f(z), f(z)), has_aux=True))
        jac, _ = jac_and_f(xu)
        eps = 1e-6
        steps = np.eye(xu.shape[0]) * eps
        fd = jnp.stack([(jac_and_f(xu + d)[1] - jac_and_f(xu - d)[1]) / (2 * eps) for d in steps], axis=1)
        assert jac.shape == (n, n + model.act_dim) and jac.dtype == jnp.float64
        scale = float(jnp.abs(jac).max())
        np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-6 * scale)
        assert float(jnp.abs(jac[:, n:]).max()) > 1e-3  # the action moves the state


# ----------------------------------------------------------------------------------------------
# Own MJCF tasks

_SLIDER_XML = """
<mujoco>
  <option timestep="0.01" gravity="0 0 0" integrator="Euler"/>
  <worldbody>
    <body name="mass">
      <joint name="slide" type="slide" axis="1 0 0"/>
      <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
    </body>
  </worldbody>
  <actuator><motor joint="slide" gear="1" ctrlrange="-1 1" ctrllimited="true"/></actuator>
</mujoco>
"""


def test_mjcf_task_registers_and_steps():
    from envs import mjcf

    def factory(**overrides):
        return mjcf.make_env(
            "test/slider",
            _SLIDER_XML,
            reward=lambda data, u: data.qpos[0],
            observe=lambda data: jnp.concatenate([data.qpos, data.qvel]),
            init_qpos=lambda key, m: jnp.zeros(m.nq),
            ctrl_dt=0.02,
            **overrides,
        )

    if "test/slider" not in envs.names():
        envs.register("test/slider", factory)
    with pytest.raises(ValueError, match="already registered"):
        envs.register("test/slider", factory)
    env = envs.make("test/slider", episode_length=3)
    assert (env.spec.obs_dim, env.spec.act_dim, env.spec.dt, env.spec.source) == (2, 1, 0.02, "mjcf")
    _, _, reset, step = _compiled(env)
    s = step(reset(jax.random.key(0)), jnp.array([1.0]))
    # unit mass, unit force, semi-implicit Euler, h = 0.01, two substeps:
    # v1 = 0.01, p1 = 0.0001; v2 = 0.02, p2 = 0.0001 + 0.0002 = 0.0003; reward = p2
    np.testing.assert_allclose(s.obs, [0.0003, 0.02], rtol=1e-5)
    assert float(s.reward) == pytest.approx(0.0003, rel=1e-5)
    s = step(step(s, jnp.array([1.0])), jnp.array([1.0]))  # third step: truncated, back to rest
    assert bool(s.truncated) and int(s.t) == 0
    np.testing.assert_array_equal(s.obs, [0.0, 0.0])


def test_settling_reset_runs_in_the_step_and_equals_the_hand_derived_fall():
    # A unit mass under unit acceleration along its slide, semi-implicit Euler, h = 0.01: after k
    # steps from rest v_k = 0.01·k and p_k = 1e-4·k(k+1)/2. The reset settles 4 steps: x0 = [0.001,
    # 0.04]. A control step is 2 substeps (ctrl_dt 0.02) and an episode 2 control steps.

    env = _falling_env("test/falling")
    x0 = [1e-4 * 10, 0.04]
    np.testing.assert_allclose(env.model.init(jax.random.key(0)), x0, rtol=1e-5)
    _, _, reset, step = _compiled(env)
    s = reset(jax.random.key(0))
    np.testing.assert_allclose(s.obs, x0, rtol=1e-5)
    s = step(s, jnp.array([0.0]))  # 6 steps from rest
    np.testing.assert_allclose(s.obs, [1e-4 * 21, 0.06], rtol=1e-5)
    s = step(s, jnp.array([0.0]))  # 8 steps from rest, truncated: back to the settled start
    assert bool(s.truncated) and int(s.t) == 0
    np.testing.assert_allclose(s.final_obs, [1e-4 * 36, 0.08], rtol=1e-5)
    np.testing.assert_allclose(s.physics, x0, rtol=1e-5)
    np.testing.assert_allclose(s.obs, x0, rtol=1e-5)
    # one copy of the physics: the step is the transition plus bookkeeping, not a second pipeline
    u = jnp.array([0.0])
    assert _equations(env.step, s, u) < 1.5 * _equations(env.model.transition, s.physics, u)


def test_the_observing_stages_and_the_rest_of_forward_compose_to_mjx_forward_bitwise():
    # `Physics._observing` (positions and velocities with their sensors) then `_after_velocity` is
    # `mjx.forward`, leaf for leaf and bit for bit; and `written_after_velocity` names every leaf the
    # rest writes (named, not traced, at run time: the trace below is the check).
    from envs.physics import mjx

    for name in ("pendulum_swingup", "cartpole_swingup", "hopper_stand"):
        physics = envs.make(name).physics
        data = physics.data(envs.make(name).model.init(jax.random.key(3)))
        data = data.replace(qvel=data.qvel + 0.5)
        if name != "hopper_stand":  # hopper's compile is minutes; its names are checked below
            full = jax.jit(functools.partial(mjx.forward, physics.mjx_model))(data)
            composed = jax.jit(lambda d, p=physics: p._after_velocity(p._observing(d)))(data)
            for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(composed), strict=True):
                np.testing.assert_array_equal(a, b)
        shapes = jax.eval_shape(physics._observing, data)
        leaves, tree = jax.tree.flatten(shapes)
        rest = lambda *ls, p=physics, t=tree: jax.tree.leaves(p._after_velocity(jax.tree.unflatten(t, ls)))
        jaxpr = jax.make_jaxpr(rest)(*leaves).jaxpr
        written = {i for i, (a, b) in enumerate(zip(jaxpr.invars, jaxpr.outvars, strict=True)) if a is not b}
        assert written <= physics.written_after_velocity and len(written) >= 6, name
        paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(shapes)[0]]
        late = {paths[i] for i in physics.written_after_velocity}
        assert ".qacc" in late and ".qpos" not in late and ".xpos" not in late
        assert (".sensordata" in late) == (name == "hopper_stand"), name  # hopper's touch sensors


def test_a_step_observes_after_its_loop_where_its_readers_allow_and_gives_the_same_bits(monkeypatch):
    # Tasks whose observation and reward read only positions and velocities, and whose termination
    # reads x alone, observe x' with `_observing` after the step's loop; a touch sensor (hopper) or a
    # termination reading `mjx.Data` keeps the full forward inside it. Either way the same bits: the
    # falling slider (4 settling steps, episodes of 2 steps) both ways, over resets, with 2 substeps
    # a control step and with 3 control steps of 1 substep each (action repeat), its reward and
    # observation reading the body's position (the kinematics' `xpos`), never 0.
    from envs import mjcf, physics

    taken = {}
    advance = physics.Physics.advance

    def recording(self, *args, **kwargs):
        taken[self.mj_model] = kwargs["observe_after"]
        return advance(self, *args, **kwargs)

    monkeypatch.setattr(physics.Physics, "advance", recording)
    for name, expected in [("pendulum_swingup", True), ("hopper_stand", False)]:
        env = envs.make(name)
        jax.eval_shape(env.model.transition, jnp.zeros(env.model.state_dim), jnp.zeros(env.spec.act_dim))
        assert taken[env.physics.mj_model] is expected, name
    reads_data = mjcf.make_env(
        "test/slider_terminates",
        _SLIDER_XML,
        reward=lambda data, u: data.qpos[0],
        observe=lambda data: data.qpos,
        init_qpos=lambda key, m: jnp.zeros(m.nq),
        ctrl_dt=0.02,
        terminated=lambda data: data.qpos[0] > 1.0,
    )
    jax.eval_shape(reads_data.model.transition, jnp.zeros(2), jnp.zeros(1))
    assert taken[reads_data.physics.mj_model] is False

    def rollout(env):
        states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(1), 3))
        step, out = jax.jit(jax.vmap(env.step)), []
        for t in range(5):  # resets after steps 2 and 4
            states = step(states, jnp.full((3, 1), 0.3 * t - 0.5))
            out.append(
                jax.tree.map(
                    lambda v: (
                        jax.random.key_data(v) if jax.dtypes.issubdtype(v.dtype, jax.dtypes.prng_key) else v
                    ),
                    states,
                )
            )
        return env, out

    cases = [(1, 0.02), (3, 0.01)]  # (control steps a step, seconds a control step): 2 substeps, then 1
    after = [rollout(_sliding_env(f"test/sliding_after_{r}", r, dt)) for r, dt in cases]
    monkeypatch.setattr(physics, "observed_by_early_stages", lambda *args: False)
    inside = [rollout(_sliding_env(f"test/sliding_inside_{r}", r, dt)) for r, dt in cases]
    for (repeats, _), (after_env, a), (inside_env, b) in zip(cases, after, inside, strict=True):
        assert taken[after_env.physics.mj_model] is True and taken[inside_env.physics.mj_model] is False
        assert bool(jnp.all(a[1].truncated)) and bool(jnp.all(a[3].truncated))
        assert float(jnp.min(a[0].reward)) > repeats * 1.2  # each control step's xpos ≥ 0.25, + 1 − 0.05
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_array_equal(x, y)


def _sliding_env(name: str, repeats: int, ctrl_dt: float):
    """The falling slider from x = 0.25, reset after 4 settling steps, `repeats` control steps a
    step: its reward (xpos + 1 + u/10 a control step) and observation read the body's position."""
    from envs import mjcf, physics

    reward = lambda data, u: data.xpos[1, 0] + 1.0 + 0.1 * u[0]
    observe = lambda data: jnp.concatenate([data.xpos[1], data.qvel])
    xml = _SLIDER_XML.replace('gravity="0 0 0"', 'gravity="1 0 0"')
    start = lambda key, m: jnp.full(m.nq, 0.25)
    env = mjcf.make_env(
        name, xml, reward=reward, observe=observe, init_qpos=start, ctrl_dt=ctrl_dt, episode_length=2
    )
    p = env.physics

    def init(key):
        data = p.make_data()
        return p.layout.flatten(data.replace(qpos=start(key, p.mj_model).astype(data.qpos.dtype)))

    finite = lambda x, data: ~p.is_finite(x)
    model = physics.model_over(
        p, init=init, reward=reward, observe=observe, terminated=finite, repeats=repeats, settle=4
    )
    return dataclasses.replace(env, model=model)


def _falling_env(name: str):
    """A unit mass on a slide under unit acceleration, reset after 4 settling steps (see above)."""
    from envs import mjcf

    return mjcf.make_env(
        name,
        _SLIDER_XML.replace('gravity="0 0 0"', 'gravity="1 0 0"'),
        reward=lambda data, u: data.qpos[0],
        observe=lambda data: jnp.concatenate([data.qpos, data.qvel]),
        init_qpos=lambda key, m: jnp.zeros(m.nq),
        ctrl_dt=0.02,
        episode_length=2,
        settle=4,
    )


def test_mjx_forward_runs_its_python_once_for_reset_step_and_observation(monkeypatch):
    """`Physics._forward`: the settling reset, the step's loop (batched) and the observation of a
    state replay one trace of `mjx.forward`, bitwise what the direct calls give."""
    from envs import physics

    calls = []
    direct = physics.mjx.forward
    monkeypatch.setattr(physics.mjx, "forward", lambda m, d: calls.append(1) or direct(m, d))
    env = _falling_env("test/falling_once")
    keys = jax.random.split(jax.random.key(0), 3)
    states = jax.jit(jax.vmap(env.reset))(keys)
    after = jax.jit(jax.vmap(env.step))(states, jnp.ones((3, 1)))
    jax.jit(env.model.observe)(after.physics[0])
    assert len(calls) == 1
    data = env.physics.data(after.physics[0])
    np.testing.assert_array_equal(
        np.asarray(env.physics.forward(after.physics[0]).qacc),
        np.asarray(direct(env.physics.mjx_model, data).qacc),
    )


def test_batched_as_keeps_the_values_and_batches_every_leaf_empty_ones_included():
    """`physics.batched_as`: the carry of `Physics.advance`'s loop is batched from its start (vmap's
    loop rule then batches MJX's pipeline once, not three times). `out_axes=None` is vmap's own
    check: it refuses an output that is batched."""
    from envs.physics import batched_as

    tree = (jnp.zeros((0, 3)), jnp.array(7, jnp.int32), jnp.array([True, False]), jnp.array([1.5, -2.0]))
    for ref in (jnp.float32(2.0), jnp.float32(jnp.nan)):
        for a, b in zip(batched_as(ref, tree), tree, strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    refs = jnp.array([1.0, jnp.nan, 3.0])
    jax.vmap(lambda r: tree, out_axes=None)(refs)  # constants stay unbatched...
    jax.vmap(lambda r: jnp.where(r == r, tree[0], tree[0]), out_axes=None)(refs)  # ... so does where's empty
    for i, leaf in enumerate(tree):
        with pytest.raises(ValueError):
            jax.vmap(lambda r, leaf=leaf: batched_as(r, leaf), out_axes=None)(refs)
        got = jax.vmap(lambda r, i=i: batched_as(r, tree)[i])(refs)
        np.testing.assert_array_equal(np.asarray(got), np.broadcast_to(np.asarray(leaf), (3, *leaf.shape)))


def _equations(fn, *args) -> int:
    """Equations in fn's jaxpr, those of nested jaxprs (loop bodies, branches) included."""

    def walk(jaxpr):
        total = len(jaxpr.eqns)
        for eqn in jaxpr.eqns:
            for value in eqn.params.values():
                for v in value if isinstance(value, tuple | list) else (value,):
                    sub = v if hasattr(v, "eqns") else getattr(v, "jaxpr", None)
                    total += walk(sub) if hasattr(sub, "eqns") else 0
        return total

    return walk(jax.make_jaxpr(fn)(*args).jaxpr)


def test_batched_equals_nested_vmaps_bitwise_and_traces_the_step_once():
    """`envs.batched`: under an outer `vmap` (the host's run axis) the results are bitwise those of
    plain nested `vmap`s on the CPU, and the physics' Python runs once for every program and
    batch size (`envs.traced`)."""
    env = envs.make("pendulum_swingup")
    traces = []
    model = dataclasses.replace(env.model, autoreset=_counting(env.model.autoreset, traces))
    counted = envs.Env(spec=env.spec, model=model)
    reset_envs, step_envs = envs.batched(counted)
    assert envs.batched(counted) is envs.batched(counted)  # one pair per env: shared traces

    def run(step, reset, key):  # 2 runs × 3 envs × 4 steps
        states = reset(jax.random.split(key, 3))

        def one(s, k):
            s = step(s, jax.random.uniform(k, (3, env.spec.act_dim), minval=-1.0, maxval=1.0))
            return s, (s.reward, s.physics)

        return jax.lax.scan(one, states, jax.random.split(key, 4))[1]

    keys = jax.random.split(jax.random.key(3), 2)
    nested = jax.jit(jax.vmap(functools.partial(run, jax.vmap(env.step), jax.vmap(env.reset))))(keys)
    program = jax.vmap(functools.partial(run, step_envs, reset_envs))
    got = jax.jit(program)(keys)
    for a, b in zip(nested, got, strict=True):
        assert a.shape == b.shape and a.shape[:3] == (2, 4, 3)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert len(traces) == 1
    jax.jit(lambda k: jax.tree.map(lambda x: 2 * x, program(k))).lower(keys)  # another program
    deeper = jax.jit(jax.vmap(program))(jnp.stack([keys, keys]))  # a third vmap level
    np.testing.assert_array_equal(np.asarray(deeper[0][1]), np.asarray(got[0]))
    assert len(traces) == 1  # ... traced the physics' Python no more


def _counting(fn, traces):
    def counted(*args):
        traces.append(jnp.shape(args[0]))
        return fn(*args)

    return counted


def test_traced_once_replays_without_dead_code_bitwise_and_under_transforms():
    """`envs.traced.traced_once`: one trace per input shapes; the replay equals `fn` bitwise under
    jit and vmap, differentiates like it, and holds only live equations (Playground's reset
    forwards a whole `mjx.Data` its initial state does not read)."""
    from envs.traced import _AVAILABLE, _trace, traced_once

    calls = []

    def fn(x, y):
        calls.append(1)
        dead = jnp.sin(x) @ jnp.cos(x).T  # no output reads it
        del dead
        return {"a": jnp.tanh(x * y), "b": x.sum()}

    lean = traced_once(fn)
    x, y = jnp.linspace(-1.0, 1.0, 6).reshape(2, 3), jnp.float32(0.7)
    for got, want in ((lean(x, y), fn(x, y)), (jax.jit(lean)(x, y), jax.jit(fn)(x, y))):
        np.testing.assert_array_equal(got["a"], want["a"])
        np.testing.assert_array_equal(got["b"], want["b"])
    xs = jnp.stack([x, 2 * x])
    np.testing.assert_array_equal(jax.vmap(lean, (0, None))(xs, y)["a"], jax.vmap(fn, (0, None))(xs, y)["a"])
    np.testing.assert_allclose(
        jax.jacfwd(lambda v: lean(v, y)["a"])(x), jax.jacfwd(lambda v: fn(v, y)["a"])(x)
    )
    if not _AVAILABLE:
        pytest.skip("this JAX release lacks the internals traced_once replays with")
    assert len(calls) == 1 + 4  # lean: once, for (2, 3) whatever the transform; fn: eager, jit, vmap, jacfwd
    live = _trace(fn, jax.tree.structure((x, y)), (jax.typeof(x), jax.typeof(y)))[0]
    assert "cos" not in str(live) and "tanh" in str(live)
    init = envs.make("cartpole_swingup").model.init  # traced_once over Playground's reset
    key = jax.random.key(0)
    assert len(jax.make_jaxpr(init.__wrapped__)(key).eqns) > 1000
    assert len(_trace(init.__wrapped__, jax.tree.structure((key,)), (jax.typeof(key),))[0].eqns) < 60
