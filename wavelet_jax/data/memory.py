"""Sampling batches from arrays held in (accelerator) memory, as an alternative to the grain loader.

``sample_batch`` draws (episode, t) with replacement from the grain pipeline's distribution and
gathers the "Batches" dict on the device (``gather_samples`` equals ``pipeline.EpisodeSource.sample``
for the same (episode, t)); vmap it over one key per seed.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from wavelet_jax.data import episodes as ep
from wavelet_jax.data import pipeline


def load_arrays(data_dir: str | os.PathLike, cameras: Sequence[str], split: str = "train", *,
                val_fraction: float = 0.2, split_seed: int = 0, image_size: tuple[int, int] | None = None,
                episodes: int | None = None, max_bytes: int | None = None, progress: bool = True) -> dict[str, np.ndarray]:
    """Reads the episodes of ``split`` (the grain pipeline's split) into stacked arrays.

    E episodes, Tm the longest length, images at ``image_size`` (default the first episode's): images
    uint8 [E, Tm, C, H, W, 3] (zeros past each length), qpos f32 [E, Tm, Dq], actions f32 [E, Tm, Da],
    lengths int32 [E], background_unique uint8 [U, C, H, W, 3] and background_index int32 [E].
    Raises ``MemoryError`` before reading if the images would exceed ``max_bytes``.
    """
    infos = pipeline.select_episodes(data_dir, cameras, split, val_fraction=val_fraction, split_seed=split_seed,
                                     episodes=episodes)
    E, Tm, C = len(infos), max(i.length for i in infos), len(cameras)
    H, W = image_size or infos[0].image_size
    nbytes = E * Tm * C * H * W * 3
    if max_bytes is not None and nbytes > max_bytes:
        raise MemoryError(
            f"{data_dir}: split '{split}' needs {nbytes / 2**30:.2f} GiB of images "
            f"({E} episodes x {Tm} steps x {C} cameras x {H}x{W}), over max_bytes={max_bytes / 2**30:.2f} GiB"
        )
    background = np.zeros((E, C, H, W, 3), np.uint8)
    out = {
        "images": np.zeros((E, Tm, C, H, W, 3), np.uint8),
        "qpos": np.zeros((E, Tm, infos[0].qpos_dim), np.float32),
        "actions": np.zeros((E, Tm, infos[0].action_dim), np.float32),
        "lengths": np.array([i.length for i in infos], np.int32),
    }
    for e, info in enumerate(tqdm(infos, desc=f"loading {split} episodes", disable=not progress)):
        T = info.length
        with ep.open_episode(info.path) as f:
            out["qpos"][e, :T] = f[ep.QPOS][()]
            out["actions"][e, :T] = f[ep.ACTION][()]
            for c, cam in enumerate(cameras):
                out["images"][e, :T, c] = ep.read_frames(f[f"{ep.IMAGES}/{cam}"], slice(None), (H, W))
                if info.has_background:
                    background[e, c] = ep.fit_image(f[f"{ep.BACKGROUND}/{cam}"][()], (H, W))
                else:  # ACT's files: first frame, as the grain source does
                    background[e, c] = out["images"][e, 0, c]
    out["background_unique"], out["background_index"] = distinct_backgrounds(background)
    return out


def distinct_backgrounds(background: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode backgrounds ``[E, ...]`` -> (distinct ones ``[U, ...]`` in order of first
    appearance, index ``int32 [E]`` into them)."""
    _, first, index = np.unique(background.reshape(len(background), -1), axis=0, return_index=True,
                                return_inverse=True)
    order = np.argsort(first)  # distinct backgrounds in order of first appearance
    return background[first[order]], np.argsort(order).astype(np.int32)[index.reshape(-1)]


def gather_samples(arrays, episode, t, horizon: int) -> dict[str, jax.Array]:
    """The "Batches" dict of samples (episode[b], t[b]) (int [B]; horizon static); with fewer distinct
    backgrounds U than B, "background" is those U with "background_index" int32 [B]."""
    episode = jnp.asarray(episode, jnp.int32)
    t = jnp.asarray(t, jnp.int32)
    images, actions = jnp.asarray(arrays["images"]), jnp.asarray(arrays["actions"])
    steps = t[:, None] + jnp.arange(horizon, dtype=jnp.int32)  # [B, H]
    valid = steps < jnp.asarray(arrays["lengths"])[episode][:, None]
    chunk = actions[episode[:, None], jnp.minimum(steps, actions.shape[1] - 1)]  # [B, H, Da]
    out = {
        "images": images[episode, t],
        "qpos": jnp.asarray(arrays["qpos"])[episode, t],
        "actions": jnp.where(valid[..., None], chunk, 0.0).astype(jnp.float32),
        "is_pad": ~valid,
    }
    unique = jnp.asarray(arrays["background_unique"])
    index = jnp.asarray(arrays["background_index"])[episode]
    if unique.shape[0] < episode.shape[0]:
        out["background"], out["background_index"] = unique, index
    else:
        out["background"] = unique[index]
    return out


@functools.partial(jax.jit, static_argnames=("batch_size", "horizon"))
def sample_batch(key: jax.Array, arrays, batch_size: int, horizon: int) -> dict[str, jax.Array]:
    """Draws B (episode, t), each valid timestep with probability 1 / sum(lengths), and gathers them."""
    lengths = jnp.asarray(arrays["lengths"], jnp.int32)
    ends = jnp.cumsum(lengths)  # [E]
    flat = jax.random.randint(key, (batch_size,), 0, ends[-1])
    episode = jnp.searchsorted(ends, flat, side="right").astype(jnp.int32)
    t = flat - (ends[episode] - lengths[episode])
    return gather_samples(arrays, episode, t, horizon)
