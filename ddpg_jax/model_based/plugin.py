"""NAF with model-based acceleration (Gu, Lillicrap, Sutskever, Levine 2016, arXiv 1603.00748, Alg. 2)
as a plug-in of the one training loop (`train.Plugin`).

`make_plugin(cfg, mbcfg, env, agent)` returns the hooks; their state, `MBState`, lives in
`TrainState.ext`: the current batch of episodes B, the previous one B_old, the dynamics model, the
iLQG controller and the fictional replay R_f. The model (`MBConfig.model`) is either

    "tvlg": a time-varying linear-Gaussian model refitted from the E episodes of each batch
            (`control.tvlg.fit_tvlg`, ridge and optional pooled prior over B ∪ B_old), or
    "nn":   the paper's "-NN" comparison: one global MLP of the residual x' − x
            (`control.nn_model`, `nn_layers` × `nn_width` ReLU) trained online by Adam (step size
            `HParams.mb_nn_lr`, traced) on every real transition, kept as (x, u, x') in a ring D
            beside R (`nn_capacity`, default the replay's): `nn_updates` minibatch steps of
            `batch_size` per loop iteration, warmup included, from the first iteration D holds a
            minibatch. Its standardisation statistics are those of D at each refit;
            `NNModel.renormalize` re-expresses the first and last layers so the model's predictions
            do not jump when they change.

One loop iteration (one vectorised env step, E env steps), hook by hook:

    act:     (iLQG exploration) per env, the controller of the last refit for the whole episode
             with probability 1 − p instead of the NAF policy + noise the loop chose
    observe: insert the step into B at the episode's time index t and (model "nn") into D;
             refit when the (aligned) episodes end: (model "tvlg") TVLG ← fit_tvlg(B), or (model
             "nn") the NN's statistics ← those of D; B_old ← B; one iLQG iteration
             (`ilqr(max_iterations=1)`) on the model (`ilqg_model="fitted"`) or on env.model
             (`ilqg_model="true"`, the paper's "model-guided exploration") → controller, and a fresh
             draw of which envs follow it next episode (none when the iLQG step left non-finite
             gains: see `mb/controller_finite`)
    update:  (model "nn") `nn_updates` Adam steps on minibatches from D; every `imagination_every`
             iterations, while imagination is on, sample start states (x, t) from B_old, roll the
             model forward l = `imagination_steps` steps under the current policy + Gaussian noise
             (σ = hp.noise_sigma) with the true reward and observation (`imagination.imagine`),
             insert the l·K transitions into R_f, and run I·l updates from R_f (once it holds a
             minibatch); then the loop runs its own I updates from R (I = cfg.updates_per_step)

iLQG with the NN model: `ilqr` linearises whatever dynamics it is given with `jax.jacfwd` along its
nominal trajectory, so on the NN it plans on the NN's local linearisation F_t = ∂f/∂[x; u] at
(X_t, U_t) — the same iLQG step (Todorov & Li 2005; Tassa et al. 2012) the paper takes on a fitted
model, with the TVLG being the case where the model is already linear. That is the faithful reading
of Alg. 2 (iLQG on the learned model) for a nonlinear learned model, so it is allowed rather than
refused. The -NN comparison (NAF + imagination rollouts on the NN) needs no iLQG: runs that
reproduce it keep `ilqg_exploration` off. The NN is deterministic, so `imagination_sample` (next
states drawn from the TVLG's Gaussian) is refused with it.

Warmup (uniformly random actions) refits the model at episode ends but runs no iLQG: its
controller would go unused, and leaving iLQG out of the warmup program keeps it out of a second
compile. So when warmup ends on an episode boundary, the first learning batch follows the policy
alone; iLQG exploration starts with the first refit during learning.

Refits and imagination are `branch.cond`s, which stay branches when the host vmaps runs with the
named run axis. Everything in `MBConfig` is static; p (`HParams.mb_policy_prob`), the NN's step
size (`HParams.mb_nn_lr`) and the imagination noise (`HParams.noise_sigma`) are traced, so a sweep
vmaps over them in one program (with p = 1 the controller is computed and never followed).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ddpg_jax import agents, optim
from ddpg_jax.config import Config, HParams, MBConfig
from ddpg_jax.control import costs, nn_model, tvlg
from ddpg_jax.control.controller import TVLGController, sample_tvlg_action, tvlg_controller
from ddpg_jax.control.ilqr import ilqr
from ddpg_jax.model_based.branch import cond
from ddpg_jax.model_based.checks import nn_capacity, rollouts, validate_mb
from ddpg_jax.model_based.imagination import imagine, nn_step, tvlg_step
from ddpg_jax.replay import make_flat_replay
from ddpg_jax.train import Plugin, Trainer, TrainState, all_finite, episode_length, make_train, run_updates
from ddpg_jax.types import Agent, Metrics


class ModelData(NamedTuple):
    """Real transitions in the model's state space, as the NN model trains on them."""

    x: jax.Array  # [..., n]
    u: jax.Array  # [..., m]  the action env.step took (in [-1, 1])
    x_next: jax.Array  # [..., n]  the state it reached (before any auto-reset)


class MBState(NamedTuple):
    """Model-based part of the carry (`TrainState.ext`); every leaf an array (fields a model does not
    use are None)."""

    X: jax.Array  # [T+1, E, n]  B: states of the current episodes, by time index
    U: jax.Array  # [T, E, m]    B: actions
    X_old: jax.Array  # [T+1, E, n] B_old: the previous batch
    U_old: jax.Array  # [T, E, m]
    tvlg: tvlg.TVLG | None  # "tvlg": fitted on B_old (F [T, n, n+m], f [T, n], cov [T, n, n])
    nn: nn_model.NNParams | None  # "nn": weights and standardisation statistics
    nn_opt: Any  # "nn": its Adam state (learning rate inside, `optim.with_lr`)
    data: Any  # "nn": replay.FlatReplayState of `ModelData`, D
    nn_updates: jax.Array  # [] int32 Adam steps the NN model took
    ctrl: TVLGController  # iLQG controller of the last refit
    use_ilqg: jax.Array  # [E] bool: env follows the controller this episode
    fictional: Any  # replay.FlatReplayState: R_f
    have_model: jax.Array  # [] bool: one refit has happened (B_old and the model are valid)
    episodes: jax.Array  # [] int32 env episodes ended (all envs)
    refits: jax.Array  # [] int32
    real_updates: jax.Array  # [] int32 minibatch updates from R (the loop's)
    imagined_updates: jax.Array  # [] int32 minibatch updates from R_f
    imagined_added: jax.Array  # [] int32 transitions inserted into R_f


def make_model_nn(env: Any, mbcfg: MBConfig) -> nn_model.NNModel:
    """The NN dynamics model `MBConfig` describes, over env.model's state (x [n], u [m])."""
    return nn_model.make_nn_model(env.model.state_dim, env.spec.act_dim, (mbcfg.nn_width,) * mbcfg.nn_layers)


def make_train_mb(cfg: Config, mbcfg: MBConfig, env: Any, agent: Agent | None = None) -> Trainer:
    """The one loop with the model-based plug-in: `make_train(cfg, env, agent, make_plugin(...))`."""
    agent = agents.for_config(cfg) if agent is None else agent
    return make_train(cfg, env, agent, make_plugin(cfg, mbcfg, env, agent))


def make_plugin(cfg: Config, mbcfg: MBConfig, env: Any, agent: Agent) -> Plugin:
    """Model-based NAF's hooks for the loop (see the module docstring).

    Validates with `validate_mb` first (raises `ConfigError`); compiles nothing.
    """
    validate_mb(cfg, mbcfg, env)
    spec, model = env.spec, env.model
    E, m, n = cfg.num_envs, spec.act_dim, model.state_dim
    T = episode_length(cfg, env)
    ell = mbcfg.imagination_steps
    K = rollouts(cfg, mbcfg)
    I = cfg.updates_per_step  # noqa: E741 — the paper's name
    use_nn = mbcfg.model == "nn"
    fictional = make_flat_replay(mbcfg.imagination_capacity, cfg.batch_size, obs_dim=spec.obs_dim, act_dim=m)
    f32 = jnp.float32
    if use_nn:
        net = make_model_nn(env, mbcfg)
        D = nn_capacity(cfg, mbcfg)
        item = ModelData(*(jax.ShapeDtypeStruct(s, f32) for s in ((n,), (m,), (n,))))
        model_data = make_flat_replay(D, cfg.batch_size, item=item)
    envs_idx = jnp.arange(E)

    def cost(x, u, t):
        return jnp.where(t == T, 0.0, -model.reward(x, jnp.clip(u, -1.0, 1.0)))

    if mbcfg.ilqg_cost == "shaped" and mbcfg.ilqg_exploration:
        settings = costs.settings_for(str(spec.name))
        if settings != costs.PlanSettings():  # a task without an entry keeps −reward exactly
            _, cost, _ = costs.task_problem(model, settings, T, spec.dt)

    def true_dynamics(x, u, t):
        return model.dynamics(x, u)

    def init(key: jax.Array, hp: HParams) -> MBState:
        fit = params = opt_state = data = None
        if use_nn:
            params = net.init(key)
            opt_state = optim.with_lr(net.opt_init(params), hp.mb_nn_lr)
            data = model_data.init()
        else:
            fit = tvlg.TVLG(jnp.zeros((T, n, n + m), f32), jnp.zeros((T, n), f32), jnp.zeros((T, n, n), f32))
        zero = jnp.zeros((), jnp.int32)
        return MBState(
            X=jnp.zeros((T + 1, E, n), f32),
            U=jnp.zeros((T, E, m), f32),
            X_old=jnp.zeros((T + 1, E, n), f32),
            U_old=jnp.zeros((T, E, m), f32),
            tvlg=fit,
            nn=params,
            nn_opt=opt_state,
            data=data,
            nn_updates=zero,
            ctrl=TVLGController(
                jnp.zeros((T + 1, n), f32),
                jnp.zeros((T, m), f32),
                jnp.zeros((T, m, n), f32),
                jnp.broadcast_to(jnp.eye(m, dtype=f32), (T, m, m)),
            ),
            use_ilqg=jnp.zeros((E,), bool),
            fictional=fictional.init(),
            have_model=jnp.zeros((), bool),
            episodes=zero,
            refits=zero,
            real_updates=zero,
            imagined_updates=zero,
            imagined_added=zero,
        )

    def refit(mb: MBState, key: jax.Array, hp: HParams, *, plan: bool) -> MBState:
        Xe, Ue = jnp.swapaxes(mb.X, 0, 1), jnp.swapaxes(mb.U, 0, 1)  # [E, T+1, n], [E, T, m]
        fit, params = mb.tvlg, mb.nn
        if use_nn:
            filled = jnp.arange(D) < model_data.size(mb.data)
            d = mb.data.data
            params = net.renormalize(mb.nn, d.x, d.u, d.x_next, weights=filled)
            fitted = nn_model.nn_dynamics(net, params)
        else:
            prior = None
            if mbcfg.tvlg_prior:
                Xo = jnp.where(mb.have_model, jnp.swapaxes(mb.X_old, 0, 1), Xe)
                Uo = jnp.where(mb.have_model, jnp.swapaxes(mb.U_old, 0, 1), Ue)
                prior = tvlg.fit_prior(jnp.concatenate([Xe, Xo]), jnp.concatenate([Ue, Uo]))
            fit = tvlg.fit_tvlg(
                Xe, Ue, ridge=mbcfg.tvlg_ridge, prior=prior, prior_weight=mbcfg.tvlg_prior_weight
            )
            fitted = tvlg.as_dynamics(fit)
        ctrl, use_ilqg = mb.ctrl, mb.use_ilqg
        if mbcfg.ilqg_exploration and plan:
            dyn = fitted if mbcfg.ilqg_model == "fitted" else true_dynamics
            x0 = jnp.mean(Xe[:, 0], axis=0)
            U0 = jnp.clip(jnp.mean(Ue, axis=0), -1.0, 1.0)
            ctrl = tvlg_controller(ilqr(dyn, cost, x0, U0, max_iterations=1))
            # A backward pass that found no positive-definite Q̃_uu up to μ_max (e.g. a fitted model
            # whose controls barely act, under a cost concave in u) leaves NaN gains: nobody
            # follows such a controller; this batch of episodes is the policy's.
            p = jnp.asarray(hp.mb_policy_prob, f32)
            use_ilqg = ~jax.random.bernoulli(key, p, (E,)) & all_finite(ctrl)
        return mb._replace(
            X_old=mb.X,
            U_old=mb.U,
            tvlg=fit,
            nn=params,
            ctrl=ctrl,
            use_ilqg=use_ilqg,
            have_model=jnp.ones((), bool),
            refits=mb.refits + 1,
        )

    def act(state: TrainState, action: jax.Array, key: jax.Array, hp: HParams) -> tuple[jax.Array, Metrics]:
        if not mbcfg.ilqg_exploration:
            return action, {}
        mb = state.ext
        a_ctrl = jax.vmap(sample_tvlg_action, in_axes=(None, 0, 0, 0, None))(
            mb.ctrl,
            state.env.t,
            state.env.physics.astype(f32),
            jax.random.split(key, E),
            mbcfg.ilqg_noise_scale,
        )
        # (and never a non-finite action: a NaN in the physics would end every episode at once)
        follow = mb.use_ilqg & mb.have_model & jnp.all(jnp.isfinite(a_ctrl), axis=-1)
        action = jnp.where(follow[:, None], jnp.clip(a_ctrl, -1.0, 1.0), action)
        return action, {
            "mb/ilqg_fraction": jnp.mean(follow.astype(f32)),
            "mb/controller_finite": all_finite(mb.ctrl).astype(f32),
        }

    def observe(before, action, after, key, hp, *, learning: bool) -> tuple[MBState, Metrics]:
        """Record the step in B (and D); refit when the episodes end (`plan`: iLQG too, not in warmup)."""
        x, t = before.env.physics, before.env.t
        done = after.env.terminated | after.env.truncated
        ending = jnp.any(done)
        # The state an ending episode reached (the env has already reset `physics`).
        x_end = cond(ending, lambda: jax.vmap(model.dynamics)(x, action), lambda: after.env.physics)
        x_next = jnp.where(done[:, None], x_end, after.env.physics)
        mb = before.ext
        mb = mb._replace(
            X=mb.X.at[t, envs_idx].set(x.astype(f32)).at[t + 1, envs_idx].set(x_next.astype(f32)),
            U=mb.U.at[t, envs_idx].set(action),
        )
        if use_nn:
            mb = mb._replace(data=model_data.add(mb.data, ModelData(x, action, x_next)))
        mb = cond(ending, lambda mb: refit(mb, key, hp, plan=learning), lambda mb: mb, mb)
        mb = mb._replace(episodes=mb.episodes + jnp.sum(done).astype(jnp.int32))
        return mb, {"health/episodes_aligned": (jnp.all(done) == jnp.any(done)).astype(f32)}

    def train_nn(mb: MBState, key: jax.Array, hp: HParams) -> tuple[MBState, Metrics]:
        """`nn_updates` Adam steps of the NN model on minibatches from D (once D holds one)."""

        def steps():
            def one(carry, sample_key):
                params, opt_state = carry
                b = model_data.sample(mb.data, sample_key)
                params, opt_state, loss = net.fit_step(params, opt_state, b.x, b.u, b.x_next)
                return (params, opt_state), loss

            opt_state = optim.with_lr(mb.nn_opt, hp.mb_nn_lr)
            return jax.lax.scan(one, (mb.nn, opt_state), jax.random.split(key, mbcfg.nn_updates))

        def skip():
            return (mb.nn, mb.nn_opt), jnp.zeros((mbcfg.nn_updates,), f32)

        ready = model_data.size(mb.data) >= cfg.batch_size
        (params, opt_state), losses = cond(ready, steps, skip)
        mb = mb._replace(
            nn=params, nn_opt=opt_state, nn_updates=mb.nn_updates + jnp.where(ready, mbcfg.nn_updates, 0)
        )
        return mb, {"model/loss": jnp.mean(losses), "model/trained": ready.astype(f32)}

    def imagination_on(mb: MBState) -> jax.Array:
        on = mb.have_model & jnp.asarray(mbcfg.imagination)
        if mbcfg.imagination_episodes >= 0:
            on = on & (mb.episodes < mbcfg.imagination_episodes)
        return on

    def add_imagined(state: TrainState, key: jax.Array, hp: HParams) -> MBState:
        mb = state.ext
        e_key, t_key, roll_key = jax.random.split(key, 3)
        e = jax.random.randint(e_key, (K,), 0, E)
        t0 = jax.random.randint(t_key, (K,), 0, T - ell + 1)
        step = nn_step(net, mb.nn) if use_nn else tvlg_step(mb.tvlg, sample=mbcfg.imagination_sample)
        tr = imagine(env, agent, state.agent, step, mb.X_old[t0, e], t0, roll_key, hp.noise_sigma, ell)
        flat = jax.tree.map(lambda a: a.reshape(ell * K, *a.shape[2:]), tr)
        return mb._replace(
            fictional=fictional.add(mb.fictional, flat), imagined_added=mb.imagined_added + ell * K
        )

    def imagined_updates(state: TrainState, key: jax.Array, hp: HParams) -> tuple[TrainState, Metrics]:
        """Imagination rollouts into R_f when due, then I·l updates from R_f once it holds a batch."""
        add_key, learn_key = jax.random.split(key)
        on = imagination_on(state.ext)
        due = on & (state.iteration % mbcfg.imagination_every == 0)
        mb = cond(due, lambda: add_imagined(state, add_key, hp), lambda: state.ext)
        ready = on & (fictional.size(mb.fictional) >= cfg.batch_size)
        count = I * ell

        def updates(agent_state):
            return run_updates(
                agent, agent_state, lambda k: fictional.sample(mb.fictional, k), learn_key, count, hp
            )

        shapes = jax.eval_shape(updates, state.agent)[1]
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        agent_state, metrics = cond(ready, updates, lambda a: (a, zeros), state.agent)
        mb = mb._replace(imagined_updates=mb.imagined_updates + jnp.where(ready, count, 0))
        stats = {f"imagination/{k.split('/')[-1]}": v for k, v in metrics.items()}
        stats["imagination/on"] = on.astype(f32)
        return state._replace(agent=agent_state, ext=mb), stats

    def update(state: TrainState, key: jax.Array, hp: HParams, *, learning: bool):
        nn_key, im_key = jax.random.split(key)
        stats: Metrics = {}
        if use_nn:
            mb, stats = train_nn(state.ext, nn_key, hp)
            state = state._replace(ext=mb)
        if learning:
            if mbcfg.imagination:
                state, im_stats = imagined_updates(state, im_key, hp)
                stats = {**stats, **im_stats}
            state = state._replace(ext=state.ext._replace(real_updates=state.ext.real_updates + I))
        return state.agent, state.ext, stats

    def reduce(per_iter: Metrics, state: TrainState) -> Metrics:
        """Means over the chunk; imagination's and the NN's losses over the iterations that ran them."""
        out = {k: jnp.mean(v) for k, v in per_iter.items() if not k.startswith(("imagination/", "model/"))}
        if mbcfg.imagination:
            w = per_iter["imagination/on"]
            for k, v in per_iter.items():
                if k.startswith("imagination/"):
                    out[k] = (
                        jnp.mean(v) if k == "imagination/on" else jnp.sum(v * w) / jnp.maximum(jnp.sum(w), 1)
                    )
        mb = state.ext
        if use_nn:
            w = per_iter["model/trained"]
            # In losses/ so that the host logs it: the NN's mean training MSE over the chunk
            # (standardised units; 1 ≈ predicting the mean residual).
            out["losses/model_loss"] = jnp.sum(per_iter["model/loss"] * w) / jnp.maximum(jnp.sum(w), 1)
            out["mb/nn_updates"] = mb.nn_updates.astype(f32)
        out["mb/refits"] = mb.refits.astype(f32)
        out["mb/imagined_updates"] = mb.imagined_updates.astype(f32)
        out["mb/real_updates"] = mb.real_updates.astype(f32)
        return out

    return Plugin(init=init, act=act, observe=observe, update=update, reduce=reduce)
