"""Physics on the Transfer Cube scene: joint tracking, gripper range, a scripted grasp and lift,
the Transfer stage on hand-placed states, and a short soak. All rollouts share one compiled harness."""

import numpy as np
import pytest

import env_harness
import ik_helpers
from envs import scene
from envs.tasks import transfer_cube

TASK = "transfer_cube"
HARNESS_TASKS = (TASK,)


@pytest.fixture(scope="module")
def h(harness):
    return harness(TASK)


def test_rollout_outputs_and_dtypes(h):
    state = h.start(seed=0)
    state, trace = h.run(state, np.tile(np.asarray(h.env.start_action()), (env_harness.CHUNK, 1)))
    assert state.obs["qpos"].shape == (14,) and state.obs["qpos"].dtype == np.float32
    assert state.reward.dtype == np.float32 and state.done.dtype == bool
    assert state.metrics["stages"].shape == (3,) and state.metrics["stages"].dtype == bool
    assert int(state.info["step"]) == env_harness.CHUNK
    assert trace["obs_qpos"].shape == (env_harness.CHUNK, 14)
    # Holding the start pose: nothing moves, nothing is reached.
    np.testing.assert_allclose(trace["obs_qpos"][-1], np.asarray(h.env.start_action()), atol=2e-3)
    assert not trace["stages"].any() and (trace["reward"] == 0).all()
    assert not trace["done"].any()


def test_joint_targets_are_tracked(h):
    env = h.env
    start = np.asarray(env.start_action())
    target = start.copy()
    delta = np.array([0.4, 0.25, -0.3, 0.5, 0.35, -0.6])
    target[0:6] += delta
    target[7:13] -= delta
    target[6], target[13] = 1.0, 0.0  # left gripper open, right closed
    state, trace = h.run(h.start(seed=1), np.tile(target, (40, 1)))
    assert np.isfinite(trace["qpos"]).all()
    q = trace["obs_qpos"]
    err = np.abs(q[:, [*range(6), *range(7, 13)]] - target[[*range(6), *range(7, 13)]])
    assert err[19].max() < 0.02, err[19]  # within 1 s
    assert err[-1].max() < 5e-3, err[-1]
    # No overshoot beyond 10% of the step on any joint.
    step = np.abs(delta)
    overshoot = (np.sign(delta) * (q[:, :6] - target[:6])).max(axis=0)
    assert (overshoot < 0.1 * step + 2e-3).all(), overshoot
    # Fingers reach their limits: open -> ~0.975 (joint max 0.057), closed -> ~0.066 (joint min 0.021).
    assert q[-1, 6] == pytest.approx(scene.gripper_normalize(scene.FINGER_RANGE[1]), abs=0.02)
    assert q[-1, 13] == pytest.approx(scene.gripper_normalize(scene.FINGER_RANGE[0]), abs=0.02)


def test_scripted_grasp_lifts_the_cube(h):
    env = h.env
    state = h.start(seed=5)
    cube = np.asarray(state.info["spawn"])[0]
    qpos0 = np.asarray(state.data.qpos)
    above, low = cube + [0, 0, 0.10], cube + [0, 0, 0.0]
    waypoints = [
        (0.0, ik_helpers.pinch_position(env, qpos0, "right"), 1.0),
        (1.0, above, 1.0),
        (1.75, low, 1.0),
        (2.25, low, 0.0),
        (3.25, cube + [0, 0, 0.16], 0.0),
        (4.0, cube + [0, 0, 0.16], 0.0),
    ]
    actions, err = ik_helpers.plan(env, qpos0, "right", waypoints, ik_helpers.DOWN["right"], env.control_dt)
    assert err < 1e-4
    state, trace = h.run(state, actions)
    z = h.object_pos(trace, "cube")[:, 2]
    assert np.isfinite(trace["qpos"]).all()
    assert z[:30].max() < transfer_cube.CUBE_HALF + 2e-3  # untouched while approaching
    assert z[-1] > cube[2] + 0.13, z[-1]  # lifted (the gripper rose by 0.16)
    assert np.ptp(z[-10:]) < 2e-3  # held steadily, not slipping
    held = h.touching(trace, "right/left_pad", "cube") & h.touching(trace, "right/right_pad", "cube")
    assert held[-20:].all()
    stages = trace["stages"][-1]
    assert stages[0] and stages[1] and not stages[2]  # Touch, Lift; no Transfer
    assert trace["reward"][-1] == 2.0


def _left_hold_state(h, finger_gap):
    """qpos with the left gripper top-down at (-0.05, 0.5, 0.2) and the cube between its pads."""
    env = h.env
    pinch = np.array([-0.05, 0.5, 0.2])
    qpos, arms = ik_helpers.grasp_qpos(env, {"left": (pinch, finger_gap)}, np.zeros((1, 3)))
    return qpos, arms, pinch


def test_transfer_counts_a_held_cube_after_the_hold_time(h):
    env = h.env
    x = transfer_cube.CUBE_HALF + scene.PAD_INSET  # pads on the cube faces
    qpos, arms, pinch = _left_hold_state(h, x)
    adr = env.ids.object_qpos["cube"]
    qpos[adr : adr + 3] = pinch
    command = arms.copy()
    command[6] = 0.0  # squeeze
    state = h.start(seed=0, qpos=qpos, stages=[True, True, False])  # as if the right arm had lifted it
    state, trace = h.run(state, np.tile(command, (20, 1)))
    z = h.object_pos(trace, "cube")[:, 2]
    assert z.min() > 0.19  # held, not dropped
    transfer = trace["stages"][:, 2]
    assert not transfer[:3].any()  # must persist for HOLD_SECONDS (5 steps at 20 Hz)
    assert transfer[-1] and trace["reward"][-1] == 4.0
    # The same hold without the earlier stages does not count (stages are nested).
    state, trace = h.run(h.start(seed=0, qpos=qpos), np.tile(command, (20, 1)))
    assert not trace["stages"].any()
    assert trace["conditions"][-1, 2]  # the hold condition itself holds


def test_transfer_ignores_a_touch_while_the_cube_falls(h):
    """Pads touching the cube (both of them) with too little squeeze to hold it: the cube slides out
    and drops to the table while the left gripper touches it. ACT's rule ("left touches, cube off the
    table") fires; ours must not."""
    env = h.env
    x = transfer_cube.CUBE_HALF + scene.PAD_INSET
    qpos, arms, pinch = _left_hold_state(h, x)
    adr = env.ids.object_qpos["cube"]
    qpos[adr : adr + 3] = pinch
    command = arms.copy()
    command[6] = scene.gripper_normalize(x - 2e-4)  # a 0.2 mm squeeze: friction < weight
    state = h.start(seed=0, qpos=qpos, stages=[True, True, False])
    state, trace = h.run(state, np.tile(command, (20, 1)))
    z = h.object_pos(trace, "cube")[:, 2]
    assert z[-1] < transfer_cube.CUBE_HALF + 2e-3  # it fell to the table
    left = h.touching(trace, "left/left_pad", "cube") | h.touching(trace, "left/right_pad", "cube")
    off_table = ~h.touching(trace, "cube", "table")
    assert (left & off_table).any()  # ACT's stage-4 rule would have fired here
    assert not trace["stages"][:, 2].any()
    assert (trace["reward"] < 4).all()


def test_a_touch_within_one_control_step_disturbs_the_cube(h):
    """Pads on the faces of the cube on the table, gripper opened at once: they leave the cube
    within the first control step, so its last substep's contacts show no touch, yet the cube was
    touched and must count as disturbed."""
    qpos, command = ik_helpers.brush_start(h.env)
    state, trace = h.run(h.start(seed=0, qpos=qpos), np.tile(command, (2, 1)))
    left = h.touching(trace, "left/left_pad", "cube") | h.touching(trace, "left/right_pad", "cube")
    assert not left.any()  # gone by the end of the first control step
    assert trace["disturbed"][:, h.env.object_names.index("cube")].all()


@pytest.mark.parametrize("seed", [0, 1])
def test_short_soak(h, seed):
    _soak(h, seed)


def _soak(h, seed, steps=40):
    state = h.start(seed=100 + seed)
    spawn = np.asarray(state.info["spawn"])
    state, trace = h.run(state, env_harness.random_walk(h.env, steps, seed))
    assert np.isfinite(trace["qpos"]).all()
    for i, name in enumerate(h.env.object_names):
        if not trace["disturbed"][-1, i]:
            drift = np.linalg.norm(h.object_pos(trace, name) - spawn[i], axis=-1).max()
            assert drift < 1e-3, (name, drift)
