"""LeRobot datasets: read as ``Episode``s (training reads an hdf5 copy), and our episodes written as one.

    python -m wavelet_jax.data.lerobot --from data/insertion_64x64_top --out lerobot/insertion

Reads ``codebase_version`` "v2.1" (as lerobot 0.3.3 writes it) and "v3.0" (lerobot 0.4.4); writes v3.0 with one
data file and one video file per camera (layouts and feature mapping: docs/design.md, "LeRobot datasets"). Videos
are written as lossless H.264 of the RGB frames themselves (libx264rgb, rgb24, ``-qp 0``, a keyframe every 2
frames), so they decode to the recorded pixels exactly; statistics as LeRobot's.
pyarrow and ffmpeg are imported by the functions that read or write LeRobot files, so training on hdf5
episodes needs neither.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import uuid
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from wavelet_jax.data import episodes as ep

VERSIONS, INFO, CHUNKS_SIZE = ("v2.1", "v3.0"), "meta/info.json", 1000
STATE, VELOCITY, ACTION, IMAGES = "observation.state", "observation.velocity", "action", "observation.images."
TASKS_PANDAS = json.dumps({"index_columns": ["__index_level_0__"], "column_indexes": [], "columns": [  # index: task strings
    {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
    {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}]})
V30_PATHS = ("data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
             "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")


def is_lerobot(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a LeRobot dataset (has ``meta/info.json``)."""
    return bool(str(path)) and (Path(path) / INFO).is_file()


def read_info(root: str | os.PathLike) -> dict:
    """``meta/info.json`` of a v2.1 or v3.0 dataset, else ``EpisodeError`` naming the file."""
    path = Path(root) / INFO
    try:
        info = json.loads(path.read_text())
        if info["codebase_version"] not in VERSIONS or not {STATE, ACTION} <= set(info["features"]):
            raise ValueError(f"codebase_version {info['codebase_version']!r} is not one of {VERSIONS} or no {STATE}, {ACTION}")
        return info | {k: info[k] for k in ("fps", "chunks_size", "data_path", "video_path")}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ep.EpisodeError(f"{path}: not LeRobot's info.json: {e!r}") from e


def _index(root: Path, info: dict, keys: Sequence[str]) -> list[tuple[int, int, Path, dict]]:
    """(episode_index, length, data file, video key -> (mp4, start in seconds)) per episode, in order."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if info["codebase_version"] == "v2.1":
        rows = [json.loads(x) for x in (root / "meta/episodes.jsonl").read_text().splitlines() if x.strip()]
        fmt = [dict(episode_chunk=r["episode_index"] // info["chunks_size"], episode_index=r["episode_index"]) for r in rows]
        return sorted((r["episode_index"], r["length"], root / info["data_path"].format(**f),
                       {k: (root / info["video_path"].format(video_key=k, **f), 0) for k in keys}) for r, f in zip(rows, fmt))
    files = sorted((root / "meta/episodes").glob("*/*.parquet"))
    cols = ["episode_index", "length", "data/chunk_index", "data/file_index"] + [
        f"videos/{k}/{c}" for k in keys for c in ("chunk_index", "file_index", "from_timestamp")]
    rows = pa.concat_tables([pq.read_table(f, columns=cols) for f in files]).to_pylist() if files else []
    path = lambda t, r, pre, **kw: root / t.format(chunk_index=r[pre + "chunk_index"], file_index=r[pre + "file_index"], **kw)  # noqa: E731
    return sorted((r["episode_index"], r["length"], path(info["data_path"], r, "data/"),
                   {k: (path(info["video_path"], r, f"videos/{k}/", video_key=k),
                        r[f"videos/{k}/from_timestamp"]) for k in keys}) for r in rows)


def _decode(path: Path, start: float, n: int, shape, fps: float) -> np.ndarray:
    """n frames [n, H, W, 3] of an mp4 from ``start`` s (seeking half a frame early absorbs rounded timestamps)."""
    import imageio_ffmpeg

    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-ss", f"{max(0.0, start - 0.5 / fps):.6f}", "-i", str(path),
           "-frames:v", str(n), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
    r, size = subprocess.run(cmd, capture_output=True), int(np.prod(shape))
    if len(r.stdout) != size * n:
        raise ep.EpisodeError(f"{path}: has {len(r.stdout) // size} of {n} frames {shape} from {start:.3f} s: {r.stderr[-500:]}")
    return np.frombuffer(r.stdout, np.uint8).reshape(n, *shape)


def read_lerobot(root: str | os.PathLike, cameras: Sequence[str] | None = None) -> Iterator[ep.Episode]:
    """The episodes of a LeRobot v2.1 or v3.0 dataset in order, with ``cameras`` (default: all); ``attrs``
    hold ``control_hz`` (the dataset's fps) and ``lerobot_episode_index``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    feats = (info := read_info(root := Path(root)))["features"]
    cams = [k[len(IMAGES):] for k, f in feats.items() if k.startswith(IMAGES) and f["dtype"] == "video"]
    if not cams or not set(cameras or ()) <= set(cams):
        raise ep.EpisodeError(f"{root / INFO}: no video feature {IMAGES}<cam> for {list(cameras or ['a camera'])}; has {cams}")
    cams = list(cameras or cams)
    try:
        for e, T, data, videos in _index(root, info, [IMAGES + c for c in cams]):
            rows = pq.read_table(data, filters=[("episode_index", "==", e)]).sort_by("frame_index")
            if rows.num_rows != T:
                raise ep.EpisodeError(f"{data}: episode {e} has {rows.num_rows} frames, meta/ says {T}")
            vec = {k: np.asarray(rows[k].combine_chunks().flatten(), np.float32).reshape(T, -1)
                   for k in (STATE, VELOCITY, ACTION) if k in rows.column_names}
            images = {c: _decode(*videos[IMAGES + c], T, feats[IMAGES + c]["shape"], info["fps"]) for c in cams}
            yield ep.Episode(vec[STATE], vec.get(VELOCITY, np.zeros_like(vec[STATE])), vec[ACTION], images, None, None,
                             None, None, {"control_hz": float(info["fps"]), "lerobot_episode_index": e})
    except (OSError, KeyError, pa.ArrowException) as err:
        raise ep.EpisodeError(f"{root}: cannot be read as a LeRobot {info['codebase_version']} dataset: {err!r}") from err


def _stats(x: np.ndarray, image: bool = False) -> dict:
    if image:  # per channel, in [0, 1], from up to 100 evenly spaced frames: [3, 1, 1]
        x = x[np.linspace(0, len(x) - 1, min(len(x), 100)).round().astype(int)].transpose(0, 3, 1, 2) / 255.0
    axes, shape = ((0, 2, 3), (3, 1, 1)) if image else (0, (-1,))
    s = dict(min=x.min(axes), max=x.max(axes), mean=x.mean(axes), std=x.std(axes))
    return {k: v.reshape(shape).tolist() for k, v in s.items()} | {"count": [len(x)]}


def _pooled(stats: list[dict]) -> dict:
    """LeRobot's aggregate: min of mins, max of maxes, count-weighted mean, pooled variance."""
    n, m, sd, lo, hi = (np.array([s[k] for s in stats], np.float64) for k in ("count", "mean", "std", "min", "max"))
    w = n.reshape(-1, *[1] * (m.ndim - 1)) / n.sum()
    var = (w * (sd**2 + (m - (w * m).sum(0)) ** 2)).sum(0)
    return dict(min=lo.min(0), max=hi.max(0), mean=(w * m).sum(0), std=np.sqrt(var), count=n.sum(0).astype(int))


def _features(e: ep.Episode, fps: int) -> dict:
    H, W = next(iter(e.images.values())).shape[1:3]
    video = {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"], "info": {
        "video.height": H, "video.width": W, "video.codec": "h264", "video.pix_fmt": "rgb24",
        "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}}
    vec = {k: {"dtype": "float32", "shape": [x.shape[1]], "names": None} for k, x in ((STATE, e.qpos), (VELOCITY, e.qvel), (ACTION, e.action))}
    return vec | {IMAGES + c: video for c in sorted(e.images)} | {k: {"dtype": d, "shape": [1], "names": None} for k, d in (
        ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"), ("task_index", "int64"))}


def write_lerobot(episodes: Iterable[ep.Episode], out: str | os.PathLike, fps: float | None = None,
                  progress: bool = True) -> Path:
    """Writes episodes (at least one; same cameras, sizes, dimensions) as a new LeRobot v3.0 dataset ``out``
    (written under a temporary name, then renamed); ``fps`` defaults to the episodes' ``control_hz``."""
    import imageio_ffmpeg
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out}: exists; a LeRobot dataset is written into a new directory")
    tmp, file0 = out.parent / f".{out.name}.{uuid.uuid4().hex}.tmp", dict(chunk_index=0, file_index=0)
    feats, tasks, rows, tables, stats, videos, total = None, {}, [], [], [], {}, 0
    try:
        for d in ("data/chunk-000", "meta/episodes/chunk-000"):
            (tmp / d).mkdir(parents=True)
        for i, e in enumerate(tqdm(episodes, desc=f"writing {out}", disable=not progress)):
            if (fps := int(round(fps or e.attrs.get("control_hz", 0)))) <= 0:
                raise ValueError("pass fps: the episodes have no control_hz attribute")
            if (feats := feats or _features(e, fps)) != _features(e, fps):
                raise ep.EpisodeError(f"episode {i}: cameras, image size or dimensions differ from episode 0's")
            T, t, task = e.length, np.arange(e.length), e.task or "demonstration"
            cols = {STATE: e.qpos, VELOCITY: e.qvel, ACTION: e.action, "timestamp": (t / fps).astype(np.float32),
                    "frame_index": t, "episode_index": np.full(T, i), "index": total + t,
                    "task_index": np.full(T, tasks.setdefault(task, len(tasks)))}
            tables.append(pa.table({k: pa.FixedSizeListArray.from_arrays(pa.array(v.ravel()), v.shape[1]) if v.ndim == 2
                                    else pa.array(v) for k, v in cols.items()}))
            stats.append({k: _stats(np.asarray(v, np.float64)) for k, v in cols.items()}
                         | {IMAGES + c: _stats(x, image=True) for c, x in e.images.items()})
            video = {"chunk_index": 0, "file_index": 0, "from_timestamp": total / fps, "to_timestamp": (total + T) / fps}
            rows.append({"episode_index": i, "tasks": [task], "length": T, "dataset_from_index": total, "dataset_to_index": total + T}
                        | {f"{k}/{j}_index": 0 for k in ("data", "meta/episodes") for j in ("chunk", "file")}
                        | {f"videos/{IMAGES}{c}/{k}": v for c in e.images for k, v in video.items()}
                        | {f"stats/{k}/{s}": v for k, st in stats[-1].items() for s, v in st.items()})
            for c, x in e.images.items():
                if c not in videos:  # lossless H.264 of the RGB frames sent to ffmpeg's stdin
                    (path := tmp / V30_PATHS[1].format(video_key=IMAGES + c, **file0)).parent.mkdir(parents=True)
                    videos[c] = subprocess.Popen(
                        [imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s",
                         f"{x.shape[2]}x{x.shape[1]}", "-r", str(fps), "-i", "-", "-c:v", "libx264rgb", "-pix_fmt", "rgb24",
                         "-qp", "0", "-g", "2", str(path)], stdin=subprocess.PIPE, stderr=subprocess.PIPE)
                videos[c].stdin.write(np.ascontiguousarray(x).tobytes())
            total += T
        if feats is None:
            raise ValueError(f"{out}: no episodes to write")
        for c in list(videos):
            if (err := videos[c].communicate()[1]) or videos.pop(c).returncode:
                raise OSError(f"{tmp}: ffmpeg failed on camera {c}: {err.decode(errors='replace')}")
        pq.write_table(pa.concat_tables(tables), tmp / V30_PATHS[0].format(**file0))
        pq.write_table(pa.Table.from_pylist(rows), tmp / "meta/episodes/chunk-000/file-000.parquet")
        pq.write_table(pa.table({"task_index": list(tasks.values()), "__index_level_0__": list(tasks)})
                       .replace_schema_metadata({"pandas": TASKS_PANDAS}), tmp / "meta/tasks.parquet")
        (tmp / "meta/stats.json").write_text(json.dumps(
            {k: {s: v.tolist() for s, v in _pooled([x[k] for x in stats]).items()} for k in stats[0]}))
        (tmp / INFO).write_text(json.dumps({"codebase_version": "v3.0", "robot_type": "aloha", "total_episodes": len(rows),
            "total_frames": total, "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(rows)}"}, "data_path": V30_PATHS[0],
            "video_path": V30_PATHS[1], "features": feats}, indent=1))
        os.replace(tmp, out)
    finally:
        for proc in videos.values():
            proc.kill()
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def episode_dir(path: str | os.PathLike, root: str | os.PathLike = "data") -> Path:
    """The hdf5 episodes' directory training reads for ``path``: ``path``, or for a LeRobot dataset (only read)
    its copy ``<root>/lerobot_<name>_<digest>``, converted once (the digest covers its path and ``meta/``)."""
    path = Path(path)
    if not is_lerobot(path):
        return path
    meta = sorted(p for p in (path / "meta").rglob("*") if p.is_file())
    h = hashlib.sha256(b"".join([str(path.resolve()).encode()] + [f"{f}\n".encode() + f.read_bytes() for f in meta]))
    out = Path(root) / f"lerobot_{path.name}_{h.hexdigest()[:12]}"
    if not out.is_dir():
        tmp = out.parent / f".{out.name}.{uuid.uuid4().hex}.tmp"
        try:
            for i, e in enumerate(tqdm(read_lerobot(path), total=read_info(path).get("total_episodes"), desc=f"to {out}")):
                ep.write_episode(ep.episode_path(tmp, i), qpos=e.qpos, qvel=e.qvel, action=e.action, images=e.images,
                                 attrs=e.attrs | {"lerobot_source": str(path.resolve())})
            os.replace(tmp, out)
        except OSError:
            if not out.is_dir():  # else another process made the same copy first
                raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Write a directory of our hdf5 episodes as a new LeRobot dataset.")
    p.add_argument("--from", dest="source", required=True, help="directory of episode_{i}.hdf5 files")
    p.add_argument("--out", required=True, help="the LeRobot dataset directory to create")
    p.add_argument("--fps", type=float, help="frames per second (default: the episodes' control_hz)")
    a = p.parse_args(argv)
    print(f"wrote {write_lerobot((ep.read_episode(f) for f in ep.list_episodes(a.source)), a.out, a.fps)}")


if __name__ == "__main__":
    main()
