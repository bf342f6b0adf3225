"""Pure-JAX ray caster for MuJoCo scenes built from primitive geoms.

One primary ray per pixel centre is cast against every visible geom with closed-form intersections;
the nearest hit gives depth, geom id and normal, shaded Lambertian + ambient with the model's lights
and headlight. Runs inside ``jax.jit`` on CPU and GPU and vmaps over a batch of states. Work happens
in each camera's frame (static ray directions, rays start at the origin); a loop over the geoms of
each type keeps a running nearest hit per ray, so no [rays x geoms] array is materialised.

Conventions (MuJoCo's): a camera looks along -z, +y up, +x right, vertical field of view ``fovy``,
row 0 at the top. Depth is the Euclidean distance along the unit ray to the first surface (as
``mujoco.mj_ray``); a miss has depth ``inf`` and the background colour. Planes are one-sided.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
SUPPORTED_TYPES = {PLANE: "plane", SPHERE: "sphere", CAPSULE: "capsule", ELLIPSOID: "ellipsoid", CYLINDER: "cylinder",
                   BOX: "box"}

# MuJoCo's default visual option renders geom groups 0, 1 and 2.
DEFAULT_GROUPS = (0, 1, 2)
DEFAULT_BACKGROUND = (0.62, 0.70, 0.78)
_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
_EPS = 1e-9
# Packed hit key of a miss: the bit pattern of +inf with geom index 0 (see Renderer._pack).
_MISS_KEY = 0x7F800000


def _geom_name(m: mujoco.MjModel, g: int) -> str:
    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
    return f"geom {g} ({name!r})" if name else f"geom {g}"


def model_geom_rgba(m: mujoco.MjModel) -> np.ndarray:
    """Colours the renderer uses for each geom: float32 [ngeom, 4].

    As in MuJoCo's visualiser, a geom with a material and the default geom rgba (0.5 0.5 0.5 1)
    takes the material's colour; otherwise the geom's own rgba. Textures are not rendered.
    """
    rgba = np.array(m.geom_rgba, np.float32).reshape(m.ngeom, 4).copy()
    for g in range(m.ngeom):
        mat = int(m.geom_matid[g])
        if mat >= 0 and np.array_equal(rgba[g], _DEFAULT_GEOM_RGBA):
            rgba[g] = m.mat_rgba[mat]
    return rgba


def _visible_alpha(m: mujoco.MjModel) -> np.ndarray:
    """Alpha that decides visibility, the rule ``mj_ray`` uses: the material's if the geom has one."""
    alpha = np.array(m.geom_rgba[:, 3], np.float32)
    has_mat = m.geom_matid >= 0
    alpha[has_mat] = m.mat_rgba[m.geom_matid[has_mat], 3]
    return alpha


def camera_ray_directions(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Unit ray directions in the camera frame through pixel centres: float32 [H, W, 3].

    Camera looks along -z, +y up, +x right, row 0 at the top; ``fovy_deg`` is the vertical field of
    view and the horizontal one follows from the aspect ratio W / H.
    """
    tan_y = np.tan(np.deg2rad(fovy_deg) / 2.0)
    tan_x = tan_y * width / height
    u = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * tan_x
    v = (1.0 - 2.0 * (np.arange(height) + 0.5) / height) * tan_y
    uu, vv = np.meshgrid(u, v)  # [H, W]
    d = np.stack([uu, vv, -np.ones_like(uu)], axis=-1)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Closed-form ray-geom tests. Every ray starts at the camera-frame origin with unit direction
# d = (dx, dy, dz) [C, R]; a geom is given by w = origin - centre [C, 1] per component and its axes
# a0, a1, a2 (each a 3-tuple of [C, 1]) in the camera frame. Each returns the nearest distance
# t >= 0 or inf, shape [C, R].
# ----------------------------------------------------------------------------------------------


def _dot(d, a):
    return d[0] * a[0] + d[1] * a[1] + d[2] * a[2]


def _nearest_root(a, b, c):
    """Smallest t >= 0 with a t^2 + 2 b t + c = 0, else inf (a > 0)."""
    t0, t1, real = _roots(a, b, c)
    return _first((t0, real), (t1, real))


def _hit_sphere(d, w, ww, r):
    # |w + t d|^2 = r^2 with |d| = 1.
    return _nearest_root(1.0, _dot(d, w), ww - r * r)


def _hit_plane(d, w, axes, size):
    dz = _dot(d, axes[2])
    wz = _dot(w, axes[2])
    t = -wz / jnp.where(dz < -_EPS, dz, -1.0)
    ok = (dz < -_EPS) & (t >= 0.0)
    # A plane of size 0 along an axis is infinite along it.
    for k in (0, 1):
        p = _dot(w, axes[k]) + t * _dot(d, axes[k])
        ok &= (size[k] <= 0) | (jnp.abs(p) <= size[k])
    return jnp.where(ok, t, jnp.inf)


def _hit(gtype, d, w, axes, size):
    """Nearest hit distance of rays d with geoms of static type ``gtype`` (w, axes, size broadcast)."""
    ww = _dot(w, w)
    if gtype == PLANE:
        return _hit_plane(d, w, axes, size)
    if gtype == SPHERE:
        return _hit_sphere(d, w, ww, size[0])
    if gtype == CAPSULE:
        return _hit_capsule(d, w, ww, axes, size[0], size[1])
    if gtype == CYLINDER:
        return _hit_cylinder(d, w, ww, axes, size[0], size[1])
    if gtype == ELLIPSOID:
        return _hit_ellipsoid(d, w, axes, size)
    if gtype == BOX:
        return _hit_box(d, w, axes, size)
    raise ValueError(f"no intersector for geom type {gtype}")


def _roots(a, b, c):
    """Both roots t0 <= t1 of a t^2 + 2 b t + c = 0 (a > 0), and whether they are real."""
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    if isinstance(a, float) and a == 1.0:
        return -b - sq, -b + sq, disc >= 0.0
    inv = 1.0 / a
    return (-b - sq) * inv, (-b + sq) * inv, disc >= 0.0


def _first(*candidates):
    """Smallest t >= 0 among (t, valid) pairs, else inf."""
    best = None
    for t, ok in candidates:
        t = jnp.where(ok & (t >= 0.0), t, jnp.inf)
        best = t if best is None else jnp.minimum(best, t)
    return best


def _side_of_cylinder(d, w, ww, axis, r, h):
    """First crossing t of the side of the cylinder (radius r, |z| <= h), with projections dz, wz, dw."""
    dz = _dot(d, axis)
    wz = _dot(w, axis)
    dw = _dot(d, w)
    a = 1.0 - dz * dz
    # A ray (nearly) parallel to the axis never crosses the side; the ends catch it.
    parallel = a < 1e-10
    t0, t1, real = _roots(jnp.where(parallel, 1.0, a), dw - dz * wz, ww - wz * wz - r * r)
    ok = real & ~parallel
    # Both roots: from inside (or entering through an end) the side crossing is the far one.
    t = _first((t0, ok & (jnp.abs(wz + t0 * dz) <= h)), (t1, ok & (jnp.abs(wz + t1 * dz) <= h)))
    return t, dz, wz, dw


def _hit_capsule(d, w, ww, axes, r, h):
    # Surface = cylinder side (|z| <= h) + the outer hemispheres of the end spheres (s z >= h):
    # the first crossing of any part, which is right from outside and from inside alike.
    t, dz, wz, dw = _side_of_cylinder(d, w, ww, axes[2], r, h)
    for s in (1.0, -1.0):
        # End sphere centred at centre + s h a2, so w' = w - s h a2.
        b = dw - s * h * dz
        c = ww - 2.0 * s * h * wz + h * h - r * r
        t0, t1, real = _roots(1.0, b, c)
        cap = _first((t0, real & (s * (wz + t0 * dz) >= h)), (t1, real & (s * (wz + t1 * dz) >= h)))
        t = jnp.minimum(t, cap)
    return t


def _hit_cylinder(d, w, ww, axes, r, h):
    t, dz, wz, dw = _side_of_cylinder(d, w, ww, axes[2], r, h)
    safe_dz = jnp.where(jnp.abs(dz) > _EPS, dz, _EPS)
    for s in (1.0, -1.0):
        tc = (s * h - wz) / safe_dz
        # Squared distance from the axis at the cap crossing.
        rho2 = ww + 2.0 * tc * dw + tc * tc - (s * h) ** 2
        ok = (jnp.abs(dz) > _EPS) & (tc >= 0.0) & (rho2 <= r * r)
        t = jnp.minimum(t, jnp.where(ok, tc, jnp.inf))
    return t


def _hit_ellipsoid(d, w, axes, size):
    # Local coordinates scaled by 1/size map the ellipsoid to the unit sphere.
    dl = [_dot(d, axes[k]) / size[k] for k in range(3)]
    wl = [_dot(w, axes[k]) / size[k] for k in range(3)]
    a = dl[0] * dl[0] + dl[1] * dl[1] + dl[2] * dl[2]
    b = dl[0] * wl[0] + dl[1] * wl[1] + dl[2] * wl[2]
    c = wl[0] * wl[0] + wl[1] * wl[1] + wl[2] * wl[2] - 1.0
    return _nearest_root(a, b, c)


def _hit_box(d, w, axes, size):
    # Slab method in the box frame.
    t_near = jnp.full(jnp.broadcast_shapes(d[0].shape, w[0].shape), -jnp.inf, d[0].dtype)
    t_far = jnp.full_like(t_near, jnp.inf)
    for k in range(3):
        dk = _dot(d, axes[k])
        wk = _dot(w, axes[k])
        inv = 1.0 / jnp.where(jnp.abs(dk) > _EPS, dk, _EPS)
        ta = (-size[k] - wk) * inv
        tb = (size[k] - wk) * inv
        # A ray parallel to a slab is inside it everywhere or nowhere.
        inside = jnp.abs(wk) <= size[k]
        lo = jnp.where(jnp.abs(dk) > _EPS, jnp.minimum(ta, tb), jnp.where(inside, -jnp.inf, jnp.inf))
        hi = jnp.where(jnp.abs(dk) > _EPS, jnp.maximum(ta, tb), jnp.where(inside, jnp.inf, -jnp.inf))
        t_near = jnp.maximum(t_near, lo)
        t_far = jnp.minimum(t_far, hi)
    t = jnp.where(t_near >= 0.0, t_near, t_far)
    return jnp.where((t_near <= t_far) & (t_far >= 0.0), t, jnp.inf)


def _local_normal(gtype, size, p, types_present):
    """Outward unnormalised geom-frame normal (3-tuple of [...]) at local point ``p`` (3-tuple).

    Only the formulas of ``types_present`` are evaluated; ``gtype`` int [...] picks among them.
    """
    x, y, z = p
    sx, sy, sz = size
    zero, one = jnp.zeros_like(x), jnp.ones_like(x)
    formulas = {}
    if PLANE in types_present:
        formulas[PLANE] = (zero, zero, one)
    if SPHERE in types_present:
        formulas[SPHERE] = (x, y, z)
    if CAPSULE in types_present:
        # From the nearest point of the axis segment (half-length size[1]).
        formulas[CAPSULE] = (x, y, z - jnp.clip(z, -sy, sy))
    if ELLIPSOID in types_present:
        formulas[ELLIPSOID] = (x / (sx * sx), y / (sy * sy), z / (sz * sz))
    if CYLINDER in types_present:
        # A cap if the point is nearer the cap plane than the side.
        on_cap = jnp.abs(jnp.abs(z) - sy) < jnp.abs(jnp.sqrt(x * x + y * y) - sx)
        formulas[CYLINDER] = (
            jnp.where(on_cap, 0.0, x),
            jnp.where(on_cap, 0.0, y),
            jnp.where(on_cap, jnp.sign(z), 0.0),
        )
    if BOX in types_present:
        # The face whose slab the point is closest to leaving.
        qx, qy, qz = (jnp.abs(c) / jnp.maximum(sc, _EPS) for c, sc in zip(p, size))
        fx = (qx >= qy) & (qx >= qz)
        fy = ~fx & (qy >= qz)
        fz = ~fx & ~fy
        formulas[BOX] = tuple(jnp.where(f, jnp.sign(c), 0.0) for f, c in zip((fx, fy, fz), p))
    if len(formulas) == 1:
        return next(iter(formulas.values()))
    conds = [gtype == t for t in formulas]
    return tuple(jnp.select(conds, [f[i] for f in formulas.values()]) for i in range(3))


class Renderer:
    """Ray-cast RGB and depth images of a MuJoCo model from named cameras.

    Args:
      mj_model: the ``mujoco.MjModel`` whose geoms and cameras are rendered (its static description
        is read here once).
      cameras: camera names, rendered in this order.
      height, width: image size in pixels.
      groups: geom groups that are rendered (MuJoCo's default visual option: 0, 1, 2).
      background: RGB in [0, 1] for rays that hit nothing.
      use_model_lights: shade with the model's active lights (directional ones along their
        direction, the others as point lights at their position; spot cones and attenuation are
        ignored) in addition to the model's headlight (``visual/headlight``, a light at the camera
        shining along the view).

    Geoms are rendered if their type is plane, sphere, capsule, ellipsoid, cylinder or box, their
    group is in ``groups`` and their alpha (the material's if they have one) is not 0. Translucent
    geoms are drawn opaque. Any other geom type in a rendered group raises ValueError.
    """

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        cameras: Sequence[str],
        height: int,
        width: int,
        *,
        groups: Sequence[int] = DEFAULT_GROUPS,
        background: Sequence[float] = DEFAULT_BACKGROUND,
        use_model_lights: bool = True,
    ):
        m = mj_model
        if isinstance(cameras, str):
            raise TypeError(f"cameras must be a sequence of camera names, got the string {cameras!r}")
        if not cameras:
            raise ValueError("cameras is empty: name at least one camera to render")
        if int(height) <= 0 or int(width) <= 0:
            raise ValueError(f"image size must be positive, got height={height}, width={width}")
        self.height, self.width = int(height), int(width)
        self.camera_names = tuple(cameras)
        self.ngeom = m.ngeom

        cam_ids = []
        for name in self.camera_names:
            cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                known = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)]
                raise ValueError(f"camera {name!r} is not in the model (cameras: {known})")
            if int(m.cam_projection[cid]) != 0:
                raise ValueError(f"camera {name!r}: only perspective projection is supported")
            if np.any(m.cam_sensorsize[cid] > 0):
                raise ValueError(
                    f"camera {name!r} sets sensorsize/focal intrinsics; only fovy cameras are supported"
                )
            cam_ids.append(cid)
        self.cam_ids = np.array(cam_ids, np.int32)
        # [C, R] per direction component; static constants inside the traced function.
        dirs = np.stack(
            [camera_ray_directions(float(m.cam_fovy[c]), self.height, self.width) for c in cam_ids]
        ).reshape(len(cam_ids), -1, 3)
        self._dirs = tuple(dirs[..., k] for k in range(3))

        groups = tuple(int(g) for g in groups)
        group_ok = np.isin(m.geom_group, groups)
        visible = group_ok & (_visible_alpha(m) != 0)
        for g in np.nonzero(visible)[0]:
            if int(m.geom_type[g]) not in SUPPORTED_TYPES:
                raise ValueError(
                    f"{_geom_name(m, g)} has type {mujoco.mjtGeom(int(m.geom_type[g])).name}, which the "
                    f"renderer does not draw (supported: {sorted(SUPPORTED_TYPES.values())}); move it to a "
                    f"group outside {groups} or give it alpha 0"
                )
        self.geom_ids = np.nonzero(visible)[0].astype(np.int32)
        if len(self.geom_ids) == 0:
            raise ValueError(f"the model has no visible geom (groups {groups}, alpha > 0) to render")
        # Low bits of the packed (distance, geom) key that hold the geom index (see _pack).
        self._id_bits = max(1, int(np.ceil(np.log2(len(self.geom_ids)))))
        if self._id_bits > 12:
            raise ValueError(f"{len(self.geom_ids)} visible geoms: the renderer handles at most 4096")
        self._id_mask = (1 << self._id_bits) - 1
        self._types = np.array(m.geom_type[self.geom_ids], np.int32)
        self._sizes = np.array(m.geom_size[self.geom_ids], np.float32)
        self.default_rgba = model_geom_rgba(m)
        self.background = np.array(background, np.float32).reshape(3)

        # Lights: [L] static description; poses come from data at render time.
        hl = m.vis.headlight
        self._headlight = bool(hl.active)
        self._ambient = np.array(hl.ambient, np.float32) if hl.active else np.zeros(3, np.float32)
        self._head_diffuse = np.array(hl.diffuse, np.float32)
        lights = [i for i in range(m.nlight) if use_model_lights and m.light_active[i]]
        self._lights = np.array(lights, np.int32)
        if lights:
            self._ambient = self._ambient + m.light_ambient[lights].sum(0).astype(np.float32)
        self._light_directional = np.array(
            [int(m.light_type[i]) == int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL) for i in lights], bool
        )
        self._light_body = np.array(m.light_bodyid[lights], np.int32)
        self._light_pos = np.array(m.light_pos[lights], np.float32).reshape(-1, 3)
        self._light_dir = np.array(m.light_dir[lights], np.float32).reshape(-1, 3)
        self._light_diffuse = np.array(m.light_diffuse[lights], np.float32).reshape(-1, 3)

    # ------------------------------------------------------------------------------------------
    def _camera_frame_geoms(self, data):
        """Visible geoms in each camera's frame: centres [C, G, 3], axes [C, G, 3(axis), 3]."""
        gid = self.geom_ids
        gpos = jnp.asarray(data.geom_xpos, jnp.float32)[gid]
        gmat = jnp.asarray(data.geom_xmat, jnp.float32).reshape(-1, 3, 3)[gid]
        cpos = jnp.asarray(data.cam_xpos, jnp.float32)[self.cam_ids]
        cmat = jnp.asarray(data.cam_xmat, jnp.float32).reshape(-1, 3, 3)[self.cam_ids]
        # Explicit products, not dots: a GPU would run a float32 dot at reduced (TF32) precision.
        rel = gpos[None, :, :] - cpos[:, None, :]  # [C, G, 3] world
        centre = (cmat[:, None, :, :] * rel[:, :, :, None]).sum(2)  # R_c^T rel
        # axes[c, g, k, :] = R_c^T (k-th column of R_g)
        axes = (cmat[:, None, :, None, :] * gmat[None, :, :, :, None]).sum(2)
        return centre, axes, cpos, cmat

    def _cast(self, data, hidden):
        """Nearest hit per ray: distance [C, R] (inf: miss), index into self.geom_ids [C, R] (-1)."""
        centre, axes, _, _ = self._camera_frame_geoms(data)
        d = tuple(jnp.asarray(x) for x in self._dirs)
        if hidden is None:
            hid = jnp.zeros(len(self.geom_ids), bool)
        else:
            hidden = jnp.asarray(hidden, bool)
            if hidden.shape != (self.ngeom,):
                raise ValueError(f"hidden has shape {hidden.shape}, expected (ngeom,) = ({self.ngeom},)")
            hid = hidden[self.geom_ids]
        # Per type: w = ray origin - centre and the geom axes in the camera frame, each [C, n].
        groups = []
        for gtype in sorted(set(self._types.tolist())):
            idx = np.nonzero(self._types == gtype)[0]
            if len(idx) == 1:
                # XLA inlines a one-step loop, and the inlined test then gets fused into (and
                # recomputed by) every consumer of the hits; testing the geom twice is cheaper.
                idx = np.repeat(idx, 2)
            w = tuple(-centre[:, idx, i] for i in range(3))
            ax = tuple(tuple(axes[:, idx, a, i] for i in range(3)) for a in range(3))
            size = tuple(jnp.asarray(self._sizes[idx, i]) for i in range(3))
            groups.append((gtype, idx, w, ax, size, hid[idx]))
        t, k = self._unpack(self._hits(d, groups))
        return t, k, centre, axes

    # The nearest hit is tracked as one int32 key per ray: the float32 bit pattern of the distance
    # (monotonic for t >= 0) with its lowest bits replaced by the geom index. The running minimum
    # of keys is then the nearest geom and its distance in a single min, with no selects and one
    # array to carry. The distance loses its lowest `_id_bits` mantissa bits: a relative error
    # below 2**(id_bits - 23) (3e-5 with 64-255 geoms, i.e. 0.03 mm at 1 m).
    def _pack(self, t, k):
        bits = jax.lax.bitcast_convert_type(t.astype(jnp.float32), jnp.int32)
        return (bits & ~self._id_mask) | k

    def _unpack(self, key):
        t = jax.lax.bitcast_convert_type(key & ~self._id_mask, jnp.float32)
        hit = t < jnp.inf
        return t, jnp.where(hit, key & self._id_mask, -1)

    def _hits(self, d, groups):
        """One geom per scan step over all rays [C, R], so XLA does not fuse the chain into consumers."""
        best = jnp.full(d[0].shape, _MISS_KEY, jnp.int32)
        for gtype, idx, w, ax, size, hid in groups:

            def body(best, x, gtype=gtype):
                w_g, ax_g, size_g, hid_g, k = x
                col = lambda c: c[:, None]  # [C] -> [C, 1] against rays [C, R]
                t = _hit(gtype, d, jax.tree.map(col, w_g), jax.tree.map(col, ax_g), size_g)
                t = jnp.where(hid_g, jnp.inf, t)
                return jnp.minimum(best, self._pack(t, k)), None

            xs = jax.tree.map(lambda c: c.T, (w, ax)) + (size, hid, jnp.asarray(idx, jnp.int32))
            best, _ = jax.lax.scan(body, best, xs)
        return best

    def cast(self, data, hidden=None):
        """Geometry buffers for each camera.

        Args:
          data: an ``mjx.Data`` (or ``mujoco.MjData``) after forward kinematics: uses geom_xpos,
            geom_xmat, cam_xpos, cam_xmat.
          hidden: optional bool [ngeom]; True geoms are skipped.

        Returns:
          dict with ``depth`` float32 [C, H, W] (inf where nothing is hit), ``geom`` int32
          [C, H, W] (model geom id, -1 where nothing is hit), ``normal`` float32 [C, H, W, 3]
          (unit world-frame surface normal facing the camera, 0 where nothing is hit).
        """
        t, k, centre, axes = self._cast(data, hidden)
        hit = k >= 0
        n = self._normals(t, k, centre, axes)
        cmat = jnp.asarray(data.cam_xmat, jnp.float32).reshape(-1, 3, 3)[self.cam_ids]
        # World frame: R_c n.
        normal = jnp.stack([_dot(n, tuple(cmat[:, i, j][:, None] for j in range(3))) for i in range(3)], -1)
        normal = jnp.where(hit[..., None], normal, 0.0)
        geom = jnp.where(hit, jnp.asarray(self.geom_ids)[jnp.maximum(k, 0)], -1)
        hw = (len(self.camera_names), self.height, self.width)
        return {"depth": t.reshape(hw), "geom": geom.reshape(hw), "normal": normal.reshape(hw + (3,))}

    def _normals(self, t, k, centre, axes):
        """Unit camera-frame normals at the hits, turned to face the camera: 3-tuple of [C, R]."""
        kk = jnp.maximum(k, 0)
        d = tuple(jnp.asarray(x) for x in self._dirs)
        tt = jnp.where(jnp.isfinite(t), t, 0.0)
        # Gather the hit geom's frame component by component; [C, R] arrays throughout (small
        # trailing axes of size 3 make slow code on CPU).
        take = lambda x: jnp.take_along_axis(x, kk, axis=1)
        rel = tuple(tt * d[i] - take(centre[:, :, i]) for i in range(3))
        ax = [[take(axes[:, :, a, i]) for i in range(3)] for a in range(3)]
        local = tuple(_dot(rel, ax[a]) for a in range(3))
        gtype = jnp.asarray(self._types)[kk]
        size = tuple(jnp.asarray(self._sizes[:, i])[kk] for i in range(3))
        nl = _local_normal(gtype, size, local, set(self._types.tolist()))
        n = tuple(nl[0] * ax[0][i] + nl[1] * ax[1][i] + nl[2] * ax[2][i] for i in range(3))
        inv = jax.lax.rsqrt(jnp.maximum(_dot(n, n), _EPS * _EPS))
        # Face the camera (rays that start inside a geom, or hit a back face).
        flip = jnp.where(_dot(n, d) > 0.0, -inv, inv)
        return tuple(c * flip for c in n)

    def render(self, data, geom_rgba=None, hidden=None):
        """RGB and depth images of every camera.

        Args:
          data: an ``mjx.Data`` (or ``mujoco.MjData``) after forward kinematics; uses geom_xpos,
            geom_xmat, cam_xpos, cam_xmat, and xpos/xmat for lights on moving bodies.
          geom_rgba: optional float [ngeom, 4] colours replacing the model's (alpha is ignored;
            visibility is fixed when the Renderer is built).
          hidden: optional bool [ngeom] mask of geoms to skip (e.g. the task objects).

        Returns:
          rgb uint8 [C, H, W, 3] and depth float32 [C, H, W] (distance along the ray, inf on a miss).
        """
        t, k, centre, axes = self._cast(data, hidden)
        hit = k >= 0
        n = self._normals(t, k, centre, axes)  # camera frame
        d = tuple(jnp.asarray(x) for x in self._dirs)
        rgba = jnp.asarray(self.default_rgba if geom_rgba is None else geom_rgba, jnp.float32)
        if rgba.shape != (self.ngeom, 4):
            raise ValueError(f"geom_rgba has shape {rgba.shape}, expected (ngeom, 4) = ({self.ngeom}, 4)")
        base = rgba[jnp.asarray(self.geom_ids)]  # [G, 4]
        kk = jnp.maximum(k, 0)
        colour = base[kk]  # one gather of [C, R, 4]

        # Per colour channel: [C, R] each.
        light = [jnp.full(t.shape, self._ambient[i], jnp.float32) for i in range(3)]
        if self._headlight:
            # Headlight: at the camera, shining along the view, so the incidence is -d.
            cos = jnp.maximum(-_dot(n, d), 0.0)
            light = [light[i] + cos * self._head_diffuse[i] for i in range(3)]
        if len(self._lights):
            extra = self._model_light(data, t, n, d)
            light = [light[i] + extra[i] for i in range(3)]
        channels = []
        for i in range(3):
            c = jnp.clip(colour[..., i] * light[i], 0.0, 1.0)
            c = jnp.where(hit, c, self.background[i])
            channels.append(jnp.round(c * 255.0).astype(jnp.uint8))
        hw = (len(self.camera_names), self.height, self.width)
        return jnp.stack(channels, -1).reshape(hw + (3,)), t.reshape(hw)

    def _model_light(self, data, t, n, d):
        """Diffuse light from the model's lights at the hit points: 3-tuple (r, g, b) of [C, R]."""
        xpos = jnp.asarray(data.xpos, jnp.float32)[self._light_body]  # [L, 3]
        xmat = jnp.asarray(data.xmat, jnp.float32).reshape(-1, 3, 3)[self._light_body]
        lpos = xpos + (xmat * self._light_pos[:, None, :]).sum(-1)
        ldir = (xmat * self._light_dir[:, None, :]).sum(-1)
        cpos = jnp.asarray(data.cam_xpos, jnp.float32)[self.cam_ids]
        cmat = jnp.asarray(data.cam_xmat, jnp.float32).reshape(-1, 3, 3)[self.cam_ids]
        # Into camera frames: [C, L, 3].
        lpos_c = (cmat[:, None, :, :] * (lpos[None] - cpos[:, None])[..., None]).sum(-2)
        ldir_c = (cmat[:, None, :, :] * ldir[None, :, :, None]).sum(-2)
        tt = jnp.where(jnp.isfinite(t), t, 0.0)
        total = [jnp.zeros_like(t) for _ in range(3)]
        for i in range(len(self._lights)):
            if self._light_directional[i]:
                to_light = tuple(-ldir_c[:, i, j][:, None] for j in range(3))
                cos = _dot(n, to_light)  # unit already
            else:
                to_light = tuple(lpos_c[:, i, j][:, None] - tt * d[j] for j in range(3))
                cos = _dot(n, to_light) * jax.lax.rsqrt(jnp.maximum(_dot(to_light, to_light), _EPS * _EPS))
            cos = jnp.maximum(cos, 0.0)
            total = [total[j] + cos * self._light_diffuse[i, j] for j in range(3)]
        return total


def square_occlusion(image, key, area_lo: float, area_hi: float, fill: int = 0):
    """Covers one random axis-aligned square of ``image`` [H, W, ch] (any dtype) with ``fill``.

    Its area is a fraction U[area_lo, area_hi] of the image's (side clipped to the shorter image
    side), its position uniform inside the image. Returns the same shape and dtype.
    """
    if not 0.0 <= area_lo <= area_hi <= 1.0:
        raise ValueError(f"square_occlusion: need 0 <= area_lo <= area_hi <= 1, got ({area_lo}, {area_hi})")
    if image.ndim != 3:
        raise ValueError(f"square_occlusion: image must be [H, W, channels], got shape {image.shape}")
    h, w = image.shape[:2]
    k_area, k_row, k_col = jax.random.split(key, 3)
    frac = jax.random.uniform(k_area, (), minval=area_lo, maxval=area_hi)
    side = jnp.clip(jnp.round(jnp.sqrt(frac * h * w)), 0, min(h, w)).astype(jnp.int32)
    r0 = jax.random.randint(k_row, (), 0, h - side + 1)
    c0 = jax.random.randint(k_col, (), 0, w - side + 1)
    rows = jnp.arange(h)[:, None]
    cols = jnp.arange(w)[None, :]
    mask = (rows >= r0) & (rows < r0 + side) & (cols >= c0) & (cols < c0 + side)
    return jnp.where(mask[..., None], jnp.asarray(fill, image.dtype), image)
