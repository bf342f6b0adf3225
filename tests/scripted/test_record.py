"""wavelet_jax.data.record: episode files, open-loop replay, --resume, bad input, the command line.

All MJX work shares one compiled recording program (conftest.RECORD settings)."""

import json
import shutil

import jax
import numpy as np
import pytest

import envs
from tests.scripted.conftest import RECORD
from wavelet_jax.data import episodes as E
from wavelet_jax.data import record


def test_files_have_act_layout_and_replay_info(recorded):
    out, summary = recorded
    assert summary["episodes"] == 2 and summary["written"] == 2
    assert summary["attempts"] >= 2 and 0 < summary["success_rate"] <= 1
    assert set(summary["stage_success_rate"]) == {"Touch", "Lift", "Transfer"}
    infos = E.validate_dataset(out, cameras=("top",), episode_length=160)
    assert [i.name for i in infos] == ["episode_0.hdf5", "episode_1.hdf5"]
    assert all(i.image_size == (32, 32) for i in infos)
    env = envs.make("transfer_cube", render=False)
    attempts = []
    for i in range(2):
        ep = E.read_episode(E.episode_path(out, i))
        assert ep.attrs["sim"] and ep.attrs["scripted"]
        assert ep.qpos.shape == ep.qvel.shape == ep.action.shape == (160, 14)
        assert ep.images["top"].shape == (160, 32, 32, 3) and ep.images["top"].dtype == np.uint8
        assert ep.background["top"].shape == (32, 32, 3)
        assert ep.seed == 0 and ep.task == "transfer_cube"
        assert ep.attrs["stages"].all() and list(ep.attrs["stage_names"]) == list(env.stage_names)
        # The first observation is the start pose; the spawn is the one the env key gives.
        np.testing.assert_allclose(ep.qpos[0], np.asarray(env.start_action()), atol=1e-5)
        key = envs.attempt_key(0, int(ep.attrs["attempt"]))
        np.testing.assert_array_equal(ep.attrs["env_key"], np.asarray(jax.random.key_data(key)))
        spawn = np.asarray(env.task.spawn(jax.random.split(key)[0]))
        np.testing.assert_allclose(ep.spawn["objects"][:, :3], spawn, atol=1e-6)
        assert ep.spawn["qpos0"].shape == (env.mj_model.nq,)
        # Actions are joint targets within range plus a gripper command in [0, 1].
        assert np.all(ep.action >= env.action_low - 1e-6) and np.all(ep.action <= env.action_high + 1e-6)
        attempts.append(int(ep.attrs["attempt"]))
    assert attempts == sorted(attempts) and len(set(attempts)) == 2
    log = json.loads((out / record.LOG_NAME).read_text())
    assert len(log) == 1 and log[0]["written"] == 2


def test_replay_reproduces_the_episode(recorded):
    """Open-loop replay of the stored actions from the stored spawn gives the recorded stage flags
    (and, through the same compiled program, the very same observations)."""
    out, _ = recorded
    paths = [E.episode_path(out, i) for i in range(2)]
    res = record.replay(paths, batch_size=RECORD["batch_size"])
    for i, p in enumerate(paths):
        ep = E.read_episode(p)
        np.testing.assert_array_equal(res["stages"][i], ep.attrs["stages"])
        np.testing.assert_array_equal(res["stage_steps"][i], ep.attrs["stage_steps"])
        np.testing.assert_array_equal(res["obs_qpos"][:, i], ep.qpos)
        np.testing.assert_array_equal(res["images"]["top"][:, i], ep.images["top"])
        np.testing.assert_array_equal(res["background"]["top"][i], ep.background["top"])


def test_replay_of_other_actions_differs(recorded):
    """The replay check can fail: with the right gripper held open the cube is never lifted."""
    out, _ = recorded
    paths = [E.episode_path(out, i) for i in range(2)]
    actions = np.stack([E.read_episode(p).action for p in paths])
    actions[:, :, 13] = 1.0
    res = record.replay(paths, batch_size=RECORD["batch_size"], actions=actions)
    assert not res["stages"][:, 1].any()


def test_resume_continues_the_attempt_sequence(recorded, tmp_path):
    src, _ = recorded
    out = tmp_path / "resume"
    shutil.copytree(src, out)
    stray = out / ".episode_2.hdf5.0123abcd.tmp"  # an interrupted write
    stray.write_bytes(b"partial")
    last = max(int(E.read_episode(E.episode_path(out, i)).attrs["attempt"]) for i in range(2))
    summary = record.record_dataset(out=out, episodes=3, resume=True, progress=False, **RECORD)
    assert not stray.exists()
    assert summary["episodes"] == 3 and summary["written"] == 1 and summary["first_attempt"] == last + 1
    new = E.read_episode(E.episode_path(out, 2))
    assert int(new.attrs["attempt"]) > last
    assert len(E.list_episodes(out)) == 3
    assert len(json.loads((out / record.LOG_NAME).read_text())) == 2
    # Complete already: nothing to do.
    again = record.record_dataset(out=out, episodes=3, resume=True, progress=False, **RECORD)
    assert again["attempts"] == 0 and again["written"] == 0


def test_existing_directory_needs_resume(recorded):
    out, _ = recorded
    with pytest.raises(record.RecordError, match="--resume"):
        record.record_dataset(out=out, episodes=3, progress=False, **RECORD)


def test_resume_with_other_settings_is_refused(recorded, tmp_path):
    src, _ = recorded
    out = tmp_path / "other"
    shutil.copytree(src, out)
    settings = dict(RECORD, seed=5)
    with pytest.raises(record.RecordError, match="seed"):
        record.record_dataset(out=out, episodes=3, resume=True, progress=False, **settings)
    settings = dict(RECORD, image_size=(24, 32))
    with pytest.raises(record.RecordError, match="image_size"):
        record.record_dataset(out=out, episodes=3, resume=True, progress=False, **settings)


def test_resume_refuses_gaps(recorded, tmp_path):
    src, _ = recorded
    out = tmp_path / "gap"
    shutil.copytree(src, out)
    E.episode_path(out, 1).rename(E.episode_path(out, 4))
    with pytest.raises(record.RecordError, match="missing"):
        record.record_dataset(out=out, episodes=6, resume=True, progress=False, **RECORD)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(task="juggling"), "unknown task"),
        (dict(cameras=("top", "ceiling")), "ceiling"),
        (dict(cameras=()), "at least one camera"),
        (dict(image_size=(0, 32)), "positive"),
        (dict(episodes=0), "episodes"),
        (dict(batch_size=0), "batch_size"),
        (dict(env_overrides={"cameras": ("top",)}), "may not set"),
        (dict(env_overrides={"table_color": "chartreuse"}), "table colour"),
    ],
)
def test_bad_input_is_named(tmp_path, change, message):
    kwargs = dict(RECORD, out=tmp_path / "bad", episodes=1, progress=False)
    kwargs.update(change)
    with pytest.raises(record.RecordError, match=message):
        record.record_dataset(**kwargs)


def test_output_path_that_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(record.RecordError, match="not a directory"):
        record.record_dataset(out=f, episodes=1, progress=False, **RECORD)


def test_command_line(recorded, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        record.main(["--help"])
    assert e.value.code == 0
    assert "--resume" in capsys.readouterr().out
    out, _ = recorded
    # An existing directory without --resume: a clear message and exit status 2.
    rc = record.main(["--task", "transfer_cube", "--episodes", "3", "--out", str(out), "--image", "32x32", "--batch", "2"])
    assert rc == 2 and "--resume" in capsys.readouterr().err
    rc = record.main(["--task", "transfer_cube", "--episodes", "1", "--out", str(tmp_path / "x"), "--image", "32by32"])
    assert rc == 2 and "HxW" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        record.main(["--task", "transfer_cube", "--episodes", "1", "--out", str(tmp_path / "y"), "--env", "[1"])
    assert e.value.code == 2
