"""Renderer depth against mujoco.mj_ray for every task scene and camera at 64x64 (the acceptance
check of the renderer): at least 99.5% of pixels within 1 mm; also object-free backgrounds."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs.render import Renderer
from test_render import depth_agreement, mj_ray_image

from envs import make
from envs.tasks import TASKS

H = W = 64


def task_state(task: str, seed: int):
    """(model, MjData) of `task`: objects at a spawn drawn by the task, arm joints moved at random
    around the start pose, after forward kinematics (MuJoCo C, so no MJX compile is needed)."""
    env = make(task, render=False)
    m = env.mj_model
    rng = np.random.default_rng(seed)
    arms = np.asarray(env.start_action()).copy().reshape(2, 7)
    arms[:, :6] += rng.uniform(-0.4, 0.4, (2, 6))
    arms[:, 6] = rng.uniform(0, 1, 2)
    objects = env.task.spawn(jax.random.key(seed))
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(env.make_qpos(arms.reshape(-1), objects))
    mujoco.mj_forward(m, d)
    object_bodies = [m.body(name).id for name in env.object_names]
    return m, d, np.isin(m.geom_bodyid, object_bodies)


@pytest.mark.parametrize("task", TASKS)
def test_task_depth_matches_mj_ray(task):
    m, d, objects = task_state(task, seed=7)
    cameras = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)]
    for required in ("top", "angle", "left_wrist", "right_wrist"):
        assert required in cameras, f"{task}: camera {required!r} missing"
    r = Renderer(m, cameras, H, W)
    cast = jax.jit(r.cast)
    dx = mjx.put_data(m, d)
    out = jax.tree.map(np.asarray, cast(dx, np.zeros(m.ngeom, bool)))
    background = jax.tree.map(np.asarray, cast(dx, objects))
    # Reference for the background: the objects moved to a group that mj_ray is told to skip.
    groups = m.geom_group.copy()
    for c, cam in enumerate(cameras):
        depth, geom, _ = mj_ray_image(m, d, cam, H, W)
        agree = depth_agreement(out["depth"][c], depth)
        assert agree >= 0.995, f"{task}/{cam}: {agree:.4f} of pixels within 1 mm"
        # Guard against a vacuous pass (a camera that sees only sky agrees trivially).
        assert np.mean(geom >= 0) > 0.1, f"{task}/{cam}: camera sees almost nothing"
        m.geom_group[objects] = 5
        try:
            depth_bg, _, _ = mj_ray_image(m, d, cam, H, W)
        finally:
            m.geom_group[:] = groups
        agree = depth_agreement(background["depth"][c], depth_bg)
        assert agree >= 0.995, f"{task}/{cam} background: {agree:.4f} of pixels within 1 mm"
    assert not np.isin(background["geom"], np.nonzero(objects)[0]).any()
    assert np.isin(out["geom"], np.nonzero(objects)[0]).any(), f"{task}: no camera sees an object"
