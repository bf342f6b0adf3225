"""Episode files in ACT's hdf5 layout: atomic writing, reading, listing and validation.

One file per episode, ``episode_{i}.hdf5``::

    attrs:  sim = True (plus any extra attributes given to the writer)
    /observations/qpos              float32 [T, Dq]
    /observations/qvel              float32 [T, Dq]        (optional when reading)
    /observations/images/<cam>      uint8   [T, H, W, 3]   chunked one frame per chunk
                                    or uint8 [T, L]        JPEG bytes zero-padded to L (ALOHA's compressed
                                                           recordings, with /compress_len and attr compress)
    /action                         float32 [T, Da]
    ours only:
    /observations/background/<cam>  uint8   [H, W, 3]      object-free image (World Prior Memory)
    /spawn                          group of arrays (object poses), attrs seed, task

ACT's own files have no background group and no spawn; readers fall back to the first frame.
Other keys (``/observations/effort``, ``/compress_len``, ...) are ignored. Frames of any size are
read at the size asked for (``read_frames``: JPEG decoding and resizing happen there only).
A directory whose episodes lack the root attribute ``scripted`` (``RECORDED_ATTR``, set by
``wavelet_jax.data.record``) was written by other software: training reads it and writes nothing there.

Files are written atomically (``atomic_path``: a crash leaves no file or a complete one). Every
reading problem raises ``EpisodeError`` naming the file and the problem.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import re
import uuid
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from PIL import Image

from wavelet_jax.cli import UserError

EPISODE_PATTERN = re.compile(r"^episode_(\d+)\.hdf5$")
# Temporary files start with a dot, so neither this module nor ACT's `episode_*.hdf5` globbing
# ever mistakes one for an episode.
TEMP_PATTERN = re.compile(r"^\.episode_\d+\.hdf5\.[0-9a-f]+\.tmp$")

QPOS = "observations/qpos"
QVEL = "observations/qvel"
IMAGES = "observations/images"
BACKGROUND = "observations/background"
ACTION = "action"
SPAWN = "spawn"
RECORDED_ATTR = "scripted"


def at_boundary(point: str, where) -> None:
    """Called at each point a kill must leave files a relaunch completes: ``"rename"`` (``where``: the
    final path; its data is written, not yet renamed) and the training loop's checkpoint points. Does
    nothing; a test replaces it to kill a run at one such point."""


class EpisodeError(UserError, ValueError):
    """A problem with an episode file or an episode directory; the message names the path."""

    hint = "repair, replace or remove that file (or name another config.data.dir)"


def episode_path(data_dir: str | os.PathLike, index: int) -> Path:
    """The canonical file name of episode ``index`` in ``data_dir``."""
    return Path(data_dir) / f"episode_{int(index)}.hdf5"


def _check_frames(name: str, x: Any, path: Path, T: int | None) -> np.ndarray:
    x = np.asarray(x)
    if x.dtype != np.uint8:
        raise EpisodeError(f"{path}: {name} has dtype {x.dtype}, expected uint8")
    if x.ndim != 4 or x.shape[-1] != 3:
        raise EpisodeError(f"{path}: {name} has shape {x.shape}, expected [T, H, W, 3]")
    if T is not None and x.shape[0] != T:
        raise EpisodeError(f"{path}: {name} has {x.shape[0]} frames, expected T={T} (from qpos)")
    return x


def _check_vector_series(name: str, x: Any, path: Path, T: int | None) -> np.ndarray:
    x = np.asarray(x)
    if not np.issubdtype(x.dtype, np.floating):
        raise EpisodeError(f"{path}: {name} has dtype {x.dtype}, expected floating point (stored float32)")
    if x.ndim != 2:
        raise EpisodeError(f"{path}: {name} has shape {x.shape}, expected [T, D]")
    if T is not None and x.shape[0] != T:
        raise EpisodeError(f"{path}: {name} has length {x.shape[0]}, expected T={T} (from qpos)")
    x = x.astype(np.float32)
    if not np.all(np.isfinite(x)):
        bad = np.argwhere(~np.isfinite(x))[0]
        raise EpisodeError(f"{path}: {name} is not finite (first at t={bad[0]}, dim {bad[1]})")
    return x


def fit_image(image: Any, size: Sequence[int], what: str = "image") -> np.ndarray:
    """uint8 [h, w, 3] at ``size`` (H, W): as it is, or resized by Pillow's bilinear filter
    (antialiased when shrinking)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"{what}: expected uint8 [H, W, 3], got {image.dtype} {list(image.shape)}")
    if image.shape[:2] == tuple(size):
        return image
    return np.asarray(Image.fromarray(image).resize((int(size[1]), int(size[0])), Image.Resampling.BILINEAR))


def read_frames(d: h5py.Dataset, t: int | slice, size: Sequence[int] | None = None) -> np.ndarray:
    """Frame(s) ``t`` of an image dataset -> uint8 [(n,) H, W, 3] at ``size`` (default: as stored).

    Stored frames [T, H, W, 3], or JPEG bytes [T, L] zero-padded after each image's end marker (the
    ALOHA recorder's ``cv2.imencode`` of the camera's RGB array, read as BGR): decoded by Pillow,
    channels reversed as ``cv2.imdecode`` returns them. A frame that does not decode raises
    ``EpisodeError`` naming the file, the dataset and the frame.
    """
    x = d[t]
    if d.ndim == 4 and (size is None or x.shape[-3:-1] == tuple(size)):
        return x
    frames = x.reshape((-1,) + x.shape[-(3 if d.ndim == 4 else 1):])
    if d.ndim == 2:
        first, decoded = (t.indices(d.shape[0])[0] if isinstance(t, slice) else t), []
        for i, b in enumerate(frames):
            try:
                decoded.append(np.asarray(Image.open(io.BytesIO(b.tobytes())).convert("RGB"))[..., ::-1])
            except (OSError, ValueError) as e:
                raise EpisodeError(f"{d.file.filename}: '{d.name}' frame {first + i} is not a JPEG image ({e})") from e
        frames = decoded
    out = np.stack([fit_image(f, size or f.shape[:2], f"{d.file.filename}: '{d.name}'") for f in frames])
    return out if isinstance(t, slice) else out[0]


def _fsync(path: Path) -> None:
    """Makes a file's or a directory's bytes durable (skipped where directories have no handles)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yields a hidden temporary name beside ``path`` to write; then fsyncs it, renames it over ``path``
    and fsyncs the directory. On an error the temporary file is deleted and ``path`` left as it was."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex}.tmp"
    try:
        yield tmp
        _fsync(tmp)
        at_boundary("rename", path)
        os.replace(tmp, path)
        _fsync(path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_episode(
    path: str | os.PathLike,
    *,
    qpos: Any,
    qvel: Any,
    action: Any,
    images: Mapping[str, Any],
    background: Mapping[str, Any] | None = None,
    spawn: Mapping[str, Any] | None = None,
    seed: int | None = None,
    task: str | None = None,
    attrs: Mapping[str, Any] | None = None,
    compression: str | None = None,
    compression_opts: Any = None,
) -> Path:
    """Writes one episode atomically in ACT's layout (plus background and spawn); returns the path.

    Args:
      path: final file name, normally ``episode_{i}.hdf5`` (see ``episode_path``).
      qpos, qvel: [T, Dq] joint positions / velocities (stored float32).
      action: [T, Da] actions (stored float32).
      images: camera -> uint8 [T, H, W, 3]; stored chunked one frame per chunk, like ACT.
      background: camera -> uint8 [H, W, 3] object-free image, or None (ACT-style file); must name
        the same cameras as ``images``.
      spawn: name -> array (object poses ...) stored under ``/spawn``; ``seed`` and ``task`` become
        attributes of ``/spawn`` (the group is written whenever any of the three is given).
      attrs: extra root attributes (``sim`` is always set True).
      compression: optional hdf5 filter for the image datasets ("gzip", "lzf"); None as in ACT.

    Raises:
      EpisodeError: on inconsistent or non-finite inputs, naming the field; nothing is written.
    """
    path = Path(path)
    qpos = _check_vector_series("qpos", qpos, path, None)
    T = qpos.shape[0]
    if T == 0:
        raise EpisodeError(f"{path}: episode has no timesteps (qpos has shape {qpos.shape})")
    qvel = _check_vector_series("qvel", qvel, path, T)
    action = _check_vector_series("action", action, path, T)
    if not images:
        raise EpisodeError(f"{path}: no camera images given")
    frames = {cam: _check_frames(f"images['{cam}']", x, path, T) for cam, x in images.items()}
    sizes = {cam: x.shape[1:3] for cam, x in frames.items()}
    if background is not None and set(background) != set(frames):
        raise EpisodeError(f"{path}: background cameras {sorted(background)} differ from image cameras "
                           f"{sorted(frames)}")
    bgs = {cam: np.asarray(x) for cam, x in (background or {}).items()}
    for cam, x in bgs.items():
        if x.dtype != np.uint8 or x.shape != (*sizes[cam], 3):
            raise EpisodeError(
                f"{path}: background['{cam}'] is {x.dtype} {x.shape}, expected uint8 {(*sizes[cam], 3)} like its images"
            )
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["sim"] = True
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
        f.create_dataset(QPOS, data=qpos)
        f.create_dataset(QVEL, data=qvel)
        f.create_dataset(ACTION, data=action)
        for cam, x in frames.items():
            f.create_dataset(f"{IMAGES}/{cam}", data=x, chunks=(1, *x.shape[1:]), compression=compression,
                             compression_opts=compression_opts)
        for cam, x in bgs.items():
            f.create_dataset(f"{BACKGROUND}/{cam}", data=x)
        if spawn is not None or seed is not None or task is not None:
            g = f.require_group(SPAWN)
            for k, v in (spawn or {}).items():
                g.create_dataset(k, data=np.asarray(v))
            if seed is not None:
                g.attrs["seed"] = int(seed)
            if task is not None:
                g.attrs["task"] = str(task)
    return path


def find_temp_files(data_dir: str | os.PathLike) -> list[Path]:
    """Leftover temporary files of interrupted writes in ``data_dir`` (safe to delete on resume)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        return []
    return sorted(p for p in data_dir.iterdir() if TEMP_PATTERN.match(p.name))


def remove_temp_files(data_dir: str | os.PathLike) -> list[Path]:
    """Deletes leftover temporary files (``--resume``); returns what was removed."""
    temps = find_temp_files(data_dir)
    for p in temps:
        p.unlink(missing_ok=True)
    return temps


def list_episodes(data_dir: str | os.PathLike, *, require: bool = True) -> list[Path]:
    """``episode_{i}.hdf5`` files of ``data_dir`` in numeric order of i.

    Leftover temporary files are never listed; a warning names them. With ``require`` a missing
    directory or one without episodes raises ``EpisodeError``.
    """
    data_dir = Path(data_dir)
    if not data_dir.exists():
        if require:
            raise EpisodeError(f"{data_dir}: episode directory does not exist")
        return []
    if not data_dir.is_dir():
        raise EpisodeError(f"{data_dir}: expected an episode directory, found a file")
    found = []
    for p in data_dir.iterdir():
        m = EPISODE_PATTERN.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    temps = find_temp_files(data_dir)
    if temps:
        warnings.warn(
            f"{data_dir}: ignoring {len(temps)} leftover temporary file(s) of interrupted writes: "
            + ", ".join(p.name for p in temps),
            stacklevel=2,
        )
    if require and not found:
        raise EpisodeError(f"{data_dir}: no episode_*.hdf5 files in the directory")
    return [p for _, p in sorted(found)]


def written_by_recorder(data_dir: str | os.PathLike) -> bool:
    """True unless an episode of ``data_dir`` lacks the recorder's attribute ``RECORDED_ATTR`` (then
    the directory is read-only to training: nothing is recorded or cached into it)."""
    for path in list_episodes(data_dir, require=False):
        with open_episode(path) as f:
            if not f.attrs.get(RECORDED_ATTR, False):
                return False
    return True


def open_episode(path: str | os.PathLike) -> h5py.File:
    """Opens an episode read-only; a missing, truncated or non-hdf5 file raises ``EpisodeError``."""
    path = Path(path)
    if not path.is_file():
        raise EpisodeError(f"{path}: episode file does not exist")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise EpisodeError(f"{path}: cannot be read as hdf5 (truncated or corrupt file?): {e}") from e


@dataclasses.dataclass(frozen=True)
class EpisodeInfo:
    """What validation learned about one episode file (no image data)."""

    path: Path
    length: int  # T
    qpos_dim: int
    action_dim: int
    cameras: tuple[str, ...]  # cameras present in the file
    image_size: tuple[int, int]  # (H, W) as stored, of the first camera checked
    has_background: bool

    @property
    def name(self) -> str:
        return self.path.name


def _get(f: h5py.File, key: str, path: Path, kind: type = h5py.Dataset):
    obj = f.get(key)
    if obj is None:
        raise EpisodeError(f"{path}: missing key '/{key}'")
    if not isinstance(obj, kind):
        what = "a dataset" if kind is h5py.Dataset else "a group of cameras"
        raise EpisodeError(f"{path}: '/{key}' is not {what}")
    return obj


def _validate_open(
    f: h5py.File,
    path: Path,
    cameras: Sequence[str] | None,
    episode_length: int | None,
) -> EpisodeInfo:
    series = {}
    for key in (QPOS, QVEL, ACTION) if QVEL in f else (QPOS, ACTION):
        d = _get(f, key, path)
        if d.ndim != 2:
            raise EpisodeError(f"{path}: '/{key}' has shape {d.shape}, expected [T, D]")
        if not np.issubdtype(d.dtype, np.floating):
            raise EpisodeError(f"{path}: '/{key}' has dtype {d.dtype}, expected float32")
        series[key] = d
    T = series[QPOS].shape[0]
    if T == 0:
        raise EpisodeError(f"{path}: episode has no timesteps ('/{QPOS}' has shape {series[QPOS].shape})")
    if episode_length is not None and T != episode_length:
        raise EpisodeError(f"{path}: episode has {T} steps, expected {episode_length}")
    for key, d in series.items():
        if d.shape[0] != T:
            raise EpisodeError(f"{path}: mismatched lengths: '/{key}' has {d.shape[0]} steps, '/{QPOS}' has {T}")
        x = d[()]
        if not np.all(np.isfinite(x)):
            t, dim = np.argwhere(~np.isfinite(x))[0]
            raise EpisodeError(f"{path}: non-finite value (NaN/inf) in '/{key}' at t={t}, dim {dim}")

    group = _get(f, IMAGES, path, h5py.Group)
    present = tuple(group.keys())
    wanted = tuple(cameras) if cameras is not None else present
    if not wanted:
        raise EpisodeError(f"{path}: no cameras under '/{IMAGES}'")
    missing = [c for c in wanted if c not in present]
    if missing:
        raise EpisodeError(
            f"{path}: camera(s) {missing} not in the file; it has cameras {sorted(present)}"
        )
    size = None
    for cam in wanted:
        d = _get(f, f"{IMAGES}/{cam}", path)
        if d.dtype != np.uint8:
            raise EpisodeError(f"{path}: images of camera '{cam}' have dtype {d.dtype}, expected uint8")
        if d.ndim != 2 and (d.ndim != 4 or d.shape[-1] != 3):
            raise EpisodeError(f"{path}: '/{IMAGES}/{cam}' has shape {d.shape}, expected frames [T, H, W, 3] "
                               "or JPEG bytes [T, L]")
        if d.shape[0] != T:
            raise EpisodeError(
                f"{path}: mismatched lengths: camera '{cam}' has {d.shape[0]} frames, '/{QPOS}' has {T} steps"
            )
        # Reading (decoding) the last frame catches data cut off after the header was written.
        try:
            last = read_frames(d, T - 1)
        except OSError as e:
            raise EpisodeError(f"{path}: cannot read frame {T - 1} of camera '{cam}' (corrupt file?): {e}") from e
        size = size or last.shape[:2]

    has_bg = BACKGROUND in f
    if has_bg:
        bg = _get(f, BACKGROUND, path, h5py.Group)
        for cam in wanted:
            if cam not in bg:
                raise EpisodeError(
                    f"{path}: camera '{cam}' has no background image; '/{BACKGROUND}' has {sorted(bg.keys())}"
                )
            d = _get(f, f"{BACKGROUND}/{cam}", path)
            if d.dtype != np.uint8 or d.ndim != 3 or d.shape[-1] != 3:
                raise EpisodeError(f"{path}: background of camera '{cam}' is {d.dtype} {d.shape}, expected uint8 [H, W, 3]")
    return EpisodeInfo(
        path=path,
        length=T,
        qpos_dim=series[QPOS].shape[1],
        action_dim=series[ACTION].shape[1],
        cameras=present,
        image_size=size,
        has_background=has_bg,
    )


def validate_episode(
    path: str | os.PathLike,
    cameras: Sequence[str] | None = None,
    *,
    episode_length: int | None = None,
) -> EpisodeInfo:
    """Checks one episode file; returns its ``EpisodeInfo`` or raises ``EpisodeError``.

    Checks: readable hdf5; keys; dtypes; qpos, action, qvel (if present) and every checked camera
    have the same number of steps T > 0 (and T == ``episode_length`` if given); qpos, qvel and
    action finite; every camera of ``cameras`` (default: all in the file) present as uint8 frames
    [T, H, W, 3] or JPEG bytes [T, L] whose last frame reads (decodes); background images, when
    the file has a background group, uint8 [H, W, 3] for every checked camera. ``image_size`` of
    the result is the first checked camera's stored size.
    """
    path = Path(path)
    with open_episode(path) as f:
        return _validate_open(f, path, cameras, episode_length)


def validate_dataset(
    data_dir: str | os.PathLike,
    cameras: Sequence[str] | None = None,
    *,
    episode_length: int | None = None,
) -> list[EpisodeInfo]:
    """Validates every episode of ``data_dir`` (numeric order) and their mutual consistency: all
    share qpos/action dimensions (images of any size are resized by their readers). Raises
    ``EpisodeError`` on the first problem, naming the file.
    """
    infos = []
    for path in list_episodes(data_dir):
        info = validate_episode(path, cameras, episode_length=episode_length)
        if infos:
            ref = infos[0]
            for field in ("qpos_dim", "action_dim"):
                if getattr(info, field) != getattr(ref, field):
                    raise EpisodeError(
                        f"{path}: {field} is {getattr(info, field)}, but {ref.name} has {getattr(ref, field)}"
                    )
        infos.append(info)
    return infos


@dataclasses.dataclass
class Episode:
    """A whole episode in memory.

    qpos/qvel [T, Dq] f32 (qvel None where the file has none), action [T, Da] f32, images camera ->
    uint8 [T, H, W, 3] (JPEG frames decoded), background
    camera -> uint8 [H, W, 3] as stored (None for ACT files), spawn name -> array, seed, task, attrs.
    """

    qpos: np.ndarray
    qvel: np.ndarray | None
    action: np.ndarray
    images: dict[str, np.ndarray]
    background: dict[str, np.ndarray] | None
    spawn: dict[str, np.ndarray] | None
    seed: int | None
    task: str | None
    attrs: dict[str, Any]

    @property
    def length(self) -> int:
        return self.qpos.shape[0]

    def background_or_first_frame(self) -> dict[str, np.ndarray]:
        """The stored background images, or each camera's first frame (the paper's fallback)."""
        if self.background is not None:
            return self.background
        return {cam: x[0] for cam, x in self.images.items()}


def read_episode(path: str | os.PathLike, cameras: Sequence[str] | None = None) -> Episode:
    """Validates and reads a whole episode (all cameras by default) into memory."""
    path = Path(path)
    with open_episode(path) as f:
        _validate_open(f, path, cameras, None)
        cams = tuple(cameras) if cameras is not None else tuple(f[IMAGES].keys())
        spawn, seed, task = None, None, None
        if SPAWN in f:
            g = f[SPAWN]
            spawn = {k: g[k][()] for k in g.keys()} if isinstance(g, h5py.Group) else {"spawn": g[()]}
            seed = int(g.attrs["seed"]) if "seed" in g.attrs else None
            task = str(g.attrs["task"]) if "task" in g.attrs else None
        return Episode(
            qpos=f[QPOS][()].astype(np.float32),
            qvel=f[QVEL][()].astype(np.float32) if QVEL in f else None,
            action=f[ACTION][()].astype(np.float32),
            images={c: read_frames(f[f"{IMAGES}/{c}"], slice(None)) for c in cams},
            background={c: f[f"{BACKGROUND}/{c}"][()] for c in cams} if BACKGROUND in f else None,
            spawn=spawn,
            seed=seed,
            task=task,
            attrs={k: v for k, v in f.attrs.items()},
        )
