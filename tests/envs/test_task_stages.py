"""Stage flags of Insertion, Transfer Plus and Stack Two Blocks on hand-placed states, plus a short
soak of each scene. Grippers are placed top-down around objects with IK (tests/envs/ik_helpers.py)."""

import numpy as np
import pytest

import env_harness
import ik_helpers
from envs import scene
from envs.tasks import insertion, stack_two_blocks, transfer_plus

HARNESS_TASKS = ("insertion", "transfer_plus", "stack_two_blocks")


@pytest.mark.parametrize("task", ["insertion", "transfer_plus", "stack_two_blocks"])
def test_short_soak(harness, task):
    h = harness(task)
    for seed in (0, 1):
        state = h.start(seed=200 + seed)
        spawn = np.asarray(state.info["spawn"])
        state, trace = h.run(state, env_harness.random_walk(h.env, 40, seed))
        assert np.isfinite(trace["qpos"]).all(), task
        for i, name in enumerate(h.env.object_names):
            if not trace["disturbed"][-1, i]:
                drift = np.linalg.norm(h.object_pos(trace, name) - spawn[i], axis=-1).max()
                assert drift < 1e-3, (task, name, drift)


def _objects(env, **positions):
    return np.array([positions[n] for n in env.object_names], np.float32)


# ----------------------------------------------------------------------------------------------
# Insertion


def _insertion_state(h, peg_offset):
    """Left gripper holding the socket, right gripper holding the peg, in the air; the peg's inner
    end at socket + (0.04, 0, 0) + peg_offset (0.04: the pin's face, 2 cm inside the opening)."""
    env = h.env
    socket = np.array([-0.07, 0.5, 0.2])
    peg = socket + [0.04 + insertion.PEG_HALF[0] - 5e-4, 0, 0] + np.asarray(peg_offset)
    socket_half_width = insertion.PLATE_XZ[1] + 0.02  # outer faces of the side plates
    qpos, arms = ik_helpers.grasp_qpos(
        env,
        {
            "left": (socket, socket_half_width + scene.PAD_INSET),
            "right": (peg, insertion.PEG_HALF[1] + scene.PAD_INSET),
        },
        _objects(env, peg=peg, socket=socket),
    )
    command = arms.copy()
    command[6] = command[13] = 0.0
    return qpos, command


def test_insertion_stages_on_an_inserted_peg(harness):
    h = harness("insertion")
    qpos, command = _insertion_state(h, (0, 0, 0))
    state, trace = h.run(h.start(qpos=qpos), np.tile(command, (20, 1)))
    assert np.isfinite(trace["qpos"]).all()
    assert h.touching(trace, "peg", "pin")[:5].all()
    assert trace["stages"][0].all()  # Grasp, Contact, Insert reached at once
    assert (trace["reward"][:5] == 4).all()
    # Both objects stay in the grippers.
    assert h.object_pos(trace, "peg")[:, 2].min() > 0.18 and h.object_pos(trace, "socket")[:, 2].min() > 0.18


def test_insertion_peg_against_the_socket_rim_is_contact_not_insert(harness):
    h = harness("insertion")
    # 2 cm higher the peg's end meets the top plate's edge, outside the channel (its tip at the
    # opening, x + 0.06).
    qpos, command = _insertion_state(h, (0.02, 0, 0.02))
    state, trace = h.run(h.start(qpos=qpos), np.tile(command, (20, 1)))
    assert h.touching(trace, "peg", "socket")[:5].any()
    assert not h.touching(trace, "peg", "pin").any()
    stages = trace["stages"][-1]
    assert stages[0] and stages[1] and not stages[2]
    assert (trace["reward"] <= 3).all()


def test_insertion_needs_both_objects_off_the_table(harness):
    h = harness("insertion")
    env = h.env
    # Peg resting on the table inside a socket that rests on the table, touching the pin: ACT's
    # insert rule (pin touched) would fire; Grasp never happens, so no stage is reached.
    socket = np.array([-0.1, 0.5, insertion.SOCKET_Z])
    peg = socket + [0.04 + insertion.PEG_HALF[0] - 5e-4, 0, insertion.PEG_HALF[2] - insertion.SOCKET_Z + 2e-3]
    qpos = np.asarray(env.make_qpos(objects=_objects(env, peg=peg, socket=socket)))
    state, trace = h.run(h.start(qpos=qpos), np.tile(np.asarray(env.start_action()), (20, 1)))
    assert not trace["stages"].any()


# ----------------------------------------------------------------------------------------------
# Transfer Plus


def test_transfer_plus_stack_and_finish(harness):
    h = harness("transfer_plus")
    env = h.env
    red = np.array([0.0, 0.5, transfer_plus.RED_HALF])
    target = red + [0, 0, transfer_plus.RED_HALF + transfer_plus.BLUE_HALF]
    blue = target + [0, 0, 0.03]
    qpos, arms = ik_helpers.grasp_qpos(
        env, {"right": (blue, transfer_plus.BLUE_HALF + scene.PAD_INSET)}, _objects(env, red_box=red, blue_box=blue)
    )
    waypoints = [(0.0, blue, 0.0), (0.5, blue, 0.0), (1.5, target + [0, 0, 2e-3], 0.0), (2.0, target + [0, 0, 2e-3], 0.7),
                 (2.5, target + [0, 0, 0.06], 0.7), (3.0, target + [0, 0, 0.06], 0.7)]
    actions, err = ik_helpers.plan(env, qpos, "right", waypoints, ik_helpers.DOWN["right"], env.control_dt)
    state, trace = h.run(h.start(qpos=qpos), actions)
    blue_pos = h.object_pos(trace, "blue_box")
    lift, stack, finish = trace["stages"][:, 0], trace["stages"][:, 1], trace["stages"][:, 2]
    assert lift[:10].any() and not stack[:10].any()  # lifted while carried above the red box
    assert stack[-1] and finish[-1], (trace["stages"][-1], blue_pos[-1], target)
    assert np.linalg.norm(blue_pos[-1] - target) < 0.01
    # Finish came only after the release (the gripper opens from 2 s = step 40 on).
    assert not finish[:30].any()
    assert not h.touching(trace, "right/left_pad", "blue_box")[-5:].any()


def test_transfer_plus_blue_beside_red_on_the_table_is_not_stacked(harness):
    h = harness("transfer_plus")
    env = h.env
    red = np.array([0.0, 0.5, transfer_plus.RED_HALF])
    blue = np.array([transfer_plus.RED_HALF + transfer_plus.BLUE_HALF - 5e-4, 0.5, transfer_plus.BLUE_HALF])
    qpos = np.asarray(env.make_qpos(objects=_objects(env, red_box=red, blue_box=blue)))
    state, trace = h.run(h.start(qpos=qpos, stages=[True, False, False]), np.tile(np.asarray(env.start_action()), (20, 1)))
    assert h.touching(trace, "blue_box", "red_box")[:3].any()
    assert not trace["stages"][:, 1:].any()


# ----------------------------------------------------------------------------------------------
# Stack Two Blocks


def test_stack_two_blocks_tower(harness):
    h = harness("stack_two_blocks")
    env = h.env
    half = stack_two_blocks.HALF
    red = np.array([0.0, 0.5, half])
    blue = red + [0, 0, 2 * half]
    target = blue + [0, 0, 2 * half]
    green = target + [0, 0, 0.03]
    qpos, arms = ik_helpers.grasp_qpos(
        env, {"right": (green, half + scene.PAD_INSET)}, _objects(env, red_block=red, green_block=green, blue_block=blue)
    )
    waypoints = [(0.0, green, 0.0), (0.5, green, 0.0), (1.5, target + [0, 0, 2e-3], 0.0), (2.0, target + [0, 0, 2e-3], 0.7),
                 (2.5, target + [0, 0, 0.06], 0.7), (3.0, target + [0, 0, 0.06], 0.7)]
    actions, err = ik_helpers.plan(env, qpos, "right", waypoints, ik_helpers.DOWN["right"], env.control_dt)
    state, trace = h.run(h.start(qpos=qpos), actions)
    stages = trace["stages"]
    assert stages[0, 0] and stages[0, 1]  # blue already on red; green held in the air
    assert not stages[:30, 2].any() and stages[-1, 2], stages[-1]
    assert np.linalg.norm(h.object_pos(trace, "green_block")[-1] - target) < 0.01
    assert trace["reward"][-1] == 4


def test_stack_two_blocks_wrong_order_is_not_stacked(harness):
    h = harness("stack_two_blocks")
    env = h.env
    half = stack_two_blocks.HALF
    red = np.array([0.0, 0.5, half])
    green = red + [0, 0, 2 * half]
    blue = green + [0, 0, 2 * half]
    qpos = np.asarray(env.make_qpos(objects=_objects(env, red_block=red, green_block=green, blue_block=blue)))
    state, trace = h.run(h.start(qpos=qpos), np.tile(np.asarray(env.start_action()), (20, 1)))
    assert h.touching(trace, "blue_block", "green_block")[:5].all()  # a standing tower ...
    assert not trace["stages"].any()  # ... of the wrong order
