"""Stack Two Blocks (Wavelet Policy): stack a blue block on a red one, then a green block on the blue.

Objects (three 4 cm blocks; blue's spawn range overlaps both others, so spawns are separated) and
reward as the public release. The paper's columns Stack, Lift, Finish are read as the task's
sequence (first block stacked, second picked up, tower standing for HOLD_SECONDS): docs/envs.md.
"""

import jax.numpy as jnp

from envs.tasks import base

HALF = 0.02


def _block(name, x_range, y_range, rgba):
    return base.ObjectSpec(
        name=name,
        geoms=(base.GeomSpec(name, base.box_geom((HALF,) * 3) + ' mass="0.05"'),),
        x_range=x_range,
        y_range=y_range,
        z=HALF,
        footprint=(HALF, HALF),
        rgba=rgba,
    )


class StackTwoBlocks(base.Task):
    name = "stack_two_blocks"
    stage_names = ("Stack", "Lift", "Finish")
    episode_seconds = 12.0
    objects = (
        _block("red_block", (-0.05, 0.05), (0.4, 0.6), "red"),
        _block("green_block", (0.1, 0.2), (0.4, 0.5), "green"),
        _block("blue_block", (0.05, 0.15), (0.4, 0.6), "blue"),
    )

    def init_carry(self):
        return {"placed": jnp.int32(0)}

    def _placed(self, q, top, bottom):
        target = q.pos[bottom] + jnp.array([0.0, 0.0, 2 * HALF])
        near = jnp.linalg.norm(q.pos[top] - target) < base.MAX_PLACEMENT_ERROR
        upright = base.tilt_deg(q.mat[top]) < base.MAX_TILT_DEG
        return q.touch(top, bottom) & ~q.touch(top, "table") & near & upright

    def evaluate(self, q, carry, control_dt):
        right_blue = q.gripper_touch("right", "blue_block")
        blue_table = q.touch("blue_block", "table")
        green_table = q.touch("green_block", "table")
        blue_on_red = q.touch("blue_block", "red_block") & ~blue_table
        green_held = (q.gripper_touch("left", "green_block") | q.gripper_touch("right", "green_block")) & ~green_table
        tower = (
            self._placed(q, "blue_block", "red_block")
            & self._placed(q, "green_block", "blue_block")
            & q.touch("red_block", "table")
        )
        placed = base.count_while(carry["placed"], tower)
        finish = placed >= base.hold_steps(control_dt)
        conditions = jnp.stack([blue_on_red, green_held, finish])
        tower_touch = q.touch("green_block", "blue_block") & q.touch("red_block", "blue_block")
        reward = base.act_reward(
            [right_blue, right_blue & ~blue_table, blue_on_red, tower_touch & ~blue_table & ~green_table]
        )
        return conditions, reward, {"placed": placed}
