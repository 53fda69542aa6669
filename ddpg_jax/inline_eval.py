"""Evaluation inside the training chunk (`Config.eval_inline`; issue #19).

An evaluation is V episodes of the deterministic policy μ of one snapshot of the agent, each from a
fresh reset and L = episode-length steps long (an episode that terminates earlier stops counting
there): `train.evaluate_policy`. Run as a program of its own between two chunks it is L sequential
env steps — on the GPU, 1 000 latency-bound steps that cost more than the chunk's training on
cheetah_run (benchmarks/RESULTS.md, session 20). Inline, the same episodes run inside the training
loop: G groups of V eval envs are stepped beside the training envs, in the same batched env step,
each group acting with μ of its own snapshot of the actor. Group g's rounds end at the iterations

    clock ≡ (g + 1)·S − 1  (mod L),    S = L // G,    G = max(1, L // steps_per_chunk),

where clock counts the loop's iterations from the first learning one (the warm-up's are negative).
The groups' rounds end in turn, S iterations apart (S + L − G·S once per L); where L ≥
steps_per_chunk, S ≥ steps_per_chunk and each chunk reports at most one (with a shorter L, G = 1 and
a chunk reports the last that ended). Where a round ends, the group's envs are made to truncate
(their `t` set to L − 1 before the step), so an env whose episode terminated early starts the next
round from a reset like the others; the snapshot becomes the actor after that iteration's updates,
and Q(s₀, μ(s₀)) is read at the new episodes' first observations. The rounds under way at init are
not reported (the eval envs' reset at init is no round's start). A reported evaluation says at which
iteration its snapshot was taken (`eval/iteration`): it is the evaluation of the policy of that
iteration, known one round later, and exactly what `evaluate_policy` returns for that actor from
those resets.

The warm-up runs the schedule too, so that rounds are under way when learning begins (the first
may be of the warm-up's policy) and warm-up and chunk step one batch shape, sharing the step's
trace; the evaluation program is not built at all.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ddpg_jax.config import inline_groups
from ddpg_jax.types import Agent, Metrics


class InlineEval(NamedTuple):
    """The carried state of the inline evaluation (`TrainState.evaluation`)."""

    envs: Any  # envs.EnvState, leaves [G·V, ...], group-major
    actor: Any  # the actor's variables of each group's snapshot, leaves [G, ...]
    ret: jax.Array  # [G, V] undiscounted return of the current rounds so far
    disc: jax.Array  # [G, V] Σ γ^τ r_τ so far
    alive: jax.Array  # [G, V] 1 until the episode terminates within the round
    q0: jax.Array  # [G, V] Q(s₀, μ(s₀)) of the snapshot at the round's first observations
    valid: jax.Array  # [G] bool: the current round began at a reset with its snapshot
    began: jax.Array  # [G] int32 TrainState.iteration when the round's snapshot was taken
    clock: jax.Array  # [] int32 learning iterations taken
    last: Metrics  # the last reported evaluation (eval/* metrics; `eval/iteration` -1 before any)
    reported: jax.Array  # [] int32 evaluations reported so far


class Schedule(NamedTuple):
    """Static sizes: G groups of V envs, rounds of L steps, a round ending every S iterations."""

    groups: int
    episodes: int
    length: int
    spacing: int

    @classmethod
    def of(cls, episodes: int, length: int, steps_per_chunk: int) -> Schedule:
        groups = inline_groups(length, steps_per_chunk)
        return cls(groups, episodes, length, length // groups)

    @property
    def envs(self) -> int:
        return self.groups * self.episodes

    def phase(self, clock: jax.Array) -> jax.Array:
        """[G] int32: the index within its round of the step each group takes at `clock`."""
        ends = (jnp.arange(self.groups) + 1) * self.spacing
        return jnp.mod(clock - ends, self.length)


def init(schedule: Schedule, agent: Agent, agent_state: Any, env_states: Any, warmup: int) -> InlineEval:
    """The evaluation's state: `env_states` [G·V] freshly reset, every snapshot the initial actor,
    the clock at -`warmup` (the warm-up's iterations)."""
    _, variables = agent.actor(agent_state)
    g, v = schedule.groups, schedule.episodes
    zeros = jnp.zeros((g, v), jnp.float32)
    last = {
        "eval/episodic_return": jnp.zeros((), jnp.float32),
        "eval/returns": jnp.zeros((v,), jnp.float32),
        "eval/discounted_returns": jnp.zeros((v,), jnp.float32),
        "eval/q_initial": jnp.zeros((v,), jnp.float32),
        "eval/iteration": jnp.full((), -1, jnp.int32),
    }
    return InlineEval(
        envs=env_states,
        actor=jax.tree.map(lambda x: jnp.broadcast_to(x, (g, *x.shape)), variables),
        ret=zeros,
        disc=zeros,
        alive=zeros + 1.0,
        q0=zeros,
        valid=jnp.zeros((g,), bool),
        began=jnp.zeros((g,), jnp.int32),
        clock=jnp.full((), -warmup, jnp.int32),
        last=last,
        reported=jnp.zeros((), jnp.int32),
    )


def act(schedule: Schedule, agent: Agent, agent_state: Any, ev: InlineEval):
    """(eval env states to step [G·V], their actions [G·V, A]): each group's μ of its snapshot; the
    envs of a group whose round ends at this step are made to truncate."""
    network, _ = agent.actor(agent_state)  # the actor's module: static
    g, v = schedule.groups, schedule.episodes
    obs = ev.envs.obs.reshape(g, v, -1)
    actions = jax.vmap(network.apply)(ev.actor, obs).reshape(g * v, -1)
    ending = jnp.repeat(schedule.phase(ev.clock) == schedule.length - 1, v)
    envs = ev.envs._replace(t=jnp.where(ending, schedule.length - 1, ev.envs.t).astype(ev.envs.t.dtype))
    return envs, actions


def record(
    schedule: Schedule, agent: Agent, ev: InlineEval, stepped: Any, agent_state: Any, iteration, gamma
) -> InlineEval:
    """`ev` after its envs took one step (`stepped` [G·V]) and the agent's updates (if any) left
    `agent_state`; `iteration` is TrainState.iteration after the step (the next step's index)."""
    g, v, length = schedule.groups, schedule.episodes, schedule.length
    phase = schedule.phase(ev.clock)  # [G]
    reward = stepped.reward.reshape(g, v)
    done = (stepped.terminated | stepped.truncated).reshape(g, v)
    ret = ev.ret + ev.alive * reward
    disc = ev.disc + ev.alive * (gamma ** phase.astype(jnp.float32))[:, None] * reward
    alive = ev.alive * (1.0 - done.astype(jnp.float32))
    ending = phase == length - 1  # [G]; at most one group
    reporting = ending & ev.valid
    which = jnp.argmax(reporting)  # the reporting group, where there is one
    new = {
        "eval/episodic_return": jnp.mean(ret[which]),
        "eval/returns": ret[which],
        "eval/discounted_returns": disc[which],
        "eval/q_initial": ev.q0[which],
        "eval/iteration": ev.began[which],
    }
    last = jax.tree.map(lambda n, o: jnp.where(jnp.any(reporting), n, o), new, ev.last)
    # The round that ends (at most one group's) starts again: its new episodes' first observations,
    # the actor as it is now. Only that group's snapshot and Q are written (the others keep theirs).
    starting, any_end = jnp.argmax(ending), jnp.any(ending)
    _, variables = agent.actor(agent_state)
    q_new = agent.value(agent_state, stepped.obs.reshape(g, v, -1)[starting])  # [V]

    def restart(old, new):  # old [G, ...], new [...]: group `starting` becomes `new` if a round ends
        return old.at[starting].set(jnp.where(any_end, new, old[starting]))

    on = ending[:, None]
    return InlineEval(
        envs=stepped,
        actor=jax.tree.map(restart, ev.actor, variables),
        ret=jnp.where(on, 0.0, ret),
        disc=jnp.where(on, 0.0, disc),
        alive=jnp.where(on, 1.0, alive),
        q0=restart(ev.q0, q_new),
        valid=ev.valid | ending,
        began=jnp.where(ending, iteration, ev.began).astype(jnp.int32),
        clock=ev.clock + 1,
        last=last,
        reported=ev.reported + jnp.any(reporting).astype(jnp.int32),
    )


def metrics(ev: InlineEval, reported_before: jax.Array) -> Metrics:
    """The chunk's eval/* metrics: the last reported evaluation, and `eval/fresh` (1.0 when it was
    reported during this chunk, else 0.0: the host logs an evaluation only then)."""
    fresh = (ev.reported > reported_before).astype(jnp.float32)
    return {**ev.last, "eval/fresh": fresh}
