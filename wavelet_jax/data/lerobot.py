"""LeRobot datasets: read as ``Episode``s (training reads an hdf5 copy), and episodes written as one.

    python -m wavelet_jax.data.lerobot --from data/insertion_64x64_top --out lerobot/insertion --version v3.0

Layouts as LeRobot's code writes them: lerobot 0.3.3 (``codebase_version`` "v2.1") and 0.4.4 ("v3.0").
Both: ``meta/info.json`` (fps, chunks_size, ``data_path`` / ``video_path`` templates, ``features``
name -> dtype / shape / names); a parquet row per frame (timestamp, frame_index, episode_index, index,
task_index and the non-video features). v2.1: a parquet per episode (``data/chunk-{episode_chunk:03d}/
episode_{episode_index:06d}.parquet``) and an mp4 per camera and episode (``videos/chunk-{episode_chunk:03d}/
{video_key}/episode_{episode_index:06d}.mp4``), episode_chunk = episode_index // chunks_size;
``meta/episodes.jsonl`` (episode_index, tasks, length), ``meta/tasks.jsonl``, ``meta/episodes_stats.jsonl``.
v3.0: many episodes per ``data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`` and per
``videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4`` (frames concatenated);
``meta/episodes/chunk-*/file-*.parquet``, a row per episode: tasks, length, data/{chunk,file}_index,
dataset_{from,to}_index, videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp},
meta/episodes/{chunk,file}_index, stats/<feature>/<stat>; ``meta/tasks.parquet``; ``meta/stats.json``.

Ours <- theirs: qpos <- ``observation.state``, action <- ``action``, qvel <- ``observation.velocity``
(zeros if absent; training reads no qvel), images[cam] <- video ``observation.images.<cam>``; no
background image (training takes the first frame). Written: v3.0 as one data file and one video file
per camera; videos H.264 (libx264) yuv444p lossless (``-qp 0``), a keyframe every 2 frames, which
LeRobot's encoder also offers (the RGB <-> YUV conversion moves pixel values by a level or two);
LeRobot's statistics (min, max, mean, std, count; images per channel in [0, 1], from <= 100 frames).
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

import imageio_ffmpeg
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm.auto import tqdm

from wavelet_jax.data import episodes as ep

VERSIONS, INFO, CHUNKS_SIZE = ("v2.1", "v3.0"), "meta/info.json", 1000
STATE, VELOCITY, ACTION, IMAGES = "observation.state", "observation.velocity", "action", "observation.images."
PATHS = {"v2.1": ("data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                  "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"),
         "v3.0": ("data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                  "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")}


def is_lerobot(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a LeRobot dataset (has ``meta/info.json``)."""
    return bool(str(path)) and (Path(path) / INFO).is_file()


def read_info(root: str | os.PathLike) -> dict:
    """``meta/info.json`` of a v2.1 or v3.0 dataset, else ``EpisodeError`` naming the file."""
    path = Path(root) / INFO
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ep.EpisodeError(f"{path}: cannot be read as JSON: {e}") from e
    if info.get("codebase_version") not in VERSIONS:
        raise ep.EpisodeError(f"{path}: codebase_version {info.get('codebase_version')!r} is not one of {VERSIONS}")
    if not {"fps", "chunks_size", "data_path", "video_path", "features"} <= set(info) or not {STATE, ACTION} <= set(info["features"]):
        raise ep.EpisodeError(f"{path}: needs fps, chunks_size, data_path, video_path and features {STATE}, {ACTION}")
    return info


def _index(root: Path, info: dict, keys: Sequence[str]) -> list[tuple[int, int, Path, dict]]:
    """(episode_index, length, data file, video key -> (mp4, first frame)) per episode, in order."""
    if info["codebase_version"] == "v2.1":
        rows = [json.loads(x) for x in (root / "meta/episodes.jsonl").read_text().splitlines() if x.strip()]
        fmt = [dict(episode_chunk=r["episode_index"] // info["chunks_size"], episode_index=r["episode_index"]) for r in rows]
        return sorted((r["episode_index"], r["length"], root / info["data_path"].format(**f),
                       {k: (root / info["video_path"].format(video_key=k, **f), 0) for k in keys}) for r, f in zip(rows, fmt))
    files = sorted((root / "meta/episodes").glob("*/*.parquet"))
    cols = ["episode_index", "length", "data/chunk_index", "data/file_index"]
    cols += [f"videos/{k}/{c}" for k in keys for c in ("chunk_index", "file_index", "from_timestamp")]
    rows = pa.concat_tables([pq.read_table(f, columns=cols) for f in files]).to_pylist() if files else []

    def path(template, r, prefix, **kw):
        return root / template.format(chunk_index=r[prefix + "chunk_index"], file_index=r[prefix + "file_index"], **kw)

    return sorted((r["episode_index"], r["length"], path(info["data_path"], r, "data/"),
                   {k: (path(info["video_path"], r, f"videos/{k}/", video_key=k),
                        round(r[f"videos/{k}/from_timestamp"] * info["fps"])) for k in keys}) for r in rows)


class _Frames:
    """One camera's mp4 files decoded forward by ffmpeg (RGB), so the episodes of a file take one pass."""

    def __init__(self, shape):
        self.shape, self.path, self.proc, self.pos = tuple(shape), None, None, 0

    def read(self, path: Path, start: int, n: int) -> np.ndarray:
        if path != self.path or start < self.pos:
            self.close()
            cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-i", str(path), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
            self.proc, self.path, self.pos = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE), path, 0
        size = int(np.prod(self.shape))
        self.proc.stdout.read(size * (start - self.pos))
        buf = self.proc.stdout.read(size * n)
        self.pos = start + len(buf) // size
        if len(buf) != size * n:
            raise ep.EpisodeError(f"{path}: has {self.pos - start} of the {n} frames {self.shape} from frame {start} "
                                  f"that the episode needs {self.close()}")
        return np.frombuffer(buf, np.uint8).reshape(n, *self.shape)

    def close(self) -> str:
        if self.proc is None:
            return ""
        self.proc.kill()
        err, self.proc, self.path = self.proc.communicate()[1].decode(errors="replace").strip(), None, None
        return err


def read_lerobot(root: str | os.PathLike, cameras: Sequence[str] | None = None) -> Iterator[ep.Episode]:
    """The episodes of a LeRobot v2.1 or v3.0 dataset in order, with ``cameras`` (default: all); ``attrs``
    hold ``control_hz`` (the dataset's fps) and ``lerobot_episode_index``."""
    root, info = Path(root), read_info(root)
    feats = info["features"]
    cams = [k[len(IMAGES):] for k, f in feats.items() if k.startswith(IMAGES) and f["dtype"] == "video"]
    if not cams or not set(cameras or ()) <= set(cams):
        raise ep.EpisodeError(f"{root / INFO}: no video feature {IMAGES}<cam> for {list(cameras or ['any camera'])}; has {cams}")
    cams = list(cameras or cams)
    frames, table = {c: _Frames(feats[IMAGES + c]["shape"]) for c in cams}, (None, None)
    try:
        for e, T, data, videos in _index(root, info, [IMAGES + c for c in cams]):
            table = table if table[0] == data else (data, pq.read_table(data))
            rows = table[1].filter(pa.compute.equal(table[1]["episode_index"], e)).sort_by("frame_index")
            if rows.num_rows != T:
                raise ep.EpisodeError(f"{data}: episode {e} has {rows.num_rows} frames, meta/ says {T}")
            vec = {k: np.asarray(rows[k].combine_chunks().flatten(), np.float32).reshape(T, -1)
                   for k in (STATE, VELOCITY, ACTION) if k in rows.column_names}
            yield ep.Episode(qpos=vec[STATE], qvel=vec.get(VELOCITY, np.zeros_like(vec[STATE])), action=vec[ACTION],
                             images={c: frames[c].read(*videos[IMAGES + c], T) for c in cams}, background=None,
                             spawn=None, seed=None, task=None, attrs={"control_hz": float(info["fps"]), "lerobot_episode_index": e})
    except (OSError, KeyError, pa.ArrowException) as err:
        raise ep.EpisodeError(f"{root}: cannot be read as a LeRobot {info['codebase_version']} dataset: {err!r}") from err
    finally:
        for f in frames.values():
            f.close()


def _stats(x: np.ndarray, image: bool = False) -> dict:
    if image:  # per channel, in [0, 1], from up to 100 evenly spaced frames: [3, 1, 1]
        x = x[np.linspace(0, len(x) - 1, min(len(x), 100)).round().astype(int)].transpose(0, 3, 1, 2) / 255.0
    axes, shape = ((0, 2, 3), (3, 1, 1)) if image else (0, (-1,))
    s = dict(min=x.min(axes), max=x.max(axes), mean=x.mean(axes), std=x.std(axes))
    return {k: v.reshape(shape).tolist() for k, v in s.items()} | {"count": [len(x)]}


def _pooled(stats: list[dict]) -> dict:
    """LeRobot's aggregate: min of mins, max of maxes, count-weighted mean, pooled variance."""
    n, m, sd = (np.array([s[k] for s in stats], np.float64) for k in ("count", "mean", "std"))
    w = n.reshape(-1, *[1] * (m.ndim - 1)) / n.sum()
    mean = (w * m).sum(0)
    return dict(min=np.min([s["min"] for s in stats], 0).tolist(), max=np.max([s["max"] for s in stats], 0).tolist(),
                mean=mean.tolist(), std=np.sqrt((w * (sd**2 + (m - mean) ** 2)).sum(0)).tolist(), count=[int(n.sum())])


def _features(e: ep.Episode, fps: int) -> dict:
    H, W = next(iter(e.images.values())).shape[1:3]
    video = {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"], "info": {
        "video.height": H, "video.width": W, "video.codec": "h264", "video.pix_fmt": "yuv444p",
        "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}}
    one = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}  # noqa: E731
    return ({k: {"dtype": "float32", "shape": [x.shape[1]], "names": None}
             for k, x in ((STATE, e.qpos), (VELOCITY, e.qvel), (ACTION, e.action))}
            | {IMAGES + c: video for c in sorted(e.images)} | {"timestamp": one("float32")}
            | {k: one("int64") for k in ("frame_index", "episode_index", "index", "task_index")})


def _encoder(path: Path, shape, fps: int) -> subprocess.Popen:
    """An ffmpeg process that writes the RGB frames sent to its stdin as lossless H.264 yuv444p."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen([imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
                             "-s", f"{shape[1]}x{shape[0]}", "-r", str(fps), "-i", "-", "-c:v", "libx264",
                             "-pix_fmt", "yuv444p", "-qp", "0", "-g", "2", str(path)], stdin=subprocess.PIPE, stderr=subprocess.PIPE)


def _finish(proc: subprocess.Popen) -> None:
    err = proc.communicate()[1].decode(errors="replace").strip()
    if proc.returncode:
        raise OSError(f"{proc.args[-1]}: ffmpeg failed: {err}")


def _parquet(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def write_lerobot(episodes: Iterable[ep.Episode], out: str | os.PathLike, version: str = "v3.0",
                  fps: float | None = None, progress: bool = True) -> Path:
    """Writes episodes (at least one; same cameras, sizes, dimensions) as a new LeRobot dataset ``out``
    (written under a temporary name, then renamed); ``fps`` defaults to the episodes' ``control_hz``."""
    out, v3 = Path(out), version == "v3.0"
    if version not in VERSIONS or out.exists():
        raise FileExistsError(f"{out}: exists") if out.exists() else ValueError(f"version {version!r} not in {VERSIONS}")
    tmp, fmt0 = out.parent / f".{out.name}.{uuid.uuid4().hex}.tmp", dict(chunk_index=0, file_index=0)
    feats, tasks, metas, tables, videos, total = None, {}, [], [], {}, 0
    try:
        for i, e in enumerate(tqdm(episodes, desc=f"writing {out}", disable=not progress)):
            fps = int(round(fps or e.attrs.get("control_hz", 0)))
            if fps <= 0:
                raise ValueError("pass fps: the episodes have no control_hz attribute")
            if (feats := feats or _features(e, fps)) != _features(e, fps):
                raise ep.EpisodeError(f"episode {i}: cameras, image size or dimensions differ from episode 0's")
            T, t, task, fmt = e.length, np.arange(e.length), e.task or "demonstration", dict(fmt0, episode_chunk=i // CHUNKS_SIZE, episode_index=i)
            cols = {STATE: e.qpos, VELOCITY: e.qvel, ACTION: e.action, "timestamp": (t / fps).astype(np.float32),
                    "frame_index": t, "episode_index": np.full(T, i), "index": total + t,
                    "task_index": np.full(T, tasks.setdefault(task, len(tasks)))}
            meta = {"episode_index": i, "tasks": [task], "length": T, "data/chunk_index": 0, "data/file_index": 0,
                    "dataset_from_index": total, "dataset_to_index": total + T,
                    "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            stats = {k: _stats(np.asarray(v, np.float64)) for k, v in cols.items()}
            for c, x in sorted(e.images.items()):
                k, first = IMAGES + c, total if v3 else 0
                if k not in videos or not v3:
                    if k in videos:
                        _finish(videos.pop(k))
                    videos[k] = _encoder(tmp / PATHS[version][1].format(video_key=k, **fmt), x.shape[1:], fps)
                videos[k].stdin.write(np.ascontiguousarray(x).tobytes())
                stats[k] = _stats(x, image=True)
                meta |= {f"videos/{k}/chunk_index": 0, f"videos/{k}/file_index": 0,
                         f"videos/{k}/from_timestamp": first / fps, f"videos/{k}/to_timestamp": (first + T) / fps}
            tables.append(pa.table({k: pa.FixedSizeListArray.from_arrays(pa.array(v.ravel()), v.shape[1]) if v.ndim == 2
                                    else pa.array(v) for k, v in cols.items()}))
            if not v3:
                _parquet(tables.pop(), tmp / PATHS[version][0].format(**fmt))
            metas.append((meta, stats))
            total += T
        if feats is None:
            raise ValueError(f"{out}: no episodes to write")
        for k in list(videos):
            _finish(videos.pop(k))
        n, meta_dir = len(metas), tmp / "meta"
        meta_dir.mkdir(parents=True, exist_ok=True)
        info = {"codebase_version": version, "robot_type": "aloha", "total_episodes": n, "total_frames": total,
                "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE, "fps": fps, "splits": {"train": f"0:{n}"},
                "data_path": PATHS[version][0], "video_path": PATHS[version][1], "features": feats}
        if v3:
            info |= {"data_files_size_in_mb": 100, "video_files_size_in_mb": 200}
            _parquet(pa.concat_tables(tables), tmp / PATHS[version][0].format(**fmt0))
            rows = [m | {f"stats/{k}/{s}": v for k, st in stats.items() for s, v in st.items()} for m, stats in metas]
            _parquet(pa.Table.from_pylist(rows), meta_dir / "episodes/chunk-000/file-000.parquet")
            # pandas' layout of a DataFrame indexed by the task strings (what LeRobot's load_tasks reads)
            cols = [{"name": n, "field_name": f, "pandas_type": p, "numpy_type": d, "metadata": None} for n, f, p, d in
                    (("task_index", "task_index", "int64", "int64"), (None, "__index_level_0__", "unicode", "object"))]
            pandas = json.dumps({"index_columns": ["__index_level_0__"], "column_indexes": [], "columns": cols})
            _parquet(pa.table({"task_index": list(tasks.values()), "__index_level_0__": list(tasks)})
                     .replace_schema_metadata({"pandas": pandas}), meta_dir / "tasks.parquet")
            (meta_dir / "stats.json").write_text(json.dumps({k: _pooled([s[k] for _, s in metas]) for k in metas[0][1]}))
        else:
            info |= {"total_chunks": (n - 1) // CHUNKS_SIZE + 1, "total_videos": n * sum(k.startswith(IMAGES) for k in feats)}
            for name, lines in (("episodes", [{k: m[k] for k in ("episode_index", "tasks", "length")} for m, _ in metas]),
                                ("tasks", [{"task_index": v, "task": k} for k, v in tasks.items()]),
                                ("episodes_stats", [{"episode_index": m["episode_index"], "stats": s} for m, s in metas])):
                (meta_dir / f"{name}.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
        (meta_dir / "info.json").write_text(json.dumps(info, indent=1))
        os.replace(tmp, out)
    finally:
        for proc in videos.values():
            proc.kill()
            proc.communicate()
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def episode_dir(path: str | os.PathLike, root: str | os.PathLike = "data") -> Path:
    """The directory of hdf5 episodes that training reads for ``path``: ``path`` itself, or for a LeRobot
    dataset its copy ``<root>/lerobot_<name>_<digest>`` (converted once; the digest covers the dataset's
    path and ``meta/`` files). A LeRobot directory is only read."""
    path = Path(path)
    if not is_lerobot(path):
        return path
    h = hashlib.sha256(str(path.resolve()).encode())
    for f in sorted(p for p in (path / "meta").rglob("*") if p.is_file()):
        h.update(f"{f.relative_to(path)}\n".encode() + f.read_bytes())
    out = Path(root) / f"lerobot_{path.name}_{h.hexdigest()[:12]}"
    if not out.is_dir():
        tmp = out.parent / f".{out.name}.{uuid.uuid4().hex}.tmp"
        try:
            for i, e in enumerate(tqdm(read_lerobot(path), total=read_info(path).get("total_episodes"),
                                       desc=f"converting {path} to {out}")):
                ep.write_episode(ep.episode_path(tmp, i), qpos=e.qpos, qvel=e.qvel, action=e.action, images=e.images,
                                 attrs=e.attrs | {"lerobot_source": str(path.resolve())})
            os.replace(tmp, out)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Write a directory of our hdf5 episodes as a new LeRobot dataset.")
    p.add_argument("--from", dest="source", required=True, help="directory of episode_{i}.hdf5 files")
    p.add_argument("--out", required=True, help="the LeRobot dataset directory to create")
    p.add_argument("--version", default="v3.0", choices=VERSIONS, help="LeRobot codebase_version (default: v3.0)")
    p.add_argument("--fps", type=float, help="frames per second (default: the episodes' control_hz)")
    a = p.parse_args(argv)
    out = write_lerobot((ep.read_episode(f) for f in ep.list_episodes(a.source)), a.out, a.version, a.fps)
    print(f"wrote {read_info(out)['total_episodes']} episodes to {out}")


if __name__ == "__main__":
    main()
