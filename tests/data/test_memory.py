"""In-memory sampling: arrays, gathers equal to the grain source, uniform draws over valid steps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.data.synthetic import write_act_file, write_synthetic
from wavelet_jax.data import memory
from wavelet_jax.data import pipeline as pl


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """Our files plus one ACT file (no background), two cameras, different lengths."""
    d = tmp_path_factory.mktemp("mixed")
    write_synthetic(d, (12, 17, 9), cameras=("top", "angle"), size=(16, 24))
    write_act_file(d / "episode_3.hdf5", 3, 14, cameras=("top", "angle"), size=(16, 24))
    return d


def test_arrays_shapes_and_padding(mixed):
    arrays = memory.load_arrays(mixed, ["angle", "top"], "all", progress=False)
    assert arrays["images"].shape == (4, 17, 2, 16, 24, 3) and arrays["images"].dtype == np.uint8
    background = arrays["background_unique"][arrays["background_index"]]
    assert "background" not in arrays and background.shape == (4, 2, 16, 24, 3)
    assert arrays["qpos"].shape == (4, 17, 14) and arrays["actions"].dtype == np.float32
    np.testing.assert_array_equal(arrays["lengths"], [12, 17, 9, 14])
    assert not arrays["images"][2, 9:].any() and not arrays["actions"][0, 12:].any()
    np.testing.assert_array_equal(background[3], arrays["images"][3, 0])  # ACT fallback
    with pytest.raises(MemoryError, match=r"needs .* GiB of images \(4 episodes x 17 steps x 2 cameras x 16x24\)"):
        memory.load_arrays(mixed, ["angle", "top"], "all", max_bytes=1000, progress=False)
    train = memory.load_arrays(mixed, ["top"], "train", val_fraction=0.25, progress=False)
    assert len(train["lengths"]) == 3


def test_gather_equals_grain_source(mixed):
    cams, H = ["angle", "top"], 6
    arrays = memory.load_arrays(mixed, cams, "all", progress=False)
    src = pl.make_source(mixed, cams, H, split="all")
    pairs = [(0, 0), (0, 11), (1, 13), (2, 8), (2, 3), (3, 10), (3, 0), (1, 16)]
    e = np.array([p[0] for p in pairs])
    t = np.array([p[1] for p in pairs])
    got = jax.jit(memory.gather_samples, static_argnums=3)(arrays, e, t, H)
    # 4 distinct backgrounds < 8 samples: the batch carries the 4 and an index per sample.
    assert got["background"].shape == (4, 2, 16, 24, 3)
    got = dict(got, background=np.asarray(got.pop("background"))[np.asarray(got.pop("background_index"))])
    for i, (ei, ti) in enumerate(pairs):
        want = src.sample(ei, ti)
        for k in want:
            assert got[k].dtype == want[k].dtype, k
            np.testing.assert_array_equal(np.asarray(got[k][i]), want[k], err_msg=f"{k} at {(ei, ti)}")
    src.close()


def test_distinct_backgrounds():
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 256, (2, 2, 4, 5, 3), dtype=np.uint8)
    bg = np.stack([a, b, a, a, b])
    unique, index = memory.distinct_backgrounds(bg)
    np.testing.assert_array_equal(index, [0, 1, 0, 0, 1])
    np.testing.assert_array_equal(unique, np.stack([a, b]))
    np.testing.assert_array_equal(unique[index], bg)
    # As many distinct as samples (or more): the batch keeps one background per sample.
    arrays = {"images": np.zeros((5, 3, 2, 4, 5, 3), np.uint8), "qpos": np.zeros((5, 3, 14)),
              "actions": np.zeros((5, 3, 14)), "lengths": np.full(5, 3, np.int32),
              "background_unique": unique, "background_index": index}
    one = memory.gather_samples(arrays, np.array([1, 3]), np.array([0, 2]), 2)
    assert "background_index" not in one
    np.testing.assert_array_equal(np.asarray(one["background"]), bg[[1, 3]])


def test_sample_batch_draws_valid_steps_uniformly(mixed):
    arrays = jax.device_put(memory.load_arrays(mixed, ["top"], "all", progress=False))
    b = memory.sample_batch(jax.random.key(0), arrays, 4000, 5)
    e, t = np.asarray(b["qpos"][:, 0]).astype(int), np.asarray(b["qpos"][:, 1]).astype(int)
    lengths = np.array([12, 17, 9, 14])
    assert (t >= 0).all() and (t < lengths[e]).all()
    # Each valid (episode, t) has probability 1/52: episode frequencies follow the lengths.
    freq = np.bincount(e, minlength=4) / len(e)
    np.testing.assert_allclose(freq, lengths / lengths.sum(), atol=0.025)
    np.testing.assert_array_equal(np.asarray(b["images"][:, 0, 0, 0, :2]), np.stack([e, t], -1))
    np.testing.assert_array_equal(np.asarray(b["is_pad"]).sum(1), np.maximum(0, 5 - (lengths[e] - t)))
    again = memory.sample_batch(jax.random.key(0), arrays, 4000, 5)
    np.testing.assert_array_equal(np.asarray(again["qpos"]), np.asarray(b["qpos"]))
    # Seed-parallel: one key per seed under vmap; seed s's draws equal its own unbatched call.
    keys = jax.random.split(jax.random.key(1), 3)
    stacked = jax.vmap(memory.sample_batch, in_axes=(0, None, None, None))(keys, arrays, 4000, 5)
    assert stacked["images"].shape == (3, 4000, 1, 16, 24, 3)
    one = memory.sample_batch(keys[2], arrays, 4000, 5)  # same shapes: reuses the compiled function
    np.testing.assert_array_equal(np.asarray(stacked["actions"][2]), np.asarray(one["actions"]))
    assert not jnp.array_equal(stacked["qpos"][0], stacked["qpos"][1])
