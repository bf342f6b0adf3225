"""config.pretrained: torchvision-named weight files grafted into the policy's trunks, refused
before any work when they do not fit, and used by ``train.py`` end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from flax import traverse_util

from configs import common
from tests.fixtures.make_torchvision_fixture import FIXTURE, random_state
from tests.train.common import LENGTHS, REPO, write_dataset
from wavelet_jax.checkpoint import load_policy
from wavelet_jax.models import weights
from wavelet_jax.policies import build_policy, zeros_batch
from wavelet_jax.train import ConfigError
from wavelet_jax.train.config import check_config
from wavelet_jax.train.pretrained import load_pretrained


def _config(arg="smoke", **pretrained):
    c = common.get_config("transfer_cube", arg + ",model.norm=frozen_bn")
    c.pretrained.update(pretrained)
    return c


def _write_file(path, arch, seed=0, **arch_kwargs):
    """A torchvision-named file of ``arch`` at the given sizes (the fixture's random values) -> its variables."""
    zeros = jax.tree.map(lambda s: np.zeros(s.shape, np.float32), weights.abstract_variables(arch, **arch_kwargs))
    keys = [(name, list(v.shape)) for name, v in weights.variables_to_state_dict(zeros, arch).items()]
    state = random_state(keys, seed)
    weights.write_state_dict(path, state)
    return weights.state_dict_to_variables(state, arch, **arch_kwargs)


def _assert_in_place(got, want):
    for collection in ("params", "batch_stats"):
        have = traverse_util.flatten_dict(got[collection])
        for key, value in traverse_util.flatten_dict(want[collection]).items():
            np.testing.assert_array_equal(np.asarray(have[key]), value)


@pytest.mark.parametrize("arg, trunk", [("smoke", "backbones_0"), ("act,smoke", "backbone")])
def test_resnet18_file_lands_in_the_trunk(tmp_path, arg, trunk):
    """The Wavelet Policy's per-camera trunk and ACT's shared one (ACT's own: ImageNet, BN frozen)."""
    file = tmp_path / "resnet18.safetensors"
    want = _write_file(file, "resnet18", width=8)
    config = _config(arg, resnet18=str(file))
    check_config(config)
    pdef = build_policy(config)
    abstract = jax.eval_shape(pdef.init, jax.random.key(0), zeros_batch(config))
    variables = load_pretrained(config, pdef)(jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), abstract))
    _assert_in_place({c: variables[c][trunk] for c in want}, want)
    assert load_pretrained(_config(arg), pdef) is None  # no file named: nothing to graft


def test_a_pretrained_file_in_the_argument_sets_frozen_bn():
    assert common.get_config("transfer_cube", "smoke,pretrained.resnet18=r.safetensors").model.norm == "frozen_bn"
    assert common.get_config("transfer_cube", "act,pretrained.resnet18=r.pth").model.norm == "frozen_bn"
    assert common.get_config("transfer_cube", "smoke").model.norm == "group"
    config = common.get_config("transfer_cube", "smoke,model.norm=group,pretrained.resnet18=r.safetensors")
    assert config.model.norm == "group"  # named in the argument: kept, and refused with the file
    with pytest.raises(ConfigError, match=r"config\.pretrained\.resnet18 needs config\.model\.norm = 'frozen_bn'"):
        check_config(config)


def test_bad_files_are_refused_naming_the_key(tmp_path):
    full = tmp_path / "resnet18_imagenet_sized.safetensors"  # torchvision's names and sizes (width 64)
    meta = json.loads(FIXTURE.with_suffix(".json").read_text())
    weights.write_state_dict(full, random_state(meta["resnet18"]["keys"], 0))
    with pytest.raises(ConfigError, match=r"config\.pretrained\.resnet18 = .*sized by config\.model\.backbone_width\): .*does not fit resnet18\(width=8\): "
                                          r"100 problem\(s\):\n  key 'bn1\.bias' has shape \(64,\), expected \(8,\)"):
        check_config(_config(resnet18=str(full)))
    renamed = tmp_path / "renamed.safetensors"
    _write_file(renamed, "resnet18", width=8)
    state = weights.read_state_dict(renamed)
    state["stem.weight"] = state.pop("conv1.weight")
    weights.write_state_dict(renamed, state)
    with pytest.raises(ConfigError, match=r"missing key 'conv1\.weight'"):
        check_config(_config(resnet18=str(renamed)))
    with pytest.raises(ConfigError, match="absent.safetensors does not exist"):
        check_config(_config(resnet18=str(tmp_path / "absent.safetensors")))
    with pytest.raises(ConfigError, match="has no efficientnet_b0"):
        check_config(_config("smoke,no_wpm", efficientnet_b0=str(renamed)))
    with pytest.raises(ConfigError, match="has no efficientnet_b0"):
        check_config(_config("act,smoke", efficientnet_b0=str(renamed)))


def _train_py(arg, workdir):
    cmd = [sys.executable, "train.py", f"--config=configs/transfer_cube.py:{arg}", f"--workdir={workdir}"]
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


def test_train_py_with_pretrained_files(tmp_path):
    """``python train.py --config configs/transfer_cube.py:smoke,pretrained.resnet18=PATH`` (here with
    the background encoder's file too and a short run on a small dataset): the frozen BatchNorm
    statistics of the checkpoint are the files'. A file that does not fit is refused before the
    missing dataset is recorded."""
    resnet = _write_file(tmp_path / "resnet18.safetensors", "resnet18", width=8)
    effnet = _write_file(tmp_path / "effnet.npz", "efficientnet_b0", seed=1, width_mult=0.25, depth_mult=0.25)
    data = write_dataset(tmp_path / "data", shared_background=True)
    short = (f"data.dir={data},data.episodes={len(LENGTHS)},batch_size=4,num_steps=1,log_every=1,val_every=0,"
             "checkpoint_every=1,progress=False")
    files = f"pretrained.resnet18={tmp_path / 'resnet18.safetensors'},pretrained.efficientnet_b0={tmp_path / 'effnet.npz'}"
    run = _train_py(f"smoke,{files},{short}", tmp_path / "run")
    assert run.returncode == 0, run.stderr[-3000:]
    assert json.loads((tmp_path / "run" / "config.json").read_text())["config"]["model"]["norm"] == "frozen_bn"
    stats = load_policy(tmp_path / "run", "latest").seed_variables(0)["batch_stats"]
    _assert_in_place({"params": {}, "batch_stats": stats["backbones_0"]}, {"params": {}, "batch_stats": resnet["batch_stats"]})
    _assert_in_place({"params": {}, "batch_stats": stats["world_memory"]["background_encoder"]},
                     {"params": {}, "batch_stats": effnet["batch_stats"]})

    _write_file(tmp_path / "wide.safetensors", "resnet18", width=16)
    run = _train_py(f"smoke,pretrained.resnet18={tmp_path / 'wide.safetensors'},data.dir={tmp_path / 'none'}", tmp_path / "never")
    assert run.returncode == 2, run.stderr  # a project error: one line on stderr
    assert run.stderr.startswith("error: ") and len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert "key 'bn1.bias' has shape (16,), expected (8,)" in run.stderr
    assert not (tmp_path / "none").exists() and not (tmp_path / "never").exists()
