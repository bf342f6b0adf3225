"""Shared model configuration (ml_collections) for every task config.

``model_config()`` is the paper's Wavelet Policy (Table "Key hyperparameters"; where the paper is
silent, the authors' public release or our choice, noted per field). ``tiny_model_config()`` is a
preset with small images and narrow networks for tests and smoke runs. The keys are exactly the
fields of ``wavelet_jax.models.policy.PolicyConfig``; build one with
``PolicyConfig.from_dict(config.model)``.

Task configs do ``from configs import common`` and ``config.model = common.model_config()``, then
override e.g. ``config.model.num_cameras``.
"""

from __future__ import annotations

import ml_collections


def model_config() -> ml_collections.ConfigDict:
    """Paper configuration: one camera, 480x640, H = 40, D = 14, S = 3 (18.2 M parameters)."""
    c = ml_collections.ConfigDict()
    # Observation / action sizes.
    c.image_size = (480, 640)  # (H, W) of camera images and backgrounds
    c.num_cameras = 1  # the paper's default is a single camera view
    c.qpos_dim = 14  # two arms x (6 joints + gripper)
    c.action_dim = 14  # D
    c.horizon = 40  # H, 2 s at 20 Hz
    # Wavelet transform along the horizon.
    c.levels = 3  # S -> subbands of 5, 5, 10, 20 steps
    c.wavelet = "haar"  # haar | bior1.1 | bior2.4 | rbio1.1 | sym5 | db5 | coif3
    # Visual trunk and tokens.
    c.backbone_width = 64  # ResNet18 (stride 32 -> 15x20x512)
    c.shared_backbone = False  # one trunk per camera (2-camera count nearer the paper's 25.31 M)
    c.norm = "group"  # group (from scratch) | frozen_bn (imported ImageNet weights)
    c.token_dim = 512  # 1x1 projection of the 728-channel [trunk; aux] map
    c.aux_pos_dim = 128  # aux map = 128 sine position + 32 camera + 56 qpos = 216 channels
    c.aux_cam_dim = 32
    c.aux_qpos_dim = 56
    c.num_tokens = 39  # L
    c.condense_kernel = 3  # 300 -> 39 token condensation as in the public release
    c.view_dim = 64  # d_v; 64 * N_c before the view projection
    # World Prior Memory.
    c.use_wpm = True
    c.memory_tokens = 8  # K (paper silent; our choice)
    c.memory_fused_dim = 128  # width of m_wp (paper silent; our choice)
    c.bg_width_mult = 1.0  # EfficientNet-B0
    c.bg_depth_mult = 1.0
    # Transformer (public release: d = 64, 16 heads, ff 2048, 4 encoder layers, post-norm, ReLU).
    c.d_model = 64
    c.num_heads = 16
    c.ff_dim = 2048
    c.enc_layers = 4
    c.dec_layers = 1  # per subband decoder ("lightweight"; our choice, matches the paper's size)
    c.dropout = 0.1
    # Ablations.
    c.use_wavelet = True
    c.use_se2md = True
    # Compute.
    c.dtype = "float32"  # bfloat16 on GPU; parameters stay float32
    c.remat = False  # rematerialise transformer layers
    c.scan_layers = True  # nn.scan over identical layers (one compiled body); False unrolls them
    return c


def tiny_model_config() -> ml_collections.ConfigDict:
    """Tiny preset: 64x64 images (2x2 trunk grid), narrow CNNs, d = 32, H = 16 (bands 2, 2, 4, 8)."""
    c = model_config()
    c.image_size = (64, 64)
    c.horizon = 16
    c.backbone_width = 8
    c.token_dim = 32
    c.aux_pos_dim = 16
    c.aux_cam_dim = 8
    c.aux_qpos_dim = 8
    c.num_tokens = 8
    c.view_dim = 16
    c.memory_tokens = 2
    c.memory_fused_dim = 32
    c.bg_width_mult = 0.25
    c.bg_depth_mult = 0.25
    c.d_model = 32
    c.num_heads = 4
    c.ff_dim = 64
    c.enc_layers = 1
    c.dec_layers = 1
    return c
