"""Scripted demonstrations: end-effector waypoints per task, turned into joint targets by IK in JAX.

Each task turns the initial object poses into one waypoint schedule per arm: static times (s),
pinch-point targets (between the finger pads), gripper orientations and gripper commands (1 open,
0 closed), interpolated linearly (orientations by slerp); control step t targets the schedule at
(t + 1) * control_dt. Each step runs IK_ITERS damped-least-squares updates on a closed-form forward
kinematics of the ViperX chain (orientation rows weighted by ORI_WEIGHT m/rad, steps clipped to
MAX_DQ, joints to their ranges), warm-started from the previous step. Pitching down from the start
pose crosses the wrist singularity, so each plan first pitches the gripper in place (READY_TIME) to
stay on the forearm_roll ~ 0 branch. Plans are open loop (as ACT's): `ScriptedController` plans
once in `start`. A gripper pitched by `pitch` reaches pad_reach(pitch) below the pinch point.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene

# IK settings (see module docstring).
IK_ITERS = 4
IK_DAMPING = 0.01
ORI_WEIGHT = 0.3
MAX_DQ = 0.35
_AXES = "zyyxyx"  # joint axes of scene.ARM_JOINTS in their link frames
_OFFSETS = np.array(
    [
        scene.SHOULDER_OFFSET,
        scene.UPPER_ARM_OFFSET,
        scene.UPPER_FOREARM_OFFSET,
        scene.LOWER_FOREARM_OFFSET,
        scene.WRIST_OFFSET,
        scene.GRIPPER_OFFSET,
    ],
    dtype=np.float64,
)
_PINCH = np.asarray(scene.PINCH_POINT, dtype=np.float64)
_JOINT_LO = scene.ARM_JOINT_RANGES[:, 0].astype(np.float32)
_JOINT_HI = scene.ARM_JOINT_RANGES[:, 1].astype(np.float32)

# Pad capsule: half-length along the approach axis around the pinch point, and radius.
PAD_HALF_LENGTH = 0.5 * (scene.PAD_X[1] - scene.PAD_X[0])


def pad_reach(pitch_deg: float) -> float:
    """How far (m) the pads reach below the pinch point for a gripper pitched down by `pitch_deg`."""
    return PAD_HALF_LENGTH * math.sin(math.radians(pitch_deg)) + scene.PAD_RADIUS


# --------------------------------------------------------------------------------------------------
# Rotations and quaternions (w, x, y, z).


def rot_np(axis: str, angle: float) -> np.ndarray:
    """Rotation matrix [3, 3] about world axis "x", "y" or "z" (numpy, for constants)."""
    return np.asarray(_rot(axis, angle, np), dtype=np.float64)


def _rot(axis: str, angle, xp=jnp):
    c, s = xp.cos(angle), xp.sin(angle)
    o, z = xp.ones_like(angle), xp.zeros_like(angle)
    if axis == "x":
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "y":
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return xp.stack([xp.stack(r) for r in rows])


def mat_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] -> unit quaternion [4] (w, x, y, z), w >= 0 (numpy, for constants)."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = np.zeros(4)
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.asarray(q, dtype=np.float64)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Unit quaternion [4] (w, x, y, z) -> rotation matrix [3, 3]."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def slerp(q0: jax.Array, q1: jax.Array, a: jax.Array) -> jax.Array:
    """Spherical interpolation between unit quaternions [4] at fraction a in [0, 1] (shortest arc)."""
    d = jnp.dot(q0, q1)
    q1 = jnp.where(d < 0, -q1, q1)
    d = jnp.abs(d)
    theta = jnp.arccos(jnp.clip(d, -1.0, 1.0))
    sin_t = jnp.sin(theta)
    small = sin_t < 1e-6
    w0 = jnp.where(small, 1.0 - a, jnp.sin((1.0 - a) * theta) / jnp.where(small, 1.0, sin_t))
    w1 = jnp.where(small, a, jnp.sin(a * theta) / jnp.where(small, 1.0, sin_t))
    q = w0 * q0 + w1 * q1
    return q / jnp.linalg.norm(q)


# --------------------------------------------------------------------------------------------------
# Forward kinematics and IK of one arm.


def forward_kinematics(q: jax.Array, arm: str) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Pinch point [3], gripper frame [3, 3] (columns: approach, closing, normal) and the geometric
    Jacobian [6, 6] (rows: linear velocity of the pinch point, angular velocity; columns: joints)
    of `arm` ("left" / "right") at joint angles q [6] (world frame)."""
    q = jnp.asarray(q, dtype=jnp.float32)
    rot = jnp.asarray(rot_np("z", scene.BASE_YAW[arm]), dtype=jnp.float32)
    pos = jnp.asarray(scene.BASE_POS[arm], dtype=jnp.float32)
    axes, origins = [], []
    for i, ax in enumerate(_AXES):
        pos = pos + rot @ jnp.asarray(_OFFSETS[i], dtype=jnp.float32)
        rot = rot @ _rot(ax, q[i])
        axes.append(rot[:, "xyz".index(ax)])
        origins.append(pos)
    pinch = pos + rot @ jnp.asarray(_PINCH, dtype=jnp.float32)
    axes = jnp.stack(axes)  # [6, 3]
    lin = jnp.cross(axes, pinch[None, :] - jnp.stack(origins))  # [6, 3]
    jac = jnp.concatenate([lin, axes], axis=1).T  # [6, 6]
    return pinch, rot, jac


def forward_kinematics_np(q: np.ndarray, arm: str) -> tuple[np.ndarray, np.ndarray]:
    """Numpy twin of forward_kinematics (pinch point [3], frame [3, 3]) for static constants."""
    rot = rot_np("z", scene.BASE_YAW[arm])
    pos = np.asarray(scene.BASE_POS[arm], dtype=np.float64)
    for i, ax in enumerate(_AXES):
        pos = pos + rot @ _OFFSETS[i]
        rot = rot @ rot_np(ax, float(q[i]))
    return pos + rot @ _PINCH, rot


def pose_error(pinch: jax.Array, rot: jax.Array, target_pos: jax.Array, target_rot: jax.Array) -> jax.Array:
    """[6]: position error (m) and orientation error (rotation vector, rad, exact up to ~90 degrees)."""
    e_rot = 0.5 * jnp.sum(jnp.cross(rot.T, target_rot.T), axis=0)
    return jnp.concatenate([target_pos - pinch, e_rot])


def ik_solve(q: jax.Array, arm: str, target_pos: jax.Array, target_rot: jax.Array, iters: int = IK_ITERS):
    """Damped-least-squares IK from q [6] towards a pinch-point target [3] / frame [3, 3].

    Returns (q [6] within the joint ranges, final error [6])."""
    w = jnp.asarray([1.0, 1.0, 1.0, ORI_WEIGHT, ORI_WEIGHT, ORI_WEIGHT], dtype=jnp.float32)
    lo, hi = jnp.asarray(_JOINT_LO), jnp.asarray(_JOINT_HI)

    eye = jnp.eye(6, dtype=jnp.float32)

    def body(q, _):
        pinch, rot, jac = forward_kinematics(q, arm)
        e = w * pose_error(pinch, rot, target_pos, target_rot)
        jw = w[:, None] * jac
        dq = jw.T @ jnp.linalg.solve(jw @ jw.T + IK_DAMPING**2 * eye, e)
        dq = jnp.clip(dq, -MAX_DQ, MAX_DQ)
        return jnp.clip(q + dq, lo, hi), None

    q, _ = jax.lax.scan(body, q, None, length=iters)
    pinch, rot, _ = forward_kinematics(q, arm)
    return q, pose_error(pinch, rot, target_pos, target_rot)


# --------------------------------------------------------------------------------------------------
# Waypoint schedules.


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Waypoints of one arm. times: static seconds [K] (non-decreasing, times[0] = 0); pos: pinch
    targets [K, 3]; quat: gripper orientations [K, 4]; grip: gripper commands [K] (1 open)."""

    times: np.ndarray
    pos: jax.Array
    quat: jax.Array
    grip: jax.Array

    def at(self, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(pos [3], rotation [3, 3], grip []) at time t (seconds; held after the last waypoint)."""
        times = jnp.asarray(self.times, dtype=jnp.float32)
        k = len(self.times)
        i = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, k - 2)
        t0, t1 = times[i], times[i + 1]
        a = jnp.clip((t - t0) / jnp.maximum(t1 - t0, 1e-9), 0.0, 1.0)
        a = jnp.where(t1 > t0, a, 1.0)
        pos = (1 - a) * self.pos[i] + a * self.pos[i + 1]
        quat = slerp(self.quat[i], self.quat[i + 1], a)
        grip = (1 - a) * self.grip[i] + a * self.grip[i + 1]
        return pos, quat_to_mat(quat), grip


def _as_quat(rot) -> jax.Array:
    if isinstance(rot, np.ndarray) and rot.shape == (3, 3):
        return jnp.asarray(mat_to_quat(rot), dtype=jnp.float32)
    q = jnp.asarray(rot, dtype=jnp.float32)
    if q.shape != (4,):
        raise ValueError(f"orientation must be a rotation matrix [3, 3] or a quaternion [4], got shape {q.shape}")
    return q


class ScheduleBuilder:
    """Builds one arm's schedule step by step: `move(t, pos=..., rot=..., grip=...)` adds a waypoint
    at time t (seconds), keeping any field left out from the previous waypoint."""

    def __init__(self, pos, rot, grip):
        self._t = [0.0]
        self._pos = [jnp.asarray(pos, dtype=jnp.float32)]
        self._quat = [_as_quat(rot)]
        self._grip = [jnp.asarray(grip, dtype=jnp.float32)]

    def move(self, t: float, pos=None, rot=None, grip=None) -> "ScheduleBuilder":
        """rot: a rotation matrix [3, 3] (numpy) or a quaternion [4] (may depend on the spawn)."""
        if t < self._t[-1]:
            raise ValueError(f"waypoint time {t} s is before the previous waypoint at {self._t[-1]} s")
        self._t.append(float(t))
        self._pos.append(self._pos[-1] if pos is None else jnp.asarray(pos, dtype=jnp.float32))
        self._quat.append(self._quat[-1] if rot is None else _as_quat(rot))
        self._grip.append(self._grip[-1] if grip is None else jnp.asarray(grip, dtype=jnp.float32))
        return self

    def hold(self, t: float) -> "ScheduleBuilder":
        """Stay where the last waypoint is until time t."""
        return self.move(t)

    @property
    def time(self) -> float:
        return self._t[-1]

    def build(self) -> Schedule:
        return Schedule(
            times=np.asarray(self._t, dtype=np.float32),
            pos=jnp.stack(self._pos),
            quat=jnp.stack(self._quat),
            grip=jnp.stack(self._grip),
        )


# Gripper frames (columns: approach, closing axis, normal), world frame.
def pitched(arm: str, pitch_deg: float) -> np.ndarray:
    """Approach from the arm's own side (left from -x, right from +x) pitched down by pitch_deg,
    fingers closing along world y."""
    return rot_np("z", scene.BASE_YAW[arm]) @ rot_np("y", math.radians(pitch_deg))


def top_down_closing_x(arm: str) -> np.ndarray:
    """Approach straight down, fingers closing along world x."""
    return pitched(arm, 90.0) @ rot_np("x", math.pi / 2)


def rolled(arm: str, roll_deg: float = 90.0) -> np.ndarray:
    """Horizontal approach from the arm's side, rolled about the approach axis (90: closing along z)."""
    return rot_np("z", scene.BASE_YAW[arm]) @ rot_np("x", math.radians(roll_deg))


OPEN, CLOSED = 1.0, 0.0
START_GRIP = float(scene.gripper_normalize(scene.START_FINGER))


# Time (s) to turn the gripper to its first working orientation at the start position.
READY_TIME = 0.6


def start_builder(arm: str, pitch_deg: float | None = None) -> ScheduleBuilder:
    """A schedule from the start pose; with `pitch_deg`, first pitches the gripper in place (by
    READY_TIME). The start pose has wrist_angle < 0, so pitching down crosses the wrist singularity;
    doing that where no roll is asked for (in the arm's own vertical plane) keeps the IK on the
    forearm_roll = 0 branch."""
    pos, rot = forward_kinematics_np(scene.START_ARM_QPOS, arm)
    b = ScheduleBuilder(pos, rot, START_GRIP)
    if pitch_deg is not None:
        b.move(READY_TIME, rot=pitched(arm, pitch_deg))
    return b


# --------------------------------------------------------------------------------------------------
# Task plans: objects [n_obj, 7] (pos, quat; env.object_names order) -> (left, right) Schedules.

Z = np.array([0.0, 0.0, 1.0], dtype=np.float32)
X = np.array([1.0, 0.0, 0.0], dtype=np.float32)


def _pick(b: ScheduleBuilder, t: float, obj, offset, rot, *, grip=OPEN, approach=0.08, t_above=1.6,
          t_down=0.8, t_close=0.6) -> float:
    """Open (to `grip`) above the object, descend, close, with the pinch point at obj + offset;
    returns the time the gripper is closed."""
    b.move(t + t_above, pos=obj + offset + approach * Z, rot=rot, grip=grip)
    b.move(b.time + t_down, pos=obj + offset)
    b.move(b.time + t_close, grip=CLOSED)
    return b.time


def _v(*xyz) -> jax.Array:
    return jnp.asarray(xyz, dtype=jnp.float32)


def plan_transfer_cube(objects: jax.Array) -> tuple[Schedule, Schedule]:
    """ACT's Transfer Cube schedule retimed (50 Hz steps / 50 -> seconds), with the handover
    re-ordered so the left gripper closes before the right one opens. The right gripper (pitched 60
    degrees) brings the cube to the meet point; the left one, rolled 90 degrees so that its fingers
    close on the cube's top and bottom faces, moves in from 10 cm away, closes and pulls back."""
    cube = objects[0, :3]
    meet = _v(0.0, 0.5, 0.25)
    lift = _v(0.0, 0.0, 0.005)
    right = start_builder("right", 60.0)
    _pick(right, 0.0, cube, lift, pitched("right", 60.0), t_above=1.6, t_down=0.8, t_close=0.6)
    right.move(4.0, pos=meet + 0.05 * X + lift)
    right.move(4.4, pos=meet + lift)
    right.hold(5.8)
    right.move(6.4, grip=OPEN)
    right.move(7.2, pos=meet + _v(0.1, 0.0, 0.05) + lift)
    right.hold(8.0)

    left = start_builder("left")
    left.move(2.4, pos=meet - 0.1 * X, rot=rolled("left", 90.0), grip=OPEN)
    left.hold(4.4)
    left.move(5.0, pos=meet)
    left.move(5.6, grip=CLOSED)
    left.hold(6.6)
    left.move(7.6, pos=meet - 0.1 * X)
    left.hold(8.0)
    return left.build(), right.build()


# Insertion: the peg's centre relative to the socket axis. The pads centre each object on its
# pinch point along y (their closing axis), so lateral offsets are the precise ones: the peg enters
# on the axis, taps the +y side plate's inner face (1.5 mm into it: the peg touches the socket, the
# Contact stage, which stays latched), returns to the axis and is pushed onto the pin.
INSERT_TAP_DY = 0.0095
# The peg (2 cm high) is held almost horizontally, so the whole length of each pad presses on its
# side face: two contacts 3 cm apart per pad hold it against rotation about the closing axis.
PEG_PITCH = 20.0


def plan_insertion(objects: jax.Array) -> tuple[Schedule, Schedule]:
    """ACT's Insertion schedule retimed, with a slower, two-phase final approach.

    Pads on the objects' +-y faces. The right gripper (pitched PEG_PITCH, pads 3 mm off the table)
    takes the peg, the left one (pitched 60 degrees) the socket; both meet around (0, 0.5, 0.15),
    the peg enters 1 cm, taps the socket's +y side plate, returns to the axis and is pushed 4 mm
    past the pin's face by each arm."""
    peg, socket = objects[0, :3], objects[1, :3]
    meet = _v(0.0, 0.5, 0.15)
    peg_off = _v(0.0, 0.0, pad_reach(PEG_PITCH) + 0.003 - 0.01)
    sock_off = _v(0.0, 0.0, 0.001)
    right = start_builder("right")
    _pick(right, 0.0, peg, peg_off, pitched("right", PEG_PITCH), t_above=2.0, t_down=0.8, t_close=0.6)
    left = start_builder("left", 60.0)
    _pick(left, 0.0, socket, sock_off, pitched("left", 60.0), t_above=2.0, t_down=0.8, t_close=0.6)
    # d: half the distance between the object centres along x (peg tip at d - 0.06, socket opening
    # at 0.06 - d, pin face at 0.04 - d).
    for t, d, dy in ((4.8, 0.1, 0.0), (6.0, 0.055, 0.0), (6.4, 0.055, INSERT_TAP_DY), (6.8, 0.055, 0.0),
                     (7.4, 0.046, 0.0)):
        right.move(t, pos=meet + _v(d, dy, 0.0) + peg_off)
        left.move(t, pos=meet + _v(-d, 0.0, 0.0) + sock_off)
    right.hold(8.0)
    left.hold(8.0)
    return left.build(), right.build()


# Partial opening for blocks on a crowded table: pad inner faces 2.8 cm from the pinch point
# (8 mm clearance around a 4 cm block) keep the pads' outer faces within 4 cm of it.
BLOCK_OPEN = 0.6


def plan_transfer_plus(objects: jax.Array) -> tuple[Schedule, Schedule]:
    """Right picks the blue box, hands it to the left above the red box, left places it there.

    Right: top-down, pads on the blue box's +-x faces; it brings the box to 13 cm above the red box
    and opens once the left has closed. Left: pitched 60 degrees, pads on the free +-y faces, 5 mm
    above the blue box's bottom (so they never touch the red box): it comes in along its approach
    axis, closes, lowers the blue box to 2 mm above its resting height on the red box, opens and
    backs out."""
    red, blue = objects[0, :3], objects[1, :3]
    hand = red + _v(0.0, 0.0, 0.13)
    r_off = _v(0.0, 0.0, 0.01)
    right = start_builder("right", 90.0)
    _pick(right, 0.0, blue, r_off, top_down_closing_x("right"), grip=BLOCK_OPEN, t_above=1.6)
    right.move(3.6, pos=blue + r_off + 0.08 * Z)
    right.move(4.8, pos=hand + r_off)
    right.hold(6.0)
    right.move(6.6, grip=BLOCK_OPEN)
    right.move(7.4, pos=hand + r_off + 0.08 * Z)
    right.move(8.2, pos=hand + r_off + _v(0.1, 0.0, 0.12))
    right.hold(12.0)

    l_rot = pitched("left", 60.0)
    back = -0.08 * jnp.asarray(l_rot[:, 0], dtype=jnp.float32)  # 8 cm back along the approach axis
    l_off = _v(0.0, 0.0, 0.01)
    place = red + _v(0.0, 0.0, 0.02 + 0.015 + 0.002)
    left = start_builder("left", 60.0)
    left.move(3.0, pos=hand + l_off + back, rot=l_rot, grip=BLOCK_OPEN)
    left.hold(4.8)
    left.move(5.4, pos=hand + l_off)
    left.move(6.0, grip=CLOSED)
    left.hold(7.4)
    left.move(8.6, pos=place + l_off)
    left.move(9.2, grip=BLOCK_OPEN)
    left.move(10.0, pos=place + l_off + back)
    left.hold(12.0)
    return left.build(), right.build()


def closing_blocked(target: jax.Array, others: jax.Array, axis: int, half: float = 0.02) -> jax.Array:
    """Whether an object of `others` [M, 3] (blocks of half-size `half`) would be hit by an open
    (BLOCK_OPEN) top-down gripper closing along world `axis` (0: x, 1: y) over `target` [3]."""
    inner = scene.gripper_unnormalize(BLOCK_OPEN) - scene.PAD_INSET
    reach_c = inner + 2 * scene.PAD_RADIUS + half + 0.003  # along the closing axis
    reach_o = scene.PAD_RADIUS + half + 0.003  # across it
    d = jnp.abs(others[:, :2] - target[None, :2])
    return jnp.any((d[:, axis] < reach_c) & (d[:, 1 - axis] < reach_o))


def plan_stack_two_blocks(objects: jax.Array) -> tuple[Schedule, Schedule]:
    """Right lifts the green block out of the way, left stacks the blue block on the red one,
    right stacks the green block on the blue one.

    Right: top-down, fingers closing along y unless a neighbouring block would be in a pad's way
    and closing along x is free; it holds the green block 16 cm above the table until the tower
    is ready. Left: pitched 60 degrees, fingers closing along y. Blocks are released 2 mm above
    their resting height."""
    red, green, blue = objects[0, :3], objects[1, :3], objects[2, :3]
    r_down_y = jnp.asarray(mat_to_quat(pitched("right", 90.0)), dtype=jnp.float32)
    r_down_x = jnp.asarray(mat_to_quat(top_down_closing_x("right")), dtype=jnp.float32)
    others = jnp.stack([red, blue])
    use_x = closing_blocked(green, others, 1) & ~closing_blocked(green, others, 0)
    r_rot = jnp.where(use_x, r_down_x, r_down_y)
    r_off = _v(0.0, 0.0, 0.006)
    right = start_builder("right", 90.0)
    _pick(right, 0.0, green, r_off, r_rot, grip=BLOCK_OPEN, t_above=1.4)
    right.move(3.6, pos=jnp.concatenate([green[:2], _v(0.16)]) + r_off)
    right.hold(8.4)
    right.move(9.4, pos=red + _v(0.0, 0.0, 0.08 + 0.06) + r_off)
    right.move(10.2, pos=red + _v(0.0, 0.0, 0.082) + r_off)
    right.move(10.8, grip=BLOCK_OPEN)
    right.move(11.4, pos=red + _v(0.0, 0.0, 0.082 + 0.06) + r_off)
    right.hold(12.0)

    l_rot = pitched("left", 60.0)
    back = -0.08 * jnp.asarray(l_rot[:, 0], dtype=jnp.float32)
    l_off = _v(0.0, 0.0, 0.007)
    place = red + _v(0.0, 0.0, 0.042)
    left = start_builder("left", 60.0)
    left.move(2.8, pos=blue + l_off + 0.08 * Z, rot=l_rot, grip=BLOCK_OPEN)
    left.hold(3.6)
    left.move(4.4, pos=blue + l_off)
    left.move(5.0, grip=CLOSED)
    left.move(5.6, pos=blue + l_off + 0.08 * Z)
    left.move(6.6, pos=place + l_off + 0.06 * Z)
    left.move(7.4, pos=place + l_off)
    left.move(8.0, grip=BLOCK_OPEN)
    left.move(8.6, pos=place + l_off + back)
    left.move(9.4, pos=red + _v(-0.15, 0.0, 0.2))
    left.hold(12.0)
    return left.build(), right.build()


PLANNERS: dict[str, Callable] = {
    "transfer_cube": plan_transfer_cube,
    "insertion": plan_insertion,
    "transfer_plus": plan_transfer_plus,
    "stack_two_blocks": plan_stack_two_blocks,
}


# --------------------------------------------------------------------------------------------------
# Policy: schedules -> joint-target actions.


class ScriptedPolicy:
    """Open-loop scripted policy of an env: plan(state) -> actions [T, 14] (jittable, vmappable)."""

    def __init__(self, env, num_steps: int | None = None):
        if env.task_name not in PLANNERS:
            raise ValueError(f"no scripted policy for task {env.task_name!r}; available: {sorted(PLANNERS)}")
        self.env = env
        self.planner = PLANNERS[env.task_name]
        self.num_steps = int(num_steps or env.episode_length)
        self.control_dt = float(env.control_dt)

    def plan_from_objects(self, objects: jax.Array, start_qpos: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Actions [T, 14] and IK errors [T, 2, 6] from object poses [n_obj, 7] and the arms' start
        joints [2, 6]."""
        scheds = self.planner(objects)  # (left, right)
        times = (jnp.arange(self.num_steps, dtype=jnp.float32) + 1.0) * self.control_dt

        def step(q, t):
            acts, errs, qs = [], [], []
            for a, arm in enumerate(scene.ARMS):
                pos, rot, grip = scheds[a].at(t)
                qa, err = ik_solve(q[a], arm, pos, rot)
                qs.append(qa)
                errs.append(err)
                acts.append(jnp.concatenate([qa, jnp.clip(grip, 0.0, 1.0)[None]]))
            return jnp.stack(qs), (jnp.concatenate(acts), jnp.stack(errs))

        _, (actions, errors) = jax.lax.scan(step, start_qpos, times)
        return actions, errors

    def plan(self, state) -> jax.Array:
        """Actions f32 [T, 14] for one reset state (vmap over a batch)."""
        return self.plan_with_errors(state)[0]

    def plan_with_errors(self, state) -> tuple[jax.Array, jax.Array]:
        q0 = state.data.qpos[jnp.asarray(self.env.ids.arm_qpos)]  # [2, 6]
        return self.plan_from_objects(self.env.object_poses(state.data), q0)


class ScriptedController:
    """The scripted policy as an evaluation-harness controller (wavelet_jax.evaluation.harness):
    horizon 1; start(params, states) plans the whole batch ([N, T, 14]); query returns the planned
    action of step t as [N, 1, 14]. `params` is ignored (pass None)."""

    horizon = 1

    def __init__(self, env, num_steps: int | None = None):
        self.policy = ScriptedPolicy(env, num_steps)

    def start(self, params, states) -> jax.Array:
        return jax.vmap(self.policy.plan)(states)

    def query(self, params, cstate: jax.Array, states, t: jax.Array) -> jax.Array:
        t = jnp.clip(jnp.asarray(t, dtype=jnp.int32), 0, cstate.shape[1] - 1)
        return jax.lax.dynamic_index_in_dim(cstate, t, axis=1, keepdims=True).astype(jnp.float32)


# --------------------------------------------------------------------------------------------------
# Batched rollouts (recorder, benchmarks).


def qvel_obs(env, data) -> jax.Array:
    """ACT's qvel observation f32 [14]: per arm 6 joint velocities + the normalised gripper velocity
    (left finger velocity / (OPEN - CLOSE))."""
    g = data.qvel[env.ids.finger_dof[:, 0]] / (scene.GRIPPER_OPEN - scene.GRIPPER_CLOSE)  # [2]
    return jnp.concatenate([data.qvel[env.ids.arm_dof], g[:, None]], axis=1).reshape(-1).astype(jnp.float32)


def no_replay(env, n: int, num_steps: int | None = None) -> dict:
    """The `replay` argument of a rollout that replays nothing (every episode is planned)."""
    t = int(num_steps or env.episode_length)
    return {
        "mask": jnp.zeros((n,), bool),
        "qpos0": jnp.zeros((n, env.mj_model.nq), jnp.float32),
        "actions": jnp.zeros((n, t, 14), jnp.float32),
    }


def _select(mask: jax.Array, a, b):
    """Per-episode choice between two pytrees with a leading batch axis: a where mask, else b."""
    return jax.tree.map(lambda x, y: jnp.where(mask.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), a, b)


def make_rollout(env, *, record: bool = True, num_steps: int | None = None):
    """-> rollout(keys [N], replay) running N episodes in one `lax.scan` (jit it).

    Episode i starts from env.reset(keys[i]) and executes its scripted plan, unless
    replay["mask"][i]: then it starts from env.reset_to(split(keys[i])[1], replay["qpos0"][i]) and
    executes replay["actions"][i] [T, 14] open loop (a recorded episode, through the same compiled
    program that recorded it). Pass `no_replay(env, N)` to plan every episode.

    Returns a dict of arrays with a leading batch axis N:
      stages bool [N, 3] (latched stages at the end), stage_steps int32 [N, 3] (first control step
      after which each stage was reached; -1 if never), actions f32 [N, T, 14] (executed), qpos0
      f32 [N, nq] (the reset state's full qpos), objects f32 [N, n_obj, 7] (spawn poses), ik_error
      f32 [N] (the plan's largest pinch-point error, m), and with `record` the observations before
      each action, time-major: obs_qpos / obs_qvel f32 [T, N, 14], images {cam: u8 [T, N, H, W, 3]},
      background {cam: u8 [N, H, W, 3]}.
    """
    policy = ScriptedPolicy(env, num_steps)
    step = jax.vmap(env.step)

    def rollout(keys, replay):
        mask = replay["mask"]
        states = jax.vmap(env.reset)(keys)
        rest = jax.vmap(lambda k: jax.random.split(k)[1])(keys)
        states = _select(mask, jax.vmap(env.reset_to)(rest, replay["qpos0"]), states)
        planned, errors = jax.vmap(policy.plan_with_errors)(states)  # [N, T, 14], [N, T, 2, 6]
        actions = jnp.where(mask[:, None, None], replay["actions"], planned)
        ik_error = jnp.where(mask, 0.0, jnp.linalg.norm(errors[..., :3], axis=-1).max(axis=(1, 2)))

        def body(carry, inputs):
            states, first = carry
            a, t = inputs
            out = {}
            if record:
                out = {
                    "obs_qpos": states.obs["qpos"],
                    "obs_qvel": jax.vmap(lambda d: qvel_obs(env, d))(states.data),
                    "images": states.obs["images"],
                }
            states = step(states, a)
            stages = states.metrics["stages"]
            first = jnp.where((first < 0) & stages, t, first)
            return (states, first), out

        n = keys.shape[0]
        first0 = jnp.full((n, 3), -1, jnp.int32)
        ts = jnp.arange(policy.num_steps, dtype=jnp.int32)
        (final, first), outs = jax.lax.scan(body, (states, first0), (jnp.swapaxes(actions, 0, 1), ts))
        result = {
            "stages": final.metrics["stages"],
            "stage_steps": first,
            "actions": actions,
            "qpos0": states.data.qpos,
            "objects": jax.vmap(env.object_poses)(states.data),
            "ik_error": ik_error,
        }
        if record:
            result.update(outs)
            result["background"] = states.obs["background"]
        return result

    return rollout
