"""Episode videos: written as MP4 without JAX's fork warning, which the ffmpeg subprocess of the
writer would otherwise raise in every evaluation."""

from __future__ import annotations

import os
import subprocess
import warnings

import jax.numpy as jnp
import numpy as np

from wavelet_jax.evaluation.report import write_video


def _fork_warnings(caught):
    return [w for w in caught if issubclass(w.category, RuntimeWarning) and "os.fork()" in str(w.message)]


def test_write_video_writes_frames_without_the_fork_warning(tmp_path):
    jnp.zeros(3).block_until_ready()  # JAX's backend is up, so its at-fork hook is armed
    frames = np.random.default_rng(0).integers(0, 256, (6, 2, 17, 23, 3), dtype=np.uint8)  # odd sizes
    curve = np.zeros((6, 3), bool)
    curve[3:, 0] = True
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        subprocess.run(["true"], check=True, preexec_fn=os.setpgrp)  # the control: the fork the writer makes
        control = _fork_warnings(caught)
        del caught[:]
        n = write_video(tmp_path / "ep.mp4", frames, curve, ["Touch", "Lift", "Transfer"], fps=10)
    assert control, "JAX no longer warns on fork; this test no longer checks anything"
    assert _fork_warnings(caught) == []
    assert n == 6
    data = (tmp_path / "ep.mp4").read_bytes()
    assert len(data) > 100 and data[4:8] == b"ftyp"
    # The filter is scoped to the writer: a fork after it warns again.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        subprocess.run(["true"], check=True, preexec_fn=os.setpgrp)
    assert _fork_warnings(caught)
