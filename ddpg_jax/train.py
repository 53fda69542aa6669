"""The compiled training loop: env steps, replay inserts and updates inside one `lax.scan`.

`make_train(cfg, env)` returns a `Trainer` of pure functions over a `TrainState` carry:

    state = trainer.init(key, hp)                 # agent, replay, envs, noise, keys, counters
    state = trainer.warmup(state, hp)             # cfg.warmup_steps of uniformly random actions
    state, metrics = trainer.chunk(state, hp)     # cfg.steps_per_chunk iterations of
                                                  #   act → env.step → replay.add → U × update
    state, evaluation = trainer.evaluate(state, hp)  # deterministic policy on separate eval envs
    final, history = trainer.train(key, hp)       # all of the above, as one function

Every function is pure, so `jax.jit` compiles each once per `Config` and `jax.vmap` batches them over
seeds and traced hyperparameters. The host driver (`run.py`) calls `chunk` and `evaluate` in turn
and does what only the host can between them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ddpg_jax import agents
from ddpg_jax.config import Config, HParams
from ddpg_jax.noise import NoiseParams, make_noise
from ddpg_jax.replay import StepBatch, make_replay
from ddpg_jax.types import Metrics, Transition


class TrainState(NamedTuple):
    """The whole carry of a run; every leaf an array, so it checkpoints and vmaps as is."""

    agent: Any  # the agent's state (ddpg.AgentState or naf.AgentState)
    replay: Any  # replay.ReplayState
    env: Any  # envs.EnvState, leaves [E, ...]
    noise: Any  # noise state, [E, A]
    key: jax.Array  # training randomness: actions, noise, minibatches
    eval_key: jax.Array  # evaluation randomness only, so evaluating never changes training
    iteration: jax.Array  # [] int32, vectorised env steps taken (env steps = iteration · E)
    episode_return: jax.Array  # [E] running undiscounted return of the current episodes


class Trainer(NamedTuple):
    init: Callable[[jax.Array, HParams], TrainState]
    warmup: Callable[[TrainState, HParams], TrainState]
    chunk: Callable[[TrainState, HParams], tuple[TrainState, Metrics]]
    evaluate: Callable[[TrainState, HParams], tuple[TrainState, Metrics]]
    train: Callable[[jax.Array, HParams], tuple[TrainState, Metrics]]
    cfg: Config


def _episode_length(cfg: Config, env: Any) -> int:
    return cfg.episode_length or env.spec.episode_length


def make_train(cfg: Config, env: Any, *, updates: bool = True) -> Trainer:
    """Build the training functions for one static `Config` and one task.

    Args:
      cfg: static configuration (validated by the caller with `config.validate`).
      env: an `envs.Env` (its `episode_length` should already match `cfg.episode_length`).
      updates: False switches gradient updates off (collection-only, for benchmarks).
    """
    spec = env.spec
    agent = agents.get(cfg.algo)
    num_envs, act_dim = cfg.num_envs, spec.act_dim
    replay = make_replay(
        capacity=cfg.replay_capacity,
        num_envs=num_envs,
        obs_dim=spec.obs_dim,
        act_dim=act_dim,
        batch_size=cfg.batch_size,
        episode_length=_episode_length(cfg, env),
    )
    noise = make_noise(cfg.noise, act_dim)
    reset_envs = jax.vmap(env.reset)
    step_envs = jax.vmap(env.step)

    def init(key: jax.Array, hp: HParams) -> TrainState:
        agent_key, env_key, train_key, eval_key = jax.random.split(key, 4)
        return TrainState(
            agent=agent.init(agent_key, spec, cfg, hp),
            replay=replay.init(),
            env=reset_envs(jax.random.split(env_key, num_envs)),
            noise=noise.init(num_envs),
            key=train_key,
            eval_key=eval_key,
            iteration=jnp.zeros((), jnp.int32),
            episode_return=jnp.zeros((num_envs,), jnp.float32),
        )

    def collect(state: TrainState, action: jax.Array, noise_state: Any) -> tuple[TrainState, Metrics]:
        """Step all envs with `action` [E, A], insert into replay, track finished episodes."""
        env_state = step_envs(state.env, action)
        batch, stats, episode_return = record_step(state.env.obs, action, env_state, state.episode_return)
        state = state._replace(
            replay=replay.add(state.replay, batch),
            env=env_state,
            noise=noise.reset(noise_state, env_state.terminated | env_state.truncated),
            iteration=state.iteration + 1,
            episode_return=episode_return,
        )
        return state, stats

    def warmup(state: TrainState, hp: HParams) -> TrainState:
        def one(state: TrainState, _) -> tuple[TrainState, None]:
            key, act_key = jax.random.split(state.key)
            action = jax.random.uniform(act_key, (num_envs, act_dim), minval=-1.0, maxval=1.0)
            state, _ = collect(state._replace(key=key), action, state.noise)
            return state, None

        state, _ = jax.lax.scan(one, state, None, length=cfg.warmup_iterations)
        return state

    def learn(agent_state: Any, replay_state: Any, key: jax.Array, hp: HParams) -> tuple[Any, Metrics]:
        def one(agent_state: Any, sample_key: jax.Array) -> tuple[Any, Metrics]:
            batch: Transition = replay.sample(replay_state, sample_key)
            return agent.update(agent_state, batch, hp)

        agent_state, metrics = jax.lax.scan(one, agent_state, jax.random.split(key, cfg.updates_per_step))
        return agent_state, _mean_update_metrics(metrics)

    def iteration(state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
        key, noise_key, learn_key = jax.random.split(state.key, 3)
        noise_params = NoiseParams(sigma=hp.noise_sigma, theta=hp.noise_theta)
        eps, noise_state = noise.sample(state.noise, noise_key, noise_params)
        action = agent.explore(state.agent, state.env.obs, eps)
        state, stats = collect(state._replace(key=key), action, noise_state)
        if updates:
            agent_state, metrics = learn(state.agent, state.replay, learn_key, hp)
            state = state._replace(agent=agent_state)
            stats = {**stats, **metrics}
        return state, stats

    def chunk(state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
        state, per_iter = jax.lax.scan(lambda s, _: iteration(s, hp), state, None, length=cfg.steps_per_chunk)
        return state, _reduce_chunk(per_iter, state)

    def evaluate(state: TrainState, hp: HParams) -> tuple[TrainState, Metrics]:
        eval_key, episodes_key = jax.random.split(state.eval_key)
        metrics = evaluate_policy(
            env, agent, state.agent, episodes_key, cfg.eval_episodes, hp, _episode_length(cfg, env)
        )
        return state._replace(eval_key=eval_key), metrics

    def train(key: jax.Array, hp: HParams) -> tuple[TrainState, Metrics]:
        state = warmup(init(key, hp), hp)

        def one_chunk(state: TrainState, _) -> tuple[TrainState, Metrics]:
            state, metrics = chunk(state, hp)
            state, evaluation = evaluate(state, hp)
            return state, {**metrics, **evaluation}

        return jax.lax.scan(one_chunk, state, None, length=cfg.num_chunks)

    return Trainer(init=init, warmup=warmup, chunk=chunk, evaluate=evaluate, train=train, cfg=cfg)


def record_step(
    obs: jax.Array, action: jax.Array, env_state: Any, episode_return: jax.Array
) -> tuple[StepBatch, Metrics, jax.Array]:
    """What one vectorised env step from `obs` [E, O] with `action` [E, A] leaves behind: the replay
    record (termination cuts the bootstrap, truncation keeps it and carries the pre-reset
    observation), the chunk's episode counters, and the running returns [E] (reset where an episode
    ended). Shared by the plain and the model-based loops."""
    done = env_state.terminated | env_state.truncated
    batch = StepBatch(
        obs=obs,
        action=action,
        reward=env_state.reward,
        discount=1.0 - env_state.terminated.astype(jnp.float32),
        next_obs=env_state.final_obs,
        reset_obs=env_state.obs,
        truncated=env_state.truncated,
        terminated=env_state.terminated,
    )
    ep_return = episode_return + env_state.reward
    stats = {
        "charts/episodic_return_sum": jnp.sum(jnp.where(done, ep_return, 0.0)),
        "charts/episodes": jnp.sum(done).astype(jnp.float32),
    }
    return batch, stats, jnp.where(done, 0.0, ep_return)


def _mean_update_metrics(metrics: Metrics) -> Metrics:
    """Average per-update metrics [U] to one value; the actor loss only over steps that moved it."""
    out = {k: jnp.mean(v) for k, v in metrics.items() if k != "losses/actor_updated"}
    if "losses/actor_updated" in metrics:
        moved = metrics["losses/actor_updated"]
        out["losses/actor_loss"] = jnp.sum(metrics["losses/actor_loss"] * moved) / jnp.maximum(
            jnp.sum(moved), 1
        )
        out["losses/actor_updated"] = jnp.sum(moved)
    return out


def _reduce_chunk(per_iter: Metrics, state: TrainState) -> Metrics:
    """Chunk-level metrics: sums for the episode counters, means for the losses, health flags."""
    out = {}
    for k, v in per_iter.items():
        out[k] = jnp.sum(v) if k in ("charts/episodic_return_sum", "charts/episodes") else jnp.mean(v)
    if "losses/actor_updated" in per_iter:
        moved = per_iter["losses/actor_updated"]
        out["losses/actor_loss"] = jnp.sum(per_iter["losses/actor_loss"] * moved) / jnp.maximum(
            jnp.sum(moved), 1
        )
        del out["losses/actor_updated"]
    out["health/params_finite"] = all_finite(state.agent).astype(jnp.float32)
    out["charts/iteration"] = state.iteration.astype(jnp.float32)
    return out


def all_finite(tree: Any) -> jax.Array:
    """[] bool: every floating-point leaf of `tree` is finite."""
    leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def evaluate_policy(
    env: Any, agent: Any, agent_state: Any, key: jax.Array, episodes: int, hp: HParams, episode_length: int
) -> Metrics:
    """Run `episodes` episodes of the deterministic policy on fresh eval envs, all in parallel.

    Returns:
      eval/episodic_return: [] mean undiscounted return,
      eval/returns: [episodes] each episode's undiscounted return,
      eval/discounted_returns: [episodes] Σ γ^t r_t from the first state,
      eval/q_initial: [episodes] the critic's Q(s_0, μ(s_0)) — DDPG Fig. 3 compares it to the above.
    """
    states = jax.vmap(env.reset)(jax.random.split(key, episodes))
    q0 = agent.value(agent_state, states.obs)

    def one(carry, t):
        states, alive, ret, disc = carry
        action = agent.policy(agent_state, states.obs)
        states = jax.vmap(env.step)(states, action)
        ret = ret + alive * states.reward
        disc = disc + alive * (hp.gamma**t) * states.reward
        alive = alive * (1.0 - (states.terminated | states.truncated).astype(jnp.float32))
        return (states, alive, ret, disc), None

    zeros = jnp.zeros((episodes,), jnp.float32)
    (_, _, ret, disc), _ = jax.lax.scan(
        one, (states, jnp.ones((episodes,)), zeros, zeros), jnp.arange(episode_length, dtype=jnp.float32)
    )
    return {
        "eval/episodic_return": jnp.mean(ret),
        "eval/returns": ret,
        "eval/discounted_returns": disc,
        "eval/q_initial": q0,
    }
