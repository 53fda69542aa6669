"""Pixel observations: the DDPG paper's stacked renders, as an `Env` over any task with MJX physics.

Lillicrap et al. 2015, §7: each agent step repeats the action for 3 steps of the simulation and
renders after each, and the observation is the 3 RGB images stacked (9 feature maps). Here one
step of the pixel env holds the action for `frames` control steps of the task, rendering the state
each reaches (`envs.render`), and sums their rewards; the observation is the frames stacked on the
channel axis, uint8, flattened:

    obs [H·W·3F] = frames [H, W, F, 3] row-major,   spec.image_shape = (H, W, 3F)

So that the pixel env is a `Model` like any other (`transition` returns `observe(x')`, planners and
tests see the same numbers as the env), its state is the stack of the task states its frames show,
oldest first: x = [x_1, …, x_F] of size F·n. The initial state repeats the task's F times (its
observation shows F equal frames). An episode is ceil(L / F) steps of the task's L.

Each frame belongs to one observation, and the trainer's replay stores each observation once
(`ddpg_jax.replay.make_replay`): a transition costs H·W·3F bytes of frames (36 864 at 64×64, F = 3).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from envs import registry, render
from envs.core import Env, make_model

# Pixel envs built so far: `make` returns the same object for the same task and settings, so its
# compiled functions are shared; `envs.origin` knows what each was built from (`registry.derived`).
_made: dict[tuple, Env] = {}


def make(env: Env, *, size: int = 64, frames: int = 3, camera: int | str = 0, episode_length: int = 0) -> Env:
    """The pixel version of `env`: `frames` renders of `size`×`size` per step, action repeat `frames`.

    Args:
        env: a task with `env.physics` (Playground or own MJCF; Brax tasks have none).
        size: height and width of each frame.
        frames: F, control steps per pixel step and frames per observation.
        camera: the model's camera (index or name); 0 is the one DM Control's pixel wrapper uses.
        episode_length: pixel steps per episode; 0: ceil(L / F) of the task's L.

    Returns:
        An `Env` with obs [size·size·3F] uint8, spec.image_shape (size, size, 3F) and dt F times the
        task's; its physics is None (its state stacks F task states).

    Raises:
        ValueError: the task has no MJX physics, or a size is not positive.
    """
    settings = {"size": size, "frames": frames, "camera": camera, "episode_length": episode_length}
    made = _made.get((env, *settings.values()))
    if made is not None:
        return made
    if env.physics is None:
        name = env.spec.name
        raise ValueError(f"'{name}' has no MJX physics to render; pixels need a Playground or MJCF task")
    if size < 1 or frames < 1 or episode_length < 0:
        raise ValueError(f"size={size}, frames={frames} must be >= 1, episode_length={episode_length} >= 0")
    task, n = env.model, env.model.state_dim
    draw = jax.vmap(render.make_renderer(env.physics, width=size, height=size, camera=camera))

    def observe(x: jax.Array) -> jax.Array:
        images = draw(x.reshape(frames, n))  # [F, H, W, 3]
        return jnp.moveaxis(images, 0, 2).reshape(-1)

    def init(key: jax.Array) -> jax.Array:
        return jnp.tile(task.init(key), frames)

    def transition(x: jax.Array, u: jax.Array):
        def one(carry, _):
            x_k, reward, ended = carry
            x_next, r, _, term = task.transition(x_k, u)
            x_next = jnp.where(ended, x_k, x_next)  # a terminated episode stays where it ended
            return (x_next, reward + jnp.where(ended, 0.0, r), ended | term), x_next

        start = (x.reshape(frames, n)[-1], jnp.zeros((), jnp.float32), jnp.zeros((), bool))
        (_, reward, ended), states = jax.lax.scan(one, start, None, length=frames)
        x1 = states.reshape(-1)
        return x1, reward, observe(x1), ended

    def terminated(x: jax.Array) -> jax.Array:
        return task.terminated(x.reshape(frames, n)[-1])

    spec = dataclasses.replace(
        env.spec,
        obs_dim=size * size * 3 * frames,
        episode_length=episode_length or math.ceil(env.spec.episode_length / frames),
        dt=env.spec.dt * frames,
        obs_dtype="uint8",
        image_shape=(size, size, 3 * frames),
    )
    model = make_model(frames * n, task.act_dim, init, transition, observe, terminated)
    made = _made[(env, *settings.values())] = Env(spec=spec, model=model)
    return registry.derived(made, env, pixels=settings)
