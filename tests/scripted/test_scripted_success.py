"""Every task's scripted policy reaches all three stages on a few of the recorder's spawns, with
MuJoCo C physics on the env's model (see csim.py; the MJX rollouts are exercised by the recorder
tests and measured over 100 seeds per task by bench/scripted_success.py)."""

import pytest

import envs
from tests.scripted.csim import csim

ATTEMPTS = (0, 1, 2)


@pytest.mark.parametrize("task", envs.TASKS)
def test_scripted_policy_succeeds(task):
    sim = csim(task)
    qpos0, actions = sim.plan(ATTEMPTS)
    for i, attempt in enumerate(ATTEMPTS):
        stages = sim.run(qpos0[i], actions[i])
        assert stages.all(), f"{task} attempt {attempt}: stages {dict(zip(sim.env.stage_names, stages))}"


def test_a_broken_script_fails():
    """The same check catches a script that never closes the right gripper."""
    sim = csim("transfer_cube")
    qpos0, actions = sim.plan(ATTEMPTS[:1])
    broken = actions[0].copy()
    broken[:, 13] = 1.0  # right gripper always open
    stages = sim.run(qpos0[0], broken)
    assert not stages[1] and not stages[2]
