"""`ddpg-jax video DIR --out FILE.(mp4|gif)`: a run's greedy policy, rendered.

The policy of the run's last checkpoint (`policy.load_policy`) acts in the run's own task, pixels
or not, and the task states it visits are drawn with the renderer the pixel observations use
(`envs.render`), at any size, from the same camera. A pixel run's step holds F task states
(`envs.pixels`); each becomes a frame, so every video plays the task's control steps:

    frames [N·T', S, S, 3] uint8    N episodes of T' = T (state) or T·F (pixels) control steps

The episodes are an evaluation's (`evaluate.evaluate_run(..., record=True)`: `ddpg-jax eval`'s
rollout, recording the physics states), so `eval --video` draws the first episode it scored, from
its own compiled program (its T steps: for a task that terminates, what follows the end is the
next episode, which the return does not count), and `video --episodes N --seed S` the episodes of
`eval --episodes N --seed S`. Frames are drawn in compiled batches. The frame rate is the task's
control rate, with frames dropped evenly where that exceeds `MAX_FPS` (viewers slow down faster
GIFs). MP4 goes through the ffmpeg that `imageio-ffmpeg` ships; GIF through Pillow.
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import envs
from ddpg_jax.config import ConfigError
from ddpg_jax.host import driver, evaluate, rundir
from ddpg_jax.host.checkpoint import locate

MAX_FPS = 50
_DRAW_BATCH = 64  # frames drawn per compiled call


def check_out(out: str | Path) -> Path:
    """The video's path, refused (ConfigError) unless it ends in .mp4 or .gif."""
    out = Path(out)
    if out.suffix.lower() not in rundir.VIDEO_SUFFIXES:
        raise ConfigError(f"--out {out}: the video must end in .mp4 or .gif")
    return out


def renderable(run_dir: str | Path) -> tuple[object, int, float]:
    """What draws a run's episodes: (the task's Env, task states per step F, seconds per frame).

    Raises ConfigError, before anything compiles, for a directory without a checkpoint or a task
    without MJX physics to draw (a Brax task). F is the pixel run's frame stack (1 for a state run)."""
    _, records, index = locate(Path(run_dir))  # refuses a directory without a checkpoint
    cfg = records[index].cfg
    env = driver.make_env(cfg)
    task = envs.make(cfg.env) if cfg.pixels else env
    if task.physics is None:
        raise ConfigError(f"'{cfg.env}' has no MJX physics to render (a Brax task): no video")
    frames = cfg.frames if cfg.pixels else 1
    return task, frames, env.spec.dt / frames


def draw(task, xs: np.ndarray, size: int, camera: int | str = 0) -> np.ndarray:
    """Render task states xs [M, n] at size×size: uint8 [M, size, size, 3]."""
    from envs import render  # here: the renderer imports MuJoCo's MJX (~1 s), which training does not need

    renderer = jax.jit(jax.vmap(render.make_renderer(task.physics, width=size, height=size, camera=camera)))
    pad = -len(xs) % _DRAW_BATCH
    padded = np.concatenate([xs, np.repeat(xs[-1:], pad, 0)]) if pad else xs
    out = [np.asarray(renderer(jnp.asarray(b))) for b in np.split(padded, len(padded) // _DRAW_BATCH)]
    return np.concatenate(out)[: len(xs)]


def write(frames: np.ndarray, out: str | Path, dt: float) -> tuple[int, float]:
    """Write frames [M, H, W, 3] uint8, `dt` seconds apart, as MP4 or GIF: (frames written, fps)."""
    out = check_out(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    every = max(1, math.ceil((1.0 / dt) / MAX_FPS))
    frames, fps = frames[::every], 1.0 / (dt * every)
    if out.suffix.lower() == ".gif":
        from PIL import Image

        first, *rest = (Image.fromarray(f) for f in frames)
        first.save(out, save_all=True, append_images=rest, duration=round(1000 / fps), loop=0)
    else:
        import imageio_ffmpeg

        height, width = frames.shape[1:3]
        writer = imageio_ffmpeg.write_frames(
            str(out), (width, height), fps=fps, codec="libx264", pix_fmt_out="yuv420p", macro_block_size=1
        )
        writer.send(None)  # start ffmpeg
        for frame in frames:
            writer.send(np.ascontiguousarray(frame))
        writer.close()
    return len(frames), fps


def make_video(
    run_dir: str | Path,
    out: str | Path,
    *,
    episodes: int = 1,
    size: int = 256,
    seed: int = 0,
    evaluation: dict | None = None,
) -> dict:
    """Render `episodes` greedy episodes of the run's last checkpoint into `out` (.mp4 or .gif).

    The episodes are those of `evaluate_run(run_dir, episodes, seed, record=True)`, or the first
    `episodes` of an `evaluation` already run with `record=True` (then nothing more runs). Bad
    arguments raise `ConfigError` before anything (more) compiles."""
    check_out(out)
    if size < 16:
        raise ConfigError(f"--size={size}; must be >= 16")
    if episodes < 1:
        raise ConfigError(f"--episodes={episodes}; must be >= 1")
    if evaluation is not None and "physics" not in evaluation:
        raise ConfigError("the evaluation recorded no physics states: run it with record=True")
    task, per_step, dt = renderable(run_dir)
    if evaluation is None:
        evaluation = evaluate.evaluate_run(run_dir, episodes, seed, record=True)
    xs = evaluation["physics"][:episodes]  # [N, T, F·n]: a pixel step's F task states in order
    frames = draw(task, xs.reshape(len(xs) * xs.shape[1] * per_step, -1), size)
    count, fps = write(frames, out, dt)
    info = {"path": str(out), "frames": count, "fps": fps, "episodes": len(xs), "size": size}
    return {**info, "returns": evaluation["returns"][:episodes]}


def describe(info: dict) -> str:
    """One line on what `make_video` wrote."""
    returns = ", ".join(f"{r:.1f}" for r in info["returns"])
    return (
        f"wrote {info['path']}: {info['episodes']} episode(s) (return {returns}), {info['frames']} frames of "
        f"{info['size']}×{info['size']} at {info['fps']:.0f} fps"
    )
