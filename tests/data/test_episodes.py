"""Episode files: layout, atomic writes, listing, and a clear error for every kind of bad input."""

import fnmatch
import os

import h5py
import numpy as np
import pytest

from tests.data.synthetic import episode_arrays, write_act_file, write_synthetic
from wavelet_jax.data import episodes as ep
from wavelet_jax.data import pipeline


def test_write_read_roundtrip_in_act_layout(tmp_path):
    qpos, qvel, action, images, bg = episode_arrays(3, 12, ("top", "left"), (16, 24))
    path = ep.write_episode(
        ep.episode_path(tmp_path, 3), qpos=qpos.astype(np.float64), qvel=qvel, action=action,
        images=images, background=bg, spawn={"cube": np.arange(7.0)}, seed=42, task="insertion",
        attrs={"control_hz": 20},
    )
    assert path.name == "episode_3.hdf5"
    with h5py.File(path, "r") as f:
        assert bool(f.attrs["sim"]) is True and f.attrs["control_hz"] == 20
        for key in ("observations/qpos", "observations/qvel", "action"):
            assert f[key].dtype == np.float32 and f[key].shape == (12, 14)
        img = f["observations/images/top"]
        assert img.dtype == np.uint8 and img.shape == (12, 16, 24, 3) and img.chunks == (1, 16, 24, 3)
        assert f["observations/background/left"].shape == (16, 24, 3)
        assert f["spawn"].attrs["seed"] == 42 and f["spawn"].attrs["task"] == "insertion"
    e = ep.read_episode(path)
    np.testing.assert_array_equal(e.qpos, qpos)
    np.testing.assert_array_equal(e.action, action)
    np.testing.assert_array_equal(e.qvel, qvel)
    assert set(e.images) == {"top", "left"}
    np.testing.assert_array_equal(e.images["left"], images["left"])
    np.testing.assert_array_equal(e.background["top"], bg["top"])
    np.testing.assert_array_equal(e.spawn["cube"], np.arange(7.0))
    assert (e.seed, e.task, e.length) == (42, "insertion", 12)
    only_top = ep.read_episode(path, cameras=["top"])
    assert list(only_top.images) == ["top"]


def test_act_file_reads_with_first_frame_background(tmp_path):
    path = tmp_path / "episode_0.hdf5"
    _, action, images = write_act_file(path, 0, 15)
    e = ep.read_episode(path)
    assert e.background is None and e.spawn is None and e.seed is None
    np.testing.assert_array_equal(e.background_or_first_frame()["top"], images["top"][0])
    info = ep.validate_episode(path, ["top"])
    assert not info.has_background and info.length == 15 and info.image_size == (32, 32)
    np.testing.assert_array_equal(e.action, action)


def test_list_episodes_numeric_order_and_foreign_files(tmp_path):
    write_synthetic(tmp_path, (3, 3, 3), first=0)
    write_synthetic(tmp_path, (3,), first=10)
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "episode_x.hdf5").write_text("x")
    names = [p.name for p in ep.list_episodes(tmp_path)]
    assert names == ["episode_0.hdf5", "episode_1.hdf5", "episode_2.hdf5", "episode_10.hdf5"]


def test_leftover_temp_file_is_ignored_and_reported(tmp_path):
    write_synthetic(tmp_path, (5, 6))

    class Crash(RuntimeError):
        pass

    real_create = h5py.Group.create_dataset

    def crash_on_action(self, name, *a, **k):
        if name == "action":
            raise Crash("simulated crash")
        return real_create(self, name, *a, **k)

    # An exception mid-write removes the temp file and leaves the old episode_1 intact.
    before = ep.read_episode(tmp_path / "episode_1.hdf5").action
    qpos, qvel, action, images, bg = episode_arrays(9, 5, ("top",), (32, 32))
    h5py.Group.create_dataset = crash_on_action
    try:
        with pytest.raises(Crash):
            ep.write_episode(tmp_path / "episode_1.hdf5", qpos=qpos, qvel=qvel, action=action,
                             images=images, background=bg)
    finally:
        h5py.Group.create_dataset = real_create
    assert ep.find_temp_files(tmp_path) == []
    np.testing.assert_array_equal(ep.read_episode(tmp_path / "episode_1.hdf5").action, before)

    # A hard crash (no cleanup) leaves a half-written temp file: it never looks like an episode.
    tmp = tmp_path / ".episode_2.hdf5.0123abcd.tmp"
    with h5py.File(tmp, "w") as f:
        f.create_dataset("observations/qpos", data=qpos)
    assert not fnmatch.fnmatch(tmp.name, "episode_*.hdf5")  # ACT's own glob skips it too
    assert ep.find_temp_files(tmp_path) == [tmp]
    assert ep.remove_temp_files(tmp_path) == [tmp] and not tmp.exists()
    with h5py.File(tmp, "w") as f:
        f.create_dataset("observations/qpos", data=qpos)
    with pytest.warns(UserWarning, match=r"\.episode_2\.hdf5\.0123abcd\.tmp"):
        names = [p.name for p in ep.list_episodes(tmp_path)]
    assert names == ["episode_0.hdf5", "episode_1.hdf5"]


def test_write_is_a_rename_of_a_complete_file(tmp_path, monkeypatch):
    seen = []
    real_replace = os.replace

    def spy(src, dst):
        with h5py.File(src, "r") as f:  # the temp file is complete before it gets the final name
            seen.append((os.path.basename(src), os.path.basename(dst), f["action"].shape))
        return real_replace(src, dst)

    monkeypatch.setattr(ep.os, "replace", spy)
    write_synthetic(tmp_path, (7,))
    (src, dst, shape), = seen
    assert ep.TEMP_PATTERN.match(src) and dst == "episode_0.hdf5" and shape == (7, 14)


def test_writer_rejects_bad_input_and_writes_nothing(tmp_path):
    qpos, qvel, action, images, bg = episode_arrays(0, 10, ("top",), (32, 32))
    path = tmp_path / "episode_0.hdf5"
    bad_action = action.copy()
    bad_action[4, 2] = np.nan
    cases = [
        (dict(action=bad_action), r"action is not finite \(first at t=4, dim 2\)"),
        (dict(qvel=qvel[:9]), r"qvel has length 9, expected T=10"),
        (dict(images={"top": images["top"][:8]}), r"images\['top'\] has 8 frames"),
        (dict(images={"top": images["top"].astype(np.float32)}), r"images\['top'\] has dtype float32"),
        (dict(background={"left": bg["top"]}), r"background cameras \['left'\] differ"),
        (dict(background={"top": bg["top"][:16]}), r"background\['top'\] is uint8 \(16, 32, 3\)"),
        (dict(images={}), r"no camera images"),
    ]
    for change, msg in cases:
        kw = dict(qpos=qpos, qvel=qvel, action=action, images=images, background=bg) | change
        with pytest.raises(ep.EpisodeError, match=msg) as info:
            ep.write_episode(path, **kw)
        assert str(path) in str(info.value)
        assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------------
# Bad input on the reading side: every case names the file and the problem.
# ----------------------------------------------------------------------------------------------


def _corrupt(path, how):
    with h5py.File(path, "a") as f:
        if how == "missing_action":
            del f["action"]
        elif how == "short_action":
            a = f["action"][:-2]
            del f["action"]
            f["action"] = a
        elif how == "short_images":
            x = f["observations/images/top"][:-1]
            del f["observations/images/top"]
            f["observations/images/top"] = x
        elif how == "nan_action":
            f["action"][3, 5] = np.nan
        elif how == "inf_qpos":
            f["observations/qpos"][7, 0] = np.inf
        elif how == "gray_images":
            x = f["observations/images/top"][..., 0]
            del f["observations/images/top"]
            f["observations/images/top"] = x
        elif how == "float_images":
            x = f["observations/images/top"][()].astype(np.float32)
            del f["observations/images/top"]
            f["observations/images/top"] = x
        elif how == "wrong_camera":
            f.move("observations/images/top", "observations/images/front")
            f.move("observations/background/top", "observations/background/front")
        elif how == "background_missing_camera":
            f.move("observations/background/top", "observations/background/front")
        elif how == "int_action":
            a = f["action"][()].astype(np.int32)
            del f["action"]
            f["action"] = a
        else:
            raise AssertionError(how)


BAD_CASES = {
    "missing_action": r"missing key '/action'",
    "short_action": r"mismatched lengths: '/action' has 10 steps, '/observations/qpos' has 12",
    "short_images": r"mismatched lengths: camera 'top' has 11 frames",
    "nan_action": r"non-finite value \(NaN/inf\) in '/action' at t=3, dim 5",
    "inf_qpos": r"non-finite value \(NaN/inf\) in '/observations/qpos' at t=7, dim 0",
    "gray_images": r"'/observations/images/top' has shape \(12, 32, 32\), expected frames \[T, H, W, 3\] or JPEG",
    "float_images": r"images of camera 'top' have dtype float32, expected uint8",
    "wrong_camera": r"camera\(s\) \['top'\] not in the file; it has cameras \['front'\]",
    "background_missing_camera": r"camera 'top' has no background image",
    "int_action": r"'/action' has dtype int32, expected float32",
}


@pytest.mark.parametrize("how", sorted(BAD_CASES))
def test_bad_file_raises_naming_file_and_problem(tmp_path, how):
    paths = write_synthetic(tmp_path, (12, 12, 12))
    _corrupt(paths[1], how)
    with pytest.raises(ep.EpisodeError, match=BAD_CASES[how]) as info:
        ep.validate_dataset(tmp_path, ["top"])
    assert str(paths[1]) in str(info.value)


def test_bad_file_fails_the_loader_rather_than_being_skipped(tmp_path):
    paths = write_synthetic(tmp_path, (12, 12, 12))
    _corrupt(paths[2], "nan_action")
    with pytest.raises(ep.EpisodeError, match="episode_2.hdf5: non-finite"):
        pipeline.make_loader(tmp_path, ["top"], horizon=4, batch_size=2, seed=0)


def test_truncated_file_raises_clearly(tmp_path):
    paths = write_synthetic(tmp_path, (12, 12))
    data = paths[0].read_bytes()
    paths[0].write_bytes(data[: len(data) // 2])
    with pytest.raises(ep.EpisodeError, match=r"episode_0.hdf5: cannot be read as hdf5 \(truncated or corrupt"):
        ep.validate_dataset(tmp_path)
    paths[1].write_bytes(b"not an hdf5 file")
    with pytest.raises(ep.EpisodeError, match=r"episode_1.hdf5: cannot be read as hdf5"):
        ep.read_episode(paths[1])


def test_missing_or_empty_directory(tmp_path):
    with pytest.raises(ep.EpisodeError, match=r"nope: episode directory does not exist"):
        ep.list_episodes(tmp_path / "nope")
    with pytest.raises(ep.EpisodeError, match=r"no episode_\*\.hdf5 files"):
        pipeline.make_loader(tmp_path, ["top"], horizon=4, batch_size=2)
    assert ep.list_episodes(tmp_path / "nope", require=False) == []


def test_dataset_consistency_across_files(tmp_path):
    write_synthetic(tmp_path, (10, 10), size=(32, 32))
    write_synthetic(tmp_path, (10,), size=(24, 32), first=2)  # another size: read at the configured one
    assert [i.image_size for i in ep.validate_dataset(tmp_path, ["top"])] == [(32, 32), (32, 32), (24, 32)]
    with h5py.File(tmp_path / "episode_1.hdf5", "a") as f:
        del f["observations/qvel"]  # optional
    ep.validate_dataset(tmp_path, ["top"])
    write_synthetic(tmp_path, (10,), first=3)
    with h5py.File(tmp_path / "episode_3.hdf5", "a") as f:
        a = f["action"][:, :7]
        del f["action"]
        f["action"] = a
    with pytest.raises(ep.EpisodeError, match=r"episode_3.hdf5: action_dim is 7, but episode_0.hdf5 has 14"):
        ep.validate_dataset(tmp_path, ["top"])
    with pytest.raises(ep.EpisodeError, match=r"episode_0.hdf5: episode has 10 steps, expected 11"):
        ep.validate_episode(tmp_path / "episode_0.hdf5", episode_length=11)
