"""Transfer Plus (Wavelet Policy): transfer a small blue box and stack it on a red box.

Objects and reward as the public release. Stages Lift, Stack, Finish: docs/envs.md. Finish is the
paper's success rule held for HOLD_SECONDS; a gripper may still touch the box (the release asks for
no release).
"""

import jax.numpy as jnp

from envs.tasks import base

RED_HALF = 0.02
BLUE_HALF = 0.015


class TransferPlus(base.Task):
    name = "transfer_plus"
    stage_names = ("Lift", "Stack", "Finish")
    episode_seconds = 12.0
    objects = (
        base.ObjectSpec(
            name="red_box",
            geoms=(base.GeomSpec("red_box", base.box_geom((RED_HALF,) * 3) + ' mass="0.05"'),),
            x_range=(-0.05, 0.05),
            y_range=(0.4, 0.6),
            z=RED_HALF,
            footprint=(RED_HALF, RED_HALF),
            rgba="red",
        ),
        base.ObjectSpec(
            name="blue_box",
            geoms=(base.GeomSpec("blue_box", base.box_geom((BLUE_HALF,) * 3) + ' mass="0.03"'),),
            x_range=(0.1, 0.2),
            y_range=(0.4, 0.5),
            z=BLUE_HALF,
            footprint=(BLUE_HALF, BLUE_HALF),
            rgba="blue",
        ),
    )

    def init_carry(self):
        return {"placed": jnp.int32(0)}

    def evaluate(self, q, carry, control_dt):
        right = q.gripper_touch("right", "blue_box")
        left = q.gripper_touch("left", "blue_box")
        blue_table = q.touch("blue_box", "table")
        on_red = q.touch("blue_box", "red_box") & ~blue_table
        target = q.pos["red_box"] + jnp.array([0.0, 0.0, RED_HALF + BLUE_HALF])
        near = jnp.linalg.norm(q.pos["blue_box"] - target) < base.MAX_PLACEMENT_ERROR
        upright = base.tilt_deg(q.mat["blue_box"]) < base.MAX_TILT_DEG
        placed_now = on_red & near & upright & q.touch("red_box", "table")
        placed = base.count_while(carry["placed"], placed_now)
        finish = placed >= base.hold_steps(control_dt)
        conditions = jnp.stack([right & ~blue_table, on_red, finish])
        reward = base.act_reward([right, right & ~blue_table, left, on_red])
        return conditions, reward, {"placed": placed}
