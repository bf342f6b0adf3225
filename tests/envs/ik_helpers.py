"""Crude joint-space plans for tests: damped-least-squares IK with MuJoCo's C kinematics.

Test-only scaffolding (the scripted demonstrations build their own IK in JAX): enough to put a
gripper's pad centre at a point with a given orientation and to turn end-effector waypoints into
20 Hz joint-target actions.
"""

import mujoco
import numpy as np

from envs import scene

# Gripper frames (columns: approach x, closing y, z) for a top-down grasp with fingers closing
# along world y, per arm.
DOWN = {
    "right": np.column_stack([[0, 0, -1], [0, -1, 0], [-1, 0, 0]]).astype(float),
    "left": np.column_stack([[0, 0, -1], [0, 1, 0], [1, 0, 0]]).astype(float),
}


class ArmIK:
    """IK for one arm of an env's model (other joints held at their values in `qpos`)."""

    def __init__(self, env, arm: str):
        self.m = env.mj_model
        self.d = mujoco.MjData(self.m)
        self.arm = arm
        self.a = scene.ARMS.index(arm)
        self.qadr = env.ids.arm_qpos[self.a]
        self.dadr = env.ids.arm_dof[self.a]
        self.site = env.ids.pinch_site[arm]

    def solve(self, qpos: np.ndarray, pos, rot, iters: int = 100) -> tuple[np.ndarray, float]:
        """Joint values [6] putting the pinch site at `pos` [3] with frame `rot` [3, 3]; and the error."""
        d = self.d
        d.qpos[:] = qpos
        jp = np.zeros((3, self.m.nv))
        jr = np.zeros((3, self.m.nv))
        err = np.inf
        for _ in range(iters):
            mujoco.mj_kinematics(self.m, d)
            mujoco.mj_comPos(self.m, d)
            x = d.site_xpos[self.site]
            r = d.site_xmat[self.site].reshape(3, 3)
            e = np.r_[pos - x, 0.5 * sum(np.cross(r[:, i], rot[:, i]) for i in range(3))]
            err = float(np.linalg.norm(e))
            if err < 1e-6:
                break
            mujoco.mj_jacSite(self.m, d, jp, jr, self.site)
            jac = np.vstack([jp[:, self.dadr], jr[:, self.dadr]])
            d.qpos[self.qadr] += jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), e)
        return d.qpos[self.qadr].copy(), err


def plan(env, qpos0: np.ndarray, arm: str, waypoints, rot, control_dt: float, other_action=None):
    """20 Hz actions [T, 14] moving `arm`'s pinch point linearly between waypoints.

    waypoints: [(time s, position [3], gripper 0..1), ...] starting at time 0; the other arm holds
    `other_action` (default: its pose in qpos0). Returns (actions, max IK error).
    """
    ik = ArmIK(env, arm)
    start = np.asarray(env.qpos_obs(qpos0))
    if other_action is not None:
        start = np.asarray(other_action, dtype=np.float32).copy()
    t_end = waypoints[-1][0]
    n = int(round(t_end / control_dt))
    actions = np.tile(start, (n, 1)).astype(np.float32)
    q = np.array(qpos0, dtype=np.float64)
    worst = 0.0
    for k in range(n):
        t = (k + 1) * control_dt
        i = max(j for j in range(len(waypoints) - 1) if waypoints[j][0] <= t + 1e-9)
        t0, p0, g0 = waypoints[i]
        t1, p1, g1 = waypoints[min(i + 1, len(waypoints) - 1)]
        a = 1.0 if t1 <= t0 else float(np.clip((t - t0) / (t1 - t0), 0, 1))
        pos = (1 - a) * np.asarray(p0) + a * np.asarray(p1)
        joints, err = ik.solve(q, pos, rot)
        worst = max(worst, err)
        q[ik.qadr] = joints
        actions[k, ik.a * 7 : ik.a * 7 + 6] = joints
        actions[k, ik.a * 7 + 6] = (1 - a) * g0 + a * g1
    return actions, worst


def grasp_qpos(env, placements, objects, base_qpos=None):
    """Full qpos with grippers placed top-down around points and objects at given positions.

    placements: {arm: (pinch position [3], finger position x in metres)}; the other arm stays at the
    start pose. objects: [n_obj, 3] positions (identity orientation). Returns (qpos [nq], arms action
    [14] with the fingers' normalised positions).
    """
    qpos = np.asarray(env.make_qpos(objects=np.asarray(objects, np.float32)), np.float64)
    if base_qpos is not None:
        qpos = np.array(base_qpos, np.float64)
    arms = np.asarray(env.qpos_obs(qpos), np.float64).copy()
    for arm, (pinch, finger) in placements.items():
        ik = ArmIK(env, arm)
        joints, err = ik.solve(qpos, np.asarray(pinch, float), DOWN[arm])
        if err > 1e-4:
            raise RuntimeError(f"IK for the {arm} arm at {pinch} failed (error {err:.2e})")
        a = scene.ARMS.index(arm)
        qpos[ik.qadr] = joints
        fl, fr = env.ids.finger_qpos[a]
        qpos[fl], qpos[fr] = finger, -finger
        arms[a * 7 : a * 7 + 6] = joints
        arms[a * 7 + 6] = scene.gripper_normalize(finger)
    return qpos.astype(np.float32), arms.astype(np.float32)


def pinch_position(env, qpos, arm: str) -> np.ndarray:
    """World position [3] of `arm`'s pinch site for a full qpos."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    return d.site_xpos[env.ids.pinch_site[arm]].copy()


def brush_start(env):
    """(qpos [nq], action [14]) for a brief touch: the cube on the table at (-0.05, 0.5), the left
    gripper top-down around it with its pads on the cube's faces, and an action that opens the
    gripper at once (the pads leave the cube within the first control step). Transfer Cube only."""
    from envs.tasks import transfer_cube

    cube = np.array([-0.05, 0.5, transfer_cube.CUBE_HALF])
    qpos, action = grasp_qpos(env, {"left": (cube, transfer_cube.CUBE_HALF + scene.PAD_INSET)}, cube[None])
    action[6] = 1.0  # open
    return qpos, action
