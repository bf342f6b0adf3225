"""Helpers for the training tests: a small learnable synthetic dataset and a tiny run config."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from wavelet_jax.data.episodes import write_episode

REPO = Path(__file__).resolve().parents[2]
LENGTHS = (24, 28, 20, 26, 22)


def write_dataset(directory: Path, lengths=LENGTHS, size=(64, 64), seed: int = 0, shared_background=False,
                  recorded=False) -> Path:
    """Episodes whose actions are a smooth function of time and of a per-episode offset that the
    image brightness reveals, so a policy can lower its loss quickly. ``shared_background``: every
    episode has the same background image (as in a simulated task). ``recorded``: marked as the
    recorder's (``episodes.RECORDED_ATTR``), so train.py may record more into the directory."""
    rng = np.random.default_rng(seed)
    shared = rng.integers(40, 200, (*size, 3)).astype(np.uint8)
    directory.mkdir(parents=True, exist_ok=True)
    for i, T in enumerate(lengths):
        offset = rng.uniform(-1, 1)
        t = np.arange(T, dtype=np.float32)[:, None]
        base = np.sin(0.2 * t + np.arange(14, dtype=np.float32)[None] * 0.3) + offset
        qpos = base.astype(np.float32)
        action = np.roll(base, -1, axis=0).astype(np.float32)
        level = np.uint8(np.clip(128 + 100 * offset, 0, 255))
        frames = np.full((T, *size, 3), level, np.uint8)
        frames[:, : size[0] // 2] = (t[:, :, None, None] * 8 % 255).astype(np.uint8)
        # A textured background: a flat one makes the background encoder's gradient a sum of
        # cancelling terms (the norms remove a constant map), i.e. pure rounding noise.
        background = shared if shared_background else rng.integers(40, 200, (*size, 3)).astype(np.uint8)
        write_episode(
            directory / f"episode_{i}.hdf5", qpos=qpos, qvel=np.zeros_like(qpos), action=action,
            images={"top": frames}, background={"top": background}, attrs={"scripted": True} if recorded else None,
        )
    return directory


def tiny_config(data_dir: Path, **overrides):
    from configs import common

    c = common.get_config("transfer_cube", "smoke")
    c.data.dir = str(data_dir)
    c.data.episodes = len(LENGTHS)
    c.data.record_if_missing = False
    c.data.val_fraction = 0.2
    c.batch_size = 4
    c.num_steps = 12
    c.log_every = 3
    c.val_every = 6
    c.val_batches = 2
    c.checkpoint_every = 4
    c.model.dropout = 0.1
    c.progress = False
    for k, v in overrides.items():
        node = c
        parts = k.split(".")
        for p in parts[:-1]:
            node = node[p]
        node[parts[-1]] = v
    return c


def run_train_subprocess(config, workdir: Path, env_extra=None, wait=True, kill_at=("", ""), timeout=600, **popen_kw):
    """Runs what train.py runs (``tests/train/kill_at.py``: record the missing episodes, then
    ``train_and_evaluate``) for a JSON-serialised config in a fresh Python process; ``kill_at`` =
    (point, where) SIGKILLs it at that ``episodes.at_boundary`` call."""
    cfg_path = Path(workdir).parent / f"{Path(workdir).name}_config.json"
    cfg_path.write_text(json.dumps(config.to_dict()))
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
    env.update(env_extra or {})
    cmd = [sys.executable, str(REPO / "tests/train/kill_at.py"), str(cfg_path), str(workdir), *kill_at]
    if not wait:
        return subprocess.Popen(cmd, env=env, cwd=REPO, **popen_kw)
    return subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=timeout)


def final_params(workdir: Path):
    """Parameters (all seeds) of the latest checkpoint of a workdir, as numpy."""
    from wavelet_jax.checkpoint import load_policy

    return load_policy(workdir, "latest").variables["params"]
