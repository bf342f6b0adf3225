"""Transfer Cube (ACT): the right arm picks up a red cube and hands it to the left arm.

Stages (paper columns): Touch, Lift, Transfer.
  Touch:    a right-gripper pad touches the cube.
  Lift:     the right gripper touches the cube and the cube does not touch the table.
  Transfer: the left gripper holds the cube: both left pads touch it, it touches neither the table nor
            the right gripper, and its bottom is at least 1 cm above the table, for HOLD_SECONDS
            (5 control steps at 20 Hz) in a row.
ACT's reward: 1 right touch; 2 right touch and off the table; 3 left touch (attempted transfer);
4 Transfer as above.

ACT's own stage 4 is "left gripper touches the cube and the cube is off the table", which also fires
when the cube, dropped by the right gripper, brushes a left finger on its way down. Requiring a
pinch by both left pads, no help from the right gripper, height, and persistence rules that out: a
falling cube leaves the fingers within a step or two. The paper's 2 cm / 10 degree rule has no
target pose to refer to here (the cube's target region is the left gripper), so the semantic hold
condition is the success rule.
"""

import jax.numpy as jnp

from envs.tasks import base

CUBE_HALF = 0.02
LIFT_CLEARANCE = 0.01


class TransferCube(base.Task):
    name = "transfer_cube"
    stage_names = ("Touch", "Lift", "Transfer")
    episode_seconds = 8.0
    objects = (
        base.ObjectSpec(
            name="cube",
            geoms=(base.GeomSpec("cube", base.box_geom((CUBE_HALF,) * 3) + ' mass="0.05"'),),
            x_range=(0.0, 0.2),
            y_range=(0.4, 0.6),
            z=CUBE_HALF,
            footprint=(CUBE_HALF, CUBE_HALF),
            rgba="red",
        ),
    )

    def init_carry(self):
        return {"hold": jnp.int32(0)}

    def evaluate(self, q, carry, control_dt):
        right = q.gripper_touch("right", "cube")
        left = q.gripper_touch("left", "cube")
        on_table = q.touch("cube", "table")
        high = q.pos["cube"][2] - CUBE_HALF >= LIFT_CLEARANCE
        held_left = q.gripper_grasp("left", "cube") & ~on_table & ~right & high
        hold = base.count_while(carry["hold"], held_left)
        transfer = hold >= base.hold_steps(control_dt)
        conditions = jnp.stack([right, right & ~on_table, transfer])
        reward = base.act_reward([right, right & ~on_table, left, transfer])
        return conditions, reward, {"hold": hold}
