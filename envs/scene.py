"""MJCF of the bimanual scene: two 6-DoF ViperX-300s-like arms over a table, with cameras.

Primitive geoms only, for MJX's fast collision paths and the ray caster. Kinematics follow the
ViperX 300s of ACT's ALOHA simulation; dynamics are tuned for MJX at 5 ms steps. Collision pairs
are kept minimal: links, housings and finger plates are visual only; each finger has one collision
capsule (the pad) on its inner face (two line contacts on opposite faces plus condim 4 friction
hold a box); pads collide with objects and the table, objects with each other and the table, pads
never with pads; the table is a plane. Every geom is visible (ray casting skips alpha 0); names are
prefixed by arm (`left/`, `right/`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

# ------------------------------------------------------------------------------------------------
# Robot facts (ViperX 300s as in ACT's ALOHA scene).

ARMS = ("left", "right")
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
# [6, 2] joint ranges (radians), in ARM_JOINTS order.
ARM_JOINT_RANGES = np.array(
    [
        [-3.14158, 3.14158],
        [-1.85005, 1.25664],
        [-1.76278, 1.6057],
        [-3.14158, 3.14158],
        [-1.8675, 2.23402],
        [-3.14158, 3.14158],
    ]
)
START_ARM_QPOS = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0])
START_FINGER = 0.024
# Finger slide-joint range of the left finger (the right finger is mirrored: [-0.057, -0.021]).
FINGER_RANGE = (0.021, 0.057)
# Gripper normalisation: finger position x (metres) <-> g in [0, 1] with x = CLOSE + g (OPEN - CLOSE).
GRIPPER_OPEN = 0.058
GRIPPER_CLOSE = 0.01844

BASE_POS = {"left": (-0.469, 0.5, 0.0), "right": (0.469, 0.5, 0.0)}
BASE_YAW = {"left": 0.0, "right": math.pi}
TABLE_POS = (0.0, 0.6, 0.0)
TABLE_HALF = (0.61, 0.37)

# Link offsets in the parent frame.
SHOULDER_OFFSET = (0.0, 0.0, 0.079)
UPPER_ARM_OFFSET = (0.0, 0.0, 0.04805)
UPPER_FOREARM_OFFSET = (0.05955, 0.0, 0.3)
LOWER_FOREARM_OFFSET = (0.2, 0.0, 0.0)
WRIST_OFFSET = (0.1, 0.0, 0.0)
GRIPPER_OFFSET = (0.069744, 0.0, 0.0)
FINGER_OFFSET = (0.0687, 0.0, 0.0)  # finger bodies in the gripper frame, sliding along y
CAMERA_FOCUS = (0.15, 0.0, 0.01)  # in the gripper frame
WRIST_CAMERA_POS = (-0.1, 0.0, 0.16)  # in the gripper frame

# Finger pad (collision capsule) geometry in the finger frame: the capsule runs along x, its inner
# surface lies PAD_INSET inside the finger's joint position, so the gap between pads is
# 2 (x - PAD_INSET): 1.4 cm fully closed (x = 0.021) and 8.6 cm fully open (x = 0.057).
PAD_RADIUS = 0.006
PAD_INSET = 0.014
PAD_X = (0.030, 0.062)  # capsule segment end points along the finger (finger frame)
PINCH_POINT = (0.0687 + 0.046, 0.0, 0.0)  # centre between the pads, gripper frame

CAMERA_FOVY = 78.0
WRIST_CAMERA_FOVY = 20.0
# Static cameras: name -> (position, look-at point).
STATIC_CAMERAS = {
    "top": ((0.0, 0.6, 0.8), TABLE_POS),
    "angle": ((0.0, 0.0, 0.6), TABLE_POS),
    "left_pillar": ((-0.5, 0.2, 0.6), TABLE_POS),
    "right_pillar": ((0.5, 0.2, 0.6), TABLE_POS),
}
CAMERAS = ("top", "angle", "left_wrist", "right_wrist", "left_pillar", "right_pillar", "front_close")

# Table colours for the paper's appearance shifts (RGB in [0, 1]); `default` is ACT's table.
TABLE_COLORS = {
    "default": (0.2, 0.2, 0.2),
    "black": (0.03, 0.03, 0.03),
    "purple": (0.42, 0.2, 0.58),
    "white": (0.93, 0.93, 0.93),
}

# Scene colours (RGBA).
RGBA = {
    "floor": (0.55, 0.52, 0.47, 1.0),
    "table_legs": (0.32, 0.3, 0.28, 1.0),
    "link": (0.62, 0.63, 0.66, 1.0),
    "motor": (0.1, 0.1, 0.11, 1.0),
    "gripper": (0.22, 0.22, 0.24, 1.0),
    "finger": (0.14, 0.14, 0.15, 1.0),
    "pad": (0.05, 0.05, 0.05, 1.0),
    "red": (0.85, 0.12, 0.1, 1.0),
    "green": (0.12, 0.68, 0.2, 1.0),
    "blue": (0.12, 0.3, 0.85, 1.0),
}

# Collision bits.
TABLE_BIT, PAD_BIT, OBJECT_BIT, PIN_BIT = 1, 2, 4, 8


# ------------------------------------------------------------------------------------------------
# Dynamics options.


@dataclasses.dataclass(frozen=True)
class Physics:
    """Solver settings and actuator tuning of the scene (the defaults are the tuned ones).

    Gains are per joint in ARM_JOINTS order; damping is chosen for near-critical damping of each
    joint's position servo given its armature and the arm's inertia at the start pose.
    """

    timestep: float = 0.005
    iterations: int = 6
    ls_iterations: int = 6
    solver: str = "Newton"
    cone: str = "pyramidal"
    impratio: float = 1.0
    gravity_compensation: bool = True
    kp: tuple[float, ...] = (800.0, 1200.0, 1000.0, 150.0, 200.0, 80.0)
    damping: tuple[float, ...] = (26.0, 37.0, 35.0, 4.2, 5.5, 2.2)
    armature: tuple[float, ...] = (0.1, 0.1, 0.1, 0.02, 0.02, 0.01)
    force_range: tuple[float, ...] = (60.0, 80.0, 60.0, 15.0, 15.0, 10.0)
    finger_kp: float = 300.0
    finger_damping: float = 10.0
    finger_armature: float = 0.05
    finger_force: float = 12.0
    object_friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    pad_friction: tuple[float, float, float] = (1.5, 0.01, 0.0001)
    # Pad contacts take the pad's parameters (geom priority): stiffer than the default soft contact
    # so a pinched object neither sinks into the pads nor creeps out of them.
    pad_solref: tuple[float, float] = (0.01, 1.0)
    pad_solimp: tuple[float, float, float] = (0.99, 0.999, 0.001)
    # MJX culling (see mujoco.mjx collision_driver): per collision-function group keep only the
    # `max_geom_pairs` nearest candidate pairs (planes excluded); -1 disables.
    max_geom_pairs: int = -1
    max_contact_points: int = 32

    def __post_init__(self):
        for name in ("kp", "damping", "armature", "force_range"):
            value = getattr(self, name)
            if len(value) != len(ARM_JOINTS):
                raise ValueError(
                    f"Physics.{name} has {len(value)} entries; expected {len(ARM_JOINTS)} (one per joint "
                    f"{ARM_JOINTS})"
                )
        if self.timestep <= 0:
            raise ValueError(f"Physics.timestep must be positive, got {self.timestep}")


# ------------------------------------------------------------------------------------------------
# Small geometry helpers.


def fmt(values: Sequence[float]) -> str:
    """Numbers as an MJCF attribute value: "0.1 0 2.5"."""
    return " ".join(f"{float(v):.6g}" for v in values)


def look_at_xyaxes(pos: Sequence[float], target: Sequence[float], up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera x and y axes ([6]) for a camera at `pos` looking at `target` (MuJoCo's -z forward).

    Matches MuJoCo's `targetbody` convention: x is orthogonal to the viewing direction and `up`; when
    they are parallel (a camera looking straight down), x falls back to +x of the frame.
    """
    pos, target, up = (np.asarray(v, dtype=np.float64) for v in (pos, target, up))
    z = pos - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.concatenate([x, y])


def gripper_normalize(x):
    """Finger position (metres, left finger convention) -> normalised gripper value (0 closed, 1 open)."""
    return (x - GRIPPER_CLOSE) / (GRIPPER_OPEN - GRIPPER_CLOSE)


def gripper_unnormalize(g):
    """Normalised gripper value -> finger position command (metres, left finger convention)."""
    return GRIPPER_CLOSE + g * (GRIPPER_OPEN - GRIPPER_CLOSE)


# ------------------------------------------------------------------------------------------------
# MJCF generation.


def _visual(kind: str, rgba_name: str, **attrs) -> str:
    """A visual-only geom (no collisions)."""
    body = " ".join(f'{k}="{v}"' for k, v in attrs.items())
    return f'<geom type="{kind}" contype="0" conaffinity="0" rgba="{fmt(RGBA[rgba_name])}" {body}/>'


def _arm_xml(arm: str, physics: Physics) -> str:
    """MJCF body tree of one arm (prefix `arm/`)."""
    p = arm + "/"
    base = fmt(BASE_POS[arm])
    yaw = BASE_YAW[arm]
    quat = fmt((math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)))
    grav = ' gravcomp="1"' if physics.gravity_compensation else ""
    ranges = {j: fmt(ARM_JOINT_RANGES[i]) for i, j in enumerate(ARM_JOINTS)}

    def joint(i: int, axis: str) -> str:
        j = ARM_JOINTS[i]
        # Arm joints are unlimited in the solver (their targets are clipped to the range instead):
        # limit rows would be paid for by every step of every env. The range is kept for reference.
        return (
            f'<joint name="{p}{j}" axis="{axis}" range="{ranges[j]}" limited="false" '
            f'damping="{physics.damping[i]:.6g}" armature="{physics.armature[i]:.6g}"/>'
        )

    fl, fh = FINGER_RANGE
    cam_xy = fmt(look_at_xyaxes(WRIST_CAMERA_POS, CAMERA_FOCUS))
    pad_y = -(PAD_INSET - PAD_RADIUS)  # left finger: pad centre inside of the joint position

    def finger(side: str, sign: float) -> str:
        # sign +1: left finger (at +y, pad facing -y); -1: right finger.
        rng = fmt((fl, fh)) if sign > 0 else fmt((-fh, -fl))
        y = sign * pad_y
        plate_y = sign * (0.004)
        return f"""
          <body name="{p}{side}_finger" pos="{fmt(FINGER_OFFSET)}"{grav}>
            <joint name="{p}{side}_finger" type="slide" axis="0 1 0" range="{rng}"
                   damping="{physics.finger_damping:.6g}" armature="{physics.finger_armature:.6g}"/>
            {_visual("box", "finger", name=f"{p}{side}_finger_plate", pos=fmt((0.035, plate_y, 0.0)),
                     size="0.035 0.004 0.012", mass="0.03")}
            <geom name="{p}{side}_pad" type="capsule" fromto="{fmt((PAD_X[0], y, 0.0, PAD_X[1], y, 0.0))}"
                  size="{PAD_RADIUS}" contype="{PAD_BIT}" conaffinity="{TABLE_BIT}" condim="4" priority="1"
                  friction="{fmt(physics.pad_friction)}" solref="{fmt(physics.pad_solref)}"
                  solimp="{fmt(physics.pad_solimp)}" mass="0.01" rgba="{fmt(RGBA["pad"])}"/>
          </body>"""

    return f"""
    <body name="{p}base_link" pos="{base}" quat="{quat}">
      {_visual("box", "motor", name=f"{p}base", pos="0 0 0.035", size="0.06 0.06 0.035")}
      <body name="{p}shoulder_link" pos="{fmt(SHOULDER_OFFSET)}"{grav}>
        {joint(0, "0 0 1")}
        {_visual("cylinder", "motor", name=f"{p}shoulder", pos="0 0 0.02", size="0.04 0.025", mass="0.8")}
        <body name="{p}upper_arm_link" pos="{fmt(UPPER_ARM_OFFSET)}"{grav}>
          {joint(1, "0 1 0")}
          {_visual("capsule", "link", name=f"{p}upper_arm", fromto=fmt((0, 0, 0, *UPPER_FOREARM_OFFSET)),
                   size="0.025", mass="0.8")}
          {_visual("cylinder", "motor", name=f"{p}shoulder_motor", pos="0 0 0", zaxis="0 1 0",
                   size="0.035 0.04", mass="0.1")}
          <body name="{p}upper_forearm_link" pos="{fmt(UPPER_FOREARM_OFFSET)}"{grav}>
            {joint(2, "0 1 0")}
            {_visual("capsule", "link", name=f"{p}upper_forearm", fromto="0 0 0 0.2 0 0", size="0.022",
                     mass="0.4")}
            {_visual("cylinder", "motor", name=f"{p}elbow_motor", pos="0 0 0", zaxis="0 1 0",
                     size="0.03 0.035", mass="0.1")}
            <body name="{p}lower_forearm_link" pos="{fmt(LOWER_FOREARM_OFFSET)}"{grav}>
              {joint(3, "1 0 0")}
              {_visual("capsule", "link", name=f"{p}lower_forearm", fromto="0 0 0 0.1 0 0", size="0.018",
                       mass="0.3")}
              <body name="{p}wrist_link" pos="{fmt(WRIST_OFFSET)}"{grav}>
                {joint(4, "0 1 0")}
                {_visual("cylinder", "motor", name=f"{p}wrist_motor", pos="0 0 0", zaxis="0 1 0",
                         size="0.024 0.03", mass="0.1")}
                {_visual("capsule", "link", name=f"{p}wrist", fromto="0 0 0 0.05 0 0", size="0.016",
                         mass="0.1")}
                <body name="{p}gripper_link" pos="{fmt(GRIPPER_OFFSET)}"{grav}>
                  {joint(5, "1 0 0")}
                  <site name="{p}gripper" pos="0 0 0" size="0.005" rgba="0 0 0 0"/>
                  <site name="{p}pinch" pos="{fmt(PINCH_POINT)}" size="0.005" rgba="0 0 0 0"/>
                  {_visual("box", "gripper", name=f"{p}gripper_housing", pos="0.035 0 0",
                           size="0.035 0.03 0.022", mass="0.25")}
                  {_visual("box", "gripper", name=f"{p}gripper_rail", pos="0.072 0 0.0",
                           size="0.006 0.068 0.012", mass="0.05")}
                  <body name="{p}camera_focus" pos="{fmt(CAMERA_FOCUS)}"/>
                  <camera name="{arm}_wrist" pos="{fmt(WRIST_CAMERA_POS)}" xyaxes="{cam_xy}"
                          fovy="{WRIST_CAMERA_FOVY}"/>
                  {finger("left", 1.0)}
                  {finger("right", -1.0)}
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def _actuators_xml(physics: Physics) -> str:
    def position(name, kp, lo, hi, force):
        return (f'<position name="{name}" joint="{name}" kp="{kp:.6g}" ctrlrange="{lo:.6g} {hi:.6g}" '
                f'forcerange="{-force:.6g} {force:.6g}"/>')

    lines = []
    for arm in ARMS:
        for i, j in enumerate(ARM_JOINTS):
            lines.append(position(f"{arm}/{j}", physics.kp[i], *ARM_JOINT_RANGES[i], physics.force_range[i]))
        kp, force = physics.finger_kp, physics.finger_force
        lines.append(position(f"{arm}/left_finger", kp, GRIPPER_CLOSE, GRIPPER_OPEN, force))
        lines.append(position(f"{arm}/right_finger", kp, -GRIPPER_OPEN, -GRIPPER_CLOSE, force))
    return "\n    ".join(lines)


def _cameras_xml() -> str:
    lines = []
    for name, (pos, target) in STATIC_CAMERAS.items():
        lines.append(
            f'<camera name="{name}" pos="{fmt(pos)}" xyaxes="{fmt(look_at_xyaxes(pos, target))}" '
            f'fovy="{CAMERA_FOVY}"/>'
        )
    # front_close follows the left gripper's focus point, so it is a target camera (MJX's camlight
    # recomputes it each step).
    lines.append(
        f'<camera name="front_close" pos="0 0.2 0.4" mode="targetbody" target="left/camera_focus" '
        f'fovy="{CAMERA_FOVY}"/>'
    )
    return "\n    ".join(lines)


def scene_xml(objects_xml: str, physics: Physics = Physics(), model_name: str = "aloha") -> str:
    """The full MJCF string: arms, table, cameras, lights, plus the task's `objects_xml` bodies."""
    tx, ty = TABLE_HALF
    leg = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            leg.append(
                _visual("box", "table_legs", name=f"table_leg_{len(leg)}",
                        pos=fmt((sx * (tx - 0.04), sy * (ty - 0.04), -0.4)), size="0.025 0.025 0.36")
            )
    legs = "\n      ".join(leg)
    table_rgba = fmt((*TABLE_COLORS["default"], 1.0))
    custom = ""
    numerics = []
    if physics.max_geom_pairs >= 0:
        numerics.append(f'<numeric name="max_geom_pairs" data="{physics.max_geom_pairs}"/>')
    if physics.max_contact_points >= 0:
        numerics.append(f'<numeric name="max_contact_points" data="{physics.max_contact_points}"/>')
    if numerics:
        custom = "<custom>" + "".join(numerics) + "</custom>"
    return f"""<mujoco model="{model_name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{physics.timestep:.6g}" integrator="implicitfast" solver="{physics.solver}"
          iterations="{physics.iterations}" ls_iterations="{physics.ls_iterations}" cone="{physics.cone}"
          impratio="{physics.impratio:.6g}">
    <flag eulerdamp="disable"/>
  </option>
  {custom}
  <visual>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <global offwidth="640" offheight="480"/>
  </visual>
  <asset>
    <!-- mjx.ray needs at least one material in the model -->
    <material name="floor" rgba="{fmt(RGBA["floor"])}"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0.6 2" dir="0.2 -0.3 -1" diffuse="0.7 0.7 0.7"
           specular="0 0 0" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0.6 -0.76" size="3 3 0.1" material="floor"
          rgba="{fmt(RGBA["floor"])}" contype="0" conaffinity="0"/>
    <body name="table" pos="{fmt(TABLE_POS)}">
      <geom name="table" type="plane" size="{tx} {ty} 0.01" rgba="{table_rgba}" contype="{TABLE_BIT}"
            conaffinity="0" condim="3" priority="2" friction="1 0.005 0.0001"/>
      {_visual("box", "table_legs", name="table_frame", pos="0 0 -0.021", size=f"{tx} {ty} 0.02")}
      {legs}
    </body>
    {_cameras_xml()}
    {_arm_xml("left", physics)}
    {_arm_xml("right", physics)}
    {objects_xml}
  </worldbody>
  <actuator>
    {_actuators_xml(physics)}
  </actuator>
</mujoco>
"""


def object_geom_attrs(physics: Physics, pin: bool = False) -> str:
    """Collision attributes shared by all task objects (condim 4, object friction)."""
    contype = OBJECT_BIT | (PIN_BIT if pin else 0)
    return (
        f'contype="{contype}" conaffinity="{TABLE_BIT | PAD_BIT | OBJECT_BIT}" condim="4" '
        f'friction="{fmt(physics.object_friction)}"'
    )


def table_rgba(color: str) -> np.ndarray:
    """RGBA [4] of a table colour name (see TABLE_COLORS)."""
    if color not in TABLE_COLORS:
        raise ValueError(f"unknown table colour {color!r}; expected one of {sorted(TABLE_COLORS)}")
    return np.array([*TABLE_COLORS[color], 1.0], dtype=np.float32)
