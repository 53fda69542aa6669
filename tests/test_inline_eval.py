"""The evaluation inside the chunk (`Config.eval_inline`, `ddpg_jax.inline_eval`): each reported
evaluation is exactly the episodes `evaluate_policy` runs for its snapshot of the actor, and it does
not change training; `eval_inline` on / off / auto and what a run directory records of it."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from ddpg_jax import inline_eval
from ddpg_jax.config import EVAL_INLINE, Config, ConfigError, HParams
from ddpg_jax.host import driver, rundir
from ddpg_jax.host.overrides import apply_overrides
from ddpg_jax.host.presets import make_preset
from ddpg_jax.train import make_train

LENGTH = 16  # episode length: two chunks of 8 iterations, so G = 2 groups, a round ending every 8
GAMMA = 0.9


def small(**kw) -> tuple[Config, HParams]:
    cfg = Config(
        env="pendulum_swingup",
        total_steps=4 * 32 + 64,
        num_envs=4,
        batch_size=32,
        replay_capacity=1_024,
        warmup_steps=64,
        updates_per_step=1,
        actor_hidden=(16, 16),
        critic_hidden=(16, 16),
        norm="layer",
        noise="gaussian",
        eval_every=32,  # 8 iterations of 4 envs per chunk
        eval_episodes=2,
        episode_length=LENGTH,
        **kw,
    )
    hp = HParams(
        actor_lr=1e-3, critic_lr=1e-3, critic_weight_decay=0.0, gamma=GAMMA, tau=0.05, noise_sigma=0.3
    )
    return cfg, hp.as_arrays()


def test_schedule_staggers_the_groups_so_one_round_ends_every_spacing():
    s = inline_eval.Schedule.of(episodes=2, length=1000, steps_per_chunk=234)
    assert (s.groups, s.spacing, s.envs) == (4, 250, 8)
    ends = [c for c in range(2000) for g in range(4) if int(s.phase(jnp.int32(c))[g]) == 999]
    assert ends == [249, 499, 749, 999, 1249, 1499, 1749, 1999]  # group g at (g+1)·250 - 1 mod 1000
    assert inline_eval.Schedule.of(episodes=2, length=100, steps_per_chunk=234).groups == 1


def test_a_reported_evaluation_is_evaluate_policy_of_its_snapshot():
    cfg, hp = small(eval_inline=True)
    env = envs.make("pendulum_swingup", episode_length=LENGTH)
    trainer = make_train(cfg, env)
    init, warmup, chunk = (jax.jit(f) for f in (trainer.init, trainer.warmup, trainer.chunk))
    # 16 warm-up iterations, so the clock starts at -16; group 0's rounds end at clock ≡ 7 and group
    # 1's at ≡ 15 (mod 16). The rounds under way at init began at no reset and are not reported.
    state = warmup(init(jax.random.key(0), hp), hp)
    s1, m1 = chunk(state, hp)  # group 0's round from clock -8 (iteration 8, in the warm-up) ends
    s2, m2 = chunk(s1, hp)  # group 1's round from clock 0 (iteration 16: the warm-up's end) ends
    s3, m3 = chunk(s2, hp)  # group 0's round from clock 8 (iteration 24: the state s1) ends
    assert [float(m["eval/fresh"]) for m in (m1, m2, m3)] == [1.0, 1.0, 1.0]
    assert [int(m["eval/iteration"]) for m in (m1, m2, m3)] == [8, 16, 24] and int(s1.iteration) == 24
    # The snapshot is the actor after chunk 1's last update; its episodes start from s1's eval envs.
    agent = trainer.agent
    network, variables = agent.actor(s1.agent)
    snapshot = jax.tree.map(lambda x: x[0], s1.evaluation.actor)
    for a, b in zip(jax.tree.leaves(snapshot), jax.tree.leaves(variables), strict=True):
        np.testing.assert_array_equal(a, b)
    group = jax.tree.map(lambda x: x[:2], s1.evaluation.envs)
    assert np.all(np.asarray(group.t) == 0)  # fresh resets

    step = jax.jit(jax.vmap(env.step))
    states, ret, disc = group, np.zeros(2), np.zeros(2)
    for t in range(LENGTH):
        states = step(states, network.apply(snapshot, states.obs))
        ret += np.asarray(states.reward)
        disc += GAMMA**t * np.asarray(states.reward)
    assert np.all(np.asarray(states.truncated))  # the round is exactly one episode
    np.testing.assert_allclose(m3["eval/returns"], ret, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(m3["eval/discounted_returns"], disc, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(m3["eval/episodic_return"], ret.mean(), rtol=1e-5, atol=1e-5)
    q0 = agent.value(s1.agent, group.obs)
    np.testing.assert_allclose(m3["eval/q_initial"], q0, rtol=1e-6, atol=1e-6)


def test_inline_evaluation_leaves_training_as_it_was():
    # The training envs are stepped in one batch with the eval envs, their keys and the training
    # key streams untouched: the agent after two chunks is, bit for bit, the one without it (CPU).
    env = envs.make("pendulum_swingup", episode_length=LENGTH)
    finals = []
    for inline in (False, True):
        cfg, hp = small(eval_inline=inline)
        trainer = make_train(cfg, env)
        state = jax.jit(trainer.warmup)(jax.jit(trainer.init)(jax.random.key(3), hp), hp)
        for _ in range(2):
            state, _ = jax.jit(trainer.chunk)(state, hp)
        finals.append(state)
    plain, inline = finals
    floats = lambda tree: [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    for a, b in zip(floats(plain.agent), floats(inline.agent), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(plain.env.obs, inline.env.obs)
    np.testing.assert_array_equal(jax.random.key_data(plain.key), jax.random.key_data(inline.key))


def test_eval_inline_is_on_off_or_auto_and_auto_is_on_off_the_cpu():
    # bools and their spellings (old config.json files, --set eval_inline=true) read as on/off
    assert [Config(eval_inline=v).eval_inline for v in (True, False, "true", "0", "ON", "auto")] == [
        "on",
        "off",
        "on",
        "off",
        "on",
        "auto",
    ]
    with pytest.raises(ConfigError, match=r"^eval_inline='maybe'; choose one of off, on, auto$"):
        Config(eval_inline="maybe")
    table = {v: [Config(eval_inline=v).inline(b) for b in ("cpu", "gpu", "tpu")] for v in EVAL_INLINE}
    assert table == {"off": [False] * 3, "on": [True] * 3, "auto": [False, True, True]}
    # what a run directory records: auto resolved, and an inline evaluation's auto episode count
    # (its envs are in the carry), so that a run resumes as it ran on any backend
    auto = Config(eval_inline="auto", eval_episodes=0, num_envs=128, eval_every=30_000)  # fast's
    on_gpu, on_cpu = auto.resolved("gpu", 1000), auto.resolved("cpu", 1000)
    assert on_gpu == dataclasses.replace(auto, eval_inline="on", eval_episodes=128)  # 4 groups of 128
    assert on_cpu == dataclasses.replace(auto, eval_inline="off")  # separate: the count stays auto
    assert on_gpu.resolved("cpu", 1000) == on_gpu and on_cpu.resolved("gpu", 1000) == on_cpu
    wide = dataclasses.replace(auto, num_envs=1024)  # 29 iterations a chunk: 34 groups of 15
    assert (wide.resolved("gpu", 1000).eval_episodes, wide.resolved("gpu", 29).eval_episodes) == (15, 512)
    assert dataclasses.replace(auto, eval_inline="on").resolved("cpu", 1000).eval_episodes == 8
    fast, hp = make_preset("fast", "cartpole_swingup", "ddpg")
    assert fast.eval_inline == "auto"
    assert apply_overrides(fast, hp, ["eval_inline=true"])[0].eval_inline == "on"
    assert make_preset("paper", "cartpole_swingup", "ddpg")[0].eval_inline == "off"


def test_auto_on_the_cpu_builds_the_separate_programs_and_records_off(tmp_path):
    cfg, hp = small(eval_inline="auto")
    cfg = dataclasses.replace(cfg, total_steps=64 + 32)  # the warm-up and one chunk
    result = driver.train_run(cfg, hp, seed=0, out=tmp_path / "run", progress=False, plots=False)
    assert rundir.read_config(tmp_path / "run").cfg.eval_inline == "off"
    assert "eval/episodic_return" in rundir.read_metrics(tmp_path / "run")[-1]  # after the one chunk
    assert result.state.evaluation is None  # no inline rounds in the carry
