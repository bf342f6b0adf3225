"""Renderer depth against mujoco.mj_ray for every task scene and camera at 64x64 (the acceptance
check of the renderer): at least 99.5% of pixels within 1 mm."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs.render import Renderer
from test_render import depth_agreement, mj_ray_image

scene = pytest.importorskip("envs.scene", reason="the task scenes (envs.scene) are not in this branch yet")
tasks = pytest.importorskip("envs.tasks")

H = W = 64


def task_state(task: str, seed: int):
    """(model, MjData): the task's scene with arm joints moved at random inside their ranges and the
    objects where the scene puts them, after forward kinematics."""
    m = scene.build_model(task)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    d.qpos[:] = m.qpos0
    for j in range(m.njnt):
        if m.jnt_type[j] in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            lo, hi = m.jnt_range[j] if m.jnt_range[j, 0] < m.jnt_range[j, 1] else (-0.5, 0.5)
            adr = m.jnt_qposadr[j]
            # A random pose near the start pose keeps the grippers over the table.
            d.qpos[adr] = np.clip(m.qpos0[adr] + rng.uniform(-0.4, 0.4), lo, hi)
    mujoco.mj_forward(m, d)
    return m, d


@pytest.mark.parametrize("task", tasks.TASKS)
def test_task_depth_matches_mj_ray(task):
    m, d = task_state(task, seed=7)
    cameras = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)]
    for required in ("top", "angle", "left_wrist", "right_wrist"):
        assert required in cameras, f"{task}: camera {required!r} missing"
    r = Renderer(m, cameras, H, W)
    out = jax.tree.map(np.asarray, jax.jit(r.cast)(mjx.put_data(m, d), np.zeros(m.ngeom, bool)))
    for c, cam in enumerate(cameras):
        depth, geom, _ = mj_ray_image(m, d, cam, H, W)
        agree = depth_agreement(out["depth"][c], depth)
        assert agree >= 0.995, f"{task}/{cam}: {agree:.4f} of pixels within 1 mm"
        # Guard against a vacuous pass (a camera that sees only sky agrees trivially).
        assert np.mean(geom >= 0) > 0.1, f"{task}/{cam}: camera sees almost nothing"
