"""Tests of `envs.render`: pixels a hand calculation predicts, and masks against two references.

1. Known pixels: cartpole's pole, upright at angle 0, is a column above the cart at the column the
   pinhole formula gives for the cart's x, and moves with it; shapes, dtypes, determinism, velocity
   independence, vmap = loop = scan.
2. MuJoCo's own renderer (EGL, in a child process that loads only MuJoCo; skipped where EGL is
   missing): geom-id masks from its segmentation rendering, IoU per geom and of the foreground.
3. Always run, no OpenGL: silhouettes of points sampled densely on every visible geom's surface,
   placed by `mujoco.mj_forward` (not MJX), projected by the pinhole camera, nearest point per
   pixel; IoU against the ray-cast masks. Also `mjx.ray`'s geom ids per pixel; camera and light
   poses against `mj_forward`'s for every camera of the paper's six tasks and of a scene with every
   drawn geom type and camera mode; the floor's checker where MuJoCo lays its texture.

The masks are 64×64 (the default size) at 3 states per model, one compiled call per model.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import render
from envs.mjx_import import mjx
from envs.physics import Layout, Physics

TASKS = ("pendulum_swingup", "cartpole_swingup", "reacher_easy", "cheetah_run", "walker_walk", "hopper_stand")
SIZE = 64  # the masks' width and height
STATES = 3  # sampled states per model: qpos0, then two perturbed ones

# Every geom type the renderer draws, every camera mode, a texture, an rgba that overrides its
# material, and two geoms that must not be drawn (group 3; alpha 0) where they would hide others.
SCENE_XML = """
<mujoco>
  <visual><headlight ambient=".4 .4 .4" diffuse=".8 .8 .8"/></visual>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".1 .2 .3" rgb2=".2 .3 .4" width="64" height="64"/>
    <material name="grid" texture="grid" texrepeat="2 2" texuniform="true"/>
    <material name="red" rgba=".8 .2 .2 1"/>
  </asset>
  <worldbody>
    <light type="directional" dir="0 0 -1" pos="0 0 3"/>
    <geom name="floor" type="plane" size="2 2 .1" material="grid"/>
    <camera name="fixed" pos="2.2 -2.2 1.8" xyaxes="1 1 0 -.4 .4 1"/>
    <body name="a" pos="0 0 .5">
      <freejoint/>
      <geom name="box" type="box" size=".2 .15 .1" material="red" rgba=".2 .6 .2 1"/>
      <camera name="track" mode="track" pos="0 -2 1" xyaxes="1 0 0 0 .5 1"/>
    </body>
    <body name="b" pos=".6 .2 .4">
      <joint type="hinge" axis="0 1 0"/>
      <geom name="capsule" type="capsule" size=".08 .25" material="red"/>
      <geom name="ellipsoid" type="ellipsoid" size=".15 .1 .06" pos="0 .3 0" rgba=".2 .2 .8 1"/>
    </body>
    <body name="c" pos="-.6 .3 .4">
      <joint type="ball"/>
      <geom name="cylinder" type="cylinder" size=".1 .2" rgba=".8 .8 .2 1"/>
      <geom name="sphere" type="sphere" size=".12" pos="0 0 .35" rgba=".8 .4 .8 1"/>
      <geom name="hidden" type="sphere" size=".3" group="3"/>
      <geom name="clear" type="sphere" size=".3" pos=".45 0 0" rgba="1 1 1 0"/>
    </body>
    <camera name="com" mode="trackcom" pos="0 -3 1.2" xyaxes="1 0 0 0 .3 1"/>
    <camera name="target" mode="targetbody" target="b" pos="-2 -2 2"/>
  </worldbody>
</mujoco>
"""


@functools.cache
def scene_physics() -> Physics:
    mj_model = mujoco.MjModel.from_xml_string(SCENE_XML)
    make_data = lambda: mjx.make_data(mj_model, impl="jax")
    return Physics(
        mj_model=mj_model,
        mjx_model=mjx.put_model(mj_model, impl="jax"),
        layout=Layout.of(mj_model, make_data(), with_ctrl=False),
        n_substeps=1,
        make_data=make_data,
    )


def physics_of(name: str) -> Physics:
    return scene_physics() if name == "scene" else envs.make(name).physics


def sample_qpos(m: mujoco.MjModel, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(qpos [n, nq], mocap_pos [n, nmocap, 3]): qpos0, then hinges and slides ±0.3, free joints
    moved ±0.1 and turned at random, ball joints turned at random; mocap bodies moved ±0.1 in x, y."""
    rng = np.random.default_rng(seed)
    qpos = np.tile(m.qpos0, (n, 1))
    mocap = np.tile(
        m.body_pos[[int(np.nonzero(m.body_mocapid == i)[0][0]) for i in range(m.nmocap)]], (n, 1, 1)
    )
    for k in range(1, n):
        for j in range(m.njnt):
            a, kind = m.jnt_qposadr[j], m.jnt_type[j]
            if kind == mujoco.mjtJoint.mjJNT_FREE:
                qpos[k, a : a + 3] += rng.uniform(-0.1, 0.1, 3)
                a += 3
            if kind in (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_BALL):
                quat = rng.normal(size=4)
                qpos[k, a : a + 4] = quat / np.linalg.norm(quat)
            else:
                qpos[k, a] += rng.uniform(-0.3, 0.3)
        mocap[k, :, :2] += rng.uniform(-0.1, 0.1, (m.nmocap, 2))
    return qpos, mocap


def flat_states(physics: Physics, qpos: np.ndarray, mocap: np.ndarray) -> jax.Array:
    """[n, layout.size]: qpos and mocap_pos in their blocks, everything else 0."""
    blocks = {k: np.zeros((len(qpos), s)) for k, s in physics.layout.sizes.items()}
    blocks["qpos"], blocks["mocap_pos"] = qpos, mocap.reshape(len(qpos), -1)
    return jnp.asarray(np.concatenate(list(blocks.values()), axis=1), jnp.float32)


def mujoco_data(m: mujoco.MjModel, qpos: np.ndarray, mocap: np.ndarray) -> mujoco.MjData:
    d = mujoco.MjData(m)
    d.qpos[:], d.mocap_pos[:] = qpos, mocap
    mujoco.mj_forward(m, d)
    return d


class Case:
    """One model's sampled states and, from one compiled call, our masks and poses at them."""

    def __init__(self, name: str):
        self.name = name
        self.physics = physics = physics_of(name)
        self.m = m = physics.mj_model
        self.qpos, self.mocap = sample_qpos(m, STATES, seed=len(name))
        scene = render.make_scene(physics, width=SIZE, height=SIZE, camera=0)

        def frame(x):  # what make_renderer and make_segmenter compute, and the poses
            data = render.kinematics(physics, x, with_com=True)
            pose = render.pose(scene, data)
            hits = render.cast(scene, pose)
            img = render.shade(scene, pose, hits)
            return hits, pose, img, data.cam_xpos, data.cam_xmat, data.geom_xpos

        out = jax.jit(jax.vmap(frame))(flat_states(physics, self.qpos, self.mocap))
        self.scene, self.hits, self.pose = scene, *(jax.tree.map(np.asarray, o) for o in out[:2])
        self.seg = self.hits.geom
        self.rgb, self.cam_xpos, self.cam_xmat, self.geom_xpos = (np.asarray(a) for a in out[2:])
        self.data = [mujoco_data(m, q, p) for q, p in zip(self.qpos, self.mocap, strict=True)]


@functools.cache
def case(name: str) -> Case:
    return Case(name)


def visible(m: mujoco.MjModel) -> np.ndarray:
    """[ngeom] bool: MuJoCo's default geom groups 0-2, and a colour with alpha > 0."""
    default = np.all(np.isclose(m.geom_rgba, [0.5, 0.5, 0.5, 1.0]), axis=1) & (m.geom_matid >= 0)
    alpha = np.where(default, m.mat_rgba[np.maximum(m.geom_matid, 0), 3], m.geom_rgba[:, 3])
    return (m.geom_group <= 2) & (alpha > 0)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def mask_ious(m: mujoco.MjModel, ours: np.ndarray, ref: np.ndarray, min_pixels: int = 20):
    """(foreground IoU, {geom name: IoU}) of two geom-id images; the foreground is every non-plane
    geom; per geom only where the reference shows it on >= min_pixels pixels."""
    solid = np.nonzero(m.geom_type != mujoco.mjtGeom.mjGEOM_PLANE)[0]
    per_geom = {
        m.geom(g).name or str(g): iou(ours == g, ref == g) for g in solid if (ref == g).sum() >= min_pixels
    }
    return iou(np.isin(ours, solid), np.isin(ref, solid)), per_geom


# 1. Known pixels --------------------------------------------------------------------------------


@functools.cache
def cartpole():
    physics = envs.make("cartpole_swingup").physics
    return physics, jax.jit(render.make_renderer(physics)), jax.jit(render.make_segmenter(physics))


def cartpole_x(cart: float, angle: float, qvel=(0.0, 0.0)) -> jax.Array:
    return jnp.asarray([cart, angle, *qvel], jnp.float32)


def test_cartpole_pole_is_a_column_above_the_cart():
    physics, draw, segment = cartpole()
    assert render.camera_names(physics) == ["fixed", "lookatcart"]
    pole = mujoco.mj_name2id(physics.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "pole_1")
    sky = np.round(np.asarray(render.SKY) * 255)
    # Camera "fixed" at (0, -4, 1) looks along +y, fovy 45°: a point (x, 0, z) is at column
    # 32 + 32·x/(4·tan 22.5°) = 32 + 19.31·x and row 32 − 19.31·(z − 1) (pixel j's centre is j + ½).
    # The pole (capsule, r = 0.045, z from 1 to 2 above the cart) is 1.7 px wide, its top at row
    # 32 − 19.31·1.045 = 11.8; the cart's top face (z = 1.1, y = −0.15) hides it below row 30.
    for cart, column in ((0.0, 32.0), (0.5, 41.66), (-0.5, 22.34)):
        seg = np.asarray(segment(cartpole_x(cart, 0.0)))
        rows, cols = np.nonzero(seg == pole)
        assert abs(cols.mean() + 0.5 - column) <= 0.5 and len(set(cols)) in (1, 2), (cart, set(cols))
        assert rows.min() in (11, 12) and 28 <= rows.max() <= 30
        img = np.asarray(draw(cartpole_x(cart, 0.0)))
        r, g, b = img[rows, cols].T.astype(int)
        assert np.all((r > g) & (g > b)) and r.max() > 170  # the "self" material, (0.7, 0.5, 0.3), lit
        np.testing.assert_array_equal(img[5, cols], np.broadcast_to(sky, (len(cols), 3)))  # sky above
    # A positive hinge angle turns the pole about +y: its top moves to +x, i.e. right.
    rows, cols = np.nonzero(np.asarray(segment(cartpole_x(0.0, 0.4))) == pole)
    assert cols[rows == rows.min()].mean() > cols[rows == rows.max()].mean() + 4


def test_frames_follow_the_state_and_only_the_state():
    physics, draw, segment = cartpole()
    a, b = np.asarray(draw(cartpole_x(0.1, 0.2))), np.asarray(draw(cartpole_x(0.1, 0.2)))
    assert a.shape == (64, 64, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(
        a, np.asarray(draw(cartpole_x(0.1, 0.2, qvel=(3.0, -5.0))))
    )  # positions only
    assert (np.asarray(draw(cartpole_x(0.12, 0.2))) != a).any(axis=-1).sum() >= 4
    assert (np.asarray(draw(cartpole_x(0.1, 0.3))) != a).any(axis=-1).sum() >= 4
    assert segment(cartpole_x(0.0, 0.0)).dtype == jnp.int32


def test_sizes_cameras_and_errors():
    physics = envs.make("cartpole_swingup").physics
    wide = jax.jit(render.make_renderer(physics, width=24, height=10, camera="lookatcart"))(
        cartpole_x(0.0, 0.0)
    )
    assert wide.shape == (10, 24, 3) and wide.dtype == jnp.uint8
    assert [render.make_scene(physics, width=4, height=4, camera=c).camera for c in ("fixed", 1)] == [0, 1]
    with pytest.raises(ValueError, match="unknown camera 'nope'"):
        render.make_renderer(physics, camera="nope")
    with pytest.raises(ValueError, match="out of range"):
        render.make_renderer(physics, camera=2)
    with pytest.raises(ValueError, match="width and height"):
        render.make_renderer(physics, width=0)
    with pytest.raises(ValueError, match="no MJX physics"):
        render.make_renderer(None)


def test_vmap_equals_a_loop_and_a_scan():
    physics, one, _ = cartpole()
    draw = render.make_renderer(physics)
    xs = jnp.stack([cartpole_x(c, a) for c, a in ((0.0, 0.0), (0.3, 1.0), (-0.8, 3.0), (1.2, -2.0))])
    batched = np.asarray(jax.jit(jax.vmap(draw))(xs))
    np.testing.assert_array_equal(batched, np.stack([np.asarray(one(x)) for x in xs]))
    scanned = jax.jit(lambda xs: jax.lax.scan(lambda c, x: (c, draw(x)), 0, xs)[1])(xs)
    np.testing.assert_array_equal(batched, np.asarray(scanned))
    assert len({frame.tobytes() for frame in batched}) == 4


# 2. MuJoCo's renderer ---------------------------------------------------------------------------

# Run with MUJOCO_GL=egl; imports MuJoCo alone. argv: in.npz out.npz. Exit 77: no OpenGL context.
MUJOCO_CHILD = textwrap.dedent(
    """
    import sys
    import mujoco
    import numpy as np

    spec = dict(np.load(sys.argv[1]))
    out = {}
    for name in [str(n) for n in spec["names"]]:
        m = mujoco.MjModel.from_binary_path(str(spec["mjb_" + name]))
        try:
            r = mujoco.Renderer(m, int(spec["size"]), int(spec["size"]))
        except Exception as e:
            print(f"no OpenGL context: {e}")
            sys.exit(77)
        d = mujoco.MjData(m)
        segs, rgbs = [], []
        for qpos, mocap in zip(spec["qpos_" + name], spec["mocap_" + name]):
            d.qpos[:], d.mocap_pos[:] = qpos, mocap
            mujoco.mj_forward(m, d)
            r.enable_segmentation_rendering()
            r.update_scene(d, camera=0)
            seg = r.render()
            segs.append(np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1))
            r.disable_segmentation_rendering()
            r.update_scene(d, camera=0)
            rgbs.append(r.render())
        r.close()
        out["seg_" + name], out["rgb_" + name] = np.stack(segs), np.stack(rgbs)
    np.savez(sys.argv[2], **out)
    """
)


@pytest.fixture(scope="module")
def mujoco_frames(tmp_path_factory):
    """{name: (seg [STATES, SIZE, SIZE], rgb [STATES, SIZE, SIZE, 3])} from MuJoCo's renderer."""
    tmp = tmp_path_factory.mktemp("mujoco")
    names = (*TASKS, "scene")
    spec = {"names": np.array(names), "size": SIZE}
    for name in names:
        c = case(name)
        mujoco.mj_saveModel(c.m, str(tmp / f"{name}.mjb"), None)
        spec |= {f"mjb_{name}": str(tmp / f"{name}.mjb"), f"qpos_{name}": c.qpos, f"mocap_{name}": c.mocap}
    np.savez(tmp / "in.npz", **spec)
    env = {**os.environ, "MUJOCO_GL": "egl"}
    argv = [sys.executable, "-c", MUJOCO_CHILD, str(tmp / "in.npz"), str(tmp / "out.npz")]
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
    if proc.returncode == 77:
        pytest.skip(f"MuJoCo's renderer needs EGL here: {proc.stdout.strip()[-300:]}")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = np.load(tmp / "out.npz")
    return {name: (out[f"seg_{name}"], out[f"rgb_{name}"]) for name in names}


@pytest.mark.parametrize("name", (*TASKS, "scene"))
def test_masks_match_mujocos_renderer(name, mujoco_frames):
    c = case(name)
    ref_seg, ref_rgb = mujoco_frames[name]
    for i in range(STATES):
        foreground, per_geom = mask_ious(c.m, c.seg[i], ref_seg[i])
        assert foreground >= 0.95, (name, i, foreground)
        assert min(per_geom.values()) >= 0.9, (name, i, per_geom)
    # Colours where both see the same solid geom: near MuJoCo's, which adds specular highlights
    # (its floor's reflections are not on these pixels). A light missing or doubled is off by 30+.
    same = (c.seg == ref_seg) & np.isin(c.seg, np.nonzero(c.m.geom_type != mujoco.mjtGeom.mjGEOM_PLANE)[0])
    assert np.median(np.abs(c.rgb[same].astype(int) - ref_rgb[same]), axis=0).max() <= 20, name
    if name == "scene":  # nothing hidden or clear is drawn, nor shown by MuJoCo
        hidden = [mujoco.mj_name2id(c.m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in ("hidden", "clear")]
        assert not np.isin(c.seg, hidden).any() and not np.isin(ref_seg, hidden).any()


# 3. Without OpenGL ------------------------------------------------------------------------------


def fibonacci_sphere(n: int) -> np.ndarray:
    """[n, 3] near-uniform unit vectors."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i
    return np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)


def surface_points(geom_type: int, size: np.ndarray, spacing: float) -> np.ndarray:
    """[N, 3] points about `spacing` apart covering a geom's surface, in its frame."""
    count = lambda area: max(int(np.ceil(area / spacing**2)), 8)
    r, half = size[0], size[1]

    def side(z0, z1):  # the round side of a cylinder between heights z0 and z1
        theta, z = np.meshgrid(
            np.linspace(0, 2 * np.pi, max(int(2 * np.pi * r / spacing), 8), endpoint=False),
            np.linspace(z0, z1, max(int((z1 - z0) / spacing), 2)),
        )
        return np.stack([r * np.cos(theta), r * np.sin(theta), z], axis=-1).reshape(-1, 3)

    if geom_type == render.SPHERE:
        return r * fibonacci_sphere(count(4 * np.pi * r * r))
    if geom_type == render.ELLIPSOID:
        return size * fibonacci_sphere(count(4 * np.pi * np.max(size) ** 2))
    if geom_type == render.CAPSULE:
        ball = r * fibonacci_sphere(count(4 * np.pi * r * r))
        return np.concatenate([side(-half, half), ball + np.where(ball[:, 2:] >= 0, 1, -1) * [0, 0, half]])
    if geom_type == render.CYLINDER:
        n = count(np.pi * r * r)
        rho, phi = r * np.sqrt((np.arange(n) + 0.5) / n), np.pi * (1 + 5**0.5) * np.arange(n)
        disc = np.stack([rho * np.cos(phi), rho * np.sin(phi), np.full(n, half)], axis=1)
        return np.concatenate([side(-half, half), disc, disc * [1, 1, -1]])
    if geom_type == render.BOX:
        faces = []
        for axis in range(3):
            a, b = [i for i in range(3) if i != axis]
            u, v = np.meshgrid(
                *(np.linspace(-size[i], size[i], max(int(2 * size[i] / spacing), 2)) for i in (a, b))
            )
            for sign in (-1, 1):
                face = np.zeros((u.size, 3))
                face[:, a], face[:, b], face[:, axis] = u.ravel(), v.ravel(), sign * size[axis]
                faces.append(face)
        return np.concatenate(faces)
    raise ValueError(geom_type)


def silhouettes(m: mujoco.MjModel, d: mujoco.MjData, size: int, radius: float = 0.15) -> np.ndarray:
    """int32 [size, size]: the solid geom nearest the eye among the surface points that project
    within `radius` pixels of each pixel's centre (-1: none), hidden behind the front face of any
    visible plane that the line of sight crosses within its extent."""
    cam = 0
    eye, cam_mat = d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3)
    tan = np.tan(np.deg2rad(m.cam_fovy[cam]) / 2)
    znear, zfar = m.vis.map.znear * m.stat.extent, m.vis.map.zfar * m.stat.extent
    shown = visible(m)
    planes = np.nonzero(shown & (m.geom_type == render.PLANE))[0]
    ids, depths, pixels = [], [], []
    for g in np.nonzero(shown & (m.geom_type != render.PLANE))[0]:
        pos, rot, kind = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_type[g]
        coarse = pos + surface_points(kind, m.geom_size[g], np.max(m.geom_size[g]) / 10) @ rot.T
        near = max(np.min(-((coarse - eye) @ cam_mat)[:, 2]), 0.1)
        pixel = -((pos - eye) @ cam_mat)[2] * 2 * tan / size  # a pixel's width at the geom, metres
        # Shrunk by the splat's radius, whose reach would otherwise widen every silhouette by it.
        shrunk = np.maximum(m.geom_size[g] - radius * pixel, 0.1 * m.geom_size[g])
        if kind == render.CAPSULE:
            shrunk[1] = m.geom_size[g, 1]
        spacing = radius / 2 * near * 2 * tan / size  # half the radius, in metres, at the geom's nearest
        points = pos + surface_points(kind, shrunk, spacing) @ rot.T
        q = (points - eye) @ cam_mat  # camera frame
        depth = -q[:, 2]
        col = (q[:, 0] / depth / tan + 1) / 2 * size
        row = (1 - q[:, 1] / depth / tan) / 2 * size
        keep = (depth >= znear) & (depth <= zfar) & (col >= 0) & (col < size) & (row >= 0) & (row < size)
        keep &= np.hypot(col % 1 - 0.5, row % 1 - 0.5) <= radius
        for p in planes:  # the line of sight crosses a plane's front face within its extent
            p_pos, p_rot, extent = d.geom_xpos[p], d.geom_xmat[p].reshape(3, 3), m.geom_size[p, :2]
            e, t = (eye - p_pos) @ p_rot, (points - p_pos) @ p_rot
            s = e[2] / np.where(e[2] - t[:, 2] != 0, e[2] - t[:, 2], 1.0)
            cross = e[:2] + s[:, None] * (t[:, :2] - e[:2])
            inside = np.all((extent <= 0) | (np.abs(cross) <= extent), axis=1)
            keep &= ~((e[2] > 0) & (t[:, 2] < 0) & inside)
        ids.append(np.full(keep.sum(), g))
        depths.append(depth[keep])
        pixels.append(row[keep].astype(int) * size + col[keep].astype(int))
    ids, depths, pixels = np.concatenate(ids), np.concatenate(depths), np.concatenate(pixels)
    order = np.lexsort((depths, pixels))
    first = np.r_[True, pixels[order][1:] != pixels[order][:-1]]
    out = np.full(size * size, -1, np.int32)
    out[pixels[order][first]] = ids[order][first]
    return out.reshape(size, size)


@pytest.mark.parametrize("name", (*TASKS, "scene"))
def test_masks_match_projected_surface_points(name):
    c = case(name)
    solid = np.nonzero(c.m.geom_type != render.PLANE)[0]
    for i in range(STATES):
        ours = np.where(np.isin(c.seg[i], solid), c.seg[i], -1)
        foreground, per_geom = mask_ious(c.m, ours, silhouettes(c.m, c.data[i], SIZE))
        assert foreground >= 0.9, (name, i, foreground)
        assert min(per_geom.values()) >= 0.85, (name, i, per_geom)


@pytest.mark.parametrize("name", (*TASKS, "scene"))
def test_poses_match_mj_forward(name):
    """Camera poses for every camera mode, geom positions and the light, as the renderer has them."""
    c = case(name)
    for i, d in enumerate(c.data):
        np.testing.assert_allclose(c.cam_xpos[i], d.cam_xpos, atol=2e-5, err_msg=name)
        np.testing.assert_allclose(c.cam_xmat[i].reshape(-1, 9), d.cam_xmat, atol=2e-5, err_msg=name)
        np.testing.assert_allclose(c.geom_xpos[i], d.geom_xpos, atol=2e-5, err_msg=name)
        light = int(np.nonzero(c.m.light_active)[0][0])  # the one the renderer lights with
        np.testing.assert_allclose(c.pose.light_pos[i], d.light_xpos[light], atol=2e-5, err_msg=name)
        np.testing.assert_allclose(c.pose.light_dir[i], d.light_xdir[light], atol=2e-5, err_msg=name)
    assert name != "scene" or sorted(c.m.cam_mode) == [0, 1, 2, 3]


def test_floor_is_mujocos_checker():
    """The scene's floor (size 2, texrepeat 2, texuniform): squares of 1/2 m counted from the
    corner (−2, +2), as MuJoCo lays the texture (checked against its renderer once); the first
    tone, rgb1 = (.1, .2, .3), where the squares' indices sum to an even number, else rgb2."""
    c = case("scene")
    floor = c.scene.groups[0]
    assert floor.type == render.PLANE and floor.ids.tolist() == [0]
    np.testing.assert_allclose(floor.square, [[0.5, 0.5]])
    np.testing.assert_allclose(floor.rgb[0], [[0.1, 0.2, 0.3], [0.2, 0.3, 0.4]], atol=0.5 / 255)
    for i in range(STATES):
        on = c.seg[i] == 0
        view = (
            c.scene.u[None, :, None] * c.cam_xmat[i, 0, :, 0]
            + c.scene.v[:, None, None] * c.cam_xmat[i, 0, :, 1]
        )
        depth = np.where(on, c.hits.depth[i], 0.0)[..., None]
        point = c.cam_xpos[i, 0] + depth * (view - c.cam_xmat[i, 0, :, 2])
        sx, sy = (point[..., 0] + 2) / 0.5, (2 - point[..., 1]) / 0.5
        clear = on & (np.abs(sx - np.round(sx)) > 1e-3) & (np.abs(sy - np.round(sy)) > 1e-3)
        odd = (np.floor(sx) + np.floor(sy)) % 2 == 1
        expected = np.where(odd[..., None], floor.rgb[0, 1], floor.rgb[0, 0])
        np.testing.assert_allclose(c.hits.rgb[i][clear], expected[clear], atol=1e-6)
        assert clear.sum() > 200 and 0.2 < odd[clear].mean() < 0.8


def test_ids_match_mjx_ray():
    """`mjx.ray` through each pixel's centre sees the geom we do (it has no cylinders)."""
    c = case("scene")
    scene = render.make_scene(c.physics, width=SIZE, height=SIZE, camera=0)
    groups = tuple(g in render.VISIBLE_GROUPS for g in range(mujoco.mjNGROUP))
    rays = np.stack(np.broadcast_arrays(scene.u[None, :], scene.v[:, None], -1.0), axis=-1).reshape(-1, 3)

    def ray_ids(x):
        data = render.kinematics(c.physics, x)
        vecs = jnp.asarray(rays) @ data.cam_xmat[0].T
        return jax.vmap(lambda v: mjx.ray(c.physics.mjx_model, data, data.cam_xpos[0], v, groups)[1])(vecs)

    ids = np.asarray(jax.jit(jax.vmap(ray_ids))(flat_states(c.physics, c.qpos, c.mocap))).reshape(c.seg.shape)
    cylinder = mujoco.mj_name2id(c.m, mujoco.mjtObj.mjOBJ_GEOM, "cylinder")
    compared = c.seg != cylinder
    assert (c.seg[compared] == ids[compared]).mean() >= 0.995
    assert len(np.unique(c.seg)) >= 6  # floor, sky and most solids are in view
