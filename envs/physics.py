"""Flat MJX state: which `mjx.Data` fields make up `x`, and one differentiable control step.

    x = [qpos (nq), qvel (nv), act (na), mocap_pos (3·nmocap), ctrl (nu)?, qacc_warmstart (nv)?]

Everything else in `mjx.Data` is recomputed from these by `mjx.forward`. Two blocks are optional:

- `ctrl`, the last applied control, where an observation reads an acceleration-stage sensor
  (touch): the sensor's value depends on the control being applied.
- `qacc_warmstart`, the constraint solver's starting point, where the solver handles contacts.
  Playground's tasks run it for 2-4 iterations, so it does not converge and the start matters:
  starting Walker cold moves a step's state by up to 28% (relative, max over 60 random steps; 1e-6
  median). Tasks without contacts (pendulum, cartpole, reacher) are unaffected and leave it out.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.core import Model, Stepped, make_model
from envs.mjx_import import mjx
from envs.readers import observed_by_early_stages
from envs.traced import traced_once


@dataclasses.dataclass(frozen=True)
class Layout:
    """Sizes of the blocks of `x`, in order; `mocap_pos` is flattened row-major [nmocap, 3]."""

    nq: int
    nv: int
    na: int
    nmocap: int
    nu: int
    with_ctrl: bool
    with_warmstart: bool

    @classmethod
    def of(cls, mj_model: mujoco.MjModel, data: mjx.Data, *, with_ctrl: bool) -> Layout:
        """The layout for `mj_model`; `data` (an empty `mjx.Data`, or its shapes: `jax.eval_shape`)
        tells whether contacts are solved."""
        impl = getattr(data, "_impl", data)  # MJX >= 3.3 keeps the JAX-only fields in `_impl`
        solves = impl.efc_J.shape[0] > 0
        with_warmstart = solves and impl.contact.dist.shape[0] > 0
        return cls(
            mj_model.nq, mj_model.nv, mj_model.na, mj_model.nmocap, mj_model.nu, with_ctrl, with_warmstart
        )

    @property
    def sizes(self) -> dict[str, int]:
        return {
            "qpos": self.nq,
            "qvel": self.nv,
            "act": self.na,
            "mocap_pos": 3 * self.nmocap,
            "ctrl": self.nu if self.with_ctrl else 0,
            "qacc_warmstart": self.nv if self.with_warmstart else 0,
        }

    @property
    def size(self) -> int:
        return sum(self.sizes.values())

    def split(self, x: jax.Array) -> dict[str, jax.Array]:
        """x [n] -> {block name: [size]} (absent blocks have size 0)."""
        sizes = self.sizes
        parts = jnp.split(x, np.cumsum(list(sizes.values()))[:-1])
        return dict(zip(sizes, parts, strict=True))

    def flatten(self, data: mjx.Data) -> jax.Array:
        """The blocks of `data` that make up x, concatenated: [n]."""
        parts = [getattr(data, k).reshape(-1) for k, size in self.sizes.items() if size]
        return jnp.concatenate(parts)


class Advanced(NamedTuple):
    """Result of `Physics.advance`."""

    x: jax.Array  # [n] state reached
    reward: jax.Array  # [] reward summed over the control steps
    obs: jax.Array  # [O] observation at x
    terminated: jax.Array  # [] bool, terminated(x)
    reset_obs: jax.Array  # [O] observation of the restart state (valid where done)
    done: jax.Array  # [] bool, truncating | terminated
    reset_x: jax.Array  # [n] the restart state, after its settling steps (valid where done)


# What `mjx.forward` writes after its velocity stage (actuation, acceleration, the constraint solver
# and its forces), by field name; `sensordata` as well where a sensor needs the acceleration stage.
LATE_FIELDS = frozenset(
    {"act_dot", "actuator_force", "qfrc_actuator", "qfrc_smooth", "qacc_smooth", "qacc"}
    | {"qfrc_constraint", "efc_force", "cacc", "cfrc_int", "cfrc_ext"}
)


@dataclasses.dataclass(frozen=True)
class Physics:
    """An MJX model with a flat state: build `Data` from x, step it, read x back.

    Attributes:
        mj_model: the compiled MuJoCo model (host side).
        mjx_model: its MJX counterpart (`impl="jax"`: differentiable).
        layout: the blocks of x.
        n_substeps: physics steps per control step.
        make_data: `() -> mjx.Data`, an empty data for this model (called at trace time so its
            float width follows `jax_enable_x64`).
    """

    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    layout: Layout
    n_substeps: int
    make_data: Callable[[], mjx.Data]

    def data(self, x: jax.Array, ctrl: jax.Array | None = None) -> mjx.Data:
        """x [n] -> `mjx.Data` before `forward`; ctrl [nu] defaults to x's block, else zeros."""
        blocks = self.layout.split(x)
        data = self.make_data()
        if ctrl is None:
            ctrl = blocks["ctrl"] if self.layout.with_ctrl else jnp.zeros(self.layout.nu, x.dtype)
        data = data.replace(qpos=blocks["qpos"], qvel=blocks["qvel"], ctrl=ctrl.astype(x.dtype))
        if self.layout.na:
            data = data.replace(act=blocks["act"])
        if self.layout.nmocap:
            data = data.replace(mocap_pos=blocks["mocap_pos"].reshape(self.layout.nmocap, 3))
        if self.layout.with_warmstart:
            data = data.replace(qacc_warmstart=blocks["qacc_warmstart"])
        return data

    def forward(self, x: jax.Array) -> mjx.Data:
        """`mjx.forward` at x: positions, velocities, sensors and contacts all consistent with x."""
        return self._forward(self.data(x))

    @functools.cached_property
    def _forward(self) -> Callable[[mjx.Data], mjx.Data]:
        """`mjx.forward` on this model, its Python traced once per data shape (`envs.traced`): the
        reset's settling loop, the step's loop and the observation of a state replay one trace."""
        return traced_once(lambda data: mjx.forward(self.mjx_model, data))

    @functools.cached_property
    def _observing(self) -> Callable[[mjx.Data], mjx.Data]:
        """The position and velocity stages of `mjx.forward` with their sensors — no actuation, no
        constraint solver: all that an observation needs which reads nothing the later stages write
        (`written_after_velocity`). ~1/5 of `mjx.forward` on cheetah_run (CPU, 32 envs: 0.31 ms
        against 1.54 ms). Traced once, as `_forward`."""
        m = self.mjx_model

        def stages(data):
            data = mjx.sensor_pos(m, mjx.fwd_position(m, data))
            return mjx.sensor_vel(m, mjx.fwd_velocity(m, data))

        return traced_once(stages)

    def _after_velocity(self, data: mjx.Data) -> mjx.Data:
        """The rest of `mjx.forward` after `_observing`, in MJX's order: actuation, acceleration,
        then, where the model has constraints, the solver and the acceleration-stage sensors
        (`tests/test_envs.py` checks that the two compose to `mjx.forward` bitwise)."""
        m = self.mjx_model
        data = mjx.fwd_acceleration(m, mjx.fwd_actuation(m, data))
        if getattr(data, "_impl", data).efc_J.size == 0:
            return data.replace(qacc=data.qacc_smooth)
        return mjx.sensor_acc(m, mjx.solve(m, data))

    @functools.cached_property
    def written_after_velocity(self) -> frozenset[int]:
        """The leaves of `mjx.Data` (in `jax.tree.flatten`'s order) that `mjx.forward` writes after
        its velocity stage (`LATE_FIELDS`; `sensordata` too where a sensor needs the acceleration
        stage, a touch sensor's contact force). Named rather than traced: tracing the solver costs
        seconds per task; `tests/test_envs.py` checks the names against `_after_velocity`'s jaxpr."""
        acc = any(s == mujoco.mjtStage.mjSTAGE_ACC for s in self.mj_model.sensor_needstage)
        late = LATE_FIELDS | ({"sensordata"} if acc else set())
        paths = jax.tree_util.tree_flatten_with_path(jax.eval_shape(self.make_data))[0]
        return frozenset(i for i, (path, _) in enumerate(paths) if getattr(path[-1], "name", None) in late)

    def ctrl(self, u: jax.Array) -> jax.Array:
        """Action u in [-1, 1]^nu -> actuator control, rescaled onto `ctrlrange` where limited."""
        low, high = self.mj_model.actuator_ctrlrange.T
        limited = self.mj_model.actuator_ctrllimited.astype(bool)
        low = np.where(limited, low, -1.0)
        high = np.where(limited, high, 1.0)
        if np.all(low == -1.0) and np.all(high == 1.0):
            return u
        return low + (u + 1.0) * 0.5 * (high - low)

    def integrate(self, data: mjx.Data) -> mjx.Data:
        """The model's integrator on forwarded data; `mjx.step` is `forward` then this."""
        integrator = mujoco.mjtIntegrator(int(self.mj_model.opt.integrator))
        if integrator == mujoco.mjtIntegrator.mjINT_EULER:
            return mjx.euler(self.mjx_model, data)
        if integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
            return mjx.implicit(self.mjx_model, data)
        if integrator == mujoco.mjtIntegrator.mjINT_RK4:
            return mjx.rungekutta4(self.mjx_model, data)
        raise NotImplementedError(f"integrator {integrator.name} is not supported by MJX")

    def at_rest(self, data: mjx.Data) -> jax.Array:
        """x [n] of `data` with the control and the solver's warmstart zeroed: the state a reset
        starts an episode from (a step from a state given without a warmstart starts cold too)."""
        data = data.replace(ctrl=jnp.zeros_like(data.ctrl))
        if self.layout.with_warmstart:
            data = data.replace(qacc_warmstart=jnp.zeros_like(data.qacc_warmstart))
        return self.layout.flatten(data)

    def settle(self, x: jax.Array, steps: int) -> jax.Array:
        """`steps` zero-control `mjx.step`s from x, then `at_rest`: [n] -> [n]."""
        step = lambda _, x: self.layout.flatten(self.integrate(self._forward(self.data(x))))
        return self.at_rest(self.data(jax.lax.fori_loop(0, steps, step, x)))

    def advance(
        self,
        x: jax.Array,
        u: jax.Array,
        *,
        repeats: int,
        reward: Callable[[mjx.Data], jax.Array],
        observe: Callable[[mjx.Data], jax.Array],
        terminated: Callable[[jax.Array, mjx.Data], jax.Array],
        restart: tuple[jax.Array, jax.Array] | None = None,
        settle: int = 0,
        observe_after: bool = False,
    ) -> Advanced:
        """Holds ctrl(u) for `repeats` control steps of `n_substeps` `mjx.step`s each, from x.

        One loop whose body is `mjx.forward` then (where a step is due) the integrator, so the
        compiled program holds a single copy of `forward` (a `while_loop` with `restart`, whose
        settling iterations run only where an episode ends; without, a `fori_loop` of a known trip
        count):

        - iterations 0 .. total-1 (total = repeats·n_substeps) are `mjx.step`s;
        - iteration total rebuilds the data from x' and forwards it: exactly `forward(x')`, which
          the reward, observation and termination read (not with `observe_after`, below);
        - with `restart=(x0, truncating)`, the iterations after it run only when the step ends the
          episode (truncating or terminated(x')): `settle` zero-control `mjx.step`s from x0 (total+1
          .. total+settle; `Physics.settle`, which puts the result `at_rest`), then one that
          forwards the restart state to observe it. Under `vmap` the loop runs them only while some
          batch element resets. (With `observe_after` each of these is one iteration earlier.)

        `reward(data)` is summed over the forwards that end each control step; `observe(data)` and
        `terminated(x, data)` are read at x'.

        With `observe_after` (for readers that read nothing past the velocity stage, and a
        `terminated` that reads x alone: `model_over` checks), iteration total starts from x0 (the
        first settling step, or where `settle` is 0 the restart state's forward), and x' is observed
        after the loop by `_observing` — the position and velocity stages alone, not one more loop
        iteration of the full forward with its constraint solver; the program then holds a second
        copy of those stages (compiling ~25 % longer on cheetah_run, CPU). Same values: the stages
        the readers read are the same operations on the same data (bitwise on the CPU, tested; on
        the GPU a separate computation may fuse differently in the last bits).
        """
        ctrl = self.ctrl(u).astype(x.dtype)
        total = repeats * self.n_substeps
        x0, truncating = restart if restart is not None else (x, jnp.zeros((), bool))
        settle = settle if restart is not None else 0
        first = total if observe_after else total + 1  # the iteration that starts from x0
        observed = first + settle  # the iteration that forwards the restart state
        last = total - 1 if observe_after else total  # the iteration that reaches x' (at its end)
        select = lambda pred, a, b: jax.tree.map(lambda p, q: jnp.where(pred, p, q), a, b)
        obs_shape = jax.eval_shape(observe, self.make_data())

        def ended(out, reached, x_reached, data):  # x' where reached, and whether it ends the episode
            term = jnp.asarray(terminated(x_reached, data), bool)
            return out._replace(
                x=x_reached,
                terminated=jnp.where(reached, term, out.terminated),
                done=jnp.where(reached, truncating | term, out.done),
            )

        def body(carry):
            i, data, out = carry
            reached = i == last
            if not observe_after:  # this iteration forwards x' itself: exactly what forward(x') sees
                x_reached = jnp.where(reached, self.layout.flatten(data), out.x)
                data = select(reached, self.data(x_reached), data)
            data = select(i == first, self.data(x0), data)
            reset_x = out.reset_x
            if settle:  # the settled state, rebuilt as forward(reset_x) would see it
                reset_x = jnp.where(i == observed, self.at_rest(data), reset_x)
                data = select(i == observed, self.data(reset_x), data)
            data = self._forward(data)
            at_end = (i > 0) & (i % self.n_substeps == 0) & (i <= last)
            obs = observe(data)
            if not observe_after:
                out = ended(out, reached, x_reached, data)
            out = out._replace(
                reward=out.reward + jnp.where(at_end, reward(data), 0.0).astype(x.dtype),
                obs=out.obs if observe_after else jnp.where(reached, obs, out.obs),
                reset_obs=jnp.where(i == observed, obs, out.reset_obs),
                reset_x=reset_x,
            )
            stepping = (i < total) | ((i >= first) & (i < observed))
            data = select(stepping, self.integrate(data), data)
            if observe_after:  # x' is this iteration's integrated state; `terminated` reads x alone
                out = ended(out, reached, jnp.where(reached, self.layout.flatten(data), out.x), data)
            return i + 1, data, out

        def cond(carry):
            i, _, out = carry
            return (i < first) | ((i >= first) & (i <= observed) & out.done)

        zeros_obs = jnp.zeros(obs_shape.shape, obs_shape.dtype)
        false = jnp.zeros((), bool)
        out = Advanced(x, jnp.zeros((), x.dtype), zeros_obs, false, zeros_obs, false, x0)
        carry = batched_as(x[0], (jnp.zeros((), jnp.int32), self.data(x, ctrl), out))
        if restart is None:  # a trip count known when compiling: no predicate to read back each iteration
            out = jax.lax.fori_loop(0, first, lambda _, carry: body(carry), carry)[2]
        else:
            out = jax.lax.while_loop(cond, body, carry)[2]
        if not observe_after:
            return out
        data = self._observing(self.data(out.x))  # the readers of x' read these stages alone
        return out._replace(obs=observe(data), reward=out.reward + reward(data).astype(x.dtype))

    def is_finite(self, x: jax.Array) -> jax.Array:
        """Whether qpos and qvel are finite (Playground's only termination for DM Control): []."""
        return jnp.all(jnp.isfinite(x[: self.layout.nq + self.layout.nv]))


def batched_as(ref: jax.Array, tree: Any) -> Any:
    """`tree`'s values, batched wherever the scalar `ref` is under `vmap`.

    Each leaf goes through `select(ref == ref, leaf, leaf)`: the same values (whatever `ref` holds,
    NaN included), a select XLA folds away (`lax.select`, not `jnp.where`, which returns empty
    arrays as they are — `mjx.Data` has dozens). A loop's carry wants it: vmap's rule for `while_loop`
    and `scan` batches the loop's body once more for every pass its fixpoint needs to find which
    carry leaves end up batched, and a `while_loop` whose predicate is batched batches its whole
    carry, with one more pass, where any leaf started unbatched. For `Physics.advance` (a counter
    and an empty `mjx.Data` beside the batched state) that was three batchings of MJX's pipeline
    per vmap level; from a carry batched at the start, one.
    """
    same = ref == ref
    return jax.tree.map(lambda leaf: jax.lax.select(same, leaf, leaf), tree)


def model_over(
    physics: Physics,
    *,
    init: Callable[[jax.Array], jax.Array],
    reward: Callable[[mjx.Data, jax.Array], jax.Array],
    observe: Callable[[mjx.Data], jax.Array],
    terminated: Callable[[jax.Array, mjx.Data], jax.Array],
    repeats: int = 1,
    settle: int = 0,
) -> Model:
    """The `Model` of a task over `physics`: `transition` and `autoreset` run `Physics.advance`.

    Args:
        physics: the flat-state MJX model.
        init: `key -> x [n]`, the initial-state distribution before settling; it should run no
            physics (`autoreset` samples it on every step and uses it where an episode ends).
        reward: `(data, u) -> r []`, on data forwarded at the state a control step reached (its
            ctrl is x's ctrl block, or zeros: control costs should read u).
        observe: `data -> obs [O]`, likewise.
        terminated: `(x, data) -> bool []`, likewise.
        repeats: control steps per `transition` (action repeat); rewards are summed.
        settle: zero-control physics steps a reset runs from init's state (Playground's cheetah
            drops its body onto the floor for 200): `Model.init` is `Physics.settle(init(key))`,
            and `autoreset` runs them inside the step's own loop, where an episode ends — so the
            step's program holds one copy of the physics, not a second for the reset (beside it,
            where the readers allow `observe_after`, only the position and velocity stages).
    """

    sample = traced_once(init)  # Playground's reset builds and forwards a whole `mjx.Data`: dead here

    @functools.cache  # decided at the first trace of a step
    def observe_after():
        data = jax.eval_shape(lambda: physics._observing(physics.make_data()))
        x, u = (jax.ShapeDtypeStruct((n,), data.qpos.dtype) for n in (physics.layout.size, physics.layout.nu))
        return observed_by_early_stages(
            data, physics.written_after_velocity, x, u, observe, reward, terminated
        )

    model_init = traced_once(lambda key: physics.settle(sample(key), settle)) if settle else sample

    def advance(x, u, restart=None):
        return physics.advance(
            x,
            u,
            repeats=repeats,
            reward=lambda data: reward(data, u),
            observe=observe,
            terminated=terminated,
            restart=restart,
            settle=settle,
            observe_after=observe_after(),
        )

    def transition(x, u):
        out = advance(x, u)
        return out.x, out.reward, out.obs, out.terminated

    def autoreset(x, u, reset_key, truncating):
        out = advance(x, u, restart=(sample(reset_key), truncating))
        next_x = jnp.where(out.done, out.reset_x, out.x)
        return Stepped(
            out.x, out.reward, out.obs, out.terminated, next_x, jnp.where(out.done, out.reset_obs, out.obs)
        )

    def observe_x(x):
        return observe(physics.forward(x))

    def terminated_x(x):
        return jnp.asarray(terminated(x, physics.forward(x)), bool)

    return make_model(
        physics.layout.size, physics.layout.nu, model_init, transition, observe_x, terminated_x, autoreset
    )
