"""Pixels from a flat MJX state: analytic ray casting of the model's primitive geoms, in JAX.

    r = make_renderer(env.physics, width=64, height=64, camera=0)
    img = r(x)                        # x [n] (`physics.layout`) -> uint8 [height, width, 3]
    imgs = jax.vmap(r)(xs)            # jit-, vmap- and scan-able, on CPU and GPU

From x only what drawing needs is computed: `mjx.kinematics` (geom poses), `mjx.com_pos` where the
camera or the light tracks a subtree's centre of mass, and `mjx.camlight` (camera poses, equal to
MuJoCo's for fixed, track, trackcom and target cameras) — not a full `mjx.forward`.

The camera is a pinhole with the model's `cam_fovy`, in MuJoCo's convention: it looks along −z of
`cam_xmat`, y is up, pixel centres sit at half-integers, row 0 is the top. The ray through pixel
(i, j) has camera-frame direction (u_j, v_i, −1), left unnormalised so that its parameter t is the
depth along the view axis and MuJoCo's clip planes are t ∈ [znear, zfar] (`vis.map` × extent).

Geom types are static in the model, so the visible geoms are grouped by type once, in Python, and
each group's ray test is one vectorised closed form over [geoms, pixels]: sphere and ellipsoid a
quadratic; capsule its side, else the end sphere on the side where the ray enters its cylinder;
cylinder its side and two discs; box three slabs; plane its front face, finite where size[0],
size[1] > 0. The nearest hit wins, through a running `where` over the geoms. This hit test is
faster than `jax.vmap(mjx.ray)` over the pixels, which maps the ray into every geom's frame per
pixel: cheetah_run at 64×64 on the 2-core CPU (the trainer's XLA flags), 0.16 ms a frame against
2.0 ms for 16 states (0.22 against 0.79 for 8), and 0.46 ms for the whole picture
(`experiments/bench/render.py --variants render,segment,mjx_ray`). `mjx.ray` has no cylinders.

What is drawn follows MuJoCo's defaults: geom groups 0-2, and geoms whose colour has alpha > 0.
A geom's colour is its `rgba` where that differs from MuJoCo's default (0.5, 0.5, 0.5, 1), else its
material's (MuJoCo's rule). Planes are a two-tone checker, a cue of motion like DM Control's grid
floors: the tones are the material's 2D texture's texels at (¼, ¼) and (¼, ¾) (DM Control's
`builtin="checker"`), else rgb and 0.8·rgb, laid out as MuJoCo maps the texture. Shading is
ambient plus Lambert from the headlight (`vis.headlight`, along the view axis) and from the
model's first active light (spot cone and exponent, directional or point; no attenuation,
shadows, specular or reflections): on the pixels of the bodies, MuJoCo's renderer (which adds
specular highlights) differs by a median of at most 13 levels of 255. The background is one sky
colour.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.mjx_import import mjx
from envs.physics import Physics

VISIBLE_GROUPS = (0, 1, 2)  # mjvOption.geomgroup's default
SKY = (0.26, 0.4, 0.52)  # background rgb in [0, 1]: DM Control's skybox near the horizon
DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)  # MuJoCo's default geom rgba, under which the material shows

_G, _C = mujoco.mjtGeom, mujoco.mjtCamLight
PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX = (
    int(_G.mjGEOM_PLANE),
    int(_G.mjGEOM_SPHERE),
    int(_G.mjGEOM_CAPSULE),
    int(_G.mjGEOM_ELLIPSOID),
    int(_G.mjGEOM_CYLINDER),
    int(_G.mjGEOM_BOX),
)
TYPES = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX)
TRACK, TRACKCOM = int(_C.mjCAMLIGHT_TRACK), int(_C.mjCAMLIGHT_TRACKCOM)
TARGETBODY, TARGETBODYCOM = int(_C.mjCAMLIGHT_TARGETBODY), int(_C.mjCAMLIGHT_TARGETBODYCOM)
SPOT, DIRECTIONAL = int(mujoco.mjtLightType.mjLIGHT_SPOT), int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)


class Group(NamedTuple):
    """The visible geoms of one type (static, NumPy)."""

    type: int  # mjtGeom
    ids: np.ndarray  # [k] int32 geom ids
    size: np.ndarray  # [k, 3] geom_size
    rgb: np.ndarray  # [k, 2, 3] colour; planes: the checker's two tones (others: the same twice)
    square: np.ndarray  # [k, 2] planes: checker square along plane x, y in metres (others: 1)


class Light(NamedTuple):
    """The model's first active light (static, NumPy); `diffuse` and `ambient` are 0 without one."""

    body: int
    mode: int  # mjtCamLight
    type: int  # mjtLightType
    pos: np.ndarray  # [3] light_pos, body frame
    dir: np.ndarray  # [3] light_dir, body frame
    pos0: np.ndarray  # [3] light_pos0: offset from the body, world frame (track)
    poscom0: np.ndarray  # [3] light_poscom0: offset from the subtree COM, world frame (trackcom)
    dir0: np.ndarray  # [3] light_dir0, world frame
    target: int  # light_targetbodyid
    ambient: np.ndarray  # [3]
    diffuse: np.ndarray  # [3]
    cos_cutoff: float  # spot lights: cos(light_cutoff)
    exponent: float  # spot lights: the cone's falloff, cos^exponent


class Scene(NamedTuple):
    """Everything static about drawing one model from one camera."""

    groups: tuple[Group, ...]
    camera: int
    light: Light
    ambient: np.ndarray  # [3] headlight + light ambient
    headlight: np.ndarray  # [3] headlight diffuse (0 when it is off)
    u: np.ndarray  # [W] camera-frame x of pixel columns at depth 1
    v: np.ndarray  # [H] camera-frame y of pixel rows at depth 1, row 0 at the top
    znear: float
    zfar: float
    with_com: bool  # whether the camera or the light needs `mjx.com_pos`


class Hits(NamedTuple):
    """The nearest visible surface along each pixel's ray."""

    depth: jax.Array  # [H, W] t, the depth along the view axis; inf where the ray hits nothing
    geom: jax.Array  # [H, W] int32 geom id; -1 where the ray hits nothing
    rgb: jax.Array  # [H, W, 3] unshaded colour at the hit
    normal: jax.Array  # [H, W, 3] unit world-frame normal at the hit


def camera_names(physics: Physics) -> list[str]:
    """The model's camera names in id order ("" for an unnamed one); `camera=i` picks the i-th."""
    m = physics.mj_model
    return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) or "" for i in range(m.ncam)]


def camera_id(physics: Physics, camera: int | str) -> int:
    """A camera index or name -> its id; raises `ValueError` naming the cameras there are."""
    names = camera_names(physics)
    if isinstance(camera, str):
        if camera not in names:
            raise ValueError(f"unknown camera {camera!r}; the model has {names}")
        return names.index(camera)
    if not 0 <= int(camera) < len(names):
        raise ValueError(f"camera index {camera} out of range; the model has {len(names)}: {names}")
    return int(camera)


def make_scene(physics: Physics, *, width: int, height: int, camera: int | str) -> Scene:
    """The static part of drawing: visible geoms grouped by type, the pixels' rays, clip planes, light.

    Raises:
        ValueError: a bad size or camera, or no physics (a Brax env).
        NotImplementedError: a visible geom of another type (mesh, height field, SDF), or an
            orthographic or sensor-sized camera.
    """
    if physics is None:
        raise ValueError("this task has no MJX physics (a Brax env): nothing to render")
    if width < 1 or height < 1:
        raise ValueError(f"width and height must be >= 1, got {width}x{height}")
    m = physics.mj_model
    cam = camera_id(physics, camera)
    if m.cam_projection[cam] != mujoco.mjtProjection.mjPROJ_PERSPECTIVE or np.any(m.cam_sensorsize[cam]):
        raise NotImplementedError(f"camera {cam} is not a perspective camera given by fovy")
    rgba = _geom_rgba(m)
    visible = np.isin(m.geom_group, VISIBLE_GROUPS) & (rgba[:, 3] > 0)
    unsupported = sorted({_G(int(t)).name for t in m.geom_type[visible] if t not in TYPES})
    if unsupported:
        raise NotImplementedError(f"the renderer draws {[_G(t).name for t in TYPES]}, not {unsupported}")
    groups = []
    for geom_type in TYPES:
        (ids,) = np.nonzero(visible & (m.geom_type == geom_type))
        if ids.size:
            rgb = np.repeat(rgba[ids, None, :3], 2, axis=1)
            square = np.ones((ids.size, 2), np.float32)
            if geom_type == PLANE:
                rgb, square = _checker(m, ids, rgba[ids, :3])
            size = m.geom_size[ids].astype(np.float32)
            groups.append(Group(geom_type, ids.astype(np.int32), size, rgb, square))
    light = _first_light(m)
    on = float(m.vis.headlight.active != 0)
    half = np.tan(np.deg2rad(m.cam_fovy[cam]) / 2)
    return Scene(
        groups=tuple(groups),
        camera=cam,
        light=light,
        ambient=(on * np.asarray(m.vis.headlight.ambient) + light.ambient).astype(np.float32),
        headlight=(on * np.asarray(m.vis.headlight.diffuse)).astype(np.float32),
        u=((2 * (np.arange(width) + 0.5) / width - 1) * half * width / height).astype(np.float32),
        v=((1 - 2 * (np.arange(height) + 0.5) / height) * half).astype(np.float32),
        znear=float(m.vis.map.znear * m.stat.extent),
        zfar=float(m.vis.map.zfar * m.stat.extent),
        with_com=bool({int(m.cam_mode[cam]), light.mode} & {TRACKCOM, TARGETBODYCOM}),
    )


def _geom_rgba(m: mujoco.MjModel) -> np.ndarray:
    """[ngeom, 4]: geom_rgba where it is set (not MuJoCo's default), else the material's rgba."""
    rgba = m.geom_rgba.astype(np.float32)
    use_material = (m.geom_matid >= 0) & np.all(np.isclose(rgba, DEFAULT_RGBA), axis=1)
    return np.where(use_material[:, None], m.mat_rgba[np.maximum(m.geom_matid, 0)], rgba).astype(np.float32)


def _checker(m: mujoco.MjModel, ids: np.ndarray, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planes' checker: (tones [k, 2, 3], square [k, 2] metres) from their materials' 2D textures.

    As MuJoCo lays a 2D texture on a plane (checked against its renderer): a square is
    1/texrepeat metres with `texuniform`, else size/texrepeat (the texture, 2×2 squares, spans
    the plane texrepeat times); squares count from the corner (−size[0], +size[1]).
    """
    tones = np.stack([rgb, 0.8 * rgb], axis=1)
    square = np.ones((ids.size, 2))
    for i, g in enumerate(ids):
        mat = m.geom_matid[g]
        if mat < 0:
            continue
        repeat = np.where(m.mat_texrepeat[mat] > 0, m.mat_texrepeat[mat], 1.0)
        size = m.geom_size[g, :2]
        square[i] = 1.0 / repeat if m.mat_texuniform[mat] or np.any(size <= 0) else size / repeat
        tex = m.mat_texid[mat, mujoco.mjtTextureRole.mjTEXROLE_RGB]
        if tex >= 0 and m.tex_type[tex] == mujoco.mjtTexture.mjTEXTURE_2D:
            h, w, c = m.tex_height[tex], m.tex_width[tex], m.tex_nchannel[tex]
            texels = m.tex_data[m.tex_adr[tex] : m.tex_adr[tex] + h * w * c].reshape(h, w, c)
            tones[i] = texels[[h // 4, h // 4], [w // 4, 3 * w // 4], :3] / 255.0 * rgb[i]
    return tones.astype(np.float32), square.astype(np.float32)


def _first_light(m: mujoco.MjModel) -> Light:
    """The first active light, or an unlit stand-in."""
    (active,) = np.nonzero(m.light_active)
    if active.size == 0:
        zero = np.zeros(3, np.float32)
        return Light(0, 0, DIRECTIONAL, zero, zero, zero, zero, zero, -1, zero, zero, 0.0, 0.0)
    i = int(active[0])
    f32 = lambda a: np.asarray(a, np.float32)
    return Light(
        body=int(m.light_bodyid[i]),
        mode=int(m.light_mode[i]),
        type=int(m.light_type[i]),
        pos=f32(m.light_pos[i]),
        dir=f32(m.light_dir[i]),
        pos0=f32(m.light_pos0[i]),
        poscom0=f32(m.light_poscom0[i]),
        dir0=f32(m.light_dir0[i]),
        target=int(m.light_targetbodyid[i]),
        ambient=f32(m.light_ambient[i]),
        diffuse=f32(m.light_diffuse[i]),
        cos_cutoff=float(np.cos(np.deg2rad(m.light_cutoff[i]))),
        exponent=float(m.light_exponent[i]),
    )


# Kinematics ----------------------------------------------------------------------------------------


def kinematics(physics: Physics, x: jax.Array, *, with_com: bool = True) -> mjx.Data:
    """What drawing needs from x [n]: body and geom poses, subtree COMs (with_com), camera poses."""
    data = mjx.kinematics(physics.mjx_model, physics.data(x))
    if with_com:
        data = mjx.com_pos(physics.mjx_model, data)
    return mjx.camlight(physics.mjx_model, data)


class Pose(NamedTuple):
    """Where things are, for one frame (float32): all that ray casting and shading read of x."""

    eye: jax.Array  # [3] the camera's position
    cam_mat: jax.Array  # [3, 3] the camera's axes (columns: right, up, back)
    geom_xpos: jax.Array  # [ngeom, 3]
    geom_xmat: jax.Array  # [ngeom, 3, 3]
    light_pos: jax.Array  # [3]
    light_dir: jax.Array  # [3] unit


def pose(scene: Scene, data: mjx.Data) -> Pose:
    """The scene's camera, geoms and light in `kinematics`' data."""
    light_pos, light_dir = _light_pose(scene.light, data)
    f32 = lambda a: a.astype(jnp.float32)
    return Pose(
        f32(data.cam_xpos[scene.camera]),
        f32(data.cam_xmat[scene.camera]),
        f32(data.geom_xpos),
        f32(data.geom_xmat),
        light_pos,
        light_dir,
    )


def _light_pose(light: Light, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """The light's world position [3] and unit direction [3], placed as `mj_camlight` places it."""
    b = light.body
    if light.mode == TRACK:
        pos, direction = data.xpos[b] + light.pos0, jnp.asarray(light.dir0)
    elif light.mode == TRACKCOM:
        pos, direction = data.subtree_com[b] + light.poscom0, jnp.asarray(light.dir0)
    else:
        pos, direction = data.xpos[b] + data.xmat[b] @ light.pos, data.xmat[b] @ light.dir
    if light.mode in (TARGETBODY, TARGETBODYCOM) and light.target >= 0:
        at = data.subtree_com if light.mode == TARGETBODYCOM else data.xpos
        direction = at[light.target] - pos
    return pos.astype(jnp.float32), _unit(direction.astype(jnp.float32))


# Ray-geom tests: o [..., 3] origin, d [..., 3] direction in the geom's frame, size [..., 3],
# lo the near clip -> t [...], the first front-face hit at or beyond lo, inf where there is none.
# Sums over the last axis are spelled out: elementwise, XLA fuses them; a reduce over 3 it does
# not, and the hit tests ran 4× slower on a CPU with `jnp.sum`.


def _dot(a: jax.Array, b: jax.Array) -> jax.Array:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _unit(v: jax.Array) -> jax.Array:
    return v * jax.lax.rsqrt(jnp.maximum(_dot(v, v), 1e-24))[..., None]


def _first_root(a, b, c, lo):
    """The smaller root of a·t² + 2b·t + c = 0 where it is real and >= lo, else inf."""
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(a, 1e-30)
    return jnp.where((disc >= 0) & (a > 0) & (t >= lo), t, jnp.inf)


def _sphere_t(o, d, r, lo):
    """|o + t·d| = r."""
    return _first_root(_dot(d, d), _dot(o, d), _dot(o, o) - r * r, lo)


def _side_t(o, d, r, half, lo):
    """The round side of a cylinder: x² + y² = r², |z| <= half."""
    ox, oy, dx, dy = o[..., 0], o[..., 1], d[..., 0], d[..., 1]
    t = _first_root(dx * dx + dy * dy, ox * dx + oy * dy, ox * ox + oy * oy - r * r, lo)
    return jnp.where(jnp.abs(o[..., 2] + t * d[..., 2]) <= half, t, jnp.inf)


def _hit_plane(o, d, size, lo):
    down = d[..., 2] < 0  # only the front face (+z) is drawn, as MuJoCo does
    t = -o[..., 2] / jnp.where(down, d[..., 2], -1.0)
    inside = [(size[..., i] <= 0) | (jnp.abs(o[..., i] + t * d[..., i]) <= size[..., i]) for i in (0, 1)]
    return jnp.where(down & (t >= lo) & inside[0] & inside[1], t, jnp.inf)


def _hit_sphere(o, d, size, lo):
    return _sphere_t(o, d, size[..., 0], lo)


def _hit_capsule(o, d, size, lo):
    """Where the ray enters the infinite cylinder decides (Quilez): between the ends it is the
    side; beyond one, the first hit if any is on that end's sphere; a miss misses the capsule."""
    r, half = size[..., 0], size[..., 1]
    ox, oy, dx, dy = o[..., 0], o[..., 1], d[..., 0], d[..., 1]
    a, b, c = dx * dx + dy * dy, ox * dx + oy * dy, ox * ox + oy * oy - r * r
    disc = b * b - a * c
    enter = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(a, 1e-30)  # may lie behind the eye
    z = o[..., 2] + enter * d[..., 2]
    side = jnp.where((jnp.abs(z) <= half) & (enter >= lo), enter, jnp.inf)
    end = jnp.where(z >= 0, half, -half)[..., None] * jnp.array([0.0, 0.0, 1.0])
    return jnp.where(disc >= 0, jnp.minimum(side, _sphere_t(o - end, d, r, lo)), jnp.inf)


def _hit_ellipsoid(o, d, size, lo):
    return _sphere_t(o / size, d / size, 1.0, lo)


def _hit_cylinder(o, d, size, lo):
    r, half = size[..., 0], size[..., 1]
    dz = jnp.where(jnp.abs(d[..., 2]) > 1e-12, d[..., 2], 1e-12)
    t = _side_t(o, d, r, half, lo)
    for z in (-half, half):
        s = (z - o[..., 2]) / dz
        px, py = o[..., 0] + s * d[..., 0], o[..., 1] + s * d[..., 1]
        t = jnp.minimum(t, jnp.where((s >= lo) & (px * px + py * py <= r * r), s, jnp.inf))
    return t


def _hit_box(o, d, size, lo):
    inv = 1.0 / jnp.where(d >= 0, jnp.maximum(d, 1e-12), jnp.minimum(d, -1e-12))
    t1, t2 = (-size - o) * inv, (size - o) * inv
    near, far = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
    near = jnp.maximum(jnp.maximum(near[..., 0], near[..., 1]), near[..., 2])
    far = jnp.minimum(jnp.minimum(far[..., 0], far[..., 1]), far[..., 2])
    return jnp.where((near <= far) & (near >= lo), near, jnp.inf)


_HIT = {
    PLANE: _hit_plane,
    SPHERE: _hit_sphere,
    CAPSULE: _hit_capsule,
    ELLIPSOID: _hit_ellipsoid,
    CYLINDER: _hit_cylinder,
    BOX: _hit_box,
}


def _normal(geom_type: int, p: jax.Array, size: jax.Array) -> jax.Array:
    """Outward unit normal [..., 3] at a point p [..., 3] on a geom's surface, in the geom's frame."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    zero = jnp.zeros_like(x)
    if geom_type == PLANE:
        return jnp.stack([zero, zero, zero + 1.0], axis=-1)
    if geom_type == SPHERE:
        return _unit(p)
    if geom_type == ELLIPSOID:
        return _unit(p / (size * size))
    if geom_type == CAPSULE:
        return _unit(jnp.stack([x, y, z - jnp.clip(z, -size[..., 1], size[..., 1])], axis=-1))
    if geom_type == CYLINDER:
        on_disc = jnp.abs(z) - size[..., 1] > jnp.sqrt(x * x + y * y) - size[..., 0]
        disc = jnp.stack([zero, zero, jnp.sign(z)], axis=-1)
        return jnp.where(on_disc[..., None], disc, _unit(jnp.stack([x, y, zero], axis=-1)))
    q = jnp.abs(p) / size  # box: the face whose slab p is furthest out of
    qx, qy, qz = q[..., 0], q[..., 1], q[..., 2]
    on_x, on_y = (qx >= qy) & (qx >= qz), (qy > qx) & (qy >= qz)
    return jnp.stack([on_x * jnp.sign(x), on_y * jnp.sign(y), (~on_x & ~on_y) * jnp.sign(z)], axis=-1)


# Casting and shading -------------------------------------------------------------------------------


def _group_rays(group: Group, scene: Scene, pose: Pose) -> tuple[jax.Array, jax.Array]:
    """Every pixel's ray in each of one type's k geoms' frames: origins [k, 1, 1, 3], directions
    [k, H, W, 3].

    In geom k's frame the ray through pixel (i, j) is o_k + t·(u_j·A_k0 + v_i·A_k1 − A_k2), with
    A_k = R_kᵀ·C (R_k the geom's rotation, C the camera's; A_kc is camera axis c) and
    o_k = R_kᵀ·(eye − p_k).
    """
    rot = pose.geom_xmat[group.ids]  # [k, 3, 3]
    a = jnp.einsum("kji,jc->kci", rot, pose.cam_mat)[:, None, None]  # [k, 1, 1, camera axis, geom axis]
    o = jnp.einsum("kji,kj->ki", rot, pose.eye - pose.geom_xpos[group.ids])[:, None, None]
    u, v = jnp.asarray(scene.u)[:, None], jnp.asarray(scene.v)[:, None, None]  # [W, 1], [H, 1, 1]
    return o, u * a[..., 0, :] + v * a[..., 1, :] - a[..., 2, :]


def _group_surface(group: Group, scene: Scene, pose: Pose, o: jax.Array, d: jax.Array, t: jax.Array):
    """Colour and world normal [k, H, W, 3] of one type's geoms where the rays reach t [k, H, W]."""
    size = group.size[:, None, None]  # [k, 1, 1, 3]
    p = o + jnp.where(jnp.isfinite(t), t, 0.0)[..., None] * d  # [k, H, W, 3] in the geom's frame
    local = _normal(group.type, p, size)
    rot = pose.geom_xmat[group.ids][:, None, None]  # [k, 1, 1, 3, 3]
    normal = sum(rot[..., :, j] * local[..., j, None] for j in range(3))
    tones = group.rgb[:, None, None]  # [k, 1, 1, 2, 3]
    if group.type != PLANE:
        return jnp.broadcast_to(tones[..., 0, :], normal.shape), normal
    # MuJoCo's layout: squares counted from the corner (−size[0], +size[1]); even: the first tone
    cx = jnp.floor((p[..., 0] + size[..., 0]) / group.square[:, None, None, 0])
    cy = jnp.floor((size[..., 1] - p[..., 1]) / group.square[:, None, None, 1])
    return jnp.where(((cx + cy) % 2 == 1)[..., None], tones[..., 1, :], tones[..., 0, :]), normal


def cast(scene: Scene, pose: Pose) -> Hits:
    """The nearest visible surface along every pixel's ray.

    Each group's ray tests, colours and normals run over [k, H, W]; the nearest geom's are kept by
    a running `where` over the geoms, elementwise, so that XLA fuses it all into a few loops (an
    argmin over the geoms and gathers by geom id ran 2-6× slower on the CPU, the trainer's flags).
    """
    shape = (scene.v.size, scene.u.size)
    depth = jnp.full(shape, scene.zfar, jnp.float32)
    geom = jnp.full(shape, -1, jnp.int32)
    rgb = normal = jnp.zeros((*shape, 3), jnp.float32)
    for group in scene.groups:
        o, d = _group_rays(group, scene, pose)
        t = _HIT[group.type](o, d, group.size[:, None, None], scene.znear)  # [k, H, W]
        rgb_k, normal_k = _group_surface(group, scene, pose, o, d, t)
        for k, geom_id in enumerate(group.ids):
            nearer = t[k] < depth  # ties keep the first geom
            depth, geom = jnp.where(nearer, t[k], depth), jnp.where(nearer, geom_id, geom)
            rgb = jnp.where(nearer[..., None], rgb_k[k], rgb)
            normal = jnp.where(nearer[..., None], normal_k[k], normal)
    return Hits(jnp.where(geom >= 0, depth, jnp.inf), geom, rgb, normal)


def shade(scene: Scene, pose: Pose, hits: Hits) -> jax.Array:
    """uint8 [H, W, 3]: rgb·(ambient + headlight·cos + light·cone·cos) at hits, the sky elsewhere."""
    cam_mat = pose.cam_mat
    n = hits.normal
    lit = scene.ambient + scene.headlight * jnp.maximum(_dot(n, cam_mat[:, 2]), 0.0)[..., None]
    light = scene.light
    if np.any(light.diffuse > 0):
        pos, direction = pose.light_pos, pose.light_dir
        if light.type == DIRECTIONAL:
            ray = jnp.broadcast_to(direction, n.shape)
        else:
            u, v = jnp.asarray(scene.u)[:, None], jnp.asarray(scene.v)[:, None, None]
            view = u * cam_mat[:, 0] + v * cam_mat[:, 1] - cam_mat[:, 2]  # [H, W, 3]
            depth = jnp.where(jnp.isfinite(hits.depth), hits.depth, 0.0)[..., None]
            ray = _unit(pose.eye + depth * view - pos)
        gain = jnp.maximum(-_dot(n, ray), 0.0)
        if light.type == SPOT:
            cos = _dot(ray, jnp.broadcast_to(direction, n.shape))
            cone = jnp.maximum(cos, light.cos_cutoff) ** light.exponent  # 0 below the cutoff anyway
            gain = gain * jnp.where(cos >= light.cos_cutoff, cone, 0.0)
        lit = lit + light.diffuse * gain[..., None]
    rgb = jnp.where((hits.geom >= 0)[..., None], hits.rgb * lit, jnp.asarray(SKY, jnp.float32))
    return jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255).astype(jnp.uint8)


# The public factories ------------------------------------------------------------------------------


def make_renderer(
    physics: Physics, *, width: int = 64, height: int = 64, camera: int | str = 0
) -> Callable[[jax.Array], jax.Array]:
    """`render(x [n]) -> uint8 [height, width, 3]`, the picture of state x seen from `camera`.

    Args:
        physics: the task's `envs.physics.Physics` (`envs.make(name).physics`).
        width, height: the image's size in pixels.
        camera: a camera index or name of the model (`camera_names`); 0 is the camera DM Control's
            pixel wrapper uses (cartpole "fixed", cheetah and walker "side", hopper "cam0").

    `render` is pure, jit-, vmap- and scan-able; equal states give bitwise equal images.
    """
    scene = make_scene(physics, width=width, height=height, camera=camera)

    def render(x: jax.Array) -> jax.Array:
        where = pose(scene, kinematics(physics, x, with_com=scene.with_com))
        return shade(scene, where, cast(scene, where))

    return render


def make_segmenter(
    physics: Physics, *, width: int = 64, height: int = 64, camera: int | str = 0
) -> Callable[[jax.Array], jax.Array]:
    """`segment(x [n]) -> int32 [height, width]`: the geom id seen at each pixel, -1 for the sky.

    The rays and visibility of `make_renderer` (arguments as there), without shading: the analogue
    of MuJoCo's segmentation rendering, and the hit test alone.
    """
    scene = make_scene(physics, width=width, height=height, camera=camera)

    def segment(x: jax.Array) -> jax.Array:
        return cast(scene, pose(scene, kinematics(physics, x, with_com=scene.with_com))).geom

    return segment
