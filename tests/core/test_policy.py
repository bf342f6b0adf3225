"""The Wavelet Policy model: size, entry points, training, ablations, input checks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs import common
from wavelet_jax import losses
from wavelet_jax.models import policy as P
from wavelet_jax.models.policy import PolicyConfig, WaveletPolicy
from wavelet_jax.models.resnet import shares_trunk
from wavelet_jax.summary import abstract_variables, count_params

PAPER_1CAM = 18.20e6
PAPER_2CAM = 25.31e6


# ------------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------------


def test_config_dict_keys_are_policy_config_fields():
    fields = {f.name for f in dataclasses.fields(PolicyConfig)}
    for cfg_dict in (common.model_config(), common.tiny_model_config()):
        assert set(cfg_dict.keys()) == fields
    # The paper preset and the dataclass defaults agree value by value.
    assert PolicyConfig.from_dict(common.model_config()) == PolicyConfig()
    cfg = PolicyConfig.from_dict(common.tiny_model_config())
    assert hash(cfg) == hash(PolicyConfig.from_dict(cfg.to_dict()))
    with pytest.raises(ValueError, match="unknown keys.*'widht'"):
        PolicyConfig.from_dict({"widht": 3})


def test_stored_config_with_removed_keys_loads():
    """An older workdir's config.json still names stem / depthwise / scan_layers: they are dropped."""
    stored = dict(PolicyConfig(num_cameras=2, shared_backbone=False).to_dict(), stem="space_to_depth",
                  depthwise="shift", scan_layers=False)
    assert PolicyConfig.from_dict(stored) == PolicyConfig(num_cameras=2, shared_backbone=False)
    with pytest.raises(ValueError, match=r"unknown keys \['stems'\]"):
        PolicyConfig.from_dict(dict(stored, stems="conv"))


@pytest.mark.parametrize(
    "override,match",
    [
        ({"horizon": 36}, r"horizon H = 36 is not divisible by 2\*\*S = 8"),
        ({"wavelet": "db7"}, "wavelet 'db7'"),
        ({"norm": "batch"}, "norm 'batch'"),
        ({"dtype": "int8"}, "dtype 'int8'"),
        ({"num_heads": 5}, "not divisible by num_heads 5"),
        ({"condense_kernel": 0}, "15x20 trunk positions of a 480x640 image as tokens, so num_tokens must be 300, got 39"),
        ({"condense_kernel": -1}, "condense_kernel must be >= 1"),
        ({"shared_backbone": "false"}, "shared_backbone must be True, False or None, got 'false'"),
    ],
)
def test_bad_config_raises(override, match):
    with pytest.raises(ValueError, match=match):
        PolicyConfig(**override)


# ------------------------------------------------------------------------------------------------
# Size of the paper configuration (abstract: nothing is allocated)
# ------------------------------------------------------------------------------------------------


def test_paper_parameter_count():
    one_vars = abstract_variables(PolicyConfig())["params"]
    one = count_params(one_vars)
    two_vars = abstract_variables(PolicyConfig(num_cameras=2))["params"]
    two = count_params(two_vars)
    per_camera = count_params(abstract_variables(PolicyConfig(num_cameras=2, shared_backbone=False))["params"])
    print(f"\nparameters: 1 camera {one / 1e6:.2f} M (paper 18.20 M), 2 cameras {two / 1e6:.2f} M (paper 25.31 M; "
          f"{per_camera / 1e6:.2f} M with one ResNet18 per camera)")
    assert abs(one - PAPER_1CAM) < 0.05e6
    # One camera keeps the tree of earlier runs: its trunk is backbones_0, and shared_backbone=False (the
    # earlier default) is the same config.
    assert "backbones_0" in one_vars and "backbone" not in one_vars
    assert PolicyConfig(shared_backbone=False) == PolicyConfig()
    assert "backbone" in abstract_variables(PolicyConfig(shared_backbone=True))["params"]
    # Two cameras share the ResNet18, tokenizer and EfficientNet-B0: only the camera embedding, the
    # view projection (64 more inputs) and W_f (1280 more inputs) grow.
    assert "backbone" in two_vars and "backbones_0" not in two_vars
    cfg = PolicyConfig()
    grown = cfg.aux_cam_dim + cfg.view_dim * cfg.d_model + 1280 * cfg.memory_fused_dim
    assert two - one == grown
    # The paper's 25.31 M lies between: above this structure, below any with a second ResNet18.
    resnet = count_params(one_vars["backbones_0"])
    assert two < PAPER_2CAM < one + resnet
    assert per_camera == two + resnet


def test_paper_data_flow_shapes():
    cfg = PolicyConfig()
    model = WaveletPolicy(cfg)
    images = jax.ShapeDtypeStruct((1, 1, 480, 640, 3), jnp.uint8)
    qpos = jax.ShapeDtypeStruct((1, 14), jnp.float32)
    variables = abstract_variables(cfg)
    out, state = jax.eval_shape(
        lambda v, i, q: model.apply(v, i, q, i, mutable=["intermediates"]), variables, images, qpos
    )
    inter = state["intermediates"]
    assert out.shape == (1, 40, 14) and out.dtype == jnp.float32
    assert inter["trunk_map"][0].shape == (1, 1, 15, 20, 512)
    assert inter["aux_map"][0].shape == (1, 1, 15, 20, 216)
    assert inter["tokenizer"]["fused_map"][0].shape == (1, 15, 20, 512)
    assert inter["X_t"][0].shape == (1, 39, 64)
    assert inter["M_wp"][0].shape == (1, cfg.memory_tokens, 64)
    assert inter["H_t"][0].shape == (1, cfg.memory_tokens + 39, 64)
    assert inter["Z"][0].shape == (1, 40, 64)
    assert [s.shape[1] for s in inter["subbands"][0]] == [5, 5, 10, 20]
    # The background encoder is where the WPA loss looks for it.
    assert "background_encoder" in variables["params"]["world_memory"]


def test_qpos_token_adds_one_encoder_token_that_carries_the_robot_state(tiny_cfg, helpers):
    cfg = dataclasses.replace(tiny_cfg, qpos_token=True, dropout=0.0)
    model = WaveletPolicy(cfg)
    b = helpers.make_inputs(cfg, batch=2, seed=5)
    variables = helpers.host_variables(model, b["images"], b["qpos"], b["background"])
    run = helpers.fast_jit(lambda v, q: model.apply(v, b["images"], q, b["background"], mutable=["intermediates"]))
    out, state = run(variables, b["qpos"])
    assert state["intermediates"]["H_t"][0].shape == (2, cfg.memory_tokens + 1 + cfg.num_tokens, cfg.d_model)
    # With the aux map's robot-state channels zeroed, the qpos still reaches the actions through
    # the token, and only through it.
    params = jax.tree.map(lambda x: x, variables["params"])
    aux = params["auxiliary"]
    aux_q = [k for k in aux if "qpos" in k]
    assert aux_q, sorted(aux)
    for k in aux_q:
        aux[k] = jax.tree.map(jnp.zeros_like, aux[k])
    v2 = {**variables, "params": params}
    a1, _ = run(v2, b["qpos"])
    a2, _ = run(v2, b["qpos"] + 1.0)
    assert float(jnp.abs(a1 - a2).max()) > 1e-4
    params["qpos_proj"] = jax.tree.map(jnp.zeros_like, params["qpos_proj"])
    a1, _ = run(v2, b["qpos"])
    a2, _ = run(v2, b["qpos"] + 1.0)
    np.testing.assert_allclose(np.asarray(a1), np.asarray(a2), rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------------
# Entry points: the per-step path never touches the background encoder
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_fns(tiny_cfg, helpers):
    """Jitted entry points of the tiny model, compiled once for this module."""
    model = WaveletPolicy(tiny_cfg)
    jit = helpers.fast_jit
    return {
        "model": model,
        "jit": jit,
        "encode_world": jit(lambda v, bg: model.apply(v, bg, method="encode_world")),
        "act": jit(lambda v, i, q, m: model.apply(v, i, q, m, method="act")),
        "forward": jit(lambda v, i, q, bg: model.apply(v, i, q, bg)),
    }


def _without_world_memory(variables):
    params = dict(variables["params"])
    del params["world_memory"]  # background encoder, W_f and W_m all absent
    return {"params": params}


def test_act_runs_without_world_memory_params(tiny_cfg, tiny_batch, tiny_variables, tiny_fns):
    b = tiny_batch
    memory = tiny_fns["encode_world"](tiny_variables, b["background"])
    assert memory.shape == (2, tiny_cfg.memory_tokens, tiny_cfg.d_model)
    act_vars = _without_world_memory(tiny_variables)
    actions = tiny_fns["act"](act_vars, b["images"], b["qpos"], memory)
    assert actions.shape == (2, tiny_cfg.horizon, tiny_cfg.action_dim)
    full = tiny_fns["forward"](tiny_variables, b["images"], b["qpos"], b["background"])
    np.testing.assert_allclose(actions, full, rtol=1e-5, atol=1e-5)
    # The memory matters: another one changes the actions.
    other = tiny_fns["act"](act_vars, b["images"], b["qpos"], memory + 1.0)
    assert np.abs(np.asarray(other - actions)).max() > 1e-4


def test_per_step_loss_gives_background_encoder_zero_gradient(tiny_cfg, tiny_batch, tiny_variables, tiny_fns):
    model = tiny_fns["model"]
    b = tiny_batch
    params = tiny_variables["params"]
    memory = tiny_fns["encode_world"](tiny_variables, b["background"])

    # Differentiate the per-step loss with respect to the world-memory parameters (and, as a
    # control, the action head); everything else is held fixed.
    def step_loss(sub):
        pred = model.apply({"params": {**params, **sub}}, b["images"], b["qpos"], memory, method="act")
        return losses.masked_l1(pred, b["actions"], b["is_pad"])

    sub = {"world_memory": params["world_memory"], "action_head": params["action_head"]}
    g = tiny_fns["jit"](jax.grad(step_loss))(sub)
    norm = lambda t: float(sum(jnp.sum(jnp.abs(x)) for x in jax.tree.leaves(t)))  # noqa: E731
    assert norm(g["world_memory"]["background_encoder"]) == 0.0
    assert norm(g["world_memory"]) == 0.0
    assert norm(g["action_head"]) > 0


# ------------------------------------------------------------------------------------------------
# Training on a fixed batch
# ------------------------------------------------------------------------------------------------


def test_tiny_model_trains_on_fixed_batch(tiny_cfg, tiny_batch, tiny_variables, tiny_fns, helpers):
    # Dropout off for this test: with it, 30 steps on 2 samples stay near the batch mean (dropout
    # runs in the variant tests). Eval uses the shared deterministic forward (same parameters).
    model = WaveletPolicy(dataclasses.replace(tiny_cfg, dropout=0.0))
    b = tiny_batch
    params = tiny_variables["params"]
    bg_init = losses.background_params(params)
    # One flat parameter vector for the optimiser: the same AdamW, far fewer ops to compile.
    tx = optax.flatten(optax.adamw(3e-3, weight_decay=1e-4))
    opt_state = tx.init(params)

    def loss_fn(p, key):
        pred = model.apply({"params": p}, b["images"], b["qpos"], b["background"], train=True, rngs={"dropout": key})
        return losses.policy_loss(pred, b["actions"], b["is_pad"], p, bg_init)

    @tiny_fns["jit"]
    def step(p, s, key):
        (_, metrics), g = jax.value_and_grad(loss_fn, has_aux=True)(p, key)
        updates, s = tx.update(g, s, p)
        return optax.apply_updates(p, updates), s, metrics

    def eval_loss(p):  # deterministic (no dropout) L1 on the batch, through the shared forward
        pred = tiny_fns["forward"]({"params": p}, b["images"], b["qpos"], b["background"])
        return float(losses.masked_l1(pred, b["actions"], b["is_pad"]))

    initial = eval_loss(params)
    key = helpers.init_key(1)
    for i in range(30):
        params, opt_state, metrics = step(params, opt_state, jax.random.fold_in(key, i))
        assert np.isfinite(float(metrics["loss"]))
    final = eval_loss(params)
    print(f"\ntiny training: L1 {initial:.4f} -> {final:.4f}, r_bg {float(metrics['r_bg']):.4f}")
    assert final < 0.5 * initial
    # The full forward trains the background encoder too (its drift enters the WPA term).
    assert float(metrics["r_bg"]) > 0


# ------------------------------------------------------------------------------------------------
# Ablations and variants: each builds and runs (host-filled weights, training-mode forward pass)
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "override",
    [
        {"use_wavelet": False},
        {"use_se2md": False, "wavelet": "coif3"},
        {"use_wpm": False, "wavelet": "db5"},
        {"wavelet": "sym5", "norm": "frozen_bn"},
        {"wavelet": "bior2.4", "levels": 2, "num_cameras": 2},  # one trunk for both cameras
        {"shared_backbone": False, "num_cameras": 2},  # one trunk per camera
        {"condense_kernel": 0, "num_tokens": 4},  # no condensation: the 2x2 trunk positions are the tokens
        {"qpos_token": True},  # the robot state also as one encoder token
        {"query_pos_every_layer": True},  # decoder positions in every decoder layer (DETR style)
        {"query_pos_every_layer": True, "use_wavelet": False},
        {"query_pos_every_layer": True, "use_se2md": False},
        {"query_residual": False},  # Z = LayerNorm(CrossAttn(Q, H_t)), no residual from Q
    ],
    ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()),
)
def test_variants_run(tiny_cfg, helpers, override):
    cfg = dataclasses.replace(tiny_cfg, **override)
    model = WaveletPolicy(cfg)
    b = helpers.make_inputs(cfg, batch=2, seed=3)
    variables = helpers.host_variables(model, b["images"], b["qpos"], b["background"])
    params = variables["params"]
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(params))
    if not cfg.use_wpm:
        assert "world_memory" not in params
    if not cfg.use_wavelet:
        assert "decoder" in params and not any(k.startswith("se2md") for k in params)
    if not cfg.use_se2md:
        assert "shared_decoder" in params and not any(k.startswith("se2md") for k in params)
    if shares_trunk(cfg):
        assert "backbone" in params and "backbones_0" not in params
    else:
        assert [k for k in params if k.startswith("backbone")] == [f"backbones_{i}" for i in range(cfg.num_cameras)]
    if cfg.norm == "frozen_bn":
        assert "batch_stats" in variables
    assert ("condense" in params["tokenizer"]) == (cfg.condense_kernel > 0)
    assert ("qpos_proj" in params) == cfg.qpos_token
    assert params["encoder"]["layers"]["ff"]["linear1"]["kernel"].shape[0] == cfg.enc_layers
    # Training mode (dropout on), so each variant's dropout paths run too.
    @helpers.fast_jit
    def run(v, bg, i, q, key):
        rngs = {"dropout": key}
        memory = model.apply(v, bg, train=True, rngs=rngs, method="encode_world")
        return memory, model.apply(v, i, q, memory, train=True, rngs=rngs, method="act")

    memory, actions = run(variables, b["background"], b["images"], b["qpos"], helpers.init_key(0))
    _, actions_other_key = run(variables, b["background"], b["images"], b["qpos"], helpers.init_key(1))
    assert np.abs(np.asarray(actions - actions_other_key)).max() > 0  # dropout is active
    assert actions.shape == (2, cfg.horizon, cfg.action_dim) and actions.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(actions)))
    assert memory.shape == (2, cfg.memory_tokens if cfg.use_wpm else 0, cfg.d_model)


def test_bfloat16_compute_keeps_float32_params(tiny_cfg):
    cfg = dataclasses.replace(tiny_cfg, dtype="bfloat16")
    model = WaveletPolicy(cfg)
    variables = abstract_variables(cfg)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(variables))
    images = jax.ShapeDtypeStruct((2, 1, 64, 64, 3), jnp.uint8)
    qpos = jax.ShapeDtypeStruct((2, 14), jnp.float32)
    out, state = jax.eval_shape(lambda v, i, q: model.apply(v, i, q, i, mutable=["intermediates"]), variables, images, qpos)
    assert out.dtype == jnp.float32  # actions are returned in float32
    inter = state["intermediates"]
    assert inter["X_t"][0].dtype == jnp.bfloat16 and inter["H_t"][0].dtype == jnp.bfloat16


def test_remat_grad_and_no_wpm_without_backgrounds_trace(tiny_cfg):
    images = jax.ShapeDtypeStruct((2, 1, 64, 64, 3), jnp.uint8)
    qpos = jax.ShapeDtypeStruct((2, 14), jnp.float32)
    cfg = dataclasses.replace(tiny_cfg, remat=True)
    model = WaveletPolicy(cfg)
    v = abstract_variables(cfg)

    def loss(v, i, q):
        return model.apply(v, i, q, i, train=True, rngs={"dropout": jax.random.key(1)}).sum()

    g = jax.eval_shape(jax.grad(loss), v, images, qpos)
    assert jax.tree.structure(g) == jax.tree.structure(v)
    # Without WPM the training forward needs no backgrounds; with WPM it does.
    cfg = dataclasses.replace(tiny_cfg, use_wpm=False)
    model = WaveletPolicy(cfg)
    v = abstract_variables(cfg)
    assert jax.eval_shape(lambda v, i, q: model.apply(v, i, q), v, images, qpos).shape == (2, 16, 14)
    model = WaveletPolicy(tiny_cfg)
    with pytest.raises(ValueError, match="backgrounds is None"):
        jax.eval_shape(lambda v, i, q: model.apply(v, i, q), abstract_variables(tiny_cfg), images, qpos)


# ------------------------------------------------------------------------------------------------
# Bad inputs
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def abstract_tiny(tiny_cfg):
    return abstract_variables(tiny_cfg)


def _sds(shape, dtype=jnp.uint8):
    return jax.ShapeDtypeStruct(shape, dtype)


@pytest.mark.parametrize(
    "images,qpos,match",
    [
        ((2, 1, 48, 64, 3), (2, 14), r"image size 48x64 .* PolicyConfig.image_size 64x64"),
        ((2, 2, 64, 64, 3), (2, 14), r"2 cameras .* num_cameras = 1"),
        ((2, 64, 64, 3), (2, 14), r"\[B, C, H, W, 3\]"),
        ((2, 1, 64, 64, 3), (2, 12), r"qpos has shape \(2, 12\); expected \[B, qpos_dim\] = \[2, 14\]"),
    ],
)
def test_bad_inputs_raise(tiny_cfg, abstract_tiny, images, qpos, match):
    model = WaveletPolicy(tiny_cfg)
    mem = _sds((2, tiny_cfg.memory_tokens, tiny_cfg.d_model), jnp.float32)
    with pytest.raises(ValueError, match=match):
        jax.eval_shape(lambda v, i, q, m: model.apply(v, i, q, m, method="act"),
                       abstract_tiny, _sds(images), _sds(qpos, jnp.float32), mem)


def test_bad_memory_and_backgrounds_raise(tiny_cfg, abstract_tiny):
    model = WaveletPolicy(tiny_cfg)
    img, q = _sds((2, 1, 64, 64, 3)), _sds((2, 14), jnp.float32)
    with pytest.raises(ValueError, match=r"memory has shape \(2, 3, 32\); expected \[B, K, d\] = \[2, 2, 32\]"):
        jax.eval_shape(lambda v, i, q, m: model.apply(v, i, q, m, method="act"),
                       abstract_tiny, img, q, _sds((2, 3, 32), jnp.float32))
    with pytest.raises(ValueError, match="memory is None"):
        jax.eval_shape(lambda v, i, q: model.apply(v, i, q, None, method="act"), abstract_tiny, img, q)
    with pytest.raises(ValueError, match=r"backgrounds image size 32x64"):
        jax.eval_shape(lambda v, b: model.apply(v, b, method="encode_world"), abstract_tiny, _sds((2, 1, 32, 64, 3)))


def test_with_pretrained_backbones_places_weights(tiny_cfg, helpers):
    from wavelet_jax.models.efficientnet import EfficientNetB0
    from wavelet_jax.models.resnet import ResNet18

    cfg = dataclasses.replace(tiny_cfg, norm="frozen_bn", num_cameras=2, shared_backbone=False)
    model = WaveletPolicy(cfg)
    b = helpers.make_inputs(cfg, batch=1)
    variables = helpers.host_variables(model, b["images"], b["qpos"], b["background"], seed=0)
    x = jnp.zeros((1, 64, 64, 3))
    resnet = helpers.host_variables(ResNet18(width=cfg.backbone_width, norm="frozen_bn"), x, seed=1)
    effnet = helpers.host_variables(
        EfficientNetB0(width_mult=cfg.bg_width_mult, depth_mult=cfg.bg_depth_mult, norm="frozen_bn"), x, seed=2)
    new = P.with_pretrained_backbones(variables, cfg, resnet18=resnet, efficientnet_b0=effnet)
    for cam in ("backbones_0", "backbones_1"):
        for col in ("params", "batch_stats"):
            for a, r in zip(jax.tree.leaves(new[col][cam]), jax.tree.leaves(resnet[col])):
                np.testing.assert_array_equal(a, r)
    bg = new["params"]["world_memory"]["background_encoder"]
    for a, r in zip(jax.tree.leaves(bg), jax.tree.leaves(effnet["params"])):
        np.testing.assert_array_equal(a, r)
    np.testing.assert_array_equal(new["params"]["action_head"]["kernel"], variables["params"]["action_head"]["kernel"])
    wrong = helpers.host_variables(ResNet18(width=16, norm="frozen_bn"), x)
    with pytest.raises(ValueError, match=r"(params|batch_stats)/backbones_0"):
        P.with_pretrained_backbones(variables, cfg, resnet18=wrong)


# ------------------------------------------------------------------------------------------------
# Summary CLI
# ------------------------------------------------------------------------------------------------


def test_summary_counts_match_real_init(tiny_cfg, tiny_variables, tmp_path, capsys):
    from wavelet_jax import summary

    s = summary.summarize(tiny_cfg)
    assert s["total_params"] == count_params(tiny_variables["params"])
    assert sum(n for name, n in s["modules"] if "/" not in name) == s["total_params"]
    out = tmp_path / "summary.json"
    assert summary.main(["--preset", "tiny", "--cameras", "2", "--image", "64x96", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "backbone " in printed and "backbones_0" not in printed and "actions" in printed
    import json

    written = json.loads(out.read_text())["config"]
    assert written["num_cameras"] == 2 and tuple(written["image_size"]) == (64, 96)
    with pytest.raises(SystemExit):
        summary.main(["--set", "horizon=36"])
    with pytest.raises(SystemExit):
        summary.main(["--image", "64"])
    assert "--image '64': expected HxW" in capsys.readouterr().err


def test_distinct_backgrounds_give_the_same_loss_and_gradient(tiny_cfg, tiny_variables, helpers):
    # A batch whose samples share one background (a simulated task: one object-free scene) may pass
    # it once with background_index: same loss, same gradient as the image repeated per sample.
    model = WaveletPolicy(dataclasses.replace(tiny_cfg, dropout=0.0))
    b = helpers.make_inputs(tiny_cfg, batch=3, seed=4)
    params = tiny_variables["params"]
    shared = jnp.asarray(b["background"][:2])  # two distinct images
    index = jnp.asarray([1, 0, 1], jnp.int32)

    def loss(p, backgrounds, background_index=None):
        pred = model.apply({"params": p}, b["images"], b["qpos"], backgrounds, background_index=background_index)
        return losses.masked_l1(pred, b["actions"], b["is_pad"])

    want_l, want_g = helpers.fast_jit(jax.value_and_grad(loss))(params, shared[index])
    got_l, got_g = helpers.fast_jit(jax.value_and_grad(loss))(params, shared, index)
    np.testing.assert_allclose(float(got_l), float(want_l), rtol=1e-6)
    bg_grads = jax.tree.leaves(got_g["world_memory"])
    assert any(float(jnp.abs(g).max()) > 0 for g in bg_grads)  # the background encoder is trained
    jax.tree.map(lambda g, w: np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-4, atol=1e-6),
                 got_g, want_g)
