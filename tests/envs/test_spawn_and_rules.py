"""Spawn sampling, stage latching, ACT reward levels and input validation (no physics compiled)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import scene, tasks
from envs.tasks import base


@pytest.mark.parametrize("task", tasks.TASKS)
def test_spawns_in_range_and_never_interpenetrate(task):
    spec = tasks.get_task(task)
    keys = jax.random.split(jax.random.PRNGKey(1), 2000)
    pos = np.asarray(jax.jit(jax.vmap(spec.spawn))(keys))  # [K, n_obj, 3]
    assert pos.shape == (2000, len(spec.objects), 3)
    for i, o in enumerate(spec.objects):
        assert (pos[:, i, 0] >= o.x_range[0]).all() and (pos[:, i, 0] <= o.x_range[1]).all(), o.name
        assert (pos[:, i, 1] >= o.y_range[0]).all() and (pos[:, i, 1] <= o.y_range[1]).all(), o.name
        np.testing.assert_allclose(pos[:, i, 2], o.z)
        # Spread over the whole range, not collapsed to a fallback layout.
        assert np.ptp(pos[:, i, 0]) > 0.8 * (o.x_range[1] - o.x_range[0]), o.name
    for i in range(len(spec.objects)):
        for j in range(i + 1, len(spec.objects)):
            fi, fj = np.array(spec.objects[i].footprint), np.array(spec.objects[j].footprint)
            gap = np.abs(pos[:, i, :2] - pos[:, j, :2]) - (fi + fj)
            assert (gap.max(axis=1) >= spec.spawn_gap - 1e-6).all(), (spec.objects[i].name, spec.objects[j].name)


def test_stack_spawn_uses_the_overlapping_ranges():
    """Blue overlaps red and green in x: valid layouts with close x must occur (separated in y)."""
    spec = tasks.get_task("stack_two_blocks")
    pos = np.asarray(jax.vmap(spec.spawn)(jax.random.split(jax.random.PRNGKey(2), 2000)))
    names = spec.object_names
    blue, green = pos[:, names.index("blue_block")], pos[:, names.index("green_block")]
    close_x = np.abs(blue[:, 0] - green[:, 0]) < 0.04
    assert close_x.mean() > 0.05
    assert (np.abs(blue[close_x, 1] - green[close_x, 1]) >= 0.045 - 1e-6).all()


def test_spawn_is_a_function_of_the_key():
    spec = tasks.get_task("stack_two_blocks")
    a = spec.spawn(jax.random.PRNGKey(3))
    b = spec.spawn(jax.random.PRNGKey(3))
    c = spec.spawn(jax.random.PRNGKey(4))
    np.testing.assert_array_equal(a, b)
    assert np.abs(np.asarray(a) - np.asarray(c)).max() > 1e-3


def test_spawn_budget_check_rejects_impossible_ranges():
    box = base.ObjectSpec("a", (), (0.0, 0.01), (0.0, 0.01), 0.02, (0.02, 0.02), "red")
    with pytest.raises(ValueError, match="never give a non-overlapping layout"):
        base.check_spawn_budget([box, dataclasses.replace(box, name="b")], gap=0.005, candidates=32)


def test_latch_stages_is_cumulative_and_nested():
    s = jnp.zeros(3, bool)
    s = base.latch_stages(s, jnp.array([False, True, True]))  # later stages need earlier ones
    assert s.tolist() == [False, False, False]
    s = base.latch_stages(s, jnp.array([True, True, False]))  # two stages in one step
    assert s.tolist() == [True, True, False]
    s = base.latch_stages(s, jnp.array([False, False, False]))  # once reached, stays reached
    assert s.tolist() == [True, True, False]
    s = base.latch_stages(s, jnp.array([False, False, True]))
    assert s.tolist() == [True, True, True]


def test_act_reward_takes_the_highest_level_that_holds():
    t, f = jnp.array(True), jnp.array(False)
    assert int(base.act_reward([t, t, f, f])) == 2
    assert int(base.act_reward([f, f, t, f])) == 3
    assert int(base.act_reward([f, f, f, f])) == 0
    assert int(base.act_reward([t, t, t, t])) == 4


def test_tilt_and_axis_angle():
    rot = jnp.asarray(np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]]))
    assert abs(float(base.tilt_deg(rot)) - np.degrees(0.3)) < 1e-3
    # A cube lying on another face is upright: tilt is measured to the nearest face normal.
    quarter = jnp.asarray(np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]))
    assert float(base.tilt_deg(quarter)) < 1e-3
    assert abs(float(base.axis_angle_deg(jnp.array([1.0, 0, 0]), jnp.array([-1.0, 0, 0])))) < 1e-3


def test_gripper_normalisation_round_trip():
    x = np.array([scene.GRIPPER_CLOSE, scene.GRIPPER_OPEN, 0.03])
    np.testing.assert_allclose(scene.gripper_unnormalize(scene.gripper_normalize(x)), x)
    assert scene.gripper_normalize(scene.GRIPPER_OPEN) == pytest.approx(1.0)
    assert scene.gripper_normalize(scene.GRIPPER_CLOSE) == pytest.approx(0.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(task="pick_and_place"), "unknown task"),
        (dict(task="insertion", cameras=("top", "ceiling")), "unknown camera 'ceiling'"),
        (dict(task="insertion", table_color="red"), "unknown table colour 'red'"),
        (dict(task="insertion", control_hz=7.0), "not a multiple of the physics timestep"),
        (dict(task="insertion", bg_occlusion=(0.5, 0.2)), "bg_occlusion"),
        (dict(task="insertion", image_size=(0, 10)), "image_size"),
        (dict(task="insertion", kp=(1.0, 2.0)), "Physics.kp has 2 entries"),
    ],
)
def test_make_rejects_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        envs.make(**kwargs)


def test_make_rejects_unknown_override():
    with pytest.raises(TypeError, match="unknown override"):
        envs.make("insertion", render=False, colour="red")


def test_env_static_description():
    env = envs.make("transfer_plus", render=False, control_hz=50)
    assert env.n_substeps == 4 and env.control_dt == pytest.approx(0.02)
    assert env.episode_length == 600  # 12 s at 50 Hz
    assert env.stage_names == ("Lift", "Stack", "Finish")
    assert env.camera_names == ()
    assert envs.make("insertion", render=False).episode_length == 160  # ACT's 8 s at 20 Hz
    with pytest.raises(ValueError, match=r"action has shape \(13,\)"):
        env.ctrl_from_action(jnp.zeros(13))
    # Geometry the tasks rely on: every camera exists, arm links never collide.
    m = env.mj_model
    for cam in scene.CAMERAS:
        assert cam in env.ids.cameras
    for g in range(m.ngeom):
        name = m.geom(g).name
        if name.startswith(("left/", "right/")) and not name.endswith("_pad"):
            assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0, name
    assert m.nmat >= 1  # mjx.ray needs a material
    assert {int(t) for t in m.geom_type} <= {0, 2, 3, 5, 6}  # plane, sphere, capsule, cylinder, box
