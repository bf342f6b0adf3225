"""The grain input pipeline: random (episode, t) samples from episode files, batched.

``MapDataset.range(N)`` over every valid (episode, t) (N = sum of episode lengths, equal weight, as
``memory.sample_batch``): train shuffles, repeats and batches (reshuffled per epoch), val is one pass
in a fixed order; ``EpisodeSource.read_batch`` reads an index batch [B] into the batch arrays of the
"Batches" contract (docs/design.md; raw values, past the episode end zero actions with ``is_pad``).

Determinism: the order depends only on the loader seed, the split seed and the files; one batch is
one grain element, so the stream is the same for any number of workers, and ``get_state`` restores
the exact next batch. ``seed=[s0, s1, ...]`` gives batches [S, B, ...] whose slice s is the batch a
loader with ``seed=s_s`` yields at that step, with one iterator state to checkpoint.
"""

from __future__ import annotations

import collections
import hashlib
import os
import threading
from collections.abc import Sequence
from typing import Any

import grain
import h5py
import numpy as np

from wavelet_jax.data import episodes as ep

SPLITS = ("train", "val", "all")


def split_episodes(
    items: Sequence[Any], val_fraction: float, split_seed: int = 0
) -> tuple[list[Any], list[Any]]:
    """Splits episodes (in numeric order) into (train, val) by a permutation from ``split_seed``.

    ``round(n * val_fraction)`` episodes, at least one when ``val_fraction > 0``, go to validation.
    Both lists keep numeric order. Raises if the training split would be empty.
    """
    n = len(items)
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n_val = 0 if val_fraction == 0 else max(1, int(round(n * val_fraction)))
    if n - n_val < 1:
        raise ValueError(f"val_fraction={val_fraction} of {n} episode(s) leaves no training episode")
    perm = np.random.default_rng(int(split_seed)).permutation(n)
    val_idx = set(perm[:n_val].tolist())
    train = [x for i, x in enumerate(items) if i not in val_idx]
    val = [x for i, x in enumerate(items) if i in val_idx]
    return train, val


def select_episodes(
    data_dir: str | os.PathLike,
    cameras: Sequence[str],
    split: str = "train",
    *,
    val_fraction: float = 0.2,
    split_seed: int = 0,
    episodes: int | None = None,
) -> list[ep.EpisodeInfo]:
    """Validates every episode of ``data_dir`` and returns those of ``split`` ("train", "val", "all") of
    the first ``episodes`` (None: all) in numeric order."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    infos = ep.validate_dataset(data_dir, cameras)[:episodes]
    if split == "all":
        return infos
    train, val = split_episodes(infos, val_fraction, split_seed)
    chosen = train if split == "train" else val
    if not chosen:
        raise ValueError(f"{data_dir}: split '{split}' is empty (val_fraction={val_fraction})")
    return chosen


class _OpenEpisode:
    """Per-process handles and small arrays of one episode."""

    def __init__(self, info: ep.EpisodeInfo, cameras: Sequence[str], size: tuple[int, int]):
        self.file = h5py.File(info.path, "r")
        self.size = size
        try:
            self.frames = [self.file[f"{ep.IMAGES}/{c}"] for c in cameras]
            # Unfiltered one-frame chunks (ACT's and our default layout) at the size read are read
            # as raw chunk bytes, about twice as fast as h5py's selection machinery.
            frame_chunk = (1, *size, 3)
            self.raw = [
                d.chunks == frame_chunk == (1, *d.shape[1:]) and d.id.get_create_plist().get_nfilters() == 0
                for d in self.frames
            ]
            self.qpos = self.file[ep.QPOS][()].astype(np.float32)
            self.action = self.file[ep.ACTION][()].astype(np.float32)
            if info.has_background:
                bg = [ep.fit_image(self.file[f"{ep.BACKGROUND}/{c}"][()], size) for c in cameras]
            else:  # ACT's files: the first rollout frame stands in for the background (paper, Sec. 3)
                bg = [ep.read_frames(d, 0, size) for d in self.frames]
            self.background = np.stack(bg)
        except BaseException:
            self.file.close()
            raise

    def read_frame(self, c: int, t: int, out: np.ndarray) -> None:
        """Frame t of camera position c into out [H, W, 3]."""
        if self.raw[c]:
            _, buf = self.frames[c].id.read_direct_chunk((t, 0, 0, 0))
            out[...] = np.frombuffer(buf, np.uint8).reshape(out.shape)
        else:
            out[...] = ep.read_frames(self.frames[c], t, self.size)

    def close(self):
        self.file.close()


class EpisodeSource:
    """Random-access grain source over all (episode, t) pairs of the given episodes.

    ``source[i]`` is one sample dict (see the module docstring, without the batch axis). The flat
    index runs over episodes in the given order, then t. hdf5 handles are opened lazily in the
    process that reads (never inherited across fork/spawn), at most ``max_open_files`` at a time,
    together with each open episode's qpos, actions and background images. Images are read at
    ``image_size`` (default: the first episode's stored size; ``episodes.read_frames``).
    """

    def __init__(
        self,
        infos: Sequence[ep.EpisodeInfo],
        cameras: Sequence[str],
        horizon: int,
        max_open_files: int = 64,
        image_size: tuple[int, int] | None = None,
    ):
        if not infos:
            raise ValueError("EpisodeSource needs at least one episode")
        if not cameras:
            raise ValueError("EpisodeSource needs at least one camera")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if max_open_files < 1:
            raise ValueError(f"max_open_files must be >= 1, got {max_open_files}")
        self.infos = tuple(infos)
        self.cameras = tuple(cameras)
        self.horizon = int(horizon)
        self.max_open_files = int(max_open_files)
        self.image_size = tuple(image_size or self.infos[0].image_size)
        self.lengths = np.array([i.length for i in self.infos], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)])
        digest = hashlib.sha256(
            "\n".join(f"{i.path.resolve()}:{i.length}" for i in self.infos).encode()
        ).hexdigest()[:16]
        self._repr = (
            f"EpisodeSource(episodes={len(self.infos)}, samples={int(self.offsets[-1])}, "
            f"files={digest}, cameras={self.cameras}, horizon={self.horizon})"
        )
        self._init_process_state()

    def _init_process_state(self):
        self._pid = os.getpid()
        self._open: collections.OrderedDict[int, _OpenEpisode] = collections.OrderedDict()
        self._lock = threading.Lock()

    def __getstate__(self):
        state = self.__dict__.copy()
        for k in ("_pid", "_open", "_lock"):
            state.pop(k)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._init_process_state()

    def __repr__(self) -> str:
        return self._repr

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def open_episodes(self) -> dict[int, list[bool]]:
        """This process's open episodes, least recently used first -> per camera, whether its
        frames are read as raw chunk bytes."""
        return {e: list(entry.raw) for e, entry in self._open.items()}

    def locate(self, index: int) -> tuple[int, int]:
        """Flat sample index -> (episode position, t)."""
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"sample index {index} out of range [0, {len(self)})")
        e = int(np.searchsorted(self.offsets, index, side="right")) - 1
        return e, index - int(self.offsets[e])

    def _episode(self, e: int) -> _OpenEpisode:
        if self._pid != os.getpid():  # forked child: never use the parent's handles
            self._init_process_state()
        entry = self._open.get(e)
        if entry is not None:
            self._open.move_to_end(e)
            return entry
        try:
            entry = _OpenEpisode(self.infos[e], self.cameras, self.image_size)
        except (OSError, KeyError) as err:
            raise ep.EpisodeError(f"{self.infos[e].path}: failed to read while loading: {err}") from err
        self._open[e] = entry
        while len(self._open) > self.max_open_files:
            _, old = self._open.popitem(last=False)
            old.close()
        return entry

    def read(self, pairs: Sequence[tuple[int, int]]) -> dict[str, np.ndarray]:
        """The batch dict of (episode position, t) pairs, read straight into the batch arrays."""
        B, C, (H, W), first = len(pairs), len(self.cameras), self.image_size, self.infos[0]
        out = {
            "images": np.empty((B, C, H, W, 3), np.uint8),
            "background": np.empty((B, C, H, W, 3), np.uint8),
            "qpos": np.empty((B, first.qpos_dim), np.float32),
            "actions": np.zeros((B, self.horizon, first.action_dim), np.float32),
            "is_pad": np.empty((B, self.horizon), bool),
        }
        steps = np.arange(self.horizon)
        with self._lock:  # h5py serialises reads anyway; the lock guards the handle cache
            for b, (e, t) in enumerate(pairs):
                T = int(self.lengths[e])
                if not 0 <= t < T:
                    raise IndexError(f"{self.infos[e].path}: timestep {t} out of range [0, {T})")
                entry = self._episode(e)
                for c in range(len(self.cameras)):
                    entry.read_frame(c, t, out["images"][b, c])
                out["background"][b] = entry.background
                out["qpos"][b] = entry.qpos[t]
                n = min(self.horizon, T - t)
                out["actions"][b, :n] = entry.action[t : t + n]
                out["is_pad"][b] = steps >= n
        return out

    def read_batch(self, indices: Any) -> dict[str, np.ndarray]:
        """The batch dict of flat sample indices [B] or [S, B], with the same leading axes."""
        indices = np.asarray(indices)
        batch = self.read([self.locate(i) for i in indices.reshape(-1)])
        return {k: v.reshape(*indices.shape, *v.shape[1:]) for k, v in batch.items()}

    def sample(self, e: int, t: int) -> dict[str, np.ndarray]:
        """The sample of episode position ``e`` at timestep ``t`` (batch dict without the B axis)."""
        return {k: v[0] for k, v in self.read([(e, t)]).items()}

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        return self.sample(*self.locate(index))

    def close(self):
        """Closes this process's open files (they reopen lazily on the next read)."""
        with self._lock:
            while self._open:
                self._open.popitem()[1].close()


def shuffle_seed(seed: int, stream: int = 0) -> int:
    """A 32-bit shuffle seed derived from a loader seed.

    grain reshuffles epoch k with seed + k, so raw seeds s and s+1 would replay each other's epochs
    one epoch apart; hashing keeps the streams of neighbouring loader seeds unrelated.
    """
    if int(seed) < 0:
        raise ValueError(f"loader seed must be >= 0, got {seed}")
    return int(np.random.SeedSequence([int(seed), int(stream)]).generate_state(1)[0])


_TRAIN_STREAM, _VAL_STREAM = 0x7261696E, 0x76616C  # fixed salts: train shuffles vs the val order


def make_source(
    data_dir: str | os.PathLike,
    cameras: Sequence[str],
    horizon: int,
    split: str = "train",
    *,
    val_fraction: float = 0.2,
    split_seed: int = 0,
    image_size: tuple[int, int] | None = None,
    episodes: int | None = None,
    max_open_files: int = 64,
) -> EpisodeSource:
    """The validated ``EpisodeSource`` of one split."""
    infos = select_episodes(data_dir, cameras, split, val_fraction=val_fraction, split_seed=split_seed,
                            episodes=episodes)
    return EpisodeSource(infos, cameras, horizon, max_open_files, image_size)


def make_dataset(
    data_dir: str | os.PathLike,
    cameras: Sequence[str],
    horizon: int,
    batch_size: int,
    seed: int | Sequence[int] = 0,
    split: str = "train",
    *,
    val_fraction: float = 0.2,
    split_seed: int = 0,
    image_size: tuple[int, int] | None = None,
    episodes: int | None = None,
    num_workers: int = 0,
    read_threads: int = 2,
    prefetch_batches: int = 2,
    max_open_files: int = 64,
    shard: tuple[int, int] | None = None,
) -> grain.IterDataset:
    """The batched grain pipeline of one split (see the module docstring).

    Args:
      data_dir: directory of ``episode_{i}.hdf5`` files; every episode is validated first.
      cameras: camera names, in the order of the C axis.
      horizon: H, the action chunk length.
      batch_size: B (drop_remainder; the validation pass drops its last partial batch).
      seed: loader seed (shuffle order), or a sequence of S seeds for [S, B, ...] batches
        (training split only; the validation order does not depend on it).
      split: "train" (infinite, reshuffled each epoch), "val" (one pass, fixed order that depends
        only on ``split_seed``) or "all" (like train, over every episode).
      val_fraction, split_seed: the episode split (see ``split_episodes``).
      image_size: (H, W) the images are read at (resized where stored otherwise); None: the first
        episode's.
      episodes: use the first N episodes (None: all; see ``select_episodes``).
      num_workers: worker processes (grain ``mp_prefetch``, spawned); 0 reads in this process.
      read_threads, prefetch_batches: threads and buffered batches per process.
      max_open_files: per-process cap on open hdf5 files.
      shard: (index, count) keeps batches index, index+count, ... (per-process input for multi-host).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if num_workers < 0:
        raise ValueError(f"num_workers must be >= 0, got {num_workers}")
    source = make_source(
        data_dir, cameras, horizon, split, val_fraction=val_fraction, split_seed=split_seed,
        image_size=image_size, episodes=episodes, max_open_files=max_open_files,
    )
    # The shuffled stream is over flat sample indices; a whole batch of indices is then read at once
    # straight into the batch arrays (one copy of each image instead of a read plus a stack).
    base = grain.MapDataset.range(len(source))
    if split == "val":
        if len(source) < batch_size:
            raise ValueError(
                f"{data_dir}: validation split has {len(source)} samples, fewer than batch_size={batch_size}"
            )
        ds = base.shuffle(seed=shuffle_seed(split_seed, _VAL_STREAM)).batch(batch_size, drop_remainder=True)
    else:
        seeds = [seed] if isinstance(seed, (int, np.integer)) else list(seed)
        if not seeds:
            raise ValueError("seed sequence is empty")
        per_seed = [
            base.shuffle(seed=shuffle_seed(s, _TRAIN_STREAM)).repeat().batch(batch_size, drop_remainder=True)
            for s in seeds
        ]
        if isinstance(seed, (int, np.integer)):
            ds = per_seed[0]
        else:  # one element = the S per-seed index batches of the same step -> [S, B]
            ds = grain.experimental.ZipMapDataset(per_seed).map(np.stack)
    ds = ds.map(source.read_batch)
    if shard is not None:
        index, count = shard
        if not 0 <= index < count:
            raise ValueError(f"shard index {index} not in [0, {count})")
        ds = ds[index::count]
    it_ds = ds.to_iter_dataset(
        grain.ReadOptions(num_threads=read_threads, prefetch_buffer_size=max(prefetch_batches, read_threads))
    )
    if num_workers > 0:
        it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers))
    return it_ds


def make_loader(
    data_dir: str | os.PathLike,
    cameras: Sequence[str],
    horizon: int,
    batch_size: int,
    seed: int | Sequence[int] = 0,
    split: str = "train",
    **kwargs: Any,
) -> grain.DatasetIterator:
    """``iter(make_dataset(...))``: a checkpointable iterator of batch dicts; close it after use."""
    return iter(make_dataset(data_dir, cameras, horizon, batch_size, seed, split, **kwargs))

