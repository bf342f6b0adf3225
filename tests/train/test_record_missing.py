"""train.py records a dataset the config names but lacks (the recorder stood in by a fake module), and
never into a directory of episodes written by other software."""

from __future__ import annotations

import sys
import types

import pytest

from tests.train.common import LENGTHS, tiny_config, write_dataset
from wavelet_jax.train import ConfigError


@pytest.fixture
def recorder(monkeypatch):
    calls = []
    fake = types.ModuleType("wavelet_jax.data.record")
    fake.record_dataset = lambda **kw: calls.append(kw)
    monkeypatch.setitem(sys.modules, "wavelet_jax.data.record", fake)
    import wavelet_jax.data

    monkeypatch.setattr(wavelet_jax.data, "record", fake, raising=False)
    return calls


def test_missing_episodes_are_recorded_before_training(tmp_path, recorder):
    import train

    config = tiny_config(write_dataset(tmp_path / "data", recorded=True))
    train.record_missing(config)
    assert recorder == []  # the dataset holds its episodes
    config.data.episodes = len(LENGTHS) + 3
    config.data.record_if_missing = True
    train.record_missing(config)
    (call,) = recorder
    assert call["out"] == tmp_path / "data" and call["episodes"] == len(LENGTHS) + 3 and call["resume"] is True
    assert call["task"] == config.task and call["cameras"] == tuple(config.cameras)
    config.data.record_if_missing = False
    with pytest.raises(ConfigError, match="lacks 3 of config.data.episodes = 8 episodes, and config.data.record_if_missing"):
        train.record_missing(config)


def test_a_directory_of_other_software_is_only_read(tmp_path, recorder):
    import train

    config = tiny_config(write_dataset(tmp_path / "data"))  # no recorder attribute: ACT's files, say
    config.data.episodes, config.data.record_if_missing = 50, True
    train.record_missing(config, episodes_given=False)
    assert recorder == [] and config.data.episodes == len(LENGTHS)  # all of its episodes, none recorded
    config.data.episodes = 50
    train.record_missing(config)
    assert recorder == [] and config.data.episodes == 50  # asked for: train_and_evaluate refuses the shortfall


def test_training_reads_the_first_episodes_asked_for(tmp_path):
    from wavelet_jax.data import pipeline
    from wavelet_jax.train.loop import loader_kwargs

    config = tiny_config(write_dataset(tmp_path / "data"))
    config.data.episodes = 3
    infos = pipeline.select_episodes(config.data.dir, ("top",), "all", **loader_kwargs(config))
    assert [i.name for i in infos] == [f"episode_{i}.hdf5" for i in range(3)]
