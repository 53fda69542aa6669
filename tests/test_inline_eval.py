"""The evaluation inside the chunk (`Config.eval_inline`, `ddpg_jax.inline_eval`): each reported
evaluation is exactly the episodes `evaluate_policy` runs for its snapshot of the actor, and it does
not change training."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import envs
from ddpg_jax import inline_eval
from ddpg_jax.config import Config, HParams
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
