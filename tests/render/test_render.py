"""Renderer tests: depth, geom ids and normals against MuJoCo's C ray caster, shading, masks."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs.render import Renderer, camera_ray_directions, model_geom_rgba, square_occlusion
from scenes import INSIDE_XML, PRIMITIVES_XML, SPHERE_XML

H = W = 64
CAMERAS = ("top", "oblique", "close", "onboard")
GROUPS = np.array([1, 1, 1, 0, 0, 0], np.uint8)  # the renderer's default groups, as mj_ray's mask


def random_state(m, seed):
    """MjData with every free body at a random pose above the floor and the hinge at random."""
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    for j in range(m.njnt):
        adr = m.jnt_qposadr[j]
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            d.qpos[adr : adr + 3] = rng.uniform([-0.35, -0.35, 0.05], [0.35, 0.35, 0.3])
            q = rng.normal(size=4)
            d.qpos[adr + 3 : adr + 7] = q / np.linalg.norm(q)
        elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
            d.qpos[adr] = rng.uniform(-0.8, 0.8)
    mujoco.mj_forward(m, d)
    return d


def mj_ray_image(m, d, camera, height, width):
    """Reference buffers from mujoco.mj_ray, one ray per pixel centre: depth [H, W] (inf on a miss),
    geom id [H, W] (-1), world normal [H, W, 3]."""
    cid = m.camera(camera).id
    dirs = camera_ray_directions(float(m.cam_fovy[cid]), height, width).reshape(-1, 3).astype(np.float64)
    vecs = dirs @ d.cam_xmat[cid].reshape(3, 3).T
    depth = np.empty(len(vecs))
    geom = np.empty(len(vecs), np.int32)
    normal = np.zeros((len(vecs), 3))
    gid, nrm = np.zeros(1, np.int32), np.zeros(3)
    for i, vec in enumerate(vecs):
        depth[i] = mujoco.mj_ray(m, d, d.cam_xpos[cid], vec, GROUPS, 1, -1, gid, nrm)
        geom[i], normal[i] = gid[0], nrm
    depth[depth < 0] = np.inf
    return depth.reshape(height, width), geom.reshape(height, width), normal.reshape(height, width, 3)


def depth_agreement(depth, ref, tol=1e-3):
    both_miss = np.isinf(depth) & np.isinf(ref)
    with np.errstate(invalid="ignore"):
        close = np.abs(depth - ref) <= tol
    return np.mean(both_miss | close)


@pytest.fixture(scope="module")
def prim():
    m = mujoco.MjModel.from_xml_string(PRIMITIVES_XML)
    r = Renderer(m, CAMERAS, H, W)
    states = [random_state(m, s) for s in (0, 1)]
    no_hidden = np.zeros(m.ngeom, bool)
    # One compiled function each: hidden and colours are always passed, so the signature is fixed.
    cast = jax.jit(r.cast)
    render = jax.jit(r.render)
    return {
        "m": m,
        "r": r,
        "states": states,
        "cast": lambda dx, hidden=no_hidden: cast(dx, hidden),
        "render": lambda dx, rgba=model_geom_rgba(m), hidden=no_hidden: render(dx, rgba, hidden),
    }


def test_visible_geoms_skip_transparent_and_unrendered_groups(prim):
    m, r = prim["m"], prim["r"]
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in r.geom_ids}
    assert "ghost" not in names and "hidden_group" not in names
    assert {"floor", "tile", "box", "sphere", "capsule", "cylinder", "ellipsoid", "link"} <= names


@pytest.mark.parametrize("state", [0, 1])
def test_depth_ids_normals_match_mj_ray(prim, state):
    m, d = prim["m"], prim["states"][state]
    out = jax.tree.map(np.asarray, prim["cast"](mjx.put_data(m, d)))
    seen_types = set()
    for c, cam in enumerate(CAMERAS):
        depth, geom, normal = mj_ray_image(m, d, cam, H, W)
        assert depth_agreement(out["depth"][c], depth) >= 0.995, cam
        assert np.mean(out["geom"][c] == geom) >= 0.995, cam
        hit = geom >= 0
        cos = (out["normal"][c][hit] * normal[hit]).sum(-1)
        assert np.mean(cos > 0.999) >= 0.995, cam
        seen_types |= set(m.geom_type[geom[hit]].tolist())
    # Every primitive type was actually hit somewhere, so each intersector was checked.
    assert seen_types >= {0, 2, 3, 4, 5, 6}, seen_types


def test_depth_from_inside_each_primitive_matches_mj_ray():
    """A camera inside a geom sees where its rays leave it (as mj_ray reports)."""
    m = mujoco.MjModel.from_xml_string(INSIDE_XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cameras = [m.camera(i).name for i in range(m.ncam)]
    r = Renderer(m, cameras, 24, 24)
    out = jax.tree.map(np.asarray, jax.jit(r.cast)(mjx.put_data(m, d), np.zeros(m.ngeom, bool)))
    for c, cam in enumerate(cameras):
        depth, geom, _ = mj_ray_image(m, d, cam, 24, 24)
        assert np.all(geom == m.geom(cam[3:]).id), cam
        assert depth_agreement(out["depth"][c], depth) >= 0.995, cam


def test_hidden_removes_exactly_the_hidden_geoms(prim):
    m, d = prim["m"], prim["states"][0]
    hide = [m.geom(n).id for n in ("box", "sphere", "capsule")]
    hidden = np.zeros(m.ngeom, bool)
    hidden[hide] = True
    dx = mjx.put_data(m, d)
    full = jax.tree.map(np.asarray, prim["cast"](dx))
    part = jax.tree.map(np.asarray, prim["cast"](dx, hidden))
    # Reference: the same scene with those geoms in a group that mj_ray is told to skip.
    m2 = mujoco.MjModel.from_xml_string(PRIMITIVES_XML)
    m2.geom_group[hide] = 5
    assert not np.isin(part["geom"], hide).any()
    assert np.isin(full["geom"], hide).any()  # the hidden geoms were in view
    for c, cam in enumerate(CAMERAS):
        depth, geom, _ = mj_ray_image(m2, d, cam, H, W)
        assert depth_agreement(part["depth"][c], depth) >= 0.995, cam
        # Pixels that did not show a hidden geom are unchanged.
        keep = ~np.isin(full["geom"][c], hide)
        np.testing.assert_array_equal(part["depth"][c][keep], full["depth"][c][keep])


def test_geom_rgba_recolours_only_that_geom(prim):
    m, d = prim["m"], prim["states"][1]
    dx = mjx.put_data(m, d)
    floor = m.geom("floor").id
    rgba = model_geom_rgba(m)
    rgba[floor] = (0.5, 0.0, 0.5, 1.0)
    rgb0, depth0 = map(np.asarray, prim["render"](dx))
    rgb1, depth1 = map(np.asarray, prim["render"](dx, jnp.asarray(rgba)))
    geom = np.asarray(prim["cast"](dx)["geom"])
    on_floor = geom == floor
    assert on_floor.mean() > 0.1
    np.testing.assert_array_equal(rgb0[~on_floor], rgb1[~on_floor])
    np.testing.assert_array_equal(depth0, depth1)
    assert np.all(rgb1[on_floor][:, 1] == 0)  # no green in purple
    assert np.all(rgb0[on_floor][:, 1] > 0)


def test_vmap_over_states_matches_single_renders(prim):
    m = prim["m"]
    dxs = [mjx.put_data(m, d) for d in prim["states"]]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *dxs)
    rgba, hidden = model_geom_rgba(m), np.zeros(m.ngeom, bool)
    rgb_b, depth_b = jax.jit(jax.vmap(prim["r"].render, in_axes=(0, None, None)))(batch, rgba, hidden)
    for i, dx in enumerate(dxs):
        rgb, depth = prim["render"](dx)
        np.testing.assert_array_equal(np.asarray(rgb_b[i]), np.asarray(rgb))
        np.testing.assert_allclose(np.asarray(depth_b[i]), np.asarray(depth), rtol=1e-6)
    assert rgb_b.shape == (2, len(CAMERAS), H, W, 3) and rgb_b.dtype == jnp.uint8
    assert depth_b.shape == (2, len(CAMERAS), H, W) and depth_b.dtype == jnp.float32


def test_lambert_shading_of_a_sphere():
    """Headlight-only scene: colour = rgb * (ambient + diffuse * cos(normal, -ray)), with the
    normals taken from mj_ray, so a wrong normal or shading formula shows up in the pixels."""
    m = mujoco.MjModel.from_xml_string(SPHERE_XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    r = Renderer(m, ["front"], 48, 48)
    rgb, _ = map(np.asarray, jax.jit(r.render)(mjx.put_data(m, d)))
    depth, geom, normal = mj_ray_image(m, d, "front", 48, 48)
    dirs = camera_ray_directions(45.0, 48, 48) @ d.cam_xmat[0].reshape(3, 3).T
    cos = np.maximum(-(normal * dirs).sum(-1), 0.0)
    base = model_geom_rgba(m)[np.maximum(geom, 0), :3]
    light = np.array(m.vis.headlight.ambient) + cos[..., None] * np.array(m.vis.headlight.diffuse)
    expect = np.round(np.clip(base * light, 0, 1) * 255)
    hit = geom >= 0
    assert (geom == m.geom("ball").id).mean() > 0.1
    diff = np.abs(rgb[0].astype(int) - expect)[hit]
    assert np.mean(diff.max(-1) <= 1) >= 0.995
    # Brightest ball pixel faces the camera; the rim is darker.
    ball = geom == m.geom("ball").id
    lum = rgb[0].sum(-1).astype(float)
    assert lum[ball].max() > lum[ball].min() + 100


def test_square_occlusion_area_and_shape():
    img = jnp.full((60, 80, 3), 200, jnp.uint8)
    occ = jax.jit(jax.vmap(lambda k: square_occlusion(img, k, 0.1, 0.3)))(jax.random.split(jax.random.key(0), 64))
    occ = np.asarray(occ)
    masked = np.all(occ == 0, axis=-1)  # [N, H, W]
    frac = masked.mean((1, 2))
    assert np.all(frac >= 0.1 - 0.02) and np.all(frac <= 0.3 + 0.02)
    tops = []
    for mk in masked:
        rows, cols = np.nonzero(mk.any(1))[0], np.nonzero(mk.any(0))[0]
        side_r, side_c = rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1
        assert side_r == side_c and mk.sum() == side_r * side_c  # a solid square
        tops.append((rows[0], cols[0]))
    assert len(set(tops)) > 32  # the location varies with the key
    assert np.all(occ[~masked] == 200)
    with pytest.raises(ValueError, match="area_lo"):
        square_occlusion(img, jax.random.key(0), 0.5, 0.2)


def test_bad_input_raises_clear_errors(prim):
    m = prim["m"]
    with pytest.raises(ValueError, match="camera 'nope' is not in the model"):
        Renderer(m, ["nope"], 8, 8)
    mesh_xml = """<mujoco><asset><mesh name="t" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>
      <worldbody><geom name="m" type="mesh" mesh="t"/><camera name="c"/></worldbody></mujoco>"""
    with pytest.raises(ValueError, match="'m'.*MESH"):
        Renderer(mujoco.MjModel.from_xml_string(mesh_xml), ["c"], 8, 8)
    with pytest.raises(ValueError, match="geom_rgba has shape"):
        jax.eval_shape(prim["r"].render, mjx.put_data(m, prim["states"][0]), jnp.zeros((3, 4)))
    with pytest.raises(ValueError, match="hidden has shape"):
        jax.eval_shape(prim["r"].cast, mjx.put_data(m, prim["states"][0]), jnp.zeros(3, bool))
