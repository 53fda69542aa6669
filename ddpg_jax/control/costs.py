"""Per-task costs and planner settings for iLQG on a task's true model (`control.mpc`).

The planner (`ddpg_jax.host.planner`) minimises, over a horizon of H control steps,

    stage cost   l(x, u, t) = −w_r · reward(x, u) + w_s · shape(x) + w_u · |u|²       t < H
    terminal     l(x, H)    = w_T · shape(x)

with H = round(horizon_seconds / spec.dt). Model-based NAF's iLQG exploration uses the same cost
over the whole episode (`MBConfig.ilqg_cost="shaped"`). The executed episode is always scored with
the task's *true* reward: shaping changes what the planner optimises, never what is reported.

Why shaping: DM Control rewards are `tolerance(d, bounds)`; with a zero margin (pendulum's
cos θ ≥ cos 30°, reacher's "finger inside the target") the reward is an indicator, flat almost
everywhere, so its gradient — all iLQR sees — is zero far from the target. Those tasks get a smooth
`shape` (see `SHAPES` and the comments in `SETTINGS`).

A sampling stage (MPPI or CEM, `control.sampling`) may improve each control step's plan before
iLQR does; it needs no gradient, so its cost may weigh in the task's reward itself, indicator or not:

    sampler's cost   l_s(x, u, t) = w_c · l(x, u, t) − w_sr · reward(x, u)   t < H,   w_c · l(x, H)

Public: `PlanSettings`, `SETTINGS`, `SHAPES`, `settings_for`, `task_problem`, `sampling_cost`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from ddpg_jax.config import ConfigError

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
    # its gradient only rocks the pole near the bottom, so the pendulum's energy pumping is added,
    # with cosine, centring and damping terms to settle on top mid-track (the weights tried are in
    # benchmarks/RESULTS.md, "Planner costs").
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


def _hopper_shape(model, x):
    # reward = 1[torso − foot height in (0.6, 2)] · small control: flat. x = [qpos, qvel, …] with
    # qpos = [rootx, rootz, rooty, waist, hip, knee, ankle]; rootz = 0 stands the torso 0.98 above the
    # foot, −0.93 lies on the floor. Shaped by −rootz and the torso's tilt 1 − cos(rooty).
    return -x[1] + 0.5 * (1.0 - jnp.cos(x[2]))


SHAPES: dict[str, Callable[[Any, jax.Array], jax.Array]] = {
    "none": lambda model, x: jnp.zeros((), x.dtype),
    "pendulum": _pendulum_shape,  # these two need ω²: bound in `task_problem`
    "cartpole": _cartpole_shape,
    "reacher": _reacher_shape,
    "cheetah": _cheetah_shape,
    "hopper": _hopper_shape,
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
    sampling_iterations: int = 0
    """Sampling iterations per control step before the iLQR ones (0: no sampling, iLQR alone)."""
    samples: int = 64
    """K, control sequences rolled out per sampling iteration (the noise-free plan among them)."""
    sampling_std: float = 0.3
    """σ, std of the Gaussian noise on each control of a sampled sequence."""
    temperature: float = 0.1
    """λ of MPPI's weights softmax(−(C − min C)/λ), in units of the sampler's cost."""
    sampling_method: str = "mppi"
    """"mppi" or "cem" (`control.sampling.METHODS`)."""
    elites: int = 8
    """E, CEM's elites (unused by MPPI)."""
    noise_knots: int = 0
    """P, knots the sampler's noise is interpolated from (0: white noise per control step)."""
    sampling_reward_weight: float = 0.0
    """w_sr, weight of −reward in the sampler's cost (module docstring)."""
    sampling_cost_weight: float = 1.0
    """w_c, weight of the planner's cost l in the sampler's cost."""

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
    # iLQR alone over 0.6 s: 804.6 over 8 full episodes, one in four stalling below the top (~790
    # against ~867). Two MPPI iterations of 64 before each step's iLQR and a 1.0 s horizon swing up
    # every episode and hold the pole still: 880.8 ± 1.2 over 4 on a CPU, 879.8 ± 1.4 over the
    # anchor's 8 (0.6 s: 852.9, the stall kept; 0.8 s: 877.9; benchmarks/planner_sampling_cpu.md).
    "cartpole_swingup": PlanSettings(
        horizon_seconds=1.0,
        iterations_per_step=3,
        initial_iterations=0,
        initial_control=1.0,
        reward_weight=0.0,
        shape="cartpole",
        shape_weight=1.0,
        terminal_weight=5.0,
        sampling_iterations=2,
        samples=64,
        sampling_std=0.3,
        temperature=0.1,
    ),
    # reward = 1[finger within target radius]: flat → shaped by the finger-to-target distance alone.
    # iLQR on it alone stalls in some episodes (arm folded the wrong way round the target: 196–980 over
    # 8 episodes); one MPPI iteration of 64 per step first, on the same cost, gets those out (what was
    # tried: benchmarks/planner_sampling_cpu.md; before it RESULTS.md, "Planner costs"): 980.0 over 4
    # full episodes (the anchor). The reward in the sampler's cost changed nothing measured, so it
    # stays out.
    "reacher_easy": PlanSettings(
        horizon_seconds=0.4,
        iterations_per_step=1,
        initial_iterations=20,
        reward_weight=0.0,
        shape="reacher",
        shape_weight=1.0,
        terminal_weight=5.0,
        control_weight=0.01,
        sampling_iterations=1,
        samples=64,
        sampling_std=0.3,
        temperature=0.1,
    ),
    # reward = linear ramp in forward speed on [0, 10], flat outside: shaped by −(root forward velocity),
    # which is the torso's speed up to the centre-of-mass offset; the reward itself is left out of the
    # cost (its speed sensor would put the physics' kinematics in the cost's Hessian). iLQR on it, one
    # iteration a step, ran at 0.19 reward per step (contacts stall its gradients). Sampling alone, three
    # CEM iterations of 64 sequences with noise from 4 knots, σ 0.8, ran at 0.44 per step over the first
    # 200 steps on a CPU and 0.55 over steps 100–200, once running (two MPPI iterations: ≤ 0.41;
    # benchmarks/planner_sampling_cpu.md), and compiles no iLQR at all.
    "cheetah_run": PlanSettings(
        horizon_seconds=0.3,
        iterations_per_step=0,
        initial_iterations=0,
        reward_weight=0.0,
        shape="cheetah",
        shape_weight=0.1,
        terminal_weight=0.5,
        control_weight=0.01,
        sampling_iterations=3,
        samples=64,
        sampling_std=0.8,
        sampling_method="cem",
        elites=8,
        noise_knots=4,
    ),
    # The first settings of the two contact-rich tasks, sampling alone (no iLQR is compiled: MJX
    # walker and hopper steps take seconds per control step on a 2-core CPU, 3.3 s and 10.5 s here,
    # so full episodes are played on a GPU; benchmarks/planner_sampling_cpu.md). walker_walk's
    # reward — standing height and uprightness times forward speed, each with a margin — is smooth
    # enough to rank samples by itself: the sampler's cost is −reward alone. It walks: 888.7 over
    # two full episodes on a CPU (the shipped anchor; random 31.4).
    "walker_walk": PlanSettings(
        horizon_seconds=0.4,
        iterations_per_step=0,
        initial_iterations=0,
        reward_weight=0.0,
        sampling_iterations=3,
        samples=64,
        sampling_std=0.5,
        sampling_method="cem",
        elites=8,
        noise_knots=4,
        sampling_reward_weight=1.0,
        sampling_cost_weight=0.0,
    ),
    # hopper_stand's reward is an indicator of standing height: over 100 steps −reward alone ranked
    # nothing (return 0.0). Shaped by the torso's height and tilt (`_hopper_shape`), reward added.
    # With the walker's search (0.4 s, σ 0.5) both of 2 episodes lay still on the floor (rootz −0.87)
    # and scored 0 over their first 160 steps; from there, a search twice as long and wider (0.8 s,
    # σ 1.0) stood both up within 42 steps and kept them up, ~0.9 reward a step, to step 240 where
    # the probe stopped (benchmarks/planner_sampling_cpu.md, session 26).
    "hopper_stand": PlanSettings(
        horizon_seconds=0.8,
        iterations_per_step=0,
        initial_iterations=0,
        reward_weight=0.0,
        shape="hopper",
        shape_weight=1.0,
        terminal_weight=5.0,
        control_weight=0.01,
        sampling_iterations=3,
        samples=64,
        sampling_std=1.0,
        sampling_method="cem",
        elites=8,
        noise_knots=4,
        sampling_reward_weight=1.0,
    ),
}


def settings_for(name: str) -> PlanSettings:
    """The table's settings for task `name`; a task not in it gets −reward alone over 0.5 s."""
    return SETTINGS.get(name, PlanSettings())


@functools.cache
def task_problem(model, settings: PlanSettings, H: int, dt: float):
    """(dynamics(x, u, t), cost(x, u, t), plant(x, u)) of task `settings` over a horizon of H steps.

    The stage cost for t < H and the terminal cost at t ≥ H are those of the module docstring. Cached:
    the same function objects reuse the compile. Used by the MPC planner and by model-based NAF's
    iLQG exploration (`MBConfig.ilqg_cost`, with H the episode length).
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
        # With w_r = 0 the physics stays out of the cost's trace altogether.
        r = settings.reward_weight * model.reward(x, u) if settings.reward_weight != 0.0 else 0.0
        stage = -r + settings.shape_weight * s + settings.control_weight * jnp.sum(u**2)
        return jnp.where(t >= H, settings.terminal_weight * s, stage)

    return dynamics, cost, model.dynamics


@functools.cache
def sampling_cost(model, settings: PlanSettings, H: int, dt: float):
    """The sampler's cost l_s(x, u, t) of the module docstring (`task_problem`'s cost when w_c = 1
    and w_sr = 0, the same function object)."""
    _, cost, _ = task_problem(model, settings, H, dt)
    w_c, w_r = settings.sampling_cost_weight, settings.sampling_reward_weight
    if w_c == 1.0 and w_r == 0.0:
        return cost

    def sampled(x, u, t):
        c = w_c * cost(x, u, t) if w_c != 0.0 else jnp.zeros((), x.dtype)
        if w_r == 0.0:
            return c
        return jnp.where(t >= H, c, c - w_r * model.reward(x, u))

    return sampled
