"""A training run SIGKILLed at each boundary in turn, and relaunched after each kill, finishes with the
episodes, parameters, best parameters and metrics of an uninterrupted run, bit for bit.

The kills come at deterministic points (``episodes.at_boundary``, replaced in the subprocess by
``tests/train/kill_at.py``): while recording, between an episode's write and its rename; after
``best/M`` before checkpoint M; mid-checkpoint (every item written, the step folder not yet renamed);
after checkpoint M before the metrics that follow.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from tests.train.common import final_params, run_train_subprocess, tiny_config
from wavelet_jax.checkpoint import load_policy
from wavelet_jax.data import episodes

KILLS = [("rename", "episode_1.hdf5"), ("best", "2"), ("checkpoint_rename", "checkpoints/4"), ("latest", "4")]


def _config(data_dir):
    # Recorded by the run itself (train.py's record_missing): 4 scripted transfer_cube episodes at 32x32.
    return tiny_config(data_dir, image_size=(32, 32), num_steps=6, val_every=2, checkpoint_every=2, log_every=1,
                       **{"data.episodes": 4, "data.record_if_missing": True, "data.record_batch": 2,
                          "data.val_fraction": 0.25})


def _rows(workdir):
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k != "steps_per_sec"} for r in rows]


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_kill_at_each_boundary_then_relaunch_is_bit_identical(tmp_path):
    ref = tmp_path / "ref"
    r = run_train_subprocess(_config(tmp_path / "ref_data"), ref, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    killed, data = tmp_path / "killed", tmp_path / "data"
    cfg = _config(data)
    for point, where in KILLS:
        r = run_train_subprocess(cfg, killed, kill_at=(point, where), timeout=1200)
        assert r.returncode == -9, f"not killed at {point} {where}: {r.stderr[-3000:]}"
        if point == "rename":  # killed with episode_1's data written, not renamed
            with pytest.warns(UserWarning, match="leftover temporary file"):
                assert len(episodes.find_temp_files(data)) == 1 and len(episodes.list_episodes(data)) == 1
    r = run_train_subprocess(cfg, killed, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming" in r.stdout and json.loads(r.stdout.splitlines()[-1])["complete"]

    assert [p.name for p in episodes.list_episodes(data)] == [p.name for p in episodes.list_episodes(tmp_path / "ref_data")]
    for a, b in zip(episodes.list_episodes(data), episodes.list_episodes(tmp_path / "ref_data")):
        ea, eb = episodes.read_episode(a), episodes.read_episode(b)
        for field in ("qpos", "qvel", "action"):
            np.testing.assert_array_equal(getattr(ea, field), getattr(eb, field))
        np.testing.assert_array_equal(ea.images["top"], eb.images["top"])
    for a, b in zip(_leaves(final_params(ref)), _leaves(final_params(killed))):
        np.testing.assert_array_equal(a, b)
    best_ref, best_killed = load_policy(ref, "best"), load_policy(killed, "best")
    assert best_ref.step == best_killed.step
    for a, b in zip(_leaves(best_ref.variables), _leaves(best_killed.variables)):
        np.testing.assert_array_equal(a, b)
    assert _rows(ref) == _rows(killed)
