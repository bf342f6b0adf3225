"""Transfer Cube (ACT): the right arm picks up a red cube and hands it to the left arm.

Stages Touch, Lift, Transfer and ACT's reward: docs/envs.md. Transfer needs a pinch by both left
pads, no right-gripper contact, 1 cm height, for HOLD_SECONDS: ACT's own "left touches, off the
table" also fires for a dropped cube brushing a left finger on its way down.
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
