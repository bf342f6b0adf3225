"""ResNet18 trunk (torchvision's structure without avgpool/fc), NHWC, Flax Linen.

Layout exactly torchvision's ``resnet18``; every spatial step is ``ceil(n / 2)``, so
``[B, H, W, 3] -> [B, ceil(H/32), ceil(W/32), 8w]`` (480x640 -> 15x20x512 at width 64). Module
names (``conv1``, ``norm1``, ``layer2_0/downsample_conv`` ...) mirror torchvision's; ``weights.py``
maps one onto the other.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from wavelet_jax.models import trunk_ops
from wavelet_jax.models.common import (check_image_input, check_norm, conv_init, make_conv, make_norm,
                                       normalize_imagenet, space_to_depth_conv7x7s2)

__all__ = ["BasicBlock", "ResNet18", "SpaceToDepthStem", "camera_features", "camera_trunks", "normalize_imagenet",
           "resnet18_output_shape", "shares_trunk"]

# Blocks per stage of ResNet18.
STAGE_BLOCKS = (2, 2, 2, 2)


def resnet18_output_shape(height: int, width: int, channels: int = 64) -> tuple[int, int, int]:
    """Feature-map shape ``(ceil(H/32), ceil(W/32), 8 * channels)`` of ``ResNet18(width=channels)``."""
    return math.ceil(height / 32), math.ceil(width / 32), 8 * channels


class BasicBlock(nn.Module):
    """torchvision's BasicBlock: two 3x3 convs with norms, identity or 1x1 conv shortcut:
    ``[B, H, W, C_in] -> [B, ceil(H/stride), ceil(W/stride), features]``."""

    features: int
    stride: int = 1
    norm: str = "group"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        y = make_conv(self.features, 3, self.stride, 1, self.dtype, "conv1")(x)
        y = make_norm(self.norm, self.features, self.dtype, "norm1")(y)
        y = nn.relu(y)
        y = make_conv(self.features, 3, 1, 1, self.dtype, "conv2")(y)
        y = make_norm(self.norm, self.features, self.dtype, "norm2")(y)
        shortcut = x
        if self.stride != 1 or x.shape[-1] != self.features:
            shortcut = make_conv(self.features, 1, self.stride, 0, self.dtype, "downsample_conv")(x)
            shortcut = make_norm(self.norm, self.features, self.dtype, "downsample_norm")(shortcut)
        return nn.relu(y + shortcut)


class SpaceToDepthStem(nn.Module):
    """conv1 (7x7/2, pad 3, no bias) computed by ``space_to_depth_conv7x7s2``; its one parameter is
    ``kernel [7, 7, C, features]``, exactly ``make_conv``'s."""

    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", conv_init, (7, 7, x.shape[-1], self.features), jnp.float32)
        return space_to_depth_conv7x7s2(x.astype(self.dtype), kernel.astype(self.dtype))


class ResNet18(nn.Module):
    """ResNet18 trunk: normalised images ``[B, H, W, 3]`` -> ``[B, ceil(H/32), ceil(W/32), 8 * width]``.

    ``width``: channels of conv1/layer1 (torchvision: 64); ``norm``: see ``wavelet_jax.models.common``;
    ``dtype``: compute and output dtype (parameters float32). uint8 input is rejected, so a forgotten
    ``normalize_imagenet`` cannot pass silently.
    """

    width: int = 64
    norm: str = "group"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        check_norm(self.norm, "ResNet18")
        if not isinstance(self.width, int) or self.width < 1:
            raise ValueError(f"ResNet18: width must be a positive int, got {self.width!r}")
        check_image_input(x, "ResNet18")
        x = SpaceToDepthStem(self.width, self.dtype, name="conv1")(x)
        x = make_norm(self.norm, self.width, self.dtype, "norm1")(x)
        x = nn.relu(x)
        x = trunk_ops.max_pool_3x3s2(x)
        for stage, blocks in enumerate(STAGE_BLOCKS):
            features = self.width * 2**stage
            for block in range(blocks):
                stride = 2 if stage > 0 and block == 0 else 1
                x = BasicBlock(features, stride, self.norm, self.dtype, name=f"layer{stage + 1}_{block}")(x)
        return x


def shares_trunk(cfg) -> bool:
    """Whether one ResNet18 runs over every camera: ``cfg.shared_backbone``, where None means
    ``num_cameras > 1`` (so one camera's trunk is ``backbones_0``, as with False)."""
    return cfg.num_cameras > 1 if cfg.shared_backbone is None else bool(cfg.shared_backbone)


def camera_trunks(cfg) -> dict[str, Any]:
    """The camera trunks of a model config (``PolicyConfig``, ``ACTConfig``), by attribute name:
    ``{"backbone": ResNet18}`` when ``shares_trunk(cfg)``, else ``{"backbones": [one per camera]}``."""
    make = lambda: ResNet18(width=cfg.backbone_width, norm=cfg.norm, dtype=cfg.compute_dtype)  # noqa: E731
    if shares_trunk(cfg):
        return {"backbone": make()}
    return {"backbones": [make() for _ in range(cfg.num_cameras)]}


def camera_features(model: nn.Module, images: jax.Array) -> jax.Array:
    """uint8 camera images ``[B, C, H, W, 3]`` -> trunk maps ``[B, C, h, w, F]`` through the trunks
    ``camera_trunks(model.cfg)`` set up on ``model``."""
    cfg = model.cfg
    b, c = images.shape[:2]
    x = normalize_imagenet(images, dtype=cfg.compute_dtype)
    if shares_trunk(cfg):
        feats = model.backbone(x.reshape((b * c,) + x.shape[2:]))
        feats = feats.reshape((b, c) + feats.shape[1:])
    else:
        feats = jnp.stack([model.backbones[i](x[:, i]) for i in range(c)], axis=1)
    if feats.shape[2:4] != cfg.feature_grid:
        raise ValueError(f"trunk map grid {feats.shape[2:4]} differs from the expected {cfg.feature_grid}")
    return feats
