"""Tiny synthetic episode datasets whose values identify (episode, t).

qpos[t, 0] = action[t, 0] = episode number, qpos[t, 1] = action[t, 1] = t, and pixel [0, 0] of
every frame holds (episode, t, camera), so any sample can be traced back to where it came from.
"""

import h5py
import numpy as np

from wavelet_jax.data import episodes as ep

DIM = 14


def episode_arrays(e, T, cameras, size, seed=0):
    rng = np.random.default_rng([seed, e])
    qpos = rng.normal(size=(T, DIM)).astype(np.float32)
    action = rng.normal(size=(T, DIM)).astype(np.float32)
    for x in (qpos, action):
        x[:, 0] = e
        x[:, 1] = np.arange(T)
    action[:, 13] = 1.0  # a constant gripper dimension: the std floor applies
    images = {}
    for c, cam in enumerate(cameras):
        frames = rng.integers(0, 256, size=(T, *size, 3), dtype=np.uint8)
        frames[:, 0, 0] = np.stack([np.full(T, e), np.arange(T), np.full(T, c)], -1)
        images[cam] = frames
    background = {cam: rng.integers(0, 256, size=(*size, 3), dtype=np.uint8) for cam in cameras}
    return qpos, rng.normal(size=(T, DIM)).astype(np.float32), action, images, background


def write_synthetic(data_dir, lengths, cameras=("top",), size=(32, 32), background=True, first=0):
    """Writes episodes first.. with the given lengths through our writer; returns the paths."""
    paths = []
    for k, T in enumerate(lengths):
        e = first + k
        qpos, qvel, action, images, bg = episode_arrays(e, T, cameras, size)
        paths.append(
            ep.write_episode(
                ep.episode_path(data_dir, e), qpos=qpos, qvel=qvel, action=action, images=images,
                background=bg if background else None, spawn={"cube": np.arange(7.0) + e},
                seed=100 + e, task="transfer_cube",
            )
        )
    return paths


def write_act_file(path, e, T, cameras=("top",), size=(32, 32)):
    """An episode in ACT's exact layout, written with raw h5py (no background, no spawn)."""
    qpos, qvel, action, images, _ = episode_arrays(e, T, cameras, size)
    with h5py.File(path, "w", rdcc_nbytes=1024**2 * 2) as root:
        root.attrs["sim"] = True
        obs = root.create_group("observations")
        image = obs.create_group("images")
        for cam in cameras:
            image.create_dataset(cam, (T, *size, 3), dtype="uint8", chunks=(1, *size, 3))[...] = images[cam]
        obs.create_dataset("qpos", (T, DIM), dtype="float32")[...] = qpos
        obs.create_dataset("qvel", (T, DIM), dtype="float32")[...] = qvel
        root.create_dataset("action", (T, DIM), dtype="float32")[...] = action
    return qpos, action, images


LENGTHS = (20, 23, 26, 21, 30)
