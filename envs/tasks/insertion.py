"""Bimanual Insertion (ACT): the left arm picks up a socket, the right arm a peg; insert in mid-air.

A red peg (box 12 x 2 x 2 cm) and a blue socket of four plates around a 3.6 x 3.6 cm channel along
x (1.6 cm clearance in all: the paper's 1-2 cm) with a "pin" 2 cm inside each opening that collides
with the peg only: the stop an inserted peg meets, so touching it implies the paper's 2 cm rule.
Stages Grasp, Contact, Insert and ACT's reward: docs/envs.md.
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
