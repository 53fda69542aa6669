"""Model-predictive control: receding-horizon iLQR (`ilqr`) over an episode, in one `lax.scan`.

MPC (`mpc`): one `lax.scan` over control steps; each step warm-starts `ilqr` from the previous plan
shifted by one step (and the previous μ, Δ), runs `iterations_per_step` iterations, applies U[0].
With `sampling_iterations` > 0 the shifted plan is first improved by that many MPPI or CEM
iterations (`control.sampling`), which seed the iLQR iterations (0 of them: sampling MPC alone).
An episode can be run in segments: each returns its `MPCCarry`, from which the next goes on
(`resume`, `start`, `episode_steps`), the segments together equal to the whole episode.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ddpg_jax.control.derivatives import Cost, Dynamics
from ddpg_jax.control.ilqr import Options, Reason, check_bounds, check_static, make_options, solve
from ddpg_jax.control.sampling import METHODS, improve

_SHIFT_FILLS = ("last", "zero")


class MPCCarry(NamedTuple):
    """What a closed-loop episode carries from one control step to the next (leading [B] when
    batched): where a segment of an episode ended, the next segment starts from it (`mpc(resume=)`)."""

    x: jax.Array  # [n] state before the next control
    plan: jax.Array  # [H, m] the shifted plan, the next solve's warm start
    mu: jax.Array  # [] iLQR's regulariser for the next solve
    delta: jax.Array  # [] its growth factor


class MPCResult(NamedTuple):
    """Closed-loop MPC episode (leading batch axis [B, ...] when x0 was batched)."""

    X: jax.Array  # [steps+1, n] executed states, X[0] = x0
    U: jax.Array  # [steps, m]   executed controls
    stage_cost: jax.Array  # [steps]  cost(X_t, U_t, 0): the executed running cost for time-invariant costs
    plan_cost: jax.Array  # [steps]   predicted horizon cost of the plan each control came from
    mu: jax.Array  # [steps]          regulariser after each solve
    iterations: jax.Array  # [steps]  iterations each solve ran
    reason: jax.Array  # [steps]      `Reason` of each solve
    plan: jax.Array  # [H, m]         shifted plan after the last step (warm start to go on)
    carry: MPCCarry  # the state to go on from: X[-1], plan, μ and Δ after the last step


class _Solved(NamedTuple):
    """What a step reads of a solve, when sampling alone made the plan."""

    U: jax.Array
    cost: jax.Array
    mu: jax.Array
    iterations: jax.Array
    reason: jax.Array
    delta: jax.Array


def mpc(
    dynamics: Dynamics,
    cost: Cost,
    x0: jax.Array,
    U_init: jax.Array,
    horizon: int | None = None,
    steps: int = 100,
    iterations_per_step: int = 1,
    *,
    plant: Callable[[jax.Array, jax.Array], jax.Array] | None = None,
    initial_iterations: int = 0,
    shift_fill: str = "last",
    lower: jax.Array | float | None = -1.0,
    upper: jax.Array | float | None = 1.0,
    regularization: str = "state",
    qp_iterations: int = 20,
    sampling_iterations: int = 0,
    samples: int = 64,
    sampling_std: float | jax.Array = 0.3,
    temperature: float | jax.Array = 0.1,
    sampling_method: str = "mppi",
    elites: int = 8,
    noise_knots: int = 0,
    sampling_cost: Cost | None = None,
    key: jax.Array | None = None,
    resume: MPCCarry | None = None,
    start: int = 0,
    episode_steps: int | None = None,
    **solver: float | jax.Array,
) -> MPCResult:
    """Receding-horizon iLQR: at each control step warm-start from the shifted previous plan, run
    `iterations_per_step` iLQR iterations, apply the first control, and shift (Tassa et al. 2012 §IV).

    The plan is shifted by one step and its last control repeated (`shift_fill="last"`) or zeroed
    ("zero"); μ and Δ carry over between solves (back to `mu_init`, 1 after a solve that ended in
    MU_MAX). The episode is one `lax.scan` over control steps; a batch of initial states is `vmap`ped
    over (each episode equals its solo run). Compiled once per (functions, shapes, static options);
    the first solve and the per-step ones share one compiled solve (the scan's step −1), so the
    program holds the dynamics three times (rollout, linearisation, line search) plus the plant.

    Sampling (`sampling_iterations` > 0): before each solve, the first one included, the plan is
    improved by `control.sampling.improve` (one vmapped rollout, a fourth copy of the dynamics), whose
    best sequence never costs more than the shifted plan; iLQR then starts from it. With
    `iterations_per_step` = `initial_iterations` = 0 no iLQR is compiled at all (sampling MPC; mu,
    iterations are then 0 and reason MAX_ITERATIONS). Control step s draws its samples from
    `split(key, steps)[s]` (from `split(key, steps + 1)[s + 1]` when there is a first solve, whose
    key is the [0] one). With sampling off nothing of it is traced: the episode is exactly the iLQR one.

    Segments: an episode of T control steps can run as segments of `steps` each. The first is a
    plain call with `episode_steps=T`; each later one passes the previous result's `carry` as
    `resume` (x0 and U_init are then None: the state and plan come from it, and there is no first
    solve) and `start`, the control steps already taken. Step s of the episode draws its samples
    from the same key whatever the segmentation (`split(key, T + first)[first + s]`, first = 1 when
    `initial_iterations` > 0), so the segments' controls are the whole episode's (bitwise on the CPU).

    Args:
      dynamics, cost: the model and cost as for `ilqr`; `t` is the time within the horizon.
      x0: [n] or a batch [B, n] of initial states.
      U_init: [H, m] initial plan (or [B, H, m] per episode), or [m] tiled over `horizon`.
      horizon: H; needed only when U_init is [m]; must match U_init otherwise.
      steps: control steps executed.
      iterations_per_step: iLQR iterations per control step (1 is Tassa's real-time setting).
      plant: x' = plant(x, u), the system actually stepped; default `dynamics(x, u, 0)`.
      initial_iterations: iterations of a first solve from U_init before the first control (0: none).
      shift_fill: "last" or "zero", how the freed last control of the shifted plan is filled.
      lower, upper, regularization, qp_iterations: as for `ilqr` (bounds must broadcast to [H, m]).
      sampling_iterations: sampling iterations per solve (0: off; then `iterations_per_step` ≥ 1).
      samples, sampling_std, temperature, sampling_method, elites, noise_knots: `improve`'s K, σ, λ,
        method, E and knots.
      sampling_cost: the sampler's cost (same signature as `cost`; default `cost`): it needs no
        gradient, so an indicator reward is fine here.
      key: PRNG key, required with sampling: one key, or [B] keys for a batch of B episodes (one key
        is split B ways; episode i with key i equals its solo run).
      resume: the `carry` of the episode's previous segment (leaves [B, ...] when batched); None: a
        fresh start from x0 and U_init.
      start: control steps of the episode before this segment (> 0 exactly when resuming); may be
        traced when resuming (one compiled segment for every start), and is then not checked:
        `start + steps` past `episode_steps` would clamp the key schedule, reusing its last keys.
      episode_steps: T, the whole episode's control steps (default `start + steps`): the length of
        the sampler's key schedule; `start + steps` must not exceed it.
      **solver: `ilqr`'s traced options but `delta_init` (cost_tol, grad_tol, mu_init, mu_min,
        mu_max, mu_factor, alphas, accept_ratio), with its defaults.

    Returns:
      `MPCResult`.
    """
    check_static(iterations_per_step, regularization, qp_iterations)
    if shift_fill not in _SHIFT_FILLS:
        raise ValueError(f"shift_fill={shift_fill!r}; expected one of {_SHIFT_FILLS}")
    sampling = not isinstance(sampling_iterations, bool) and isinstance(sampling_iterations, int)
    sampling = sampling and sampling_iterations > 0
    for name, v, low in (
        ("steps", steps, 1),
        ("iterations_per_step", iterations_per_step, 0 if sampling else 1),
        ("initial_iterations", initial_iterations, 0),
        ("sampling_iterations", sampling_iterations, 0),
        ("samples", samples, 2),
        ("elites", elites, 1),
        ("noise_knots", noise_knots, 0),
    ):
        if not isinstance(v, int) or isinstance(v, bool) or v < low:
            raise ValueError(f"{name}={v!r}; expected an int >= {low}")
    if resume is not None:
        if x0 is not None or U_init is not None:
            raise ValueError("with resume, pass x0=None and U_init=None: the state and plan come from it")
        x0, U_init = resume.x, resume.plan
    if isinstance(start, int) and not isinstance(start, bool):  # else traced: a resumed segment's
        if start < 0 or (start > 0) != (resume is not None):
            raise ValueError(f"start={start!r}; expected 0 for a fresh episode and > 0 when resuming")
        episode_steps = start + steps if episode_steps is None else episode_steps
        if not isinstance(episode_steps, int) or episode_steps < start + steps:
            raise ValueError(
                f"episode_steps={episode_steps!r}; expected an int >= start + steps = {start + steps}"
            )
    elif resume is None or not isinstance(episode_steps, int):
        raise ValueError("a traced start needs resume and an int episode_steps")
    x0, U_init = jnp.asarray(x0), jnp.asarray(U_init)
    if x0.ndim not in (1, 2):
        raise ValueError(f"x0 must be [n] or [B, n], got shape {x0.shape}")
    batched = x0.ndim == 2
    per_episode = batched and U_init.ndim == 3
    if U_init.ndim - per_episode == 1:
        if horizon is None:
            raise ValueError(f"U_init has shape {U_init.shape} (one control): pass horizon")
        U_init = jnp.broadcast_to(U_init[..., None, :], (*U_init.shape[:-1], horizon, U_init.shape[-1]))
    elif U_init.ndim - per_episode != 2:
        raise ValueError(f"U_init must be [H, m], [B, H, m] or [m], got shape {U_init.shape}")
    if sampling_method not in METHODS or elites > samples:
        raise ValueError(
            f"sampling_method={sampling_method!r}, elites={elites}, samples={samples}; "
            f"expected one of {METHODS} and elites <= samples"
        )
    if sampling and key is None:
        raise ValueError("sampling_iterations > 0 needs a PRNG key")
    if per_episode and U_init.shape[0] != x0.shape[0]:
        raise ValueError(f"x0 has {x0.shape[0]} episodes but U_init has {U_init.shape[0]}")
    if horizon is not None and U_init.shape[-2] != horizon:
        raise ValueError(f"horizon={horizon} but U_init has {U_init.shape[-2]} steps")
    dtype = jnp.result_type(x0, U_init, jnp.float32)
    x0, U_init = x0.astype(dtype), U_init.astype(dtype)
    lower, upper = check_bounds(lower, upper, *U_init.shape[-2:], dtype)
    if "delta_init" in solver:
        raise TypeError("mpc starts every episode with delta_init = 1; it is not an option here")
    opts = make_options(dtype, **solver)
    sampler = None
    if sampling:
        key = jnp.asarray(key)
        if not jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.wrap_key_data(key)
        if batched and key.ndim == 0:
            key = jax.random.split(key, x0.shape[0])
        if key.shape != (x0.shape[:1] if batched else ()):
            raise ValueError(f"key must be one key or [{x0.shape[0]}] keys, got shape {key.shape}")
        sampler = (
            sampling_iterations,
            samples,
            sampling_method,
            elites,
            noise_knots,
            cost if sampling_cost is None else sampling_cost,
        )
        scales = (jnp.asarray(sampling_std, dtype), jnp.asarray(temperature, dtype))
    # The key schedule is the whole episode's; a segment's step s takes its [first + start + s]. (With
    # jax_threefry_partitionable, JAX's default, split(k, n)[i] does not depend on n; without, it does.)
    first = 1 if initial_iterations > 0 else 0
    if resume is None:
        regulariser = (opts.mu_init, opts.delta_init)
    else:
        regulariser = (jnp.asarray(resume.mu, dtype), jnp.asarray(resume.delta, dtype))
    run = partial(
        _mpc,
        dynamics,
        cost,
        lower=lower,
        upper=upper,
        opts=opts,
        steps=steps,
        iterations_per_step=iterations_per_step,
        plant=plant,
        initial_iterations=0 if resume is not None else initial_iterations,
        shift_fill=shift_fill,
        regularization=regularization,
        qp_iterations=qp_iterations,
        sampler=sampler,
        schedule=episode_steps + first,
    )
    offset = jnp.asarray(first + start, jnp.int32)
    axes = (0, 0 if per_episode else None, 0 if resume is not None else None, None)
    if sampling:
        run = partial(run, scales=scales)
        if batched:
            return jax.vmap(run, in_axes=(*axes, 0))(x0, U_init, regulariser, offset, key)
        return run(x0, U_init, regulariser, offset, key)
    if batched:
        return jax.vmap(run, in_axes=axes)(x0, U_init, regulariser, offset)
    return run(x0, U_init, regulariser, offset)


@partial(
    jax.jit,
    static_argnames=(
        "dynamics",
        "cost",
        "steps",
        "iterations_per_step",
        "plant",
        "initial_iterations",
        "shift_fill",
        "regularization",
        "qp_iterations",
        "sampler",
        "schedule",
    ),
)
def _mpc(
    dynamics,
    cost,
    x0,
    U,
    regulariser,
    offset,
    key=None,
    *,
    lower,
    upper,
    opts: Options,
    steps,
    iterations_per_step,
    plant,
    initial_iterations,
    shift_fill,
    regularization,
    qp_iterations,
    sampler=None,
    scales=None,
    schedule=0,
) -> MPCResult:
    """One MPC episode or segment on checked arguments (x0 [n], U [H, m], `regulariser` (μ, Δ) [];
    with `sampler` = (iterations, samples, method, elites, knots, cost) and `scales` = (σ, λ), a key
    [] whose split into `schedule` keys gives this segment's from index `offset` − first on)."""
    if plant is None:
        plant = lambda x, u: dynamics(x, u, jnp.int32(0))
    solve_from = partial(
        solve,
        dynamics,
        cost,
        lower=lower,
        upper=upper,
        regularization=regularization,
        qp_iterations=qp_iterations,
        final_backward=False,
    )
    dtype = x0.dtype
    # One compiled solve serves the first solve (`initial_iterations` from U, before any control) and
    # the per-step ones: the first is step −1 of the scan, which applies no control and keeps its plan
    # unshifted. Two call sites would put every copy of the dynamics (rollout, linearisation, line
    # search) into the program twice, which for MJX physics is most of the compile time.
    first = 1 if initial_iterations > 0 else 0
    most = max(initial_iterations, iterations_per_step)

    def step(carry, inp):
        x, U, mu, delta = carry
        i, step_key = inp if sampler else (inp, None)
        warm = i < 0  # the first solve
        iterations = jnp.where(warm, initial_iterations, iterations_per_step)
        if sampler:
            s_iterations, samples, method, elites, knots, s_cost = sampler
            sampled = improve(
                dynamics,
                s_cost,
                x,
                U,
                step_key,
                iterations=s_iterations,
                samples=samples,
                std=scales[0],
                temperature=scales[1],
                method=method,
                elites=elites,
                knots=knots,
                lower=lower,
                upper=upper,
            )
            U = sampled.U
        if most == 0:  # sampling MPC: no iLQR in the program
            res = _Solved(sampled.U, sampled.cost, mu, jnp.int32(0), jnp.int32(Reason.MAX_ITERATIONS), delta)
        else:
            res = solve_from(
                x, U, opts=opts._replace(mu_init=mu, delta_init=delta), max_iterations=most, limit=iterations
            )
        failed = res.reason == Reason.MU_MAX  # start the next solve afresh
        mu, delta = jnp.where(failed, opts.mu_init, res.mu), jnp.where(failed, opts.delta_init, res.delta)
        u = res.U[0]
        fill = res.U[-1:] if shift_fill == "last" else jnp.zeros_like(res.U[-1:])
        x_next = jnp.where(warm, x, jnp.asarray(plant(x, u), dtype))
        U_next = jnp.where(warm, res.U, jnp.concatenate([res.U[1:], fill]))
        out = (
            x,
            u,
            jnp.asarray(cost(x, u, jnp.int32(0)), dtype),
            res.cost,
            res.mu,
            res.iterations,
            res.reason,
        )
        return (x_next, U_next, mu, delta), out

    init = (x0, U, *regulariser)
    xs = jnp.arange(-first, steps, dtype=jnp.int32)
    if sampler:
        keys = jax.random.split(key, schedule)
        xs = (xs, lax.dynamic_slice_in_dim(keys, offset - first, steps + first))
    (xT, plan, mu, delta), outs = lax.scan(step, init, xs)
    X, U, c, pc, mus, its, reasons = (o[first:] for o in outs)
    carry = MPCCarry(xT, plan, mu, delta)
    return MPCResult(jnp.concatenate([X, xT[None]]), U, c, pc, mus, its, reasons, plan, carry)
