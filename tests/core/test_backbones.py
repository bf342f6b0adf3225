"""ResNet18 / EfficientNet-B0 backbones and torchvision weight import.

Shapes and parameter counts use jax.eval_shape (nothing allocated). Variables for the weight tests
come from numpy random numbers shaped by eval_shape, so no test pays for a full-size init. Parity
with torchvision is checked against its outputs committed in tests/fixtures (no torch needed); only
reading a ``.pth`` needs torch.
"""

from __future__ import annotations

import json
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import traverse_util

from tests.fixtures.make_torchvision_fixture import FIXTURE, SEEDS, SIZES, fixture_images, random_state
from wavelet_jax.models import weights
from wavelet_jax.models.common import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    count_params,
    group_count,
    make_conv,
    normalize_imagenet,
    space_to_depth_conv7x7s2,
    trainable_mask,
    with_frozen_norms,
)
from wavelet_jax.models.efficientnet import MBConv, EfficientNetB0, efficientnet_b0_features, make_divisible
from wavelet_jax.models.resnet import ResNet18, SpaceToDepthStem, resnet18_output_shape

# torchvision's own counts: sum(p.numel()) of resnet18 without fc, of efficientnet_b0().features.
RESNET18_TRUNK_PARAMS = 11_176_512
EFFICIENTNET_B0_FEATURES_PARAMS = 4_007_548

TINY_RESNET = {"width": 8}
TINY_EFFNET = {"width_mult": 0.25, "depth_mult": 0.34}
KEY = jax.random.key(0)


def _abstract(model, shape=(2, 64, 64, 3)):
    return jax.eval_shape(model.init, KEY, jax.ShapeDtypeStruct(shape, jnp.float32))


def _random_variables(abstract, seed: int) -> dict:
    """Numpy variables shaped like ``abstract``: weights ~ N(0, 0.1), BN stats away from 0/1."""
    rng = np.random.default_rng(seed)
    flat = {}
    for path, leaf in traverse_util.flatten_dict(abstract).items():
        if path[-1] == "var":
            value = rng.uniform(0.5, 2.0, leaf.shape)
        elif path[-1] == "scale":
            value = rng.uniform(0.5, 1.5, leaf.shape)
        else:
            value = rng.normal(0.0, 0.1, leaf.shape)
        flat[path] = value.astype(np.float32)
    return traverse_util.unflatten_dict(flat)


def _rel_err(ours, ref) -> float:
    """max |ours - ref| / max |ref|."""
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(ours - ref)) / np.max(np.abs(ref)))


def _tree_equal(a, b) -> bool:
    fa, fb = traverse_util.flatten_dict(a), traverse_util.flatten_dict(b)
    return fa.keys() == fb.keys() and all(np.array_equal(np.asarray(fa[k]), np.asarray(fb[k])) for k in fa)


@pytest.fixture(scope="module")
def tiny_resnet_state():
    """A torchvision-named state dict of ResNet18(width=8) with random weights and BN statistics."""
    variables = _random_variables(_abstract(ResNet18(norm="frozen_bn", **TINY_RESNET)), seed=1)
    return variables, weights.variables_to_state_dict(variables, "resnet18")


@pytest.fixture(scope="module")
def tiny_effnet_state():
    variables = _random_variables(_abstract(EfficientNetB0(norm="frozen_bn", **TINY_EFFNET)), seed=2)
    return variables, weights.variables_to_state_dict(variables, "efficientnet_b0")


# ------------------------------------------------------------------------------------------------
# Shapes, counts, structure
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("norm", ["group", "frozen_bn"])
def test_resnet18_480x640_gives_15x20x512(norm):
    model = ResNet18(norm=norm)
    x = jax.ShapeDtypeStruct((2, 480, 640, 3), jnp.float32)
    variables = jax.eval_shape(model.init, KEY, x)
    out = jax.eval_shape(model.apply, variables, x)
    assert out.shape == (2, 15, 20, 512)
    assert out.dtype == jnp.float32
    assert count_params(variables["params"]) == RESNET18_TRUNK_PARAMS
    assert ("batch_stats" in variables) == (norm == "frozen_bn")
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(variables))


@pytest.mark.parametrize("hw", [(479, 641), (33, 31), (1, 1)])
def test_resnet18_odd_sizes_use_ceil(hw):
    x = jax.ShapeDtypeStruct((1, *hw, 3), jnp.float32)
    model = ResNet18(**TINY_RESNET)
    out = jax.eval_shape(model.apply, _abstract(model), x)
    assert out.shape[1:] == resnet18_output_shape(*hw, channels=8)
    assert out.shape[1:3] == (-(-hw[0] // 32), -(-hw[1] // 32))


@pytest.mark.parametrize("norm", ["group", "frozen_bn"])
def test_efficientnet_b0_pooled_1280_and_param_count(norm):
    model = EfficientNetB0(norm=norm)
    x = jax.ShapeDtypeStruct((2, 480, 640, 3), jnp.float32)
    variables = jax.eval_shape(model.init, KEY, x)
    assert jax.eval_shape(model.apply, variables, x).shape == (2, 1280)
    assert count_params(variables["params"]) == EFFICIENTNET_B0_FEATURES_PARAMS
    assert ("batch_stats" in variables) == (norm == "frozen_bn")
    unpooled = jax.eval_shape(EfficientNetB0(norm=norm, pool=False).apply, variables, x)
    assert unpooled.shape == (2, 15, 20, 1280)


def test_bfloat16_compute_keeps_float32_params():
    model = ResNet18(dtype=jnp.bfloat16)
    x = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
    variables = jax.eval_shape(model.init, KEY, x)
    assert {leaf.dtype for leaf in jax.tree.leaves(variables)} == {jnp.dtype(jnp.float32)}
    assert jax.eval_shape(model.apply, variables, x).dtype == jnp.bfloat16
    effnet = EfficientNetB0(dtype=jnp.bfloat16, **TINY_EFFNET)
    variables = jax.eval_shape(effnet.init, KEY, x)
    assert {leaf.dtype for leaf in jax.tree.leaves(variables)} == {jnp.dtype(jnp.float32)}
    assert jax.eval_shape(effnet.apply, variables, x).dtype == jnp.bfloat16


def test_group_counts_and_divisible_channels():
    assert [group_count(c) for c in (8, 16, 24, 40, 80, 1280, 7)] == [8, 16, 24, 20, 20, 32, 7]
    for c in range(1, 300):
        g = group_count(c)
        assert c % g == 0 and g <= 32
    # torchvision's channel rounding for the tiny preset and B0.
    assert [make_divisible(c * 0.25) for c in (32, 16, 40, 320)] == [8, 8, 16, 80]
    assert efficientnet_b0_features(1.0) == 1280 and efficientnet_b0_features(0.25) == 320


def test_normalize_imagenet_matches_formula():
    pixels = np.array([[[0, 128, 255], [255, 0, 7]]], np.uint8)
    expected = (pixels / 255.0 - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)
    np.testing.assert_allclose(normalize_imagenet(pixels), expected, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(normalize_imagenet(pixels.astype(np.float32)), expected, rtol=1e-6, atol=1e-6)
    assert normalize_imagenet(pixels, dtype=jnp.bfloat16).dtype == jnp.bfloat16
    with pytest.raises(ValueError, match="last axis of 3"):
        normalize_imagenet(np.zeros((2, 4, 4, 4), np.uint8))


def test_bad_inputs_are_clear_errors():
    images = jnp.zeros((1, 32, 32, 3), jnp.uint8)
    with pytest.raises(ValueError, match="normalize_imagenet.*uint8"):
        jax.eval_shape(ResNet18(**TINY_RESNET).init, KEY, images)
    with pytest.raises(ValueError, match=r"\[B, H, W, 3\].*\(32, 32, 3\)"):
        jax.eval_shape(EfficientNetB0(**TINY_EFFNET).init, KEY, jnp.zeros((32, 32, 3)))
    with pytest.raises(ValueError, match="norm='batch'.*group.*frozen_bn"):
        jax.eval_shape(ResNet18(norm="batch", **TINY_RESNET).init, KEY, jnp.zeros((1, 32, 32, 3)))
    with pytest.raises(ValueError, match="width must be a positive int"):
        jax.eval_shape(ResNet18(width=0).init, KEY, jnp.zeros((1, 32, 32, 3)))


# ------------------------------------------------------------------------------------------------
# Tiny presets actually run (variables from eval_shape + numpy: a jitted init costs far more to
# compile on CPU than the forward pass it wraps)
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "model, out_shape",
    [
        (ResNet18(**TINY_RESNET), (2, 2, 2, 64)),
        (EfficientNetB0(stochastic_depth_prob=0.5, dropout_rate=0.5, **TINY_EFFNET), (2, 320)),
    ],
    ids=["resnet18_w8", "effnet_b0_tiny"],
)
def test_tiny_presets_run(model, out_shape):
    images = jax.random.randint(jax.random.key(3), (2, 40, 64, 3), 0, 256).astype(jnp.uint8)
    x = normalize_imagenet(images)
    variables = _random_variables(_abstract(model), seed=4)
    apply = jax.jit(model.apply, static_argnames="train")
    out = apply(variables, x)
    assert out.shape == out_shape
    assert bool(jnp.all(jnp.isfinite(out)))
    # Different images give different features (the trunk is not constant).
    assert float(jnp.max(jnp.abs(out[0] - out[1]))) > 1e-3 * float(jnp.max(jnp.abs(out)))
    if isinstance(model, EfficientNetB0):  # train=True turns dropout / stochastic depth on
        train_out = apply(variables, x, train=True, rngs={"dropout": jax.random.key(5)})
        assert train_out.shape == out_shape and not np.allclose(train_out, out)
        np.testing.assert_array_equal(apply(variables, x), out)  # eval stays deterministic


@pytest.mark.parametrize("size, channels", [((16, 22), 3), ((17, 23), 3), ((15, 15), 3), ((16, 22), 2)])
def test_space_to_depth_stem_equals_conv1(size, channels):
    """conv1 as a 4x4/1 convolution of 2x2 pixel blocks computes the 7x7/2 convolution (values and
    the kernel's gradient, even and odd sizes; RGB's 12 block channels padded to 16, 2 channels' 8
    not), vmapped over seeds too, with make_conv's very parameter."""
    x = jax.random.normal(jax.random.key(30), (2, *size, channels))

    def reference(kernel):  # the 7x7/2 convolution, PyTorch's padding 3
        return jax.lax.conv_general_dilated(x, kernel, (2, 2), ((3, 3), (3, 3)),
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"))

    stem = SpaceToDepthStem(8, name="conv1")
    variables = stem.init(jax.random.key(31), x)
    assert _tree_equal(variables, make_conv(8, 7, 2, 3, jnp.float32, "conv1").init(jax.random.key(31), x))
    kernel = variables["params"]["kernel"]
    out, ref = stem.apply(variables, x), reference(kernel)
    assert out.shape == ref.shape == (2, -(-size[0] // 2), -(-size[1] // 2), 8)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(jax.grad(lambda k: jnp.sum(jnp.sin(space_to_depth_conv7x7s2(x, k))))(kernel),
                               jax.grad(lambda k: jnp.sum(jnp.sin(reference(k))))(kernel), rtol=1e-4, atol=1e-4)
    batched = jax.vmap(lambda k: space_to_depth_conv7x7s2(x, k))(jnp.stack([kernel, 2 * kernel]))  # two seeds
    np.testing.assert_allclose(batched[1], reference(2 * kernel), rtol=1e-5, atol=2e-5)
    with pytest.raises(ValueError, match=rf"kernel \(5, 5, {channels}, 8\) is not \[7, 7, {channels}, F\]"):
        space_to_depth_conv7x7s2(x, jnp.zeros((5, 5, channels, 8)))


def test_bfloat16_compute_is_close_to_float32():
    model32 = ResNet18(**TINY_RESNET)
    x = jax.random.normal(jax.random.key(12), (2, 40, 64, 3))
    variables = _random_variables(_abstract(model32), seed=13)
    out32 = jax.jit(model32.apply)(variables, x)
    out16 = jax.jit(ResNet18(dtype=jnp.bfloat16, **TINY_RESNET).apply)(variables, x)
    assert out16.dtype == jnp.bfloat16
    err = _rel_err(out16.astype(jnp.float32), out32)
    assert 0 < err < 5e-2  # bfloat16 has 8 mantissa bits: different, but close


def test_stochastic_depth_drops_whole_samples():
    """torchvision's "row" mode: a dropped sample's block output is exactly its input."""
    block = MBConv(in_channels=8, out_channels=8, expand_ratio=6, kernel=3, stride=1, stochastic_depth_prob=0.5)
    x = jax.random.normal(jax.random.key(8), (32, 6, 6, 8))
    variables = _random_variables(jax.eval_shape(block.init, KEY, x), seed=9)
    apply = jax.jit(block.apply, static_argnames="train")
    eval_out = apply(variables, x)
    train_out = apply(variables, x, train=True, rngs={"dropout": jax.random.key(10)})
    dropped = np.all(np.asarray(train_out) == np.asarray(x), axis=(1, 2, 3))
    assert 4 <= dropped.sum() <= 28  # about half of 32
    # Survivors carry the residual branch scaled by 1 / (1 - p) = 2.
    np.testing.assert_allclose(train_out[~dropped], (2 * (eval_out - x) + x)[~dropped], rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------------
# Frozen-BN masking for the optimiser
# ------------------------------------------------------------------------------------------------


def test_frozen_norms_do_not_move_under_adamw(tiny_resnet_state):
    variables, _ = tiny_resnet_state
    mask = trainable_mask(variables)
    assert mask["norm1"] == {"scale": False, "bias": False}
    assert mask["layer2_0"]["downsample_norm"]["scale"] is False
    assert mask["conv1"]["kernel"] is True and mask["layer4_1"]["conv2"]["kernel"] is True
    assert all(jax.tree.leaves(trainable_mask(_abstract(ResNet18(**TINY_RESNET)))))  # GroupNorm trains
    # Nested inside a bigger model, the mask follows the module paths.
    nested = {"params": {"cam": variables["params"], "head": {"w": np.ones(3)}}, "batch_stats": {"cam": variables["batch_stats"]}}
    nested_mask = trainable_mask(nested)
    assert nested_mask["head"]["w"] is True and nested_mask["cam"]["layer1_0"]["norm2"]["bias"] is False

    tx = with_frozen_norms(optax.adamw(1e-2, weight_decay=0.1), variables)
    params = jax.tree.map(jnp.asarray, variables["params"])
    grads = _random_variables(params, seed=11)  # any nonzero gradient will do

    @jax.jit
    def step(params, grads):
        updates, _ = tx.update(grads, tx.init(params), params)
        return optax.apply_updates(params, updates)

    flat_new = traverse_util.flatten_dict(step(params, grads))
    flat_old = traverse_util.flatten_dict(params)
    for path, trainable in traverse_util.flatten_dict(mask).items():
        changed = not np.array_equal(flat_new[path], flat_old[path])
        assert changed == trainable, path


# ------------------------------------------------------------------------------------------------
# Weight files: round trips and clear errors (no torch needed)
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".safetensors", ".npz"])
def test_save_load_round_trip(tmp_path, suffix, tiny_resnet_state, tiny_effnet_state):
    res_vars, _ = tiny_resnet_state
    eff_vars, _ = tiny_effnet_state
    weights.write_state_dict(tmp_path / f"r{suffix}", weights.variables_to_state_dict(res_vars, "resnet18"))
    weights.write_state_dict(tmp_path / f"e{suffix}", weights.variables_to_state_dict(eff_vars, "efficientnet_b0"))
    assert _tree_equal(weights.load_variables(tmp_path / f"r{suffix}", "resnet18"), res_vars)  # width inferred
    assert _tree_equal(weights.load_variables(tmp_path / f"e{suffix}", "efficientnet_b0", **TINY_EFFNET), eff_vars)


def test_torchvision_names_and_layouts(tiny_resnet_state, tiny_effnet_state):
    res_vars, res_state = tiny_resnet_state
    assert res_state["conv1.weight"].shape == (8, 3, 7, 7)
    np.testing.assert_array_equal(res_state["conv1.weight"], np.transpose(res_vars["params"]["conv1"]["kernel"], (3, 2, 0, 1)))
    np.testing.assert_array_equal(res_state["layer2.0.downsample.1.running_var"], res_vars["batch_stats"]["layer2_0"]["downsample_norm"]["var"])
    assert res_state["layer3.0.downsample.0.weight"].shape == (32, 16, 1, 1)
    assert len(res_state) == 100  # torchvision's resnet18 state_dict: 122 - 20 num_batches_tracked - 2 fc
    _, eff_state = tiny_effnet_state
    # stage 1 has no expand conv: depthwise is block.0; later stages start with the expand conv.
    assert eff_state["features.1.0.block.0.0.weight"].shape == (8, 1, 3, 3)
    assert eff_state["features.1.0.block.1.fc1.weight"].shape == (2, 8, 1, 1)
    assert eff_state["features.2.0.block.0.0.weight"].shape == (48, 8, 1, 1)
    assert eff_state["features.2.0.block.1.0.weight"].shape == (48, 1, 3, 3)
    assert eff_state["features.8.0.weight"].shape == (320, 80, 1, 1)


def test_classifier_and_counters_are_ignored(tmp_path, tiny_resnet_state, tiny_effnet_state):
    res_vars, res_state = tiny_resnet_state
    state = dict(res_state, **{"fc.weight": np.zeros((1000, 64), np.float32), "fc.bias": np.zeros(1000, np.float32)})
    state["layer1.0.bn1.num_batches_tracked"] = np.array(7, np.int64)
    weights.write_state_dict(tmp_path / "full.safetensors", state)
    assert _tree_equal(weights.load_variables(tmp_path / "full.safetensors", "resnet18"), res_vars)
    eff_vars, eff_state = tiny_effnet_state
    state = dict(eff_state, **{"classifier.1.weight": np.zeros((1000, 320), np.float32)})
    weights.write_state_dict(tmp_path / "full_e.npz", state)
    assert _tree_equal(weights.load_variables(tmp_path / "full_e.npz", "efficientnet_b0", **TINY_EFFNET), eff_vars)


def test_bad_weight_files_name_key_shape_and_file(tmp_path, tiny_resnet_state):
    _, state = tiny_resnet_state
    missing = dict(state)
    del missing["layer3.1.bn2.running_mean"]
    path = tmp_path / "missing.safetensors"
    weights.write_state_dict(path, missing)
    with pytest.raises(ValueError, match=r"missing\.safetensors[\s\S]*missing key 'layer3\.1\.bn2\.running_mean' \(expected shape \(32,\)\)"):
        weights.load_variables(path, "resnet18")

    extra = dict(state, **{"layer5.0.conv1.weight": np.zeros((3, 3), np.float32)})
    path = tmp_path / "extra.npz"
    weights.write_state_dict(path, extra)
    with pytest.raises(ValueError, match=r"extra\.npz[\s\S]*unexpected key 'layer5\.0\.conv1\.weight' with shape \(3, 3\)"):
        weights.load_variables(path, "resnet18")

    wrong = dict(state, **{"layer1.0.conv2.weight": np.zeros((8, 8, 5, 5), np.float32)})
    path = tmp_path / "wrong.safetensors"
    weights.write_state_dict(path, wrong)
    with pytest.raises(ValueError, match=r"wrong\.safetensors[\s\S]*'layer1\.0\.conv2\.weight' has shape \(8, 8, 5, 5\), expected \(8, 8, 3, 3\)"):
        weights.load_variables(path, "resnet18")

    # A width that does not match the file: every layer is a shape problem, listed with a count.
    path = tmp_path / "ok.safetensors"
    weights.write_state_dict(path, state)
    with pytest.raises(ValueError, match=r"resnet18\(width=16\).*problem\(s\)[\s\S]*\.\.\. and \d+ more"):
        weights.load_variables(path, "resnet18", width=16)

    with pytest.raises(ValueError, match="unknown arch"):
        weights.load_variables(path, "resnet50")


def test_unreadable_files_are_clear_errors(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="nowhere.safetensors"):
        weights.read_state_dict(tmp_path / "nowhere.safetensors")
    (tmp_path / "w.bin").write_bytes(b"\0" * 16)
    with pytest.raises(ValueError, match=r"w\.bin: unsupported extension '\.bin'"):
        weights.read_state_dict(tmp_path / "w.bin")
    (tmp_path / "corrupt.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match=r"corrupt\.safetensors could not be read"):
        weights.read_state_dict(tmp_path / "corrupt.safetensors")
    (tmp_path / "corrupt.npz").write_bytes(b"PK not a zip")
    with pytest.raises(ValueError, match=r"corrupt\.npz could not be read"):
        weights.read_state_dict(tmp_path / "corrupt.npz")
    (tmp_path / "model.pth").write_bytes(b"whatever")
    monkeypatch.setitem(sys.modules, "torch", None)  # simulate a machine without torch
    with pytest.raises(ImportError, match=r"model\.pth is a torch file and torch is not installed"):
        weights.read_state_dict(tmp_path / "model.pth")
    with pytest.raises(ValueError, match="cannot write weights file .*out.pth"):
        weights.write_state_dict(tmp_path / "out.pth", {})


def test_graft_variables(tiny_resnet_state):
    pretrained, _ = tiny_resnet_state
    host = {
        "params": {"head": {"kernel": jnp.zeros((2, 2))}, "backbone": jax.tree.map(jnp.zeros_like, pretrained["params"])},
        "batch_stats": {"backbone": jax.tree.map(jnp.zeros_like, pretrained["batch_stats"])},
    }
    grafted = weights.graft_variables(host, pretrained, ("backbone",))
    assert _tree_equal(grafted["params"]["backbone"], pretrained["params"])
    assert _tree_equal(grafted["batch_stats"]["backbone"], pretrained["batch_stats"])
    assert _tree_equal(grafted["params"]["head"], host["params"]["head"])
    wide = _random_variables(_abstract(ResNet18(width=16, norm="frozen_bn")), seed=0)
    with pytest.raises(ValueError, match=r"at (params|batch_stats)/backbone/\S+: pretrained shape \(.*16,?\), model shape \(.*8,?\)"):
        weights.graft_variables(host, wide, ("backbone",))
    with pytest.raises(ValueError, match="no variables at (params|batch_stats)/encoder"):
        weights.graft_variables(host, pretrained, ("encoder",))


def test_cli_convert_and_inspect(tmp_path, capsys, tiny_resnet_state):
    variables, state = tiny_resnet_state
    src = tmp_path / "in.npz"
    weights.write_state_dict(src, dict(state, **{"fc.bias": np.zeros(1000, np.float32)}))
    dst = tmp_path / "out.safetensors"
    assert weights.main(["convert", str(src), str(dst), "--arch", "resnet18"]) == 0
    assert "wrote 100 tensors" in capsys.readouterr().out
    assert _tree_equal(weights.load_variables(dst, "resnet18"), variables)
    assert "fc.bias" not in weights.read_state_dict(dst)
    assert weights.main(["inspect", str(dst)]) == 0
    assert "layer4.1.bn2.running_var" in capsys.readouterr().out
    assert weights.main(["convert", str(src), str(tmp_path / "e.npz"), "--arch", "efficientnet_b0"]) == 1
    err = capsys.readouterr().err
    assert "does not fit efficientnet_b0" in err and "is this file for efficientnet_b0?" in err
    assert not (tmp_path / "e.npz").exists()
    assert weights.main(["inspect", str(tmp_path / "absent.npz")]) == 1
    assert "absent.npz does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        weights.main(["--help"])
    assert re.search(r"Nothing\s+is\s+downloaded", capsys.readouterr().out)


# ------------------------------------------------------------------------------------------------
# Parity with torchvision: its outputs committed once (tests/fixtures/make_torchvision_fixture.py)
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def torchvision_fixture():
    meta = json.loads(FIXTURE.with_suffix(".json").read_text())
    with np.load(FIXTURE.with_suffix(".npz")) as archive:
        return meta, {name: archive[name] for name in archive.files}


@pytest.mark.parametrize("arch, suffix", [("resnet18", ".npz"), ("efficientnet_b0", ".safetensors")])
def test_outputs_match_torchvision(arch, suffix, torchvision_fixture, tmp_path):
    """torchvision's names, shapes and outputs: a file with its keys (regenerated from the
    fixture's seed) loads into our frozen-BN trunk, which gives torchvision's eval-mode outputs."""
    meta, outputs = torchvision_fixture
    keys = meta[arch]["keys"]
    assert meta[arch]["seed"] == SEEDS[arch]
    weights.write_state_dict(tmp_path / f"{arch}{suffix}", random_state(keys, SEEDS[arch]))
    variables = weights.load_variables(tmp_path / f"{arch}{suffix}", arch)
    trunk_params = {"resnet18": RESNET18_TRUNK_PARAMS, "efficientnet_b0": EFFICIENTNET_B0_FEATURES_PARAMS}[arch]
    assert count_params(variables["params"]) == trunk_params
    assert sum(int(np.prod(shape)) for name, shape in keys if "running" not in name) == trunk_params
    model = ResNet18(norm="frozen_bn") if arch == "resnet18" else EfficientNetB0(norm="frozen_bn")
    apply = jax.jit(model.apply)
    for hw in SIZES:
        ref = outputs[f"{arch}/{hw[0]}x{hw[1]}"]
        with jax.default_matmul_precision("highest"):  # no TF32 on GPU backends
            ours = np.asarray(apply(variables, normalize_imagenet(fixture_images(hw))))
        assert ours.shape == ref.shape
        err = _rel_err(ours, ref)
        assert err < 1e-4, f"{arch} at {hw}: relative error {err:.2e} against torchvision ({meta['versions']})"


def test_pth_checkpoint_wrappers(tmp_path):
    torch = pytest.importorskip("torch")
    weight = torch.arange(6, dtype=torch.bfloat16).reshape(2, 3)
    torch.save({"state_dict": {"module.conv1.weight": weight, "module.bn1.num_batches_tracked": torch.tensor(3)}, "epoch": 4}, tmp_path / "ckpt.pt")
    state = weights.read_state_dict(tmp_path / "ckpt.pt")
    assert sorted(state) == ["bn1.num_batches_tracked", "conv1.weight"]
    assert state["conv1.weight"].dtype == np.float32
    np.testing.assert_array_equal(state["conv1.weight"], np.arange(6, dtype=np.float32).reshape(2, 3))
    torch.save([weight], tmp_path / "list.pth")
    with pytest.raises(ValueError, match=r"list\.pth does not hold a state_dict"):
        weights.read_state_dict(tmp_path / "list.pth")
