"""The pieces of the physics-bound recipe (issue #20): the observation normaliser, the C51 critic,
per-env exploration scales, n-step returns and bf16 products in the loop — hand-computed values,
values the probes' critics must find, resume equal to the uninterrupted run with all of them on,
and a learning threshold on a real task."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import test_learning as learning
from probes import Probe
from test_train import GAMMA, probe_cfg  # the probe runs' config, shared

from ddpg_jax import agents, ddpg, normalizer
from ddpg_jax.agents import distributional
from ddpg_jax.config import ConfigError, HParams, validate
from ddpg_jax.host import rundir, sweep
from ddpg_jax.host.driver import RunSpec, drive, make_env
from ddpg_jax.host.overrides import apply_overrides
from ddpg_jax.host.policy import export_policy, load_policy
from ddpg_jax.host.presets import make_preset
from ddpg_jax.noise import NoiseParams, make_noise
from ddpg_jax.train import make_train

# --- the normaliser ---------------------------------------------------------------------------


def test_running_statistics_equal_numpys_over_everything_seen():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, (n, 4)).astype(np.float32) * [1, 10, 0.1, 0] for n in (1, 7, 128, 33)]
    stats = normalizer.init(4)
    seen = []
    for b in batches:
        stats = normalizer.update(stats, jnp.asarray(b))
        seen.append(b)
        every = np.concatenate(seen).astype(np.float64)
        np.testing.assert_allclose(stats.mean, every.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(stats.var, every.var(0), rtol=1e-4, atol=1e-6)
        assert float(stats.count) == len(every)
    x = jnp.asarray(batches[2])
    want = np.clip((batches[2] - every.mean(0)) / np.sqrt(every.var(0) + normalizer.EPS), -10, 10)
    np.testing.assert_allclose(normalizer.normalize(stats, x), want, rtol=1e-4, atol=1e-4)
    assert float(jnp.max(jnp.abs(normalizer.normalize(stats, x)[:, 3]))) == 0.0  # a constant dim: 0
    np.testing.assert_array_equal(normalizer.normalize(normalizer.init(4), x), np.clip(x, -10, 10))  # no data
    assert float(normalizer.normalize(stats, jnp.full((1, 4), 1e6))[0, 0]) == normalizer.CLIP


# --- the C51 projection -------------------------------------------------------------------------


def test_categorical_projection_equals_hand_computed_cases():
    z = distributional.support(5, 0.0, 4.0)  # atoms 0, 1, 2, 3, 4
    np.testing.assert_array_equal(z, [0, 1, 2, 3, 4])
    uniform = jnp.full((1, 5), 0.2)
    one_hot = jnp.eye(5)[2][None]
    cases = [
        # r + γ'z = 1 + 0.5·[0..4] = [1, 1.5, 2, 2.5, 3]: halves split between neighbours
        (uniform, 1.0, 0.5, [0.0, 0.3, 0.4, 0.3, 0.0]),
        (one_hot, 0.5, 1.0, [0.0, 0.0, 0.5, 0.5, 0.0]),  # 2.5: half to 2, half to 3
        (one_hot, 0.0, 1.0, [0.0, 0.0, 1.0, 0.0, 0.0]),  # on an atom: all of it stays there
        (uniform, 10.0, 0.9, [0.0, 0.0, 0.0, 0.0, 1.0]),  # clipped at v_max
        (uniform, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0, 0.0]),  # terminated (γ' = 0), r = 0 = v_min
        (uniform, 3.25, 0.0, [0.0, 0.0, 0.0, 0.75, 0.25]),  # terminated: all mass near r
    ]
    for probs, r, gd, want in cases:
        got = distributional.project(probs, jnp.asarray([r]), jnp.asarray([gd]), z)
        np.testing.assert_allclose(got[0], want, atol=1e-6, err_msg=f"r={r}, γ'={gd}")
    # mean of the projection = r + γ'·mean(Z) wherever nothing is clipped
    rng = np.random.default_rng(1)
    p = jax.nn.softmax(jnp.asarray(rng.normal(size=(64, 5))), axis=-1)
    r = jnp.asarray(rng.uniform(0, 1, 64), jnp.float32)
    m = distributional.project(p, r, jnp.full((64,), 0.7), z)
    np.testing.assert_allclose(jnp.sum(m, -1), 1.0, atol=1e-6)
    np.testing.assert_allclose(m @ z, r + 0.7 * (p @ z), atol=1e-5)
    np.testing.assert_allclose(distributional.expectation(jnp.log(m), z), m @ z, atol=1e-5)


# --- per-env exploration scales -------------------------------------------------------------------


def test_per_env_scales_lie_in_range_and_are_redrawn_only_at_episode_ends():
    noise = make_noise("gaussian", 3, sigma_range=(0.1, 0.8))
    state = noise.init(64, jax.random.key(0))
    s0 = np.asarray(state.scale)
    assert s0.shape == (64,) and s0.min() >= 0.1 and s0.max() <= 0.8 and np.std(s0) > 0.1
    eps = jax.vmap(lambda k: noise.sample(state, k, NoiseParams(jnp.float32(5.0), jnp.float32(0.15)))[0])(
        jax.random.split(jax.random.key(1), 4000)
    )  # [4000, 64, 3]: params.sigma = 5 is replaced by each env's own scale
    np.testing.assert_allclose(np.std(np.asarray(eps), axis=(0, 2)), s0, rtol=0.05)
    done = jnp.arange(64) % 4 == 0
    after = noise.reset(state, done, jax.random.key(2))
    s1 = np.asarray(after.scale)
    np.testing.assert_array_equal(s1[~np.asarray(done)], s0[~np.asarray(done)])
    assert np.all(s1[np.asarray(done)] != s0[np.asarray(done)])
    assert make_noise("gaussian", 3).init(4)._fields == ("x",)  # off: the state is as before
    with pytest.raises(ValueError, match="needs a key"):
        noise.init(4)


# --- in the loop, on probes -----------------------------------------------------------------------


def train(env, **kw):
    cfg, hp = probe_cfg(**kw)
    validate(cfg, hp)
    trainer = make_train(cfg, env)
    final, history = jax.jit(trainer.train)(jax.random.key(0), hp)
    return trainer, final, history


C51 = dict(distributional=True, num_atoms=51, v_min=-2.0, v_max=12.0)


@pytest.mark.parametrize("twin", [False, True], ids=["ddpg", "td3"])
def test_a_distributional_critic_finds_the_probes_values(twin):
    td3 = dict(algo="td3", twin_critics=True, policy_delay=2, target_smoothing=True) if twin else {}
    # reward 1 then a termination: Q = 1; reward 1 and a time limit every step: Q = 1/(1 − γ) = 10
    trainer, final, _ = train(Probe("constant"), **C51, **td3)
    assert float(trainer.agent.value(final.agent, jnp.zeros((1, 1)))[0]) == pytest.approx(1.0, abs=0.05)
    trainer, final, _ = train(Probe("endless"), updates_per_step=8, **C51, **td3)
    assert float(trainer.agent.value(final.agent, jnp.zeros((1, 1)))[0]) == pytest.approx(10.0, rel=0.05)
    q = ddpg.q_values(final.agent, jnp.zeros((1, 1)), jnp.zeros((1, 1)))
    assert q.shape == (2 if twin else 1, 1)


def test_n_step_returns_in_the_loop_end_at_terminations():
    # reward 0 then 1, then a termination: the 3-step target of s0 is 0 + γ·1 with no bootstrap
    trainer, final, _ = train(Probe("two_step"), n_step=3)
    q = trainer.agent.value(final.agent, jnp.asarray([[0.0], [1.0]]))
    np.testing.assert_allclose(np.asarray(q), [GAMMA, 1.0], atol=0.08)
    # a time limit after every step: the window is one step and bootstraps, Q = 10 as with n = 1
    trainer, final, _ = train(Probe("endless"), n_step=3, updates_per_step=8)
    assert float(trainer.agent.value(final.agent, jnp.zeros((1, 1)))[0]) == pytest.approx(10.0, rel=0.05)


class Scaled:
    """A probe whose observation is 100 + 5·obs: far from unit scale, as raw sensor readings are."""

    def __init__(self, probe):
        self.probe, self.spec = probe, probe.spec

    def _scale(self, s):
        return s._replace(obs=100.0 + 5.0 * s.obs, final_obs=100.0 + 5.0 * s.final_obs)

    def reset(self, key):
        return self._scale(self.probe.reset(key))

    def step(self, state, action):
        raw = state._replace(obs=(state.obs - 100.0) / 5.0, final_obs=(state.final_obs - 100.0) / 5.0)
        return self._scale(self.probe.step(raw, action))


def test_observation_normalisation_learns_on_raw_scales_and_is_frozen_at_evaluation():
    # reward = obs ∈ {±1}, observed as 100 ± 5: normalised by running statistics (mean 100, std 5)
    trainer, final, _ = train(Scaled(Probe("obs")), obs_norm=True)
    stats = final.agent.obs_stats
    cfg = trainer.cfg
    collected = (cfg.warmup_iterations + cfg.num_chunks * cfg.steps_per_chunk) * cfg.num_envs
    assert float(stats.count) == collected  # every acted-on observation, none of the evaluations'
    assert float(stats.mean[0]) == pytest.approx(100.0, abs=0.5)
    assert float(stats.var[0]) == pytest.approx(25.0, rel=0.05)
    q = trainer.agent.value(final.agent, jnp.asarray([[105.0], [95.0]]))
    np.testing.assert_allclose(np.asarray(q), [1.0, -1.0], atol=0.1)
    # the policy as an actor network carries the statistics (what load_policy and export keep)
    actor, variables = trainer.agent.actor(final.agent)
    obs = jnp.asarray([[103.0], [97.0], [100.0]])
    np.testing.assert_array_equal(actor.apply(variables, obs), trainer.agent.policy(final.agent, obs))


def everything(**kw):
    return dict(
        algo="td3",
        twin_critics=True,
        policy_delay=2,
        target_smoothing=True,
        n_step=3,
        obs_norm=True,
        noise_sigma_min=0.05,
        noise_sigma_max=0.6,
        bf16=True,
        eval_inline=True,  # the evaluation inside the chunk, its snapshots and rounds in the carry
        **C51,
        **kw,
    )


def test_resume_equals_the_uninterrupted_run_with_every_piece_on(tmp_path, capsys):
    base = everything(total_steps=1536, eval_every=256, episode_length=2, checkpoint_every=1)
    full_cfg, hp = probe_cfg(**base)
    part_cfg = dataclasses.replace(full_cfg, total_steps=896)
    hp = HParams(**{k: float(v) for k, v in hp._asdict().items()})

    def go(name, cfg, **kw):
        spec = RunSpec(3, hp, tmp_path / name / "run")
        spec.out.mkdir(parents=True, exist_ok=True)
        drive(cfg, Scaled(Probe("two_step")), [spec], tmp_path / name, progress=False, plots=False, **kw)
        lines = [json.loads(x) for x in (spec.out / "metrics.jsonl").read_text().splitlines()]
        return [{k: v for k, v in x.items() if k not in ("charts/SPS", "charts/wall_seconds")} for x in lines]

    full = go("full", full_cfg)
    said = [x for x in capsys.readouterr().err.splitlines() if ": compiled " in x]
    assert len(said) == 1 and "compiled init, warmup, chunk in " in said[0]  # no evaluation program
    # evaluated inside the chunk: rounds of 2 steps, the last to end before the chunk's end reported
    # (snapshot 2 iterations of 8 envs before it), in every chunk
    assert [x["step"] - x["eval/step"] for x in full] == [16] * len(full)
    assert len(go("part", part_cfg)) == 3
    assert go("part", full_cfg, resume=True) == full  # every metric bitwise (JSON floats round-trip)
    # the exported policy carries the normalisation, and load_policy applies it
    run = tmp_path / "part"  # the carry's checkpoints live in drive's state directory
    rundir.write_config(run, full_cfg, hp, 3, spec=Probe("two_step").spec)
    policy = load_policy(run)
    info = export_policy(run, tmp_path / "policy")
    norm = info["observation_normalization"]
    assert norm["clip"] == normalizer.CLIP and len(norm["mean"]) == 1 and 95 < norm["mean"][0] < 105
    obs = jnp.asarray([[100.0], [102.5]])
    exported = jax.export.deserialize(bytearray((tmp_path / "policy" / "policy.jax").read_bytes()))
    np.testing.assert_allclose(exported.call(obs), policy(obs), atol=1e-6)


def test_bad_recipe_settings_are_one_line_errors(tmp_path):
    for bad, match in [
        (dict(n_step=0), "n_step=0"),
        (dict(algo="naf", distributional=True), "distributional applies"),
        (dict(distributional=True, num_atoms=1), "num_atoms=1"),
        (dict(distributional=True, v_min=1.0, v_max=1.0), "v_min"),
        (dict(noise_sigma_min=0.5, noise_sigma_max=0.2), "noise_sigma_min=0.5"),
        (dict(noise_sigma_min=0.1), "noise_sigma_min=0.1 needs noise_sigma_max > 0"),
        (dict(noise="none", noise_sigma_max=0.2), "need noise="),
        (dict(noise_sigma_max=-0.1), "noise_sigma_max=-0.1"),
        (dict(distributional=True, v_min=-float("inf")), "must be finite"),
        (dict(algo="naf", bf16=True), "bf16=True applies"),
    ]:
        cfg, hp = probe_cfg(**bad)
        with pytest.raises(ConfigError, match=match):
            validate(cfg, hp)
    # a traced grid over σ that per-env scales would ignore: refused before anything is written
    with pytest.raises(ConfigError, match="--grid noise_sigma has no effect"):
        sweep.run_sweep(
            env="pendulum_swingup",
            algo="ddpg",
            preset="fast",
            seeds=1,
            out=tmp_path / "sweep",
            grid=["noise_sigma=0.1,0.2"],
            sets=["noise_sigma_max=0.5"],
        )
    assert not (tmp_path / "sweep").exists()


def test_obs_norm_wraps_every_agent_of_the_registry():
    for algo in ("ddpg", "td3", "naf"):
        cfg, _ = probe_cfg(algo=algo, obs_norm=True)
        agent = agents.for_config(cfg)
        assert agent.observe is not None and agent.name == agents.get(algo).name
        assert agents.for_config(dataclasses.replace(cfg, obs_norm=False)) is agents.get(algo)


def test_fast_takes_cheetahs_hoppers_and_pendulums_per_task_settings_over_the_recipe_for_ddpg_and_td3():
    cartpole, hp = make_preset("fast", "cartpole_swingup", "ddpg")
    for algo in ("ddpg", "td3"):
        cheetah, hp_ch = make_preset("fast", "cheetah_run", algo)
        sizes = (cheetah.num_envs, cheetah.updates_per_step, cheetah.batch_size, cheetah.eval_every)
        assert sizes == (512, 8, 2048, 100_000) and cheetah.total_steps == 3_000_000
        assert (cheetah.n_step, cheetah.noise_sigma_range, cheetah.eval_inline) == (3, (0.05, 0.4), "auto")
        assert hp_ch.gamma == 0.97
    assert (cartpole.num_envs, cartpole.updates_per_step, cartpole.batch_size) == (128, 16, 256)
    assert hp_ch == make_preset("fast", "cartpole_swingup", "td3")[1]._replace(gamma=0.97)  # the rest alike
    assert hp.gamma == 0.99
    hopper, hp_hop = make_preset("fast", "hopper_stand", "ddpg")
    assert hopper.total_steps == 2_500_000 and hopper.num_envs == 128 and hp_hop == hp  # its budget alone
    pendulum, hp_pend = make_preset("fast", "pendulum_swingup", "ddpg")
    assert (pendulum.noise, pendulum.total_steps, pendulum.noise_sigma_range) == ("ou", 600_000, (0.05, 0.4))
    assert hp_pend == hp._replace(noise_theta=0.02)  # slow OU noise, the σ range kept
    assert make_preset("fast", "cheetah_run", "naf")[0].num_envs == 128  # NAF's recipe unchanged
    assert make_preset("fast", "cheetah_run", "naf")[1].gamma == 0.99
    assert make_preset("paper", "cheetah_run", "ddpg")[0].num_envs == 1


# --- a learning threshold -------------------------------------------------------------------------


def test_the_recipes_pieces_together_learn_cartpole_balance():
    """cartpole_balance with 250-step episodes (max return 250), the config of test_learning.py with
    3-step returns, a C51 critic (51 atoms on [0, 100]: returns ≤ 250 at γ 0.99), per-env scales
    σ_e ~ U[0.05, 0.5] and the `fast` preset's actor penalty 1e-2. Measured on the 2-core CPU (jax
    0.10.2, seed 0): evaluations 162.9, 217.4, 208.6, 239.2, 243.5, 248.8, 248.2 (without the
    penalty, session 14: 141.7 → 249.6; the one-step, one-σ config of test_learning.py then: 188.6 →
    226.1; a random policy scores about 160). Observation normalisation is left out: on this task,
    with its warm-up of 2 000 random steps, it learned worse (176.5 → 172.8); it is checked on the
    probes above."""
    cfg, hp = make_preset("fast", "cartpole_balance", "ddpg")
    sets = learning.SMALL + [
        "n_step=3",
        "distributional=true",
        "num_atoms=51",
        "v_min=0",
        "v_max=100",
        "noise_sigma_min=0.05",
        "noise_sigma_max=0.5",
    ]
    cfg, hp = apply_overrides(cfg, hp, sets)
    hp = hp._replace(actor_lr=1e-3, critic_lr=1e-3)
    validate(cfg, hp)
    trainer = make_train(cfg, make_env(cfg))
    _, history = jax.jit(trainer.train)(jax.random.key(0), hp.as_arrays())
    returns = np.asarray(history["eval/episodic_return"])
    assert returns[0] < 200, returns  # it starts near random
    assert np.all(returns[-3:] > 235), returns  # and holds near the maximum 250
