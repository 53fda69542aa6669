"""NAF with model-based acceleration (Gu, Lillicrap, Sutskever, Levine 2016, arXiv 1603.00748, Alg. 2).

`make_train_mb(cfg, mbcfg, env)` returns a `train.Trainer` whose carry, `MBTrainState`, is the plain
`TrainState` plus `MBState`: the current batch of episodes B, the previous one B_old, the dynamics
model, the iLQG controller and the fictional replay R_f. The model (`MBConfig.model`) is either

    "tvlg": a time-varying linear-Gaussian model refitted from the E episodes of each batch
            (`dynamics.fit_tvlg`, ridge and optional pooled prior over B ∪ B_old), or
    "nn":   the paper's "-NN" comparison: one global MLP of the residual x' − x
            (`dynamics.make_nn_model`, `nn_layers` × `nn_width` ReLU) trained online by Adam
            (`nn_lr`) on every real transition, kept as (x, u, x') in a ring D beside R
            (`nn_capacity`, default the replay's): `nn_updates` minibatch steps of `batch_size`
            per loop iteration, warmup included, from the first iteration D holds a minibatch. Its
            standardisation statistics are those of D at each refit; `NNModel.renormalize`
            re-expresses the first and last layers so the model's predictions do not jump when they
            change. Weights, Adam state and D live in `MBState`, so checkpoints carry them.

One loop iteration (one vectorised env step, E env steps) is

    act:     per env, the NAF policy + noise, or (iLQG exploration) the controller of the last
             refit for the whole episode with probability 1 − p
    step:    env.step, insert into the real replay R, into B at the episode's time index t and
             (model "nn") into D
    train:   (model "nn") `nn_updates` Adam steps on minibatches from D
    imagine: every `imagination_every` iterations, while imagination is on: sample start states
             (x, t) from B_old, roll the model forward `imagination_steps` = l steps under the
             current policy + Gaussian noise (σ = hp.noise_sigma), reward env.model.reward(x, u),
             observation env.model.observe(x); insert the l·K transitions into R_f
    learn:   I·l updates from R_f (once R_f holds a minibatch and imagination is on), then I updates
             from R (I = cfg.updates_per_step)
    refit:   when the episodes end: (model "tvlg") TVLG ← fit_tvlg(B), or (model "nn") the NN's
             statistics ← those of D; B_old ← B; one iLQG iteration (`ilqg.ilqr(max_iterations=1)`)
             on the model (`ilqg_model="fitted"`) or on env.model (`ilqg_model="true"`, the paper's
             "model-guided exploration") → controller, and a fresh draw of which envs follow it
             next episode (none when the iLQG step left non-finite gains: see `mb/controller_finite`).

iLQG with the NN model: `ilqg.ilqr` linearises whatever dynamics it is given with `jax.jacfwd` along
its nominal trajectory, so on the NN it plans on the NN's local linearisation F_t = ∂f/∂[x; u] at
(X_t, U_t) — the same iLQG step (Todorov & Li 2005; Tassa et al. 2012) the paper takes on a fitted
model, with the TVLG being the case where the model is already linear. That is the faithful reading
of Alg. 2 (iLQG on the learned model) for a nonlinear learned model, so it is allowed rather than
refused. The -NN comparison (NAF + imagination rollouts on the NN) needs no iLQG: runs that
reproduce it keep `ilqg_exploration` off. The NN is deterministic, so
`imagination_sample` (next states drawn from the TVLG's Gaussian) is refused with it.

Warmup (uniformly random actions) refits the model at episode ends but runs no iLQG: its
controller would go unused, and leaving iLQG out of the warmup program keeps it out of a second
compile. So when warmup ends on an episode boundary, the first learning batch follows the policy
alone; iLQG exploration starts with the first refit during learning.

Vmapped over runs (seeds, a sweep's points), a `lax.cond` whose predicate differs per run is run as
a select that evaluates both branches on every call: the refit (TVLG fit or the NN statistics over
D, iLQG) would then run on every iteration instead of once per episode, and imagination and its
updates would go on costing after `imagination_episodes`. When the caller vmaps with
`axis_name=RUN_AXIS` ("runs"), these predicates are OR-ed over that axis (`_cond`), which makes them
unbatched. Each run still takes its own branch, and the runs' episodes end together, so the values
are those of plain `lax.cond` up to float rounding (XLA compiles a branch differently from the
inline select: on CPU the two programs agree to ~1e-6 and then drift apart as any two compiles do).

Assumption (checked eagerly by `validate_mb`): the E parallel envs are E episodes aligned in time —
they start together at t = 0 and all reset together, which holds when every episode has the same
length and nothing terminates (DM Control / Playground tasks). Tasks that terminate (Brax hopper,
walker2d, ant, humanoid, the inverted pendulums) are refused with a `ConfigError`. The alignment is
also measured in the loop (`health/episodes_aligned`).

Imagination start times are drawn uniformly from [0, T − l] so that each rollout stays inside the
fitted horizon (the TVLG has no model past step T − 1); steps near either end of an episode are
therefore under-represented as start states (they still occur inside rollouts). The NN model is
time-invariant and could start anywhere; it uses the same start-state distribution so that the two
models are compared on the same rollouts.

Static vs traced: everything in `MBConfig` is static (shapes, loop lengths, switches; floats such as
the ridge are compiled in). p, the probability of following the NAF policy instead of the iLQG
controller in an episode, is the traced `HParams.mb_policy_prob`, so a sweep vmaps over it in one
program (with p = 1 the controller is computed and never followed). The NN's learning rate is
`HParams.mb_nn_lr` when that field exists (it is written into the Adam state at init, where it is a
traced leaf), else `MBConfig.nn_lr`. The imagination noise scale is the traced `hp.noise_sigma`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ddpg_jax import agents, dynamics, ilqg, optim
from ddpg_jax.config import Config, ConfigError, HParams
from ddpg_jax.noise import NoiseParams, make_noise
from ddpg_jax.replay import make_flat_replay, make_replay
from ddpg_jax.train import (
    Trainer,
    _mean_update_metrics,
    _reduce_chunk,
    all_finite,
    make_train,
    record_step,
)
from ddpg_jax.types import Metrics, Transition

ILQG_MODELS = ("fitted", "true")
ILQG_COSTS = ("shaped", "reward")
MODELS = ("tvlg", "nn")
RUN_AXIS = "runs"
"""Axis name the host driver should give its vmap over runs (`_any_run`); the mesh axis is "runs" too."""
NN_STREAM = 0x4E4E  # fold_in constant naming the NN initialisation's key stream ("NN")

# Brax tasks whose episodes end early ("terminate_when_unhealthy" and the pendulums' angle limit).
TERMINATING_BRAX = ("ant", "hopper", "humanoid", "inverted_pendulum", "inverted_double_pendulum", "walker2d")


@dataclasses.dataclass(frozen=True)
class MBConfig:
    """Static settings of model-based NAF (Gu et al. 2016, Alg. 2). Changing a field recompiles."""

    imagination: bool = True
    """Imagination rollouts under the learned model (`model`) into the fictional replay R_f."""
    imagination_steps: int = 10
    """l: steps per imagination rollout; also the ratio of imagined to real updates (I·l : I)."""
    imagination_every: int = 1
    """m: iterations (vectorised env steps) between two batches of imagination rollouts."""
    imagination_rollouts: int = 0
    """Rollouts per batch; 0: m·E (one rollout per env step, the paper's m rollouts every m steps)."""
    imagination_episodes: int = -1
    """Imagination stops once this many env episodes (all envs, warmup included) ended; -1: never."""
    imagination_capacity: int = 100_000
    """Transitions R_f holds."""
    imagination_sample: bool = False
    """Imagined next states sampled from the TVLG's N(F z + f, Σ) (True) or its mean (False); TVLG only."""
    tvlg_ridge: float = 1e-6
    """Ridge on the [x; u] block of each step's joint covariance (`dynamics.fit_tvlg`)."""
    tvlg_prior: bool = False
    """Pooled Gaussian prior over B ∪ B_old (`dynamics.fit_prior`, K = 1); use when E ≲ n + m + 1."""
    tvlg_prior_weight: float = 1.0
    """w, the prior's weight in pseudo-episodes."""
    ilqg_exploration: bool = False
    """After each refit, one iLQG step gives a TVLG controller that an episode follows w.p. 1 − p."""
    ilqg_model: str = "fitted"
    """iLQG on the "fitted" model (`model`; the NN linearised by jacfwd), or on the "true" env.model
    (model-guided exploration)."""
    ilqg_noise_scale: float = 1.0
    """c: the controller's action covariance is c · Q̃_uu⁻¹."""
    ilqg_cost: str = "shaped"
    """iLQG's cost: "shaped", the planner's cost for the task over the episode (`planner.SETTINGS`: a
    smooth shaping such as reacher's finger-to-target distance, plus −reward where its weight is
    nonzero; −reward alone for a task without an entry), or "reward", −reward alone (zero gradient
    wherever the reward is flat)."""
    model: str = "tvlg"
    """Dynamics for imagination and for iLQG on the "fitted" model: "tvlg" (refitted per batch of
    episodes) or "nn" (one global MLP trained online on all real transitions: the paper's -NN)."""
    nn_width: int = 200
    """NN model: units in each hidden ReLU layer."""
    nn_layers: int = 2
    """NN model: hidden layers."""
    nn_lr: float = 1e-3
    """NN model: Adam step size when `HParams` has no `mb_nn_lr`."""
    nn_updates: int = 1
    """NN model: Adam steps per loop iteration (warmup included), each on `batch_size` transitions."""
    nn_capacity: int = 0
    """NN model: real (x, u, x') transitions kept for its training; 0: `replay_capacity`."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


MB_KEYS = tuple(f.name for f in dataclasses.fields(MBConfig))


def apply_mb_overrides(mbcfg: MBConfig, items: list[str]) -> tuple[MBConfig, list[str]]:
    """Take the `KEY=VALUE` items naming `MBConfig` fields; return the rest for `apply_overrides`."""
    from ddpg_jax.config import _parse_value, _split_item

    updates, rest = {}, []
    for item in items:
        key, text = _split_item(item)
        key = key.replace("-", "_")
        if key in MB_KEYS:
            updates[key] = _parse_value(key, text, getattr(mbcfg, key))
        else:
            rest.append(item)
    return dataclasses.replace(mbcfg, **updates), rest


def episode_length(cfg: Config, env: Any) -> int:
    return cfg.episode_length or env.spec.episode_length


def validate_mb(cfg: Config, mbcfg: MBConfig, env: Any) -> None:
    """Raise `ConfigError` (one line) for anything model-based NAF cannot run. Call before tracing."""
    if cfg.algo != "naf":
        raise ConfigError(f"model-based acceleration is for algo=naf, got algo={cfg.algo!r}")
    name = str(getattr(env.spec, "name", ""))
    task = name.split("/")[-1]
    terminates = getattr(env, "terminates", None)
    if terminates or (terminates is None and env.spec.source == "brax" and task in TERMINATING_BRAX):
        raise ConfigError(
            f"env {name!r} terminates episodes early; model-based NAF needs the {cfg.num_envs} envs to be "
            "episodes aligned in time (equal lengths, no termination: e.g. DM Control tasks)"
        )
    if getattr(env, "model", None) is None:
        raise ConfigError(f"env {name!r} has no model view (env.model); model-based NAF needs one")
    if cfg.episode_length and cfg.episode_length != env.spec.episode_length:
        raise ConfigError(
            f"episode_length={cfg.episode_length} but the env's is {env.spec.episode_length}: "
            "make the env with the same length"
        )
    T = episode_length(cfg, env)
    for key in ("imagination_steps", "imagination_every", "imagination_capacity"):
        if getattr(mbcfg, key) < 1:
            raise ConfigError(f"{key}={getattr(mbcfg, key)}; must be >= 1")
    if mbcfg.imagination_rollouts < 0 or mbcfg.imagination_episodes < -1:
        raise ConfigError("imagination_rollouts must be >= 0 and imagination_episodes >= -1")
    if mbcfg.imagination_steps > T:
        raise ConfigError(f"imagination_steps={mbcfg.imagination_steps} exceeds the episode length {T}")
    if mbcfg.imagination_capacity < mbcfg.imagination_steps * _rollouts(cfg, mbcfg):
        raise ConfigError("imagination_capacity must hold one batch of rollouts (steps · rollouts)")
    if mbcfg.imagination_capacity < cfg.batch_size:
        raise ConfigError(f"imagination_capacity must be >= batch_size={cfg.batch_size}")
    if mbcfg.ilqg_model not in ILQG_MODELS:
        raise ConfigError(f"ilqg_model={mbcfg.ilqg_model!r}; choose one of {', '.join(ILQG_MODELS)}")
    if mbcfg.ilqg_cost not in ILQG_COSTS:
        raise ConfigError(f"ilqg_cost={mbcfg.ilqg_cost!r}; choose one of {', '.join(ILQG_COSTS)}")
    if mbcfg.tvlg_ridge < 0 or mbcfg.tvlg_prior_weight < 0 or mbcfg.ilqg_noise_scale < 0:
        raise ConfigError("tvlg_ridge, tvlg_prior_weight and ilqg_noise_scale must be >= 0")
    if mbcfg.model not in MODELS:
        raise ConfigError(f"model={mbcfg.model!r}; choose one of {', '.join(MODELS)}")
    if mbcfg.model == "nn":
        for key in ("nn_width", "nn_layers", "nn_updates"):
            if getattr(mbcfg, key) < 1:
                raise ConfigError(f"{key}={getattr(mbcfg, key)}; must be >= 1")
        if not mbcfg.nn_lr > 0:
            raise ConfigError(f"nn_lr={mbcfg.nn_lr}; must be > 0")
        if mbcfg.nn_capacity < 0:
            raise ConfigError(f"nn_capacity={mbcfg.nn_capacity}; must be >= 0 (0: replay_capacity)")
        if _nn_capacity(cfg, mbcfg) < max(cfg.batch_size, cfg.num_envs):
            raise ConfigError(
                f"nn_capacity={_nn_capacity(cfg, mbcfg)} must hold batch_size={cfg.batch_size} and "
                f"num_envs={cfg.num_envs} transitions"
            )
        if mbcfg.imagination_sample:
            raise ConfigError(
                "imagination_sample draws next states from the TVLG's noise model; model=nn is "
                "deterministic: use model=tvlg or imagination_sample=false"
            )
    if (
        mbcfg.model == "tvlg"
        and not mbcfg.tvlg_prior
        and mbcfg.tvlg_ridge == 0
        and cfg.num_envs < env.model.state_dim + env.spec.act_dim + 1
    ):
        raise ConfigError(
            f"num_envs={cfg.num_envs} episodes cannot fit a TVLG over n + m = "
            f"{env.model.state_dim + env.spec.act_dim} without tvlg_ridge > 0 or tvlg_prior"
        )


def _rollouts(cfg: Config, mbcfg: MBConfig) -> int:
    return mbcfg.imagination_rollouts or mbcfg.imagination_every * cfg.num_envs


def _nn_capacity(cfg: Config, mbcfg: MBConfig) -> int:
    return mbcfg.nn_capacity or cfg.replay_capacity


def make_model_nn(env: Any, mbcfg: MBConfig) -> dynamics.NNModel:
    """The NN dynamics model `MBConfig` describes, over env.model's state (x [n], u [m])."""
    return dynamics.make_nn_model(
        env.model.state_dim,
        env.spec.act_dim,
        (mbcfg.nn_width,) * mbcfg.nn_layers,
        learning_rate=mbcfg.nn_lr,
    )


# Carry ------------------------------------------------------------------------------------------------


class ModelData(NamedTuple):
    """Real transitions in the model's state space, as the NN model trains on them."""

    x: jax.Array  # [..., n]
    u: jax.Array  # [..., m]  the action env.step took (in [-1, 1])
    x_next: jax.Array  # [..., n]  the state it reached (before any auto-reset)


class MBState(NamedTuple):
    """Model-based part of the carry; every leaf an array (fields a model does not use are None)."""

    X: jax.Array  # [T+1, E, n]  B: states of the current episodes, by time index
    U: jax.Array  # [T, E, m]    B: actions
    X_old: jax.Array  # [T+1, E, n] B_old: the previous batch
    U_old: jax.Array  # [T, E, m]
    tvlg: dynamics.TVLG | None  # "tvlg": fitted on B_old (F [T, n, n+m], f [T, n], cov [T, n, n])
    nn: dynamics.NNParams | None  # "nn": weights and standardisation statistics
    nn_opt: Any  # "nn": its Adam state (learning rate inside, `optim.with_lr`)
    data: Any  # "nn": replay.FlatReplayState of `ModelData`, D
    nn_updates: jax.Array  # [] int32 Adam steps the NN model took
    ctrl: ilqg.TVLGController  # iLQG controller of the last refit
    use_ilqg: jax.Array  # [E] bool: env follows the controller this episode
    fictional: Any  # replay.FlatReplayState: R_f
    have_model: jax.Array  # [] bool: one refit has happened (B_old and the model are valid)
    episodes: jax.Array  # [] int32 env episodes ended (all envs)
    refits: jax.Array  # [] int32
    real_updates: jax.Array  # [] int32 minibatch updates from R
    imagined_updates: jax.Array  # [] int32 minibatch updates from R_f
    imagined_added: jax.Array  # [] int32 transitions inserted into R_f


class MBTrainState(NamedTuple):
    """`TrainState`'s fields, then `mb`."""

    agent: Any
    replay: Any
    env: Any
    noise: Any
    key: jax.Array
    eval_key: jax.Array
    iteration: jax.Array
    episode_return: jax.Array
    mb: MBState


def _policy_prob(hp: HParams) -> jax.Array:
    return jnp.asarray(hp.mb_policy_prob, jnp.float32)


def _nn_lr(hp: HParams, mbcfg: MBConfig) -> jax.Array:
    return jnp.asarray(getattr(hp, "mb_nn_lr", mbcfg.nn_lr), jnp.float32)


# Imagination ------------------------------------------------------------------------------------------

ModelStep = Callable[[jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]
"""step(x [K, n], u [K, m], t [K] int32, key) -> x' [K, n]: one step of K imagined states."""


def tvlg_step(tvlg: dynamics.TVLG, *, sample: bool = False) -> ModelStep:
    """The TVLG as a `ModelStep`: the mean F_t [x; u] + f_t, or (`sample`) a draw from N(·, Σ_t)."""

    def step(x, u, t, key):
        if sample:
            keys = jax.random.split(key, x.shape[0])
            return jax.vmap(dynamics.sample, in_axes=(None, 0, 0, 0, 0))(tvlg, x, u, t, keys)
        return jax.vmap(dynamics.predict, in_axes=(None, 0, 0, 0))(tvlg, x, u, t)

    return step


def nn_step(model: dynamics.NNModel, params: dynamics.NNParams) -> ModelStep:
    """The NN model as a `ModelStep` (time-invariant, deterministic: t and key are unused)."""

    def step(x, u, t, key):
        del t, key
        return model.apply(params, x, u)

    return step


def imagine(
    env: Any,
    agent: Any,
    agent_state: Any,
    step: ModelStep,
    x0: jax.Array,
    t0: jax.Array,
    key: jax.Array,
    sigma: jax.Array,
    steps: int,
) -> Transition:
    """Roll K start states x0 [K, n] at time indices t0 [K] forward `steps` steps under a model.

    Step j calls `step(x, u, t0 + j, key)` (`tvlg_step`, `nn_step`); actions are
    `agent.explore(μ, ε)` with ε ~ N(0, σ²I); the reward is env.model.reward(x, u) and observations
    env.model.observe(x) (the true functions: only the dynamics are learned). No step terminates
    (discount 1). Returns a `Transition` [steps, K].
    """
    model = env.model
    K, act_dim = x0.shape[0], env.spec.act_dim
    observe = jax.vmap(model.observe)

    def one(carry, step_key):
        x, t = carry
        eps_key, model_key = jax.random.split(step_key)
        obs = observe(x).astype(jnp.float32)
        eps = sigma * jax.random.normal(eps_key, (K, act_dim))
        u = agent.explore(agent_state, obs, eps)
        r = jax.vmap(model.reward)(x, u)
        x1 = step(x, u, t, model_key)
        tr = Transition(
            obs=obs,
            action=u,
            reward=r.astype(jnp.float32),
            discount=jnp.ones((K,), jnp.float32),
            next_obs=observe(x1).astype(jnp.float32),
        )
        return (x1.astype(x.dtype), t + 1), tr

    _, out = jax.lax.scan(one, (x0, t0), jax.random.split(key, steps))
    return out


def _zeros_like_shapes(shapes: Any) -> Any:
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def _where(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def _cond(pred: jax.Array, true_fn: Callable, false_fn: Callable, *operands: Any) -> Any:
    """`lax.cond(pred, true_fn, false_fn, *operands)` that, vmapped over runs with
    `axis_name=RUN_AXIS`, evaluates `true_fn` only on calls where some run's `pred` holds (see
    `_any_run`), and then still takes each run's own branch: the values of `lax.cond`."""

    def either(*ops):
        return _where(pred, true_fn(*ops), false_fn(*ops))

    return jax.lax.cond(_any_run(pred), either, false_fn, *operands)


def _any_run(pred: jax.Array) -> jax.Array:
    """`pred` OR-ed over the run axis when the caller vmaps with `axis_name=RUN_AXIS`, else `pred`.

    Under `jax.vmap`, a `lax.cond` whose predicate is batched becomes a select that evaluates both
    branches on every call — the refit (TVLG fit, iLQG) would run on every iteration. The max over
    the named run axis is unbatched, so the branch runs only on iterations where some run's episodes
    end. The runs of one program share T, E and the warmup and never terminate, so their episodes
    end together (and their imagination and model-training switches flip together); `_cond` still
    applies each run's own branch, so this only saves work.
    """
    try:
        return jax.lax.pmax(pred.astype(jnp.int32), RUN_AXIS) > 0
    except NameError:  # not under a vmap that names the run axis
        return pred


# Trainer ----------------------------------------------------------------------------------------------


def make_train_mb(cfg: Config, mbcfg: MBConfig, env: Any) -> Trainer:
    """Build the model-based NAF training functions (same `Trainer` surface as `train.make_train`).

    Validates with `validate_mb` first (raises `ConfigError`). The carry is an `MBTrainState`.
    """
    validate_mb(cfg, mbcfg, env)
    base = make_train(cfg, env)
    spec, model = env.spec, env.model
    agent = agents.get(cfg.algo)
    E, m, n = cfg.num_envs, spec.act_dim, model.state_dim
    T = episode_length(cfg, env)
    ell = mbcfg.imagination_steps
    K = _rollouts(cfg, mbcfg)
    I = cfg.updates_per_step  # noqa: E741 — the paper's name
    use_nn = mbcfg.model == "nn"
    replay = make_replay(
        capacity=cfg.replay_capacity,
        num_envs=E,
        obs_dim=spec.obs_dim,
        act_dim=m,
        batch_size=cfg.batch_size,
        episode_length=T,
    )
    fictional = make_flat_replay(mbcfg.imagination_capacity, cfg.batch_size, obs_dim=spec.obs_dim, act_dim=m)
    f32 = jnp.float32
    if use_nn:
        nn_model = make_model_nn(env, mbcfg)
        D = _nn_capacity(cfg, mbcfg)
        model_data = make_flat_replay(
            D,
            cfg.batch_size,
            item=ModelData(
                jax.ShapeDtypeStruct((n,), f32),
                jax.ShapeDtypeStruct((m,), f32),
                jax.ShapeDtypeStruct((n,), f32),
            ),
        )
    noise = make_noise(cfg.noise, m)
    step_envs = jax.vmap(env.step)
    envs_idx = jnp.arange(E)

    def cost(x, u, t):
        return jnp.where(t == T, 0.0, -model.reward(x, jnp.clip(u, -1.0, 1.0)))

    if mbcfg.ilqg_cost == "shaped" and mbcfg.ilqg_exploration:
        from ddpg_jax import planner  # the planner's per-task cost over the whole episode (H = T)

        settings = planner.settings_for(str(spec.name))
        if settings != planner.PlanSettings():  # a task without an entry keeps −reward exactly
            _, cost, _ = planner.task_problem(model, settings, T, spec.dt)

    def true_dynamics(x, u, t):
        return model.dynamics(x, u)

    def init(key: jax.Array, hp: HParams) -> MBTrainState:
        s = base.init(key, hp)
        tvlg = nn = nn_opt = data = None
        if use_nn:
            # A stream of its own, so the agent, envs and training keys equal the plain run's.
            nn = nn_model.init(jax.random.fold_in(key, NN_STREAM))
            nn_opt = optim.with_lr(nn_model.opt_init(nn), _nn_lr(hp, mbcfg))
            data = model_data.init()
        else:
            tvlg = dynamics.TVLG(
                jnp.zeros((T, n, n + m), f32), jnp.zeros((T, n), f32), jnp.zeros((T, n, n), f32)
            )
        mb = MBState(
            X=jnp.zeros((T + 1, E, n), f32),
            U=jnp.zeros((T, E, m), f32),
            X_old=jnp.zeros((T + 1, E, n), f32),
            U_old=jnp.zeros((T, E, m), f32),
            tvlg=tvlg,
            nn=nn,
            nn_opt=nn_opt,
            data=data,
            nn_updates=jnp.zeros((), jnp.int32),
            ctrl=ilqg.TVLGController(
                jnp.zeros((T + 1, n), f32),
                jnp.zeros((T, m), f32),
                jnp.zeros((T, m, n), f32),
                jnp.broadcast_to(jnp.eye(m, dtype=f32), (T, m, m)),
            ),
            use_ilqg=jnp.zeros((E,), bool),
            fictional=fictional.init(),
            have_model=jnp.zeros((), bool),
            episodes=jnp.zeros((), jnp.int32),
            refits=jnp.zeros((), jnp.int32),
            real_updates=jnp.zeros((), jnp.int32),
            imagined_updates=jnp.zeros((), jnp.int32),
            imagined_added=jnp.zeros((), jnp.int32),
        )
        return MBTrainState(*s, mb=mb)

    def model_step(mb: MBState) -> ModelStep:
        if use_nn:
            return nn_step(nn_model, mb.nn)
        return tvlg_step(mb.tvlg, sample=mbcfg.imagination_sample)

    def refit(mb: MBState, key: jax.Array, hp: HParams, *, plan: bool) -> MBState:
        Xe, Ue = jnp.swapaxes(mb.X, 0, 1), jnp.swapaxes(mb.U, 0, 1)  # [E, T+1, n], [E, T, m]
        tvlg, nn = mb.tvlg, mb.nn
        if use_nn:
            filled = jnp.arange(D) < model_data.size(mb.data)
            d = mb.data.data
            nn = nn_model.renormalize(mb.nn, d.x, d.u, d.x_next, weights=filled)
            fitted = dynamics.nn_dynamics(nn_model, nn)
        else:
            prior = None
            if mbcfg.tvlg_prior:
                Xo = jnp.where(mb.have_model, jnp.swapaxes(mb.X_old, 0, 1), Xe)
                Uo = jnp.where(mb.have_model, jnp.swapaxes(mb.U_old, 0, 1), Ue)
                prior = dynamics.fit_prior(jnp.concatenate([Xe, Xo]), jnp.concatenate([Ue, Uo]))
            tvlg = dynamics.fit_tvlg(
                Xe, Ue, ridge=mbcfg.tvlg_ridge, prior=prior, prior_weight=mbcfg.tvlg_prior_weight
            )
            fitted = dynamics.as_dynamics(tvlg)
        ctrl = mb.ctrl
        use_ilqg = mb.use_ilqg
        if mbcfg.ilqg_exploration and plan:
            dyn = fitted if mbcfg.ilqg_model == "fitted" else true_dynamics
            x0 = jnp.mean(Xe[:, 0], axis=0)
            U0 = jnp.clip(jnp.mean(Ue, axis=0), -1.0, 1.0)
            res = ilqg.ilqr(dyn, cost, x0, U0, max_iterations=1)
            ctrl = ilqg.tvlg_controller(res)
            # A backward pass that found no positive-definite Q̃_uu up to μ_max (e.g. a fitted model
            # whose controls barely act, under a cost concave in u) leaves NaN gains: nobody
            # follows such a controller; this batch of episodes is the policy's.
            use_ilqg = ~jax.random.bernoulli(key, _policy_prob(hp), (E,)) & all_finite(ctrl)
        return mb._replace(
            X_old=mb.X,
            U_old=mb.U,
            tvlg=tvlg,
            nn=nn,
            ctrl=ctrl,
            use_ilqg=use_ilqg,
            have_model=jnp.ones((), bool),
            refits=mb.refits + 1,
        )

    def collect(state: MBTrainState, action: jax.Array, noise_state: Any, refit_key, hp, *, plan: bool):
        """Step all envs, insert into R, B (and D), refit when the (aligned) episodes end; `plan`:
        also run iLQG for the controller (False in warmup, which acts at random)."""
        obs, x, t = state.env.obs, state.env.physics, state.env.t
        env_state = step_envs(state.env, action)
        done = env_state.terminated | env_state.truncated
        ending = jnp.any(done)
        # The state an ending episode reached (the env has already reset `physics`).
        x_end = _cond(ending, lambda: jax.vmap(model.dynamics)(x, action), lambda: env_state.physics)
        x_next = jnp.where(done[:, None], x_end, env_state.physics)
        mb = state.mb
        mb = mb._replace(
            X=mb.X.at[t, envs_idx].set(x.astype(f32)).at[t + 1, envs_idx].set(x_next.astype(f32)),
            U=mb.U.at[t, envs_idx].set(action),
        )
        if use_nn:
            mb = mb._replace(data=model_data.add(mb.data, ModelData(x, action, x_next)))
        mb = _cond(ending, lambda mb: refit(mb, refit_key, hp, plan=plan), lambda mb: mb, mb)
        mb = mb._replace(episodes=mb.episodes + jnp.sum(done).astype(jnp.int32))
        step, stats, episode_return = record_step(obs, action, env_state, state.episode_return)
        stats["health/episodes_aligned"] = (jnp.all(done) == jnp.any(done)).astype(f32)
        state = state._replace(
            replay=replay.add(state.replay, step),
            env=env_state,
            noise=noise.reset(noise_state, done),
            iteration=state.iteration + 1,
            episode_return=episode_return,
            mb=mb,
        )
        return state, stats

    def train_nn(mb: MBState, key: jax.Array) -> tuple[MBState, Metrics]:
        """`nn_updates` Adam steps of the NN model on minibatches from D (once D holds one)."""

        def steps():
            def one(carry, sample_key):
                params, opt_state = carry
                b = model_data.sample(mb.data, sample_key)
                params, opt_state, loss = nn_model.fit_step(params, opt_state, b.x, b.u, b.x_next)
                return (params, opt_state), loss

            return jax.lax.scan(one, (mb.nn, mb.nn_opt), jax.random.split(key, mbcfg.nn_updates))

        def skip():
            return (mb.nn, mb.nn_opt), jnp.zeros((mbcfg.nn_updates,), f32)

        ready = model_data.size(mb.data) >= cfg.batch_size
        (nn, nn_opt), losses = _cond(ready, steps, skip)
        mb = mb._replace(
            nn=nn, nn_opt=nn_opt, nn_updates=mb.nn_updates + jnp.where(ready, mbcfg.nn_updates, 0)
        )
        return mb, {"model/loss": jnp.mean(losses), "model/trained": ready.astype(f32)}

    def warmup(state: MBTrainState, hp: HParams) -> MBTrainState:
        def one(state, _):
            if use_nn:
                key, act_key, refit_key, nn_key = jax.random.split(state.key, 4)
            else:
                key, act_key, refit_key = jax.random.split(state.key, 3)
            action = jax.random.uniform(act_key, (E, m), minval=-1.0, maxval=1.0)
            state, _ = collect(state._replace(key=key), action, state.noise, refit_key, hp, plan=False)
            if use_nn:
                state = state._replace(mb=train_nn(state.mb, nn_key)[0])
            return state, None

        state, _ = jax.lax.scan(one, state, None, length=cfg.warmup_iterations)
        return state

    def learn(agent_state, sample, key, count: int, hp):
        def one(agent_state, sample_key):
            return agent.update(agent_state, sample(sample_key), hp)

        agent_state, metrics = jax.lax.scan(one, agent_state, jax.random.split(key, count))
        return agent_state, _mean_update_metrics(metrics)

    def imagination_on(mb: MBState) -> jax.Array:
        on = mb.have_model & jnp.asarray(mbcfg.imagination)
        if mbcfg.imagination_episodes >= 0:
            on = on & (mb.episodes < mbcfg.imagination_episodes)
        return on

    def add_imagined(state: MBTrainState, key: jax.Array, hp: HParams) -> MBState:
        mb = state.mb
        e_key, t_key, roll_key = jax.random.split(key, 3)
        e = jax.random.randint(e_key, (K,), 0, E)
        t0 = jax.random.randint(t_key, (K,), 0, T - ell + 1)
        x0 = mb.X_old[t0, e]
        tr = imagine(env, agent, state.agent, model_step(mb), x0, t0, roll_key, hp.noise_sigma, ell)
        flat = jax.tree.map(lambda a: a.reshape(ell * K, *a.shape[2:]), tr)
        return mb._replace(
            fictional=fictional.add(mb.fictional, flat), imagined_added=mb.imagined_added + ell * K
        )

    def iteration(state: MBTrainState, hp: HParams) -> tuple[MBTrainState, Metrics]:
        if use_nn:
            keys = jax.random.split(state.key, 8)
            nn_key = keys[7]
        else:
            keys = jax.random.split(state.key, 7)
        key, noise_key, act_key, refit_key, im_key, im_learn_key, learn_key = keys[:7]
        noise_params = NoiseParams(sigma=hp.noise_sigma, theta=hp.noise_theta)
        eps, noise_state = noise.sample(state.noise, noise_key, noise_params)
        action = agent.explore(state.agent, state.env.obs, eps)
        stats = {}
        if mbcfg.ilqg_exploration:
            mb = state.mb
            a_ctrl = jax.vmap(ilqg.sample_tvlg_action, in_axes=(None, 0, 0, 0, None))(
                mb.ctrl,
                state.env.t,
                state.env.physics.astype(f32),
                jax.random.split(act_key, E),
                mbcfg.ilqg_noise_scale,
            )
            # (and never a non-finite action: a NaN in the physics would end every episode at once)
            follow = mb.use_ilqg & mb.have_model & jnp.all(jnp.isfinite(a_ctrl), axis=-1)
            action = jnp.where(follow[:, None], jnp.clip(a_ctrl, -1.0, 1.0), action)
            stats["mb/ilqg_fraction"] = jnp.mean(follow.astype(f32))
            stats["mb/controller_finite"] = all_finite(mb.ctrl).astype(f32)
        state, step_stats = collect(state._replace(key=key), action, noise_state, refit_key, hp, plan=True)
        stats.update(step_stats)
        if use_nn:
            mb, nn_stats = train_nn(state.mb, nn_key)
            state = state._replace(mb=mb)
            stats.update(nn_stats)
        mb = state.mb
        on = imagination_on(mb)
        if mbcfg.imagination:
            due = on & (state.iteration % mbcfg.imagination_every == 0)
            mb = _cond(due, lambda: add_imagined(state, im_key, hp), lambda: mb)
            state = state._replace(mb=mb)
            learn_im = on & (fictional.size(mb.fictional) >= cfg.batch_size)
            count = I * ell

            def im_updates(agent_state):
                return learn(
                    agent_state, lambda k: fictional.sample(mb.fictional, k), im_learn_key, count, hp
                )

            shapes = jax.eval_shape(im_updates, state.agent)[1]
            agent_state, im_metrics = _cond(
                learn_im, im_updates, lambda a: (a, _zeros_like_shapes(shapes)), state.agent
            )
            mb = mb._replace(imagined_updates=mb.imagined_updates + jnp.where(learn_im, count, 0))
            state = state._replace(agent=agent_state, mb=mb)
            stats.update({f"imagination/{k.split('/')[-1]}": v for k, v in im_metrics.items()})
            stats["imagination/on"] = on.astype(f32)
        agent_state, metrics = learn(state.agent, lambda k: replay.sample(state.replay, k), learn_key, I, hp)
        state = state._replace(
            agent=agent_state, mb=state.mb._replace(real_updates=state.mb.real_updates + I)
        )
        stats.update(metrics)
        return state, stats

    def chunk(state: MBTrainState, hp: HParams) -> tuple[MBTrainState, Metrics]:
        state, per_iter = jax.lax.scan(lambda s, _: iteration(s, hp), state, None, length=cfg.steps_per_chunk)
        own = ("imagination/", "model/")
        out = _reduce_chunk({k: v for k, v in per_iter.items() if not k.startswith(own)}, state)
        im = {k: v for k, v in per_iter.items() if k.startswith("imagination/")}
        if "imagination/on" in im:
            w = im["imagination/on"]
            for k, v in im.items():
                out[k] = jnp.mean(v) if k == "imagination/on" else jnp.sum(v * w) / jnp.maximum(jnp.sum(w), 1)
        if use_nn:
            w = per_iter["model/trained"]
            # In losses/ so that the host driver logs it: the NN's mean training MSE over the chunk
            # (standardised units; 1 ≈ predicting the mean residual).
            out["losses/model_loss"] = jnp.sum(per_iter["model/loss"] * w) / jnp.maximum(jnp.sum(w), 1)
            out["mb/nn_updates"] = state.mb.nn_updates.astype(f32)
        out["mb/refits"] = state.mb.refits.astype(f32)
        out["mb/imagined_updates"] = state.mb.imagined_updates.astype(f32)
        out["mb/real_updates"] = state.mb.real_updates.astype(f32)
        return state, out

    def train(key: jax.Array, hp: HParams) -> tuple[MBTrainState, Metrics]:
        state = warmup(init(key, hp), hp)

        def one_chunk(state, _):
            state, metrics = chunk(state, hp)
            state, evaluation = base.evaluate(state, hp)
            return state, {**metrics, **evaluation}

        return jax.lax.scan(one_chunk, state, None, length=cfg.num_chunks)

    return Trainer(init=init, warmup=warmup, chunk=chunk, evaluate=base.evaluate, train=train, cfg=cfg)
