"""Renderer throughput: frames/s of `jax.vmap` over `envs.render`'s pixels, per num_envs.

Rows (``--variants``, a comma list):

- ``render``: `render.make_renderer` — kinematics, ray casting and shading, uint8 RGB out;
- ``segment``: `render.make_segmenter` — the same rays' hit test alone (geom id per pixel);
- ``mjx_ray``: the same hit test through `jax.vmap(mjx.ray)` over the pixels' rays (groups 0-2,
  no clip planes), the alternative `envs.render` was measured against.

Every row times one jitted call on ``num_envs`` states (qpos0 plus uniform noise of ±0.3 on each
hinge and slide, seeded; mocap bodies at their model positions): the median of ``--repeats``
timed calls after a warm-up call, with the compile time separate. ``frames_per_s`` is num_envs
over that median. ``--tiny`` runs CPU sizes (8 and 16 states, 32×32, 2 repeats).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from experiments.bench.common import Rows
from experiments.bench.compile_time import configure_xla
from experiments.bench.ddpg_fast import timed

VARIANTS = ("render", "segment", "mjx_ray")


def random_states(physics, n: int, seed: int, scale: float = 0.3) -> np.ndarray:
    """[n, physics.layout.size] float32: qpos0 plus U(-scale, scale) on hinge and slide joints,
    velocities zero, mocap bodies at their model positions."""
    m, layout = physics.mj_model, physics.layout
    rng = np.random.default_rng(seed)
    scalar = np.zeros(m.nq, bool)
    for j in range(m.njnt):
        if m.jnt_type[j] in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            scalar[m.jnt_qposadr[j]] = True
    blocks = {k: np.zeros((n, size)) for k, size in layout.sizes.items()}
    blocks["qpos"] = m.qpos0 + scalar * rng.uniform(-scale, scale, (n, m.nq))
    if layout.nmocap:
        bodies = [int(np.nonzero(m.body_mocapid == i)[0][0]) for i in range(m.nmocap)]
        blocks["mocap_pos"][:] = m.body_pos[bodies].reshape(-1)
    return np.concatenate(list(blocks.values()), axis=1).astype(np.float32)


def make_mjx_ray_segmenter(physics, *, width: int, height: int, camera=0):
    """`segment(x) -> int32 [height, width]` with `mjx.ray` per pixel (the renderer's rays)."""
    from envs import render
    from envs.mjx_import import mjx

    scene = render.make_scene(physics, width=width, height=height, camera=camera)
    groups = tuple(g in render.VISIBLE_GROUPS for g in range(mujoco.mjNGROUP))
    rays = np.stack(np.broadcast_arrays(scene.u[None, :], scene.v[:, None], -1.0), axis=-1)  # [H, W, 3]

    def segment(x):
        data = render.kinematics(physics, x, with_com=scene.with_com)
        eye, cam_mat = data.cam_xpos[scene.camera], data.cam_xmat[scene.camera]
        vecs = jnp.asarray(rays, eye.dtype).reshape(-1, 3) @ cam_mat.T
        _, ids = jax.vmap(lambda vec: mjx.ray(physics.mjx_model, data, eye, vec, groups))(vecs)
        return ids.reshape(height, width).astype(jnp.int32)

    return segment


def make_fn(variant: str, physics, size: int, camera):
    from envs import render

    factory = {
        "render": render.make_renderer,
        "segment": render.make_segmenter,
        "mjx_ray": make_mjx_ray_segmenter,
    }[variant]
    return jax.vmap(factory(physics, width=size, height=size, camera=camera))


def table(rows: list[dict]) -> str:
    lines = [f"{'variant':<10} {'num_envs':>8} {'frames/s':>12} {'ms/frame':>9} {'compile s':>9}"]
    for r in rows:
        lines.append(
            f"{r['variant']:<10} {r['num_envs']:>8} {r['frames_per_s']:>12.1f} "
            f"{1e3 / r['frames_per_s']:>9.3f} {r['compile_s']:>9.2f}"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="cheetah_run")
    p.add_argument("--envs", default="128,256,512,1024", help="comma list of num_envs")
    p.add_argument("--size", type=int, default=64, help="image width = height, pixels")
    p.add_argument("--camera", default="0", help="camera index or name")
    p.add_argument("--variants", default="render", help=f"comma list of {', '.join(VARIANTS)}")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test sizes")
    args = p.parse_args(argv)
    if args.tiny:
        args.envs, args.size, args.repeats = "8,16", 32, 2
    variants = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        p.error(f"unknown variant(s) {unknown}; allowed: {', '.join(VARIANTS)}")
    counts = [int(n) for n in args.envs.split(",") if n]
    camera = int(args.camera) if args.camera.lstrip("-").isdigit() else args.camera
    configure_xla()  # the flags `ddpg-jax` runs with, before JAX's first computation

    import envs

    physics = envs.make(args.env).physics
    meta = {
        "figure": "render",
        "env": args.env,
        "size": args.size,
        "camera": camera,
        "device": str(jax.devices()[0].device_kind),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
    }
    rows = Rows(args.json, meta)
    for variant in variants:
        fn = make_fn(variant, physics, args.size, camera)
        for n in counts:
            xs = jnp.asarray(random_states(physics, n, seed=n))
            compile_s, run_s = timed(fn, xs, repeats=args.repeats)
            rows.emit(
                {
                    "variant": variant,
                    "num_envs": n,
                    "frames_per_s": n / run_s,
                    "run_s": run_s,
                    "compile_s": compile_s,
                }
            )
    print(table(rows.rows))
    print(json.dumps(meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
