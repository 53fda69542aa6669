"""The library surface, used the way the README's "For JAX programmers" shows: the package's names,
a task of the test's own, `make_train` in one `jit(vmap(...))` over seeds, and the update kernel
with the generic device replay in a loop of the test's own."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import ddpg_jax
import envs
from ddpg_jax import Config, HParams, Transition, ddpg, make_train

T = 20  # steps per episode


def point_mass() -> envs.Env:
    """x' = clip(x + 0.25·u, ±1.5) on a line, reward −x² (u ∈ [-1, 1]): drive x to 0 and hold it."""

    def transition(x, u):
        x1 = jnp.clip(x + 0.25 * u, -1.5, 1.5)
        return x1, -jnp.sum(x**2), x1, jnp.zeros((), bool)

    def init(key):
        return jax.random.uniform(key, (1,), minval=-1.0, maxval=1.0)

    model = envs.make_model(1, 1, init, transition, lambda x: x, lambda x: jnp.zeros((), bool))
    return envs.Env(envs.EnvSpec(name="point", obs_dim=1, act_dim=1, episode_length=T, dt=0.1), model)


CFG = Config(
    env="point",
    total_steps=6_400,
    num_envs=16,
    batch_size=64,
    replay_capacity=8_192,
    warmup_steps=640,
    updates_per_step=2,
    actor_hidden=(32, 32),
    critic_hidden=(32, 32),
    norm="none",
    noise="gaussian",
    eval_every=1_280,
    eval_episodes=8,
)
HP = HParams(actor_lr=1e-3, critic_lr=1e-3, critic_weight_decay=0.0, gamma=0.9, tau=0.05, noise_sigma=0.3)


def test_the_public_names():
    for name in ddpg_jax.__all__:
        assert getattr(ddpg_jax, name) is not None, name
    assert ddpg_jax.agents.get("td3") is ddpg.AGENT and ddpg_jax.naf.AGENT.name == "naf"
    ddpg_jax.configure_xla()  # after the backend started with the same flags (conftest): a no-op


def test_make_train_in_one_jit_vmap_over_seeds():
    """3 seeds, one compile: each learns, and different seeds train differently. Measured (CPU):
    first evaluations −25.9, −35.3, −34.4 (drifting to a bound scores 20 · 1.5² = −45), last −1.0,
    −1.6, −2.0 (holding x at 0 from x0 ~ U[-1, 1] scores ≈ −0.5)."""
    trainer = make_train(CFG, point_mass())
    seeds = jax.random.split(jax.random.key(0), 3)
    _, history = jax.jit(jax.vmap(trainer.train, in_axes=(0, None)))(seeds, HP.as_arrays())
    returns = np.asarray(history["eval/episodic_return"])  # [seeds, chunks]
    print(returns)
    assert returns.shape == (3, CFG.num_chunks)
    assert np.all(returns[:, 0] < -20) and np.all(returns[:, -1] > -3.0), returns
    assert len({float(r) for r in returns[:, -1]}) == 3


def test_the_update_kernel_with_the_generic_replay():
    """DDPG's `update` and `make_flat_replay` in the test's own jitted loop: on a one-step bandit
    (reward −(a − 0.4)², obs 0) the actor moves to 0.4 within 2 000 updates (measured 0.378: the
    critic's ReLU fit of the parabola biases its argmax by a few hundredths)."""
    hp = HP.as_arrays()  # Adam 1e-3 for both
    spec = envs.EnvSpec(name="bandit", obs_dim=1, act_dim=1, episode_length=1, dt=1.0)
    config = ddpg.DDPGConfig(actor_hidden=(32, 32), critic_hidden=(64, 64), norm="none")
    state = ddpg.init(jax.random.key(1), spec, config, hp)
    replay = ddpg_jax.make_flat_replay(4_096, 64, obs_dim=1, act_dim=1)

    @jax.jit
    def step(carry, key):
        state, buffer = carry
        act_key, sample_key = jax.random.split(key)
        obs = jnp.zeros((16, 1))
        action = ddpg.explore(state, obs, 0.3 * jax.random.normal(act_key, (16, 1)))
        reward = -jnp.square(action[:, 0] - 0.4)
        batch = Transition(obs, action, reward, jnp.zeros((16,)), obs)
        buffer = replay.add(buffer, batch)
        state, _ = ddpg.update(state, replay.sample(buffer, sample_key), hp)
        return (state, buffer), None

    (state, _), _ = jax.lax.scan(step, (state, replay.init()), jax.random.split(jax.random.key(2), 2_000))
    assert abs(float(ddpg.policy(state, jnp.zeros((1,)))[0]) - 0.4) < 0.05
