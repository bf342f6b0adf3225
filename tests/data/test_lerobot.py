"""LeRobot datasets: v2.1 and v3.0 directories built here in LeRobot's layouts (pyarrow + an mp4 writer,
independently of wavelet_jax.data.lerobot) train a smoke model through train.py; our episodes written as
LeRobot and read back give the same frames (within the RGB <-> YUV rounding) and actions."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.data.synthetic import write_synthetic
from wavelet_jax.data import episodes as ep
from wavelet_jax.data import lerobot

REPO = Path(__file__).resolve().parents[2]
FPS, SIZE, LENGTHS = 50, (64, 64), (22, 25, 20)


def level(e, t):
    """The flat grey level of frame t of episode e (neighbouring frames differ by 6 levels)."""
    return 30 + 6 * t + 40 * e


def episode(e, T):
    rng = np.random.default_rng(e)
    state = rng.normal(size=(T, 14)).astype(np.float32)
    state[:, 0] = e
    action = rng.normal(size=(T, 14)).astype(np.float32)
    frames = np.stack([np.full((*SIZE, 3), level(e, t), np.uint8) for t in range(T)])
    return state, action, frames


def frame_table(e, T, first_index):
    state, action, _ = episode(e, T)
    vec = lambda x: pa.FixedSizeListArray.from_arrays(pa.array(x.ravel()), 14)  # noqa: E731
    t = np.arange(T)
    return pa.table({"observation.state": vec(state), "action": vec(action),
                     "timestamp": pa.array((t / FPS).astype(np.float32)), "frame_index": t,
                     "episode_index": np.full(T, e), "index": first_index + t, "task_index": np.zeros(T, np.int64)})


def write_mp4(path, frames, codec):
    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(str(path), fps=FPS, codec=codec, pixelformat="yuv420p", macro_block_size=1,
                            output_params=["-g", "2"], ffmpeg_log_level="error") as w:
        for f in frames:
            w.append_data(f)


def info(version, data_path, video_path, codec):
    feats = {"observation.state": {"dtype": "float32", "shape": [14], "names": None},
             "action": {"dtype": "float32", "shape": [14], "names": None},
             "observation.images.top": {"dtype": "video", "shape": [*SIZE, 3], "names": ["height", "width", "channels"],
                                        "info": {"video.codec": codec, "video.pix_fmt": "yuv420p", "video.fps": FPS}}}
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    return {"codebase_version": version, "robot_type": "aloha", "total_episodes": len(LENGTHS),
            "total_frames": sum(LENGTHS), "total_tasks": 1, "chunks_size": 1000, "fps": FPS, "splits": {},
            "data_path": data_path, "video_path": video_path, "features": feats}


def make_v21(root: Path) -> Path:
    """LeRobot 0.3.3's layout: a parquet and an mp4 (AV1, LeRobot's default codec) per episode."""
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info(
        "v2.1", "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4", "av1")))
    lines, start = [], 0
    for e, T in enumerate(LENGTHS):
        p = root / f"data/chunk-000/episode_{e:06d}.parquet"
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(frame_table(e, T, start), p)
        write_mp4(root / f"videos/chunk-000/observation.images.top/episode_{e:06d}.mp4", episode(e, T)[2], "libsvtav1")
        lines.append(json.dumps({"episode_index": e, "tasks": ["insert the peg"], "length": T}))
        start += T
    (root / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "insert the peg"}) + "\n")
    return root


def make_v30(root: Path) -> Path:
    """LeRobot 0.4.4's layout, episodes 0-1 in file-000 and episode 2 in file-001 (data and H.264 video)."""
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info(
        "v3.0", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", "h264")))
    files, rows, start = ([0, 1], [2]), [], 0
    for f, eps in enumerate(files):
        tables, frames, t0 = [], [], 0.0
        for e in eps:
            T = LENGTHS[e]
            tables.append(frame_table(e, T, start))
            frames.append(episode(e, T)[2])
            rows.append({"episode_index": e, "tasks": ["insert the peg"], "length": T, "data/chunk_index": 0,
                         "data/file_index": f, "dataset_from_index": start, "dataset_to_index": start + T,
                         "videos/observation.images.top/chunk_index": 0, "videos/observation.images.top/file_index": f,
                         "videos/observation.images.top/from_timestamp": t0,
                         "videos/observation.images.top/to_timestamp": t0 + T / FPS,
                         "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            start, t0 = start + T, t0 + T / FPS
        p = root / f"data/chunk-000/file-{f:03d}.parquet"
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(tables), p)
        write_mp4(root / f"videos/observation.images.top/chunk-000/file-{f:03d}.mp4", np.concatenate(frames), "libx264")
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "__index_level_0__": ["insert the peg"]}), root / "meta/tasks.parquet")
    return root


@pytest.mark.parametrize("make", [make_v21, make_v30])
def test_reads_lerobot_layouts(tmp_path, make):
    root = make(tmp_path / "ds")
    assert lerobot.is_lerobot(root) and not lerobot.is_lerobot(tmp_path) and not lerobot.is_lerobot("")
    got = list(lerobot.read_lerobot(root, ["top"]))
    assert [g.attrs["lerobot_episode_index"] for g in got] == [0, 1, 2]
    for e, (g, T) in enumerate(zip(got, LENGTHS)):
        state, action, _ = episode(e, T)
        np.testing.assert_array_equal(g.qpos, state)
        np.testing.assert_array_equal(g.action, action)
        np.testing.assert_array_equal(g.qvel, 0)
        assert g.images["top"].shape == (T, *SIZE, 3) and g.background is None
        # each frame is the one of its (episode, t): lossy codecs keep a flat grey within a few levels
        np.testing.assert_allclose(g.images["top"].mean((1, 2, 3)), [level(e, t) for t in range(T)], atol=2.5)
        assert g.background_or_first_frame()["top"] is not None


def test_bad_lerobot_input_names_the_file(tmp_path):
    root = make_v30(tmp_path / "ds")
    info_path = root / "meta/info.json"
    meta = json.loads(info_path.read_text())
    with pytest.raises(ep.EpisodeError, match="no video feature observation.images.<cam> for \\['angle'\\]"):
        list(lerobot.read_lerobot(root, ["angle"]))
    info_path.write_text(json.dumps(meta | {"codebase_version": "v2.0"}))
    with pytest.raises(ep.EpisodeError, match=f"{info_path}: not LeRobot's info.json: .*codebase_version 'v2.0' is not one of"):
        list(lerobot.read_lerobot(root))
    info_path.write_text(json.dumps({k: v for k, v in meta.items() if k != "fps"}))
    with pytest.raises(ep.EpisodeError, match="not LeRobot's info.json: KeyError\\('fps'\\)"):
        list(lerobot.read_lerobot(root))
    info_path.write_text(json.dumps(meta))
    (root / "videos/observation.images.top/chunk-000/file-001.mp4").unlink()
    with pytest.raises(ep.EpisodeError, match=r"file-001.mp4: has 0 of 20 frames \[64, 64, 3\] from 0.000 s"):
        list(lerobot.read_lerobot(root))


@pytest.mark.slow
def test_lerobot_datasets_train_from_the_cli(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    for name, make in (("v21", make_v21), ("v30", make_v30)):
        root = make(tmp_path / name)
        before = sorted(p for p in root.rglob("*"))
        cmd = [sys.executable, str(REPO / "train.py"), f"--config={REPO}/configs/transfer_cube.py:smoke",
               f"--workdir={tmp_path / ('run_' + name)}", f"--config.data.dir={root}", "--config.num_steps=4",
               "--config.batch_size=4", "--config.log_every=2", "--config.val_every=4", "--config.val_batches=1",
               "--config.checkpoint_every=4", "--config.progress=False"]
        r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
        assert "done: 4 steps" in r.stdout
        assert sorted(p for p in root.rglob("*")) == before  # the LeRobot directory is only read
        (copy,) = (tmp_path / "data").glob(f"lerobot_{name}_*")
        assert len(ep.validate_dataset(copy, ["top"])) == len(LENGTHS)
        summary = json.loads((tmp_path / f"run_{name}" / "summary.json").read_text())
        assert summary["steps"] == 4 and all(np.isfinite(summary["best_val_l1"]))


def test_our_episodes_written_as_lerobot_read_back_the_same(tmp_path):
    src = tmp_path / "ours"
    paths = write_synthetic(src, (12, 15, 9), cameras=("top", "angle"), size=(24, 32))
    out = tmp_path / "lerobot"
    lerobot.main(["--from", str(src), "--out", str(out), "--fps", "20"])
    info_ = lerobot.read_info(out)
    assert info_["codebase_version"] == "v3.0" and info_["fps"] == 20 and info_["total_frames"] == 36
    assert info_["features"]["observation.images.angle"]["shape"] == [24, 32, 3]
    # the files named by info.json's templates and meta/episodes, as LeRobot's v3.0 reader looks them up
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["episode_index"] for r in eps] == [0, 1, 2] and [r["length"] for r in eps] == [12, 15, 9]
    assert [r["videos/observation.images.top/from_timestamp"] for r in eps] == [0, 12 / 20, 27 / 20]
    assert [(r["dataset_from_index"], r["dataset_to_index"]) for r in eps] == [(0, 12), (12, 27), (27, 36)]
    assert eps[1]["stats/observation.images.top/mean"] is not None and eps[2]["stats/action/count"] == [9]
    data = pq.read_table(out / info_["data_path"].format(chunk_index=0, file_index=0))
    assert data.column("index").to_pylist() == list(range(36)) and data.schema.field("action").type.list_size == 14
    for cam in ("top", "angle"):
        assert (out / info_["video_path"].format(video_key=f"observation.images.{cam}", chunk_index=0, file_index=0)).is_file()
    stats = json.loads((out / "meta/stats.json").read_text())
    assert stats["action"]["count"] == [36] and np.shape(stats["observation.images.top"]["mean"]) == (3, 1, 1)
    actions = np.concatenate([ep.read_episode(p).action for p in paths])
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], actions.std(0), rtol=1e-5, atol=1e-6)
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.column("__index_level_0__").to_pylist() == ["transfer_cube"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    back = list(lerobot.read_lerobot(out))
    assert len(back) == len(paths)
    for p, b in zip(paths, back):
        a = ep.read_episode(p)
        for k in ("qpos", "qvel", "action"):
            np.testing.assert_array_equal(getattr(b, k), getattr(a, k))
        for cam, x in a.images.items():  # lossless H.264 of the RGB frames: the same pixels
            np.testing.assert_array_equal(b.images[cam], x)
    with pytest.raises(FileExistsError, match="exists"):
        lerobot.write_lerobot(back, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lerobot", "ours"]  # no temporary directory left


def test_training_copy_is_made_once_and_follows_the_dataset(tmp_path):
    root, data = make_v21(tmp_path / "ds"), tmp_path / "data"
    assert lerobot.episode_dir(tmp_path / "ours", data) == tmp_path / "ours"  # not LeRobot: used as it is
    copy = lerobot.episode_dir(root, data)
    assert copy.parent == data and copy.name.startswith("lerobot_ds_")
    infos = ep.validate_dataset(copy, ["top"])
    assert [i.length for i in infos] == list(LENGTHS) and not any(i.has_background for i in infos)
    e1 = ep.read_episode(infos[1].path)
    np.testing.assert_array_equal(e1.action, episode(1, LENGTHS[1])[1])
    assert e1.attrs["control_hz"] == FPS and e1.attrs["lerobot_episode_index"] == 1
    stamp = infos[0].path.stat().st_mtime_ns
    assert lerobot.episode_dir(root, data) == copy and infos[0].path.stat().st_mtime_ns == stamp  # reused
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "another task"}) + "\n")
    changed = lerobot.episode_dir(root, data)
    assert changed != copy and changed.is_dir() and sorted(p.name for p in data.iterdir()) == sorted([copy.name, changed.name])
