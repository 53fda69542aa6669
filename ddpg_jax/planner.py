"""iLQG model-predictive control on a task's true model: the normalised score's "1".

As in Lillicrap et al. 2015 (DDPG, Table 1), a score is normalised as (R − R_random) / (R_iLQG − R_random)
where R_iLQG is the return of a planner that knows the true dynamics and reward, and R_random is the
return of the uniform random policy. Here the planner is receding-horizon iLQR (`ilqg.mpc`, Tassa,
Erez, Todorov 2012) on `env.model`:

    stage cost   l(x, u, t) = −reward(x, u) + w_s · shape(x) + w_u · |u|²       t < H
    terminal     l(x, H)    = w_T · shape(x)

with H = round(horizon_seconds / spec.dt) control steps, warm-started from the previous plan shifted by
one step, `iterations_per_step` iLQR iterations per control step (after `initial_iterations` at the
first), many episodes at once with `vmap`. The executed episode is scored with the task's *true*
reward only: shaping changes what the planner optimises, never what is reported.

Why shaping: DM Control rewards are `tolerance(d, bounds)`; with a zero margin (pendulum's
cos θ ≥ cos 30°, reacher's "finger inside the target") the reward is an indicator, flat almost
everywhere, so its gradient — all iLQR sees — is zero far from the target. Those tasks get a smooth
`shape` (see `SHAPES` and the comments in `SETTINGS`).

Public: `PlanSettings`, `SETTINGS`, `settings_for`, `task_problem`, `plan_returns`, `random_returns`,
`plan_anchors`, and the CLI pair `PlanArgs` / `cmd_plan` (`ddpg-jax plan`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ddpg_jax import ilqg
from ddpg_jax.config import ConfigError

ANCHORS_FORMAT = "ddpg-jax/anchors/1"

# ----------------------------------------------------------------------------------------------
# Shaped costs: smooth functions of the flat state x (layout: envs.playground.make's docstring,
# x = [qpos, qvel, ...]) or of the observation, minimised where the task's reward is highest.


def _swing_energy(x, angle: int, rate: int, omega2):
    """E/ω² = θ̇²/(2ω²) + cos θ − 1 of a pole with θ = 0 upright: 0 on the upright homoclinic orbit, −2
    hanging at rest. Its square as a cost makes a short-horizon planner pump energy into the swing."""
    return 0.5 * x[rate] ** 2 / omega2 + jnp.cos(x[angle]) - 1.0


def _pendulum_shape(model, x, omega2):
    # x = [θ, θ̇]; θ = 0 upright (reward 1 iff cos θ ≥ cos 30°), θ̈ = ω² sin θ + b u. A cosine cost alone
    # has a local minimum where the weak motor holds the pole part-way up over a 0.5 s horizon; the
    # energy term makes the planner pump, and the small cosine term then settles the pole on top.
    return _swing_energy(x, 0, 1, omega2) ** 2 + 0.2 * (1.0 - jnp.cos(x[0]))


def _cartpole_shape(model, x, omega2):
    # x = [cart, θ, cart velocity, θ̇]; θ = 0 upright. The reward is smooth, but over a 0.5 s horizon
    # its gradient only rocks the pole near the bottom (measured: return 0 over 300 steps), so the
    # pendulum's energy pumping is added, with cosine, centring and damping terms to settle on top
    # mid-track. Measured on 2 episodes (CPU, weights of 1 − cos θ, x², ẋ², θ̇²): (0.2, 0.05, 0, 0)
    # over 0.5 s: 405 — the pole keeps circling; (1, 0.05, 0.02, 0) over 0.6 s: 605; (1, 0.05,
    # 0.02, 0.005), 3 iterations: 640 — up by step 200, then the cart drifts to the rail's end and the
    # pole falls; (1, 0.5, 0.05, 0.005): 848 and 723 — up by step 200 and held.
    energy = _swing_energy(x, 1, 3, omega2)
    return energy**2 + (1.0 - jnp.cos(x[1])) + 0.5 * x[0] ** 2 + 0.05 * x[2] ** 2 + 0.005 * x[3] ** 2


def _omega2(model, dt, angle: int, rate: int) -> float:
    """ω² = g/l_eff of a pole from one control step at θ = π/2 from rest (θ̇' ≈ ω² dt)."""
    x = jnp.zeros((model.state_dim,), jnp.float32).at[angle].set(jnp.pi / 2)
    return float(model.dynamics(x, jnp.zeros((model.act_dim,)))[rate]) / dt


def _reacher_shape(model, x):
    # observation = [qpos (2), finger→target (2), qvel (2)]; reward is 1 iff inside the target radius.
    obs = model.observe(x)
    return jnp.sqrt(jnp.sum(obs[2:4] ** 2) + 1e-4)


def _cheetah_shape(model, x):
    # reward = tolerance(forward speed, (10, ∞), margin 10, linear): flat at 0 for speed ≤ 0 and
    # for speed ≥ 10. x[9] is qvel[0], the root's forward velocity (9 qpos first).
    return -x[9]


SHAPES: dict[str, Callable[[Any, jax.Array], jax.Array]] = {
    "none": lambda model, x: jnp.zeros((), x.dtype),
    "pendulum": _pendulum_shape,  # these two need ω²: bound in `task_problem`
    "cartpole": _cartpole_shape,
    "reacher": _reacher_shape,
    "cheetah": _cheetah_shape,
}

POLES = {"pendulum": (0, 1), "cartpole": (1, 3)}  # shapes with a swing energy: (angle, rate) in x


@dataclasses.dataclass(frozen=True)
class PlanSettings:
    """Per-task planner settings (hashable: one compile per (task, settings, episodes, steps))."""

    horizon_seconds: float = 0.5
    """Planning horizon in seconds of task time; H = round(horizon_seconds / spec.dt) steps."""
    iterations_per_step: int = 1
    """iLQR iterations per control step, warm-started from the shifted previous plan."""
    initial_iterations: int = 20
    """iLQR iterations of the first solve, from a zero plan, before the first control."""
    initial_control: float = 0.0
    """Every control of the first plan (a nonzero value breaks the symmetry of a pole at rest)."""
    reward_weight: float = 1.0
    """w_r, weight of −reward per stage; 0 where the reward is an indicator (zero gradient and Hessian,
    and differentiating it twice through the physics costs minutes of compile on a CPU)."""
    shape: str = "none"
    """Shaped cost added to −reward, a key of `SHAPES`."""
    shape_weight: float = 0.0
    """w_s, weight of the shaped cost per stage."""
    terminal_weight: float = 0.0
    """w_T, weight of the shaped cost at the end of the horizon."""
    control_weight: float = 0.0
    """w_u, weight of |u|² per stage."""

    def horizon(self, dt: float) -> int:
        return max(1, round(self.horizon_seconds / dt))

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# Per task: horizon within 0.25–0.6 s; shaping where the reward is flat (see the module docstring).
SETTINGS: dict[str, PlanSettings] = {
    # reward = 1[cos θ ≥ cos 30°]: flat → shaped by 1 − cos θ (+0.01 θ̇²); the weak motor must pump
    # energy, which the short-horizon cosine cost does by pushing toward the top on each swing.
    "pendulum_swingup": PlanSettings(
        horizon_seconds=0.5,
        iterations_per_step=2,
        initial_iterations=0,
        initial_control=1.0,
        reward_weight=0.0,
        shape="pendulum",
        shape_weight=1.0,
        terminal_weight=5.0,
    ),
    # reward = upright · centred · small control · small velocity, smooth with margins, but its gradient
    # over 0.5 s does not swing the pole up: shaped like the pendulum (energy, cosine, centring), the
    # reward left out of the cost as for the pendulum (it only adds compile time through the physics).
    "cartpole_swingup": PlanSettings(
        horizon_seconds=0.6,
        iterations_per_step=3,
        initial_iterations=0,
        initial_control=1.0,
        reward_weight=0.0,
        shape="cartpole",
        shape_weight=1.0,
        terminal_weight=5.0,
    ),
    # reward = 1[finger within target radius]: flat → shaped by the finger-to-target distance alone.
    # The weakest of the four planners: over 8 episodes (CPU) 536 ± 316, two episodes ≥ 975 and the
    # rest reaching the target late or leaving it. Tried and worse or no better on 8 other episodes:
    # 0.6 s with 2 iterations and w_u 0.001 (319; with 0.01·|q̇|² shaping 130), squared distance ×10
    # (506; with 0.01·|q̇|² 284).
    "reacher_easy": PlanSettings(
        horizon_seconds=0.4,
        iterations_per_step=1,
        initial_iterations=20,
        reward_weight=0.0,
        shape="reacher",
        shape_weight=1.0,
        terminal_weight=5.0,
        control_weight=0.01,
    ),
    # reward = linear ramp in forward speed on [0, 10], flat outside: shaped by −(root forward velocity),
    # which is the torso's speed up to the centre-of-mass offset; the reward itself is left out of the
    # cost (its speed sensor would put the physics' kinematics in the cost's Hessian). Measured (H200,
    # 16 episodes): 190.8 ± 15.5, a weak "1" (DDPG reaches 713); on a CPU it runs ~0.4 s an iteration.
    "cheetah_run": PlanSettings(
        horizon_seconds=0.3,
        iterations_per_step=1,
        initial_iterations=10,
        reward_weight=0.0,
        shape="cheetah",
        shape_weight=0.1,
        terminal_weight=0.5,
        control_weight=0.01,
    ),
}


def settings_for(name: str) -> PlanSettings:
    """The table's settings for task `name`; a task not in it gets −reward alone over 0.5 s."""
    return SETTINGS.get(name, PlanSettings())


# ----------------------------------------------------------------------------------------------
# Episodes


@functools.cache
def task_problem(model, settings: PlanSettings, H: int, dt: float):
    """(dynamics(x, u, t), cost(x, u, t), plant(x, u)) of task `settings` over a horizon of H steps.

    The stage cost for t < H and the terminal cost at t ≥ H are those of the module docstring. Cached:
    the same function objects reuse the compile. Used by the MPC planner and by model-based NAF's
    iLQG exploration (`imagination.MBConfig.ilqg_cost`, with H the episode length).
    """
    if settings.shape not in SHAPES:
        raise ConfigError(f"unknown shaped cost '{settings.shape}'; expected one of {sorted(SHAPES)}")
    shape = SHAPES[settings.shape]
    if settings.shape in POLES:
        shape = functools.partial(shape, omega2=_omega2(model, dt, *POLES[settings.shape]))

    def dynamics(x, u, t):
        del t
        return model.dynamics(x, u)

    def cost(x, u, t):
        s = shape(model, x)
        stage = (
            -settings.reward_weight * model.reward(x, u)
            + settings.shape_weight * s
            + settings.control_weight * jnp.sum(u**2)
        )
        return jnp.where(t >= H, settings.terminal_weight * s, stage)

    if settings.reward_weight == 0.0:  # leave the physics out of the cost's trace altogether

        def cost(x, u, t):
            s = shape(model, x)
            stage = settings.shape_weight * s + settings.control_weight * jnp.sum(u**2)
            return jnp.where(t >= H, settings.terminal_weight * s, stage)

    return dynamics, cost, model.dynamics


def _check(env, episodes: int, steps: int | None) -> int:
    if not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"episodes={episodes!r}; expected an int >= 1")
    steps = env.spec.episode_length if steps is None else steps
    if not isinstance(steps, int) or steps < 1:
        raise ConfigError(f"steps={steps!r}; expected an int >= 1")
    return steps


def _episode_fn(env, settings: PlanSettings, steps: int):
    """x0 [B, n] -> (returns [B], executed controls [B, steps, m]); pure and jittable."""
    model = env.model
    H = settings.horizon(env.spec.dt)
    dynamics, cost, plant = task_problem(model, settings, H, env.spec.dt)

    def run(x0):  # noqa: D401
        res = ilqg.mpc(
            dynamics,
            cost,
            x0,
            jnp.full((model.act_dim,), settings.initial_control, x0.dtype),
            horizon=H,
            steps=steps,
            iterations_per_step=settings.iterations_per_step,
            plant=plant,
            initial_iterations=settings.initial_iterations,
        )
        rewards = jax.vmap(jax.vmap(model.reward))(res.X[:, :-1], res.U)
        return jnp.sum(rewards, axis=-1), res.U

    return run


@functools.cache
def _compiled(env, settings: PlanSettings, steps: int, shape, dtype):
    run = jax.jit(_episode_fn(env, settings, steps))
    return run.lower(jax.ShapeDtypeStruct(shape, dtype)).compile()


def plan_returns(
    env, episodes: int, key: jax.Array, settings: PlanSettings | None = None, steps: int | None = None
) -> np.ndarray:
    """Returns [episodes] of iLQG MPC on `env.model`, initial states from `model.init` with split keys.

    Args:
      env: an `envs.Env`.
      episodes: number of episodes, run together under `vmap` (each equals its solo run).
      key: PRNG key; episode i starts from `model.init(split(key, episodes)[i])`.
      settings: planner settings (default `settings_for(env.spec.name)`).
      steps: control steps per episode (default `spec.episode_length`).
    """
    return _plan(env, episodes, key, settings, steps)[0]


@functools.cache
def _init_fn(model):
    """keys [B] -> initial states [B, n], compiled once per model (op by op, MJX's init is slow)."""
    return jax.jit(jax.vmap(model.init))


def _plan(env, episodes, key, settings, steps):
    settings = settings_for(env.spec.name) if settings is None else settings
    steps = _check(env, episodes, steps)
    x0 = _init_fn(env.model)(jax.random.split(key, episodes))
    t0 = time.perf_counter()
    compiled = _compiled(env, settings, steps, x0.shape, x0.dtype)
    compile_s = time.perf_counter() - t0  # 0 when this (task, settings, steps, batch) ran before
    t0 = time.perf_counter()
    returns, _ = jax.block_until_ready(compiled(x0))
    run_s = time.perf_counter() - t0
    return np.asarray(returns, np.float64), {"compile_seconds": compile_s, "run_seconds": run_s}


@functools.cache
def _random_fn(model, steps: int):
    def episode(key):
        init_key, act_key = jax.random.split(key)
        x0 = model.init(init_key)

        def step(x, k):
            u = jax.random.uniform(k, (model.act_dim,), x0.dtype, -1.0, 1.0)
            x1, r, _, _ = model.transition(x, u)
            return x1, r

        _, rewards = jax.lax.scan(step, x0, jax.random.split(act_key, steps))
        return jnp.sum(rewards)

    return jax.jit(jax.vmap(episode))


def random_returns(env, episodes: int = 100, key: jax.Array | None = None, steps: int | None = None):
    """Returns [episodes] of the uniform random policy u ~ U[-1, 1]^m, vmapped over episodes."""
    steps = _check(env, episodes, steps)
    key = jax.random.key(0) if key is None else key
    return np.asarray(_random_fn(env.model, steps)(jax.random.split(key, episodes)), np.float64)


def plan_anchors(
    env,
    episodes: int,
    key: jax.Array,
    *,
    random_episodes: int = 100,
    settings: PlanSettings | None = None,
    steps: int | None = None,
) -> dict[str, Any]:
    """The anchor record of one task: planner and random returns (mean, std, episodes) and timings."""
    settings = settings_for(env.spec.name) if settings is None else settings
    plan_key, random_key = jax.random.split(key)
    steps_ = _check(env, episodes, steps)
    returns, timing = _plan(env, episodes, plan_key, settings, steps_)
    t0 = time.perf_counter()
    rand = random_returns(env, random_episodes, random_key, steps_)
    random_s = time.perf_counter() - t0
    return anchor_record(env, settings, steps_, returns, timing, rand, random_s)


def anchor_record(env, settings: PlanSettings, steps: int, returns, timing: dict, rand, random_s: float):
    """The anchors-file record of one task from its planner returns [N] (with `timing`'s
    compile_seconds and run_seconds) and random returns [M] (played in `random_s` seconds)."""
    return {
        "env": env.spec.name,
        "episode_steps": steps,
        "full_episode": steps == env.spec.episode_length,
        "planner": {
            "mean": float(np.mean(returns)),
            "std": float(np.std(returns)),
            "episodes": len(returns),
            "returns": [float(r) for r in returns],
            "settings": {**settings.to_json(), "horizon_steps": settings.horizon(env.spec.dt)},
            "compile_seconds": timing["compile_seconds"],
            "run_seconds": timing["run_seconds"],
            "wall_seconds_per_control_step": timing["run_seconds"] / steps,
        },
        "random": {
            "mean": float(np.mean(rand)),
            "std": float(np.std(rand)),
            "episodes": len(rand),
            "seconds": random_s,
        },
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
    }


# ----------------------------------------------------------------------------------------------
# Command line


@dataclasses.dataclass
class PlanArgs:
    """iLQG MPC on the true model of a task, and the random policy: the normalised score's 1 and 0."""

    env: str = "pendulum_swingup"
    """Task id (see `ddpg-jax envs`)."""
    episodes: int = 16
    """Planner episodes (run together, vmapped)."""
    random_episodes: int = 100
    """Random-policy episodes."""
    out: str = "runs/anchors"
    """Directory to write anchors.json into."""
    steps: int | None = None
    """Control steps per episode (default: the task's episode length; shorter only for tests)."""
    seed: int = 0
    """PRNG seed of the initial states and random actions."""


def cmd_plan(args: PlanArgs) -> int:
    import envs
    from ddpg_jax.checkpoint import write_json

    if args.episodes < 1 or args.random_episodes < 1:
        raise ConfigError(f"episodes={args.episodes}, random_episodes={args.random_episodes}; expected >= 1")
    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"steps={args.steps}; expected >= 1")
    try:
        env = envs.make(args.env)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    record = plan_anchors(
        env, args.episodes, jax.random.key(args.seed), random_episodes=args.random_episodes, steps=args.steps
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "anchors.json"
    write_json(path, {"format": ANCHORS_FORMAT, "tasks": {env.spec.name: record}})
    p, r = record["planner"], record["random"]
    print(
        f"{env.spec.name}: iLQG {p['mean']:.1f} ± {p['std']:.1f} ({p['episodes']} episodes), random "
        f"{r['mean']:.1f} ± {r['std']:.1f} ({r['episodes']}), {record['episode_steps']} steps, "
        f"{p['wall_seconds_per_control_step'] * 1e3:.1f} ms per control step on {record['device']}"
    )
    print(f"wrote {path}")
    return 0
