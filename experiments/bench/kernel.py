"""Update kernel (issue #8, figure 3): our DDPG / TD3 / NAF updates/s vs a plain optax/flax update.

Every row times one compiled `lax.scan` over the same N pre-sampled minibatches (random
observations, actions in [-1, 1], rewards, discount 1), one gradient update per element:

- ``plain_ddpg`` / ``plain_td3``: a straightforward reference written here — flax linen MLPs
  (ReLU, tanh policy; the critic takes the action at its second layer, as ours), `optax.adam`
  with its learning rate baked in, `optax.incremental_update` soft targets; TD3 adds twin critics
  (stacked, vmapped), clipped target smoothing and a policy delay of 2 through `lax.cond`.
- ``ddpg`` / ``td3`` / ``naf``: `ddpg_jax.agents.ddpg.update` / `ddpg_jax.agents.naf.update` exactly as the
  training loop calls them (traced `HParams`, `inject_hyperparams` Adam, metrics), with the
  network normalisation given per row (``none``, ``layer``, ``batch``).
- ``+sample`` rows draw each minibatch inside the scan from our device replay
  (`replay.make_replay`, filled with random data), as the training loop does.

``samples_per_s`` is batch × updates/s (the figure that compares kernels across batch sizes);
``--ours-set`` puts `--set` items (distributional, bf16, obs_norm, …) on our rows.
``ratio_to_plain`` is ours / plain of the same algorithm (NAF against plain DDPG: there is no plain
NAF here). A TD3 "update" is one critic step (the actor moves on every second one). Medians of
``--repeats`` timed calls after a warm-up call; compile time separate. ``--tiny`` runs CPU sizes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import types
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from experiments.bench.compile_time import configure_xla
from experiments.bench.ddpg_fast import timed

DEFAULT_VARIANTS = (
    "plain_ddpg,plain_td3,ddpg:none,ddpg:layer,ddpg:batch,td3:none,naf:none,naf:batch,ddpg:none+sample"
)


# The plain reference -------------------------------------------------------------------------------


class PlainActor(nn.Module):
    act_dim: int
    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return jnp.tanh(nn.Dense(self.act_dim)(x))


class PlainCritic(nn.Module):
    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = nn.relu(nn.Dense(self.hidden[0])(obs))
        x = jnp.concatenate([x, action], axis=-1)
        for width in self.hidden[1:]:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(1)(x)[..., 0]


class PlainState(NamedTuple):
    actor: Any
    critic: Any  # leaves [C, ...]
    actor_target: Any
    critic_target: Any
    actor_opt: Any
    critic_opt: Any
    key: jax.Array
    step: jax.Array


def make_plain(
    obs_dim: int,
    act_dim: int,
    hidden: Sequence[int],
    *,
    td3: bool = False,
    lr: float = 1e-3,
    tau: float = 5e-3,
    gamma: float = 0.99,
) -> tuple[Callable, Callable]:
    """(init(key) -> PlainState, update(state, batch) -> (state, metrics)) of a textbook DDPG/TD3."""
    actor, critic = PlainActor(act_dim, tuple(hidden)), PlainCritic(tuple(hidden))
    tx = optax.adam(lr)
    num_critics, delay = (2, 2) if td3 else (1, 1)
    q_all = jax.vmap(critic.apply, in_axes=(0, None, None))

    def init(key: jax.Array) -> PlainState:
        actor_key, critic_key, state_key = jax.random.split(key, 3)
        obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
        a = actor.init(actor_key, obs)
        c = jax.vmap(critic.init, in_axes=(0, None, None))(
            jax.random.split(critic_key, num_critics), obs, act
        )
        return PlainState(a, c, a, c, tx.init(a), tx.init(c), state_key, jnp.zeros((), jnp.int32))

    def update(state: PlainState, batch) -> tuple[PlainState, dict]:
        key, noise_key = jax.random.split(state.key)
        next_action = actor.apply(state.actor_target, batch.next_obs)
        if td3:
            eps = jnp.clip(0.2 * jax.random.normal(noise_key, next_action.shape), -0.5, 0.5)
            next_action = jnp.clip(next_action + eps, -1.0, 1.0)
        q_next = jnp.min(q_all(state.critic_target, batch.next_obs, next_action), axis=0)
        y = jax.lax.stop_gradient(batch.reward + gamma * batch.discount * q_next)

        def critic_loss(params):
            return jnp.sum(jnp.mean(jnp.square(q_all(params, batch.obs, batch.action) - y), axis=-1))

        c_loss, c_grads = jax.value_and_grad(critic_loss)(state.critic)
        c_updates, critic_opt = tx.update(c_grads, state.critic_opt, state.critic)
        state = state._replace(
            critic=optax.apply_updates(state.critic, c_updates),
            critic_opt=critic_opt,
            key=key,
            step=state.step + 1,
        )

        def actor_step(state: PlainState) -> PlainState:
            first = jax.tree.map(lambda x: x[0], state.critic)

            def actor_loss(params):
                return -jnp.mean(critic.apply(first, batch.obs, actor.apply(params, batch.obs)))

            a_grads = jax.grad(actor_loss)(state.actor)
            a_updates, actor_opt = tx.update(a_grads, state.actor_opt, state.actor)
            new_actor = optax.apply_updates(state.actor, a_updates)
            return state._replace(
                actor=new_actor,
                actor_opt=actor_opt,
                actor_target=optax.incremental_update(new_actor, state.actor_target, tau),
                critic_target=optax.incremental_update(state.critic, state.critic_target, tau),
            )

        if delay == 1:
            state = actor_step(state)
        else:
            state = jax.lax.cond(state.step % delay == 0, actor_step, lambda s: s, state)
        return state, {"critic_loss": c_loss}

    return init, update


# Ours ----------------------------------------------------------------------------------------------


def make_ours(
    algo: str, norm: str, obs_dim: int, act_dim: int, hidden: Sequence[int], batch_size: int, sets=()
):
    """(init(key) -> AgentState, update(state, batch, hp), hp) of our agent with the loop's settings;
    `sets` (`--set` items: distributional, bf16, obs_norm, …) on top."""
    from ddpg_jax import agents
    from ddpg_jax.config import validate
    from ddpg_jax.host.overrides import apply_overrides
    from ddpg_jax.host.presets import make_preset

    preset = "td3" if algo == "td3" else "fast"
    cfg, hp = make_preset(preset, "cheetah_run", algo)
    cfg = dataclasses.replace(
        cfg, actor_hidden=tuple(hidden), critic_hidden=tuple(hidden), norm=norm, batch_size=batch_size
    )
    cfg, hp = apply_overrides(cfg, hp, list(sets))
    validate(cfg, hp)
    agent = agents.for_config(cfg)
    spec = types.SimpleNamespace(obs_dim=obs_dim, act_dim=act_dim)
    hp = hp.as_arrays()
    return (lambda key: agent.init(key, spec, agent.configure(cfg), hp)), agent.update, hp


# Harness -------------------------------------------------------------------------------------------


def random_batches(key: jax.Array, n: int, batch_size: int, obs_dim: int, act_dim: int):
    """N minibatches of random transitions, every leaf [N, B, ...]."""
    from ddpg_jax.types import Transition

    obs_key, act_key, rew_key, next_key = jax.random.split(key, 4)
    return Transition(
        obs=jax.random.normal(obs_key, (n, batch_size, obs_dim)),
        action=jax.random.uniform(act_key, (n, batch_size, act_dim), minval=-1.0, maxval=1.0),
        reward=jax.random.normal(rew_key, (n, batch_size)),
        discount=jnp.ones((n, batch_size)),
        next_obs=jax.random.normal(next_key, (n, batch_size, obs_dim)),
    )


def random_replay(key: jax.Array, capacity: int, num_envs: int, obs_dim: int, act_dim: int, batch_size: int):
    """Our trainer's replay (`make_replay`), its rows filled with random transitions: (Replay, state)."""
    from ddpg_jax.replay import make_replay

    replay = make_replay(capacity, num_envs, obs_dim, act_dim, batch_size, episode_length=1000)

    @jax.jit
    def fill(key):
        state = replay.init()
        rows = state.obs.shape[0]
        obs_key, act_key, rew_key = jax.random.split(key, 3)
        return state._replace(
            obs=jax.random.normal(obs_key, state.obs.shape),
            action=jax.random.uniform(act_key, state.action.shape, minval=-1.0, maxval=1.0),
            reward=jax.random.normal(rew_key, state.reward.shape),
            discount=jnp.ones_like(state.discount),
            insert=jnp.asarray(rows - 1, jnp.int32),
            filled=jnp.asarray(rows - 1, jnp.int32),
        )

    return replay, fill(key)


def time_variant(name: str, args, batches, replay) -> dict:
    """Compile and time one row's `lax.scan` of N updates."""
    key = jax.random.key(0)
    sample = name.endswith("+sample")
    base = name.removesuffix("+sample")
    if base.startswith("plain_"):
        init, update = make_plain(args.obs_dim, args.act_dim, args.hidden, td3=base == "plain_td3")
        algo, norm, hp = base, "none", None
        step = lambda s, b, hp: update(s, b)
    else:
        algo, norm = base.split(":")
        init, update, hp = make_ours(
            algo, norm, args.obs_dim, args.act_dim, args.hidden, args.batch_size, args.ours_set
        )
        step = update
    state = jax.jit(init)(key)

    if sample:
        replay_fns, replay_state = replay

        def run(state, replay_state, hp):
            def one(s, k):
                return step(s, replay_fns.sample(replay_state, k), hp)

            return jax.lax.scan(one, state, jax.random.split(jax.random.key(1), args.updates))

        compile_s, run_s = timed(run, state, replay_state, hp, repeats=args.repeats)
    else:

        def run(state, batches, hp):
            return jax.lax.scan(lambda s, b: step(s, b, hp), state, batches)

        compile_s, run_s = timed(run, state, batches, hp, repeats=args.repeats)
    return {
        "figure": "kernel",
        "variant": name,
        "algo": algo,
        "norm": norm,
        "replay_sample": sample,
        "hidden": list(args.hidden),
        "batch_size": args.batch_size,
        "updates": args.updates,
        "updates_per_s": args.updates / run_s,
        "samples_per_s": args.batch_size * args.updates / run_s,
        "ours_set": [] if base.startswith("plain_") else list(args.ours_set),
        "compile_s": compile_s,
    }


def add_ratios(rows: list[dict]) -> None:
    """ratio_to_plain = ours / plain of the same algorithm (NAF: plain DDPG), where that was timed."""
    plain = {r["algo"]: r["updates_per_s"] for r in rows if r["algo"].startswith("plain_")}
    for r in rows:
        ref = "plain_td3" if r["algo"] == "td3" else "plain_ddpg"
        if not r["algo"].startswith("plain_") and ref in plain:
            r["ratio_to"] = ref
            r["ratio_to_plain"] = r["updates_per_s"] / plain[ref]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test sizes")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument(
        "--variants", default=DEFAULT_VARIANTS, help="comma list: plain_ddpg, plain_td3, ALGO:NORM[+sample]"
    )
    p.add_argument("--hidden", default="400,300", help="hidden widths of every network")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--updates", type=int, default=2000, help="updates per timed call (the scan length)")
    p.add_argument("--obs-dim", type=int, default=17, help="default: cheetah_run's")
    p.add_argument("--act-dim", type=int, default=6, help="default: cheetah_run's")
    p.add_argument("--replay-capacity", type=int, default=1_000_000, help="for the +sample rows")
    p.add_argument("--replay-envs", type=int, default=128, help="for the +sample rows")
    p.add_argument("--ours-set", default="", help="comma list KEY=VALUE for our rows (e.g. bf16=true)")
    args = p.parse_args(argv)
    args.ours_set = [s for s in args.ours_set.split(",") if s]
    configure_xla()  # the flags `ddpg-jax` runs with, before JAX's first computation
    if args.tiny:
        args.hidden, args.batch_size, args.updates = "32,32", 16, 8
        args.replay_capacity, args.replay_envs = 1024, 4
    args.hidden = tuple(int(h) for h in args.hidden.split(","))
    variants = [v for v in args.variants.split(",") if v]

    meta = {
        "device": str(jax.devices()[0].device_kind),
        "jax": jax.__version__,
        "flax": flax.__version__,
        "optax": optax.__version__,
        "obs_dim": args.obs_dim,
        "act_dim": args.act_dim,
    }
    rows: list[dict] = []
    sizes = (args.updates, args.batch_size, args.obs_dim, args.act_dim)
    batches = jax.jit(random_batches, static_argnums=(1, 2, 3, 4))(jax.random.key(2), *sizes)
    replay = None
    if any(v.endswith("+sample") for v in variants):
        replay = random_replay(
            jax.random.key(3),
            args.replay_capacity,
            args.replay_envs,
            args.obs_dim,
            args.act_dim,
            args.batch_size,
        )
    for name in variants:
        rows.append(time_variant(name, args, batches, replay))
        add_ratios(rows)  # also back-fills rows timed before their plain reference
        print(json.dumps(rows[-1]), flush=True)
        if args.json:  # rewritten after every row, so a run cut short keeps what it measured
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(json.dumps(meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
