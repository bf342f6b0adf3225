"""Bimanual Insertion (ACT): the left arm picks up a socket, the right arm a peg; insert in mid-air.

Objects: a red peg (box 12 x 2 x 2 cm) and a blue socket made of four plates enclosing a 3.6 x 3.6 cm
channel along x (0.8 cm clearance per side, 1.6 cm in all: the paper's 1-2 cm), with a "pin" box
(8 x 2 x 2 cm) at the centre of the channel, 2 cm inside each opening. The pin collides with the peg
only, so it is the stop an inserted peg meets.

Stages (paper columns): Grasp, Contact, Insert.
  Grasp:   the left gripper touches the socket, the right gripper the peg, and neither object touches
           the table (both picked up).
  Contact: the peg touches the socket (a plate or the pin), neither touching the table.
  Insert:  the peg touches the pin (so it is at least 2 cm deep in the channel, the insertion
           target) with its axis within 10 degrees of the channel's axis, neither touching the table.
ACT's reward: 1 both grippers touch their objects; 2 and both off the table; 3 Contact; 4 Insert.
The paper's 2 cm rule: touching the pin places the peg's tip at the target depth, so it is implied.
"""

import jax.numpy as jnp

from envs.tasks import base

PEG_HALF = (0.06, 0.01, 0.01)
PLATE_XY = (0.06, 0.018, 0.002)  # top and bottom plates (at z +-0.02)
PLATE_XZ = (0.06, 0.002, 0.018)  # side plates (at y +-0.02)
PIN_HALF = (0.04, 0.01, 0.01)
SOCKET_Z = 0.022  # socket centre when its bottom plate rests on the table


class Insertion(base.Task):
    name = "insertion"
    stage_names = ("Grasp", "Contact", "Insert")
    episode_seconds = 8.0
    objects = (
        base.ObjectSpec(
            name="peg",
            geoms=(base.GeomSpec("peg", base.box_geom(PEG_HALF), collision="peg"),),
            x_range=(0.1, 0.2),
            y_range=(0.4, 0.6),
            z=PEG_HALF[2],
            footprint=PEG_HALF[:2],
            rgba="red",
        ),
        base.ObjectSpec(
            name="socket",
            geoms=(
                base.GeomSpec("socket_bottom", base.box_geom(PLATE_XY, (0, 0, -0.02))),
                base.GeomSpec("socket_top", base.box_geom(PLATE_XY, (0, 0, 0.02))),
                base.GeomSpec("socket_left", base.box_geom(PLATE_XZ, (0, 0.02, 0))),
                base.GeomSpec("socket_right", base.box_geom(PLATE_XZ, (0, -0.02, 0))),
                base.GeomSpec("pin", base.box_geom(PIN_HALF), collision="pin", rgba=(0.75, 0.15, 0.15, 1.0)),
            ),
            x_range=(-0.2, -0.1),
            y_range=(0.4, 0.6),
            z=SOCKET_Z,
            footprint=(0.06, 0.022),
            rgba="blue",
        ),
    )

    def evaluate(self, q, carry, control_dt):
        left = q.gripper_touch("left", "socket")
        right = q.gripper_touch("right", "peg")
        off_table = ~q.touch("peg", "table") & ~q.touch("socket", "table")
        # The pin is part of the socket: a peg that slides in without grazing the plates still
        # makes contact (at the pin), so the nested Insert stage stays reachable.
        peg_socket = q.touch("peg", ("socket", "pin"))
        aligned = base.axis_angle_deg(q.mat["peg"][:, 0], q.mat["socket"][:, 0]) < base.MAX_TILT_DEG
        pin = q.touch("peg", "pin")
        grasp = left & right & off_table
        contact = peg_socket & off_table
        insert = pin & aligned & off_table
        conditions = jnp.stack([grasp, contact, insert])
        reward = base.act_reward([left & right, grasp, contact, insert])
        return conditions, reward, carry
