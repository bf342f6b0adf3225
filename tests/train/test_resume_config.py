"""A workdir's config.json against the config a resumed run is given.

A run recorded before a model field existed must still resume when the new field holds its
default (the network and its checkpoints are the same), and must be refused when it does not.
"""

from __future__ import annotations

import json

import ml_collections
import numpy as np
import pytest

from configs import common
from wavelet_jax.checkpoint import REMOVED_MODEL_KEYS, load_meta
from wavelet_jax.data.stats import NormStats
from wavelet_jax.train.config import ConfigError, config_fingerprint
from wavelet_jax.train.loop import write_config

STATS = NormStats(*(f(14, np.float32) for f in (np.zeros, np.ones, np.zeros, np.ones)))


def _older_config_json(workdir, arg: str, drop: str) -> None:
    """config.json as a version without ``model.<drop>`` wrote it."""
    c = common.get_config("insertion", arg)
    write_config(workdir, c, STATS, [0])
    meta = json.loads((workdir / "config.json").read_text())
    assert drop in meta["config"]["model"]
    del meta["config"]["model"][drop]
    (workdir / "config.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("arg, field, other", [("smoke", "qpos_token", True), ("act,smoke", "use_cvae", False)])
def test_field_added_later_resumes_at_its_default(tmp_path, arg, field, other):
    _older_config_json(tmp_path, arg, field)
    write_config(tmp_path, common.get_config("insertion", arg), STATS, [0])  # the same run: accepted
    # config.json is rewritten with the field, and the same config still matches it
    assert field in json.loads((tmp_path / "config.json").read_text())["config"]["model"]

    _older_config_json(tmp_path, arg, field)
    changed = common.get_config("insertion", f"{arg},model.{field}={other}")
    with pytest.raises(ConfigError, match=r"different config \(fields \['model'\]\)"):
        write_config(tmp_path, changed, STATS, [0])


def test_changed_model_field_is_a_different_run(tmp_path):
    write_config(tmp_path, common.get_config("insertion", "smoke"), STATS, [0])
    with pytest.raises(ConfigError, match="different config"):
        write_config(tmp_path, common.get_config("insertion", "smoke,model.d_model=48"), STATS, [0])


def test_fingerprint_fills_defaults_only_for_the_model():
    c = common.get_config("insertion", "smoke")
    raw = c.to_dict()
    del raw["model"]["qpos_token"]
    assert config_fingerprint(ml_collections.ConfigDict(raw)) == config_fingerprint(c)
    raw["batch_size"] = int(c.batch_size) + 1
    assert config_fingerprint(ml_collections.ConfigDict(raw)) != config_fingerprint(c)


def test_removed_model_fields_of_an_older_config_json_are_ignored(tmp_path):
    c = common.get_config("insertion", "smoke")
    write_config(tmp_path, c, STATS, [0])
    meta = json.loads((tmp_path / "config.json").read_text())
    meta["config"]["model"].update(stem="space_to_depth", depthwise="shift", scan_layers=False)
    (tmp_path / "config.json").write_text(json.dumps(meta))
    assert not set(REMOVED_MODEL_KEYS) & set(load_meta(tmp_path)["config"]["model"])
    write_config(tmp_path, c, STATS, [0])  # the same run: accepted
    meta["config"]["model"]["d_model"] = 48  # any other field still counts
    (tmp_path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="different config"):
        write_config(tmp_path, c, STATS, [0])


def test_one_camera_config_stored_with_shared_backbone_false_resumes_and_fine_tunes(tmp_path):
    """One camera: shared_backbone False (the earlier default, in older config.json) and None (the
    default now) are the same network; two cameras: they are not."""
    from wavelet_jax.train.finetune import model_differences

    c = common.get_config("insertion", "smoke")
    assert c.model.shared_backbone is None
    write_config(tmp_path, c, STATS, [0])
    meta = json.loads((tmp_path / "config.json").read_text())
    meta["config"]["model"]["shared_backbone"] = False
    (tmp_path / "config.json").write_text(json.dumps(meta))
    write_config(tmp_path, c, STATS, [0])  # the same run: accepted
    assert model_differences(ml_collections.ConfigDict(meta["config"]), c) == []
    two = common.get_config("insertion", "smoke,cameras=('top','angle')")
    meta["config"]["cameras"] = ["top", "angle"]
    assert model_differences(ml_collections.ConfigDict(meta["config"]), two) == [
        "model.shared_backbone (source False, here None)"]
    (tmp_path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match=r"different config \(fields \['model'\]\)"):
        write_config(tmp_path, two, STATS, [0])
