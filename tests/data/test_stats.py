"""Normalisation statistics: values, the ACT std floor, caching beside the data, change detection."""

import json

import jax
import numpy as np
import pytest

from tests.data.synthetic import episode_arrays, write_synthetic
from wavelet_jax.data import episodes as ep
from wavelet_jax.data import stats as st


def test_values_match_numpy_with_std_floor(tmp_path):
    paths = write_synthetic(tmp_path, (20, 25, 30))
    s = st.compute_stats(paths[:2])
    q = np.concatenate([ep.read_episode(p).qpos for p in paths[:2]]).astype(np.float64)
    a = np.concatenate([ep.read_episode(p).action for p in paths[:2]]).astype(np.float64)
    np.testing.assert_allclose(s.qpos_mean, q.mean(0), rtol=1e-6)
    np.testing.assert_allclose(s.qpos_std, q.std(0), rtol=1e-6)
    np.testing.assert_allclose(s.action_mean, a.mean(0), rtol=1e-6, atol=1e-7)
    assert a[:, 13].std() == 0 and s.action_std[13] == np.float32(0.01)  # constant gripper -> floor
    np.testing.assert_allclose(s.action_std[:13], a[:, :13].std(0), rtol=1e-6)
    assert (s.num_episodes, s.num_steps) == (2, 45)
    assert s.qpos_mean.dtype == np.float32


def test_cached_beside_the_data_and_recomputed_on_change(tmp_path, monkeypatch):
    paths = write_synthetic(tmp_path, (20, 25, 30))
    s1 = st.load_or_compute_stats(tmp_path, paths[:2])
    stored = json.loads((tmp_path / st.STATS_FILENAME).read_text())
    assert [e["name"] for e in stored["episodes"]] == ["episode_0.hdf5", "episode_1.hdf5"]
    assert all(len(e["sha256"]) == 64 for e in stored["episodes"])

    calls = []
    real = st.compute_stats
    monkeypatch.setattr(st, "compute_stats", lambda *a, **k: calls.append(1) or real(*a, **k))
    s2 = st.load_or_compute_stats(tmp_path, paths[:2])
    assert calls == []  # unchanged dataset: read from the file
    np.testing.assert_array_equal(s2.action_std, s1.action_std)

    # Rewrite episode_1 with different actions: detected, recomputed, file updated.
    qpos, qvel, action, images, bg = episode_arrays(1, 25, ("top",), (32, 32), seed=7)
    ep.write_episode(paths[1], qpos=qpos, qvel=qvel, action=action * 3, images=images, background=bg)
    with pytest.raises(ep.EpisodeError, match=r"dataset_stats.json: statistics are stale: changed \['episode_1.hdf5'\]"):
        st.load_or_compute_stats(tmp_path, paths[:2], on_change="error")
    s3 = st.load_or_compute_stats(tmp_path, paths[:2])
    assert calls == [1]
    assert not np.allclose(s3.action_std, s1.action_std)
    st.load_or_compute_stats(tmp_path, paths[:2])
    assert calls == [1]  # the rewritten file is current again

    # A different training set (another split) is a change too.
    with pytest.raises(ep.EpisodeError, match=r"added \['episode_2.hdf5'\]"):
        st.load_or_compute_stats(tmp_path, paths, on_change="error")
    assert ep.find_temp_files(tmp_path) == [] and not list(tmp_path.glob(".*.tmp"))


def test_json_roundtrip_is_exact_and_pytree_works_in_jit(tmp_path):
    paths = write_synthetic(tmp_path, (20, 25))
    s = st.compute_stats(paths)
    r = st.NormStats.from_dict(json.loads(json.dumps(s.to_dict())))
    for k in ("qpos_mean", "qpos_std", "action_mean", "action_std"):
        np.testing.assert_array_equal(getattr(r, k), getattr(s, k))
    assert (r.num_episodes, r.num_steps, r.std_floor) == (2, 45, 0.01)
    with pytest.raises(ValueError, match=r"lack field\(s\) \['action_std'\]"):
        st.NormStats.from_dict({k: v for k, v in s.to_dict().items() if k != "action_std"})

    a = np.random.default_rng(0).normal(size=(3, 8, 14)).astype(np.float32)
    norm = jax.jit(lambda stats, x: stats.normalize_actions(x))(s, a)
    np.testing.assert_allclose(norm, (a - s.action_mean) / s.action_std, rtol=1e-6)
    back = jax.jit(lambda stats, x: stats.unnormalize_actions(x))(s, norm)
    np.testing.assert_allclose(back, a, rtol=1e-5, atol=1e-5)
    assert len(jax.tree.leaves(s)) == 4
