"""Real ALOHA recordings: JPEG-compressed frames, other image sizes, no qvel, extra keys."""

import io
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image

from tests.data.synthetic import DIM
from wavelet_jax.data import episodes as ep
from wavelet_jax.data import memory, pipeline

REPO = Path(__file__).resolve().parents[2]


def frames_of(e, T, size, c=0):
    """Smooth frames (JPEG keeps them close) whose colour is red-heavy and shifts with (e, t, c)."""
    y, x = np.mgrid[0 : size[0], 0 : size[1]]
    t = np.arange(T)[:, None, None]
    r = 160 + 40 * np.sin(x / 9 + t / 3 + e + c)
    return np.stack([r, 0 * r + 60 + 10 * c, 20 + 0.2 * y + 0 * t], -1).clip(0, 255).astype(np.uint8)


def write_aloha_file(path, e, T, cameras=("cam_high", "cam_left_wrist"), size=(48, 64), qvel=False):
    """An episode as ALOHA's recorder writes it with compression on: each frame the JPEG (quality
    50) of cv2.imencode, which reads the camera's RGB array as BGR (so Pillow encodes the reversed
    channels here), zero-padded to the longest; /compress_len [cameras, T]; effort; attr compress."""
    rng = np.random.default_rng(e)
    qpos, action = (rng.normal(size=(T, DIM)).astype(np.float32) for _ in range(2))
    images, encoded = {}, {}
    for c, cam in enumerate(cameras):
        images[cam] = frames_of(e, T, size, c)
        encoded[cam] = []
        for f in images[cam]:
            buf = io.BytesIO()
            Image.fromarray(f[..., ::-1]).save(buf, format="JPEG", quality=50)
            encoded[cam].append(np.frombuffer(buf.getvalue(), np.uint8))
    padded = max(len(b) for bs in encoded.values() for b in bs) + 7
    with h5py.File(path, "w") as root:
        root.attrs["sim"], root.attrs["compress"] = False, True
        obs = root.create_group("observations")
        for cam, bs in encoded.items():
            d = obs.create_dataset(f"images/{cam}", (T, padded), dtype="uint8", chunks=(1, padded))
            for t, b in enumerate(bs):
                d[t, : len(b)] = b
        obs["qpos"], obs["effort"], root["action"] = qpos, np.ones((T, DIM), np.float32), action
        if qvel:
            obs["qvel"] = np.zeros((T, DIM), np.float32)
        root["compress_len"] = np.array([[len(b) for b in bs] for bs in encoded.values()], np.float32)
    return images


def test_jpeg_frames_decode_to_the_recorded_arrays(tmp_path):
    images = write_aloha_file(tmp_path / "episode_0.hdf5", 0, 6)
    e = ep.read_episode(tmp_path / "episode_0.hdf5")
    assert e.qvel is None and set(e.images) == {"cam_high", "cam_left_wrist"}
    for cam, want in images.items():
        got = e.images[cam]
        assert got.shape == want.shape and got.dtype == np.uint8
        assert np.abs(got.astype(int) - want).mean() < 3.0  # JPEG at quality 50; channels in order
    info = ep.validate_episode(tmp_path / "episode_0.hdf5", ["cam_high"])
    assert info.image_size == (48, 64) and info.length == 6 and not info.has_background


def test_loaders_resize_to_the_configured_size(tmp_path):
    for i, size in enumerate(((48, 64), (48, 64), (60, 80))):  # episodes of different sizes
        write_aloha_file(tmp_path / f"episode_{i}.hdf5", i, 5 + i, size=size, qvel=i == 1)
    cams, kw = ["cam_high", "cam_left_wrist"], dict(val_fraction=0.0, image_size=(24, 32))
    source = pipeline.make_source(tmp_path, cams, horizon=3, split="all", **kw)
    arrays = memory.load_arrays(tmp_path, cams, "all", progress=False, **kw)
    assert arrays["images"].shape == (3, 7, 2, 24, 32, 3)
    for e, t in ((0, 0), (1, 4), (2, 6)):
        s = source.sample(e, t)
        np.testing.assert_array_equal(s["images"], arrays["images"][e, t])  # one image path
        want = ep.fit_image(ep.read_episode(tmp_path / f"episode_{e}.hdf5").images["cam_high"][t], (24, 32))
        np.testing.assert_array_equal(s["images"][0], want)
        # The background of a recording without one: its first frame, at the same size.
        np.testing.assert_array_equal(s["background"], arrays["background_unique"][arrays["background_index"][e]])
    np.testing.assert_array_equal(source.sample(2, 0)["background"], source.sample(2, 0)["images"])


def test_bad_jpeg_names_the_file_the_key_and_the_frame(tmp_path):
    path = tmp_path / "episode_0.hdf5"
    write_aloha_file(path, 0, 4)
    with h5py.File(path, "a") as f:
        f["observations/images/cam_left_wrist"][3, :50] = 7
    with pytest.raises(ep.EpisodeError, match=r"episode_0.hdf5: '/observations/images/cam_left_wrist' frame 3 is not a JPEG"):
        ep.validate_dataset(tmp_path, ["cam_high", "cam_left_wrist"])
    with h5py.File(path, "a") as f:
        del f["observations/images/cam_high"]
        f["observations/images/cam_high"] = np.zeros((4, 8, 8), np.uint8)
    with pytest.raises(ep.EpisodeError, match=r"episode_0.hdf5: '/observations/images/cam_high' has shape \(4, 8, 8\)"):
        ep.validate_episode(path, ["cam_high"])


def test_cli_trains_a_120x160_model_on_480x640_jpeg_recordings(tmp_path):
    data = tmp_path / "aloha"
    data.mkdir()
    for i in range(3):
        write_aloha_file(data / f"episode_{i}.hdf5", i, 10, cameras=("cam_high",), size=(480, 640))
    wd = tmp_path / "run"
    cmd = [sys.executable, "train.py", "--config", "configs/transfer_cube.py:smoke", "--workdir", str(wd),
           f"--config.data.dir={data}", "--config.data.episodes=3", "--config.cameras=('cam_high',)",
           "--config.image_size=(120,160)", "--config.num_steps=2", "--config.batch_size=2",
           "--config.val_every=2", "--config.val_batches=1", "--config.checkpoint_every=2",
           "--config.data.val_fraction=0.34", "--config.progress=False"]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert p.returncode == 0, p.stderr[-3000:]
    assert "done: 2 steps" in p.stdout
    from wavelet_jax.checkpoint import load_meta

    assert load_meta(wd)["config"]["image_size"] == [120, 160]
