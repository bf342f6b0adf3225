"""Fixtures of the evaluation tests.

One smoke-trained workdir serves every test: the tiny Wavelet Policy (64x64 `top` images,
EfficientNet-B0 background encoder at quarter width) trained for a few steps on the small synthetic
dataset of the training tests, its env configured with black and purple tables (the paper's
table-colour shift) and short test episodes (``env.episode_length``) so that the rollouts stay
cheap on a CPU; compiling the rollout dominates these tests.
"""

from __future__ import annotations

import pytest

from tests.train.common import tiny_config, write_dataset

EPISODE_LENGTH = 24  # control steps of a test episode (the task's own length is 160)


def smoke_config(data_dir):
    c = tiny_config(data_dir, num_steps=4, log_every=2, val_every=4, checkpoint_every=4)
    c.env.episode_length = EPISODE_LENGTH
    c.env.table_color = ("black", "purple")  # the paper's table-colour shift: trained on these, tested on others
    return c


@pytest.fixture(scope="session")
def smoke_workdir(tmp_path_factory):
    """A trained workdir (latest and best checkpoints at step 4) of a transfer_cube policy."""
    from wavelet_jax.train import train_and_evaluate

    data_dir = write_dataset(tmp_path_factory.mktemp("eval_data"))
    wd = tmp_path_factory.mktemp("eval_run") / "transfer_cube"
    train_and_evaluate(smoke_config(data_dir), wd)
    return wd
