"""MuJoCo Playground DM Control tasks as `Env`s over a flat MJX state (`impl="jax"`).

The task's own code supplies the initial-state distribution (`task.reset`), the reward
(`task._get_reward`) and the observation (`task._get_obs`); the physics step is Playground's
(`ctrl` held for `n_substeps` `mjx.step`s). Two deliberate differences from Playground's `step`:

- Reward and observation are read from `mjx.forward` at the state reached, as dm_control does.
  Playground reads them from the `Data` returned by `mjx.step`, whose kinematics and sensors are
  one physics substep old; ours are a function of the new state alone, so `observe(x)` is Markov.
- `config.action_repeat` (unused by Playground's tasks themselves) is honoured: one `env.step`
  holds the action for `action_repeat` control steps and sums their rewards.

Termination is Playground's: only a non-finite qpos/qvel ends a DM Control episode.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import mujoco

from envs.core import Env, EnvSpec
from envs.mjx_import import mjx
from envs.physics import Layout, Physics, model_over

# Tasks with acceleration-stage sensors whose observation reads none of them (checked against
# Playground 0.2.0's source): keeping the control in x would only add dimensions.
_IGNORES_ACC_SENSORS = frozenset({"HumanoidStand", "HumanoidWalk", "HumanoidRun"})


def _cheetah_pose(mj_model: mujoco.MjModel):
    """CheetahRun's initial pose before it settles: the root (x, z, pitch) at 0 and every other
    joint uniform in its range, drawn as Playground's `reset` draws it (the key's second split)."""
    nq = mj_model.nq
    low, high = mj_model.jnt_range[3:, 0], mj_model.jnt_range[3:, 1]

    def pose(key: jax.Array) -> jax.Array:
        joints = jax.random.uniform(jax.random.split(key, 2)[1], (nq - 3,), minval=low, maxval=high)
        return jnp.zeros(nq).at[3:].set(joints)

    return pose


# Tasks whose reset runs physics after sampling: (zero-control physics steps, the sampler of qpos
# before them). Their `init` runs no physics, and the settling steps run inside the step's own
# loop where an episode ends (`physics.model_over`), so the step holds one copy of MJX's pipeline.
_SETTLING_RESETS = {"CheetahRun": (200, _cheetah_pose)}

# Config keys that would make the task non-differentiable or change the observation's kind.
_FIXED_KEYS = {"impl": "jax", "vision": False}


def task_names() -> list[str]:
    """Playground's DM Control task names, e.g. "CartpoleSwingup" (imports, does not load)."""
    from mujoco_playground import dm_control_suite

    return list(dm_control_suite.ALL_ENVS)


def allowed_overrides(task: str) -> list[str]:
    """Config keys `make` accepts for this task (dotted for nested ones); the registry takes
    "episode_length" itself, in env.step calls."""
    from mujoco_playground import registry

    def keys(cfg, prefix=""):
        for k, v in cfg.items():
            if hasattr(v, "items"):
                yield from keys(v, f"{prefix}{k}.")
            else:
                yield prefix + k

    return sorted(k for k in keys(registry.get_default_config(task)) if not k.startswith("vision_"))


def _flat_obs(obs: Any) -> jax.Array:
    if isinstance(obs, Mapping):
        return jnp.concatenate([jnp.ravel(obs[k]) for k in sorted(obs)])
    return jnp.ravel(obs)


def make(task: str, name: str, **overrides: Any) -> Env:
    """Loads Playground task `task` (e.g. "CartpoleSwingup") as an `Env` named `name`.

    Args:
        task: a name in `task_names()`.
        name: the registry name to put in the spec (e.g. "cartpole_swingup").
        **overrides: config keys (see `allowed_overrides`), passed to `config_overrides`.

    Returns:
        An `Env` whose physics is x = [qpos, qvel, mocap_pos (targets), ctrl (touch-sensor tasks),
        qacc_warmstart (contact tasks)], see `envs.physics`.
    """
    from mujoco_playground import registry

    allowed = allowed_overrides(task)
    unknown = sorted(set(overrides) - set(allowed))
    if unknown:
        raise ValueError(f"unknown override(s) {unknown} for '{name}'; allowed: {', '.join(allowed)}")
    for key, fixed in _FIXED_KEYS.items():
        if key in overrides and overrides[key] != fixed:
            raise ValueError(f"'{name}' supports only {key}={fixed!r} (got {overrides[key]!r})")
    loaded = registry.load(task, config_overrides={**overrides, **_FIXED_KEYS})
    cfg = loaded._config
    repeat = int(cfg.action_repeat)
    if repeat < 1:
        raise ValueError(f"action_repeat must be >= 1, got {repeat}")
    mj_model = loaded.mj_model
    has_acc = any(s == mujoco.mjtStage.mjSTAGE_ACC for s in mj_model.sensor_needstage)
    make_data = lambda: mjx.make_data(mj_model, impl="jax", naconmax=cfg.naconmax, njmax=cfg.njmax)
    with_ctrl = has_acc and task not in _IGNORES_ACC_SENSORS
    physics = Physics(
        mj_model=mj_model,
        mjx_model=loaded.mjx_model,
        layout=Layout.of(mj_model, jax.eval_shape(make_data), with_ctrl=with_ctrl),
        n_substeps=loaded.n_substeps,
        make_data=make_data,
    )

    def obs_of(data):  # DM Control observations and rewards ignore the info dict
        return _flat_obs(loaded._get_obs(data, {}))

    settle, pose = _SETTLING_RESETS.get(task, (0, None))
    pose = pose(mj_model) if pose else None

    def init(key):
        # Playground's reset, but the solver's warmstart starts at zero (cold), as a step from any
        # state given without one would: then no forward pass is needed and XLA drops reset's.
        if pose is None:
            return physics.at_rest(loaded.reset(key).data)
        data = make_data()
        return physics.layout.flatten(data.replace(qpos=pose(key).astype(data.qpos.dtype)))

    model = model_over(
        physics,
        init=init,
        reward=lambda data, u: loaded._get_reward(data, u, {}, {}),
        observe=obs_of,
        terminated=lambda x, data: ~physics.is_finite(x),
        repeats=repeat,
        settle=settle,
    )
    # Traces `_get_obs` alone on an empty `Data` (no physics): the observation's size.
    obs_shape = jax.eval_shape(lambda: obs_of(make_data())).shape
    spec = EnvSpec(
        name=name,
        obs_dim=int(obs_shape[0]),
        act_dim=int(mj_model.nu),
        episode_length=math.ceil(int(cfg.episode_length) / repeat),
        dt=float(loaded.dt) * repeat,
        source="playground",
    )
    return Env(spec=spec, model=model, physics=physics)
