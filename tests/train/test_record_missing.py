"""train.py records a dataset the config names but lacks (the recorder stood in by a fake module), and
never into a directory of episodes written by other software."""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

import pytest

from tests.train.common import LENGTHS, REPO, tiny_config, write_dataset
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


def test_recording_settings_name_the_dataset_and_reach_the_recorder(tmp_path, recorder, monkeypatch):
    """The paper's table-colour shift: a run configured to train on black and purple tables records
    its own demonstrations with those colours, never reusing the default colour's dataset."""
    import train
    from configs import common
    from wavelet_jax.train.loop import data_dir_of

    base = common.get_config("transfer_cube", "smoke")
    assert data_dir_of(base).as_posix() == "data/transfer_cube_64x64_top"
    shift = common.get_config("transfer_cube", "smoke,env.table_color=('black','purple')")
    assert tuple(shift.env.table_color) == ("black", "purple")
    assert data_dir_of(shift).as_posix() == "data/transfer_cube_64x64_top_table-black-purple"
    one = common.get_config("transfer_cube", "smoke,env.table_color=white")
    assert tuple(one.env.table_color) == ("white",)
    names = {data_dir_of(c) for c in (
        shift, one, common.get_config("transfer_cube", "smoke,env.table_color=('purple','black')"),
        common.get_config("transfer_cube", "smoke,env.bg_occlusion=(0.06,0.1)"),
        common.get_config("transfer_cube", "smoke,data.record_seed=3"), base)}
    assert len(names) == 6, names  # every recording setting is part of the dataset's name

    monkeypatch.chdir(tmp_path)
    shift.data.record_if_missing = True
    train.record_missing(shift)
    (call,) = recorder
    assert call["out"] == Path("data/transfer_cube_64x64_top_table-black-purple")
    assert tuple(call["env_overrides"]["table_color"]) == ("black", "purple")


def test_table_colors_from_the_command_line():
    """``--config.env.table_color`` (train.py's config flag) takes one name or a tuple of them."""
    code = ("import sys\nfrom absl import flags\nfrom ml_collections import config_flags\n"
            "c = config_flags.DEFINE_config_file('config', None, lock_config=True)\nflags.FLAGS(sys.argv)\n"
            "print(tuple(c.value.env.table_color))")
    for arg, want in (("('black','purple')", "('black', 'purple')"), ("white", "('white',)")):
        p = subprocess.run([sys.executable, "-c", code, f"--config={REPO / 'configs/transfer_cube.py'}:smoke",
                            f"--config.env.table_color={arg}"], capture_output=True, text=True, cwd=REPO, timeout=120)
        assert p.returncode == 0, p.stderr
        assert p.stdout.strip() == want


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
    from wavelet_jax.train.loop import episode_kwargs

    config = tiny_config(write_dataset(tmp_path / "data"))
    config.data.episodes = 3
    infos = pipeline.select_episodes(config.data.dir, ("top",), "all", **episode_kwargs(config))
    assert [i.name for i in infos] == [f"episode_{i}.hdf5" for i in range(3)]
