"""Own MJCF tasks: an MJCF model plus reward, observation and initial state, as an `Env`.

None is registered yet. A task is a few lines::

    def _make(**overrides):
        return mjcf.make_env("my_task", XML, reward=..., observe=..., init_qpos=..., **overrides)
    envs.register("my_task", _make)

`reward(data, u)` and `observe(data)` read an `mjx.Data` already `mjx.forward`-ed at the state
reached; `init_qpos(key, mj_model)` samples qpos (qvel starts at 0), and `settle` zero-control
physics steps may follow it. x as in `envs.physics`.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco

from envs.core import Env, EnvSpec
from envs.mjx_import import mjx
from envs.physics import Layout, Physics, model_over


def make_env(
    name: str,
    xml: str,
    *,
    reward: Callable[[mjx.Data, jax.Array], jax.Array],
    observe: Callable[[mjx.Data], jax.Array],
    init_qpos: Callable[[jax.Array, mujoco.MjModel], jax.Array],
    ctrl_dt: float,
    episode_length: int = 1000,
    terminated: Callable[[mjx.Data], jax.Array] | None = None,
    settle: int = 0,
) -> Env:
    """Compiles `xml` and wraps it as an `Env`; the physics step is the XML's `timestep`.

    Args:
        name: registry name for the spec.
        xml: MJCF text.
        reward: `(data, u) -> r []` on data forwarded at the state reached.
        observe: `data -> obs [O]`.
        init_qpos: `(key, mj_model) -> qpos [nq]`.
        ctrl_dt: seconds per control step; a multiple of the XML's timestep.
        episode_length: control steps per episode.
        terminated: `data -> bool []`; default: qpos or qvel non-finite.
        settle: zero-control physics steps each reset runs from init_qpos's state (a body dropped
            onto the floor comes to rest), inside the step where an episode ends.
    """
    mj_model = mujoco.MjModel.from_xml_string(xml)
    n_substeps = round(ctrl_dt / mj_model.opt.timestep)
    if n_substeps < 1 or abs(n_substeps * mj_model.opt.timestep - ctrl_dt) > 1e-9:
        raise ValueError(f"ctrl_dt={ctrl_dt} is not a multiple of timestep={mj_model.opt.timestep}")
    make_data = lambda: mjx.make_data(mj_model, impl="jax")
    physics = Physics(
        mj_model=mj_model,
        mjx_model=mjx.put_model(mj_model, impl="jax"),
        layout=Layout.of(mj_model, jax.eval_shape(make_data), with_ctrl=False),
        n_substeps=n_substeps,
        make_data=make_data,
    )

    def init(key):
        data = physics.make_data()  # qvel, act 0; mocap bodies where the XML puts them
        return physics.layout.flatten(data.replace(qpos=init_qpos(key, mj_model).astype(data.qpos.dtype)))

    def is_terminal(x, data):
        return ~physics.is_finite(x) if terminated is None else jnp.asarray(terminated(data), bool)

    model = model_over(
        physics, init=init, reward=reward, observe=observe, terminated=is_terminal, settle=settle
    )
    obs_shape = jax.eval_shape(lambda key: model.observe(init(key)), jax.random.key(0)).shape
    spec = EnvSpec(
        name, int(obs_shape[0]), int(mj_model.nu), int(episode_length), float(ctrl_dt), source="mjcf"
    )
    return Env(spec=spec, model=model, physics=physics)
