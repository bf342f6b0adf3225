"""EfficientNet-B0 (torchvision's ``efficientnet_b0().features`` + global average pool), NHWC, Flax Linen.

Layout exactly torchvision's (stem, seven MBConv stages with squeeze-excitation, 1x1 head to 1280,
mean over H, W -> ``[B, 1280]``). ``width_mult`` / ``depth_mult`` scale channels and block counts as
torchvision does, which gives tiny presets for tests (``width_mult=0.25, depth_mult=0.34`` -> 320).
Stochastic depth (torchvision's per-sample rule) and dropout (on the pooled features) are off by
default and act only with ``train=True``, with a ``"dropout"`` rng. ``weights.py`` maps the module
names onto torchvision's ``features.{s}.{i}.block.{j}``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from wavelet_jax.models.common import check_image_input, check_norm, make_conv, make_norm

__all__ = ["EfficientNetB0", "MBConv", "SqueezeExcitation", "efficientnet_b0_stages", "efficientnet_b0_features", "make_divisible"]


class StageConfig(NamedTuple):
    """One MBConv stage: expansion ratio, kernel, stride of its first block, channels, block count."""

    expand_ratio: int
    kernel: int
    stride: int
    in_channels: int
    out_channels: int
    blocks: int


# torchvision's efficientnet_b0 inverted-residual setting (before width/depth scaling).
B0_STAGES = (
    StageConfig(1, 3, 1, 32, 16, 1),
    StageConfig(6, 3, 2, 16, 24, 2),
    StageConfig(6, 5, 2, 24, 40, 2),
    StageConfig(6, 3, 2, 40, 80, 3),
    StageConfig(6, 5, 1, 80, 112, 3),
    StageConfig(6, 5, 2, 112, 192, 4),
    StageConfig(6, 3, 1, 192, 320, 1),
)


def make_divisible(value: float, divisor: int = 8) -> int:
    """Rounds a channel count to a multiple of ``divisor`` without losing more than 10% (torchvision's rule)."""
    rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
    if rounded < 0.9 * value:
        rounded += divisor
    return rounded


def efficientnet_b0_stages(width_mult: float = 1.0, depth_mult: float = 1.0) -> tuple[StageConfig, ...]:
    """The seven stages with channels and block counts scaled like torchvision's."""
    if width_mult <= 0 or depth_mult <= 0:
        raise ValueError(f"EfficientNetB0: width_mult and depth_mult must be positive, got {width_mult}, {depth_mult}")
    return tuple(s._replace(in_channels=make_divisible(s.in_channels * width_mult),
                            out_channels=make_divisible(s.out_channels * width_mult),
                            blocks=int(math.ceil(s.blocks * depth_mult))) for s in B0_STAGES)


def efficientnet_b0_features(width_mult: float = 1.0) -> int:
    """Width of the pooled output of ``EfficientNetB0(width_mult)`` (1280 at 1.0)."""
    return 4 * efficientnet_b0_stages(width_mult)[-1].out_channels


class SqueezeExcitation(nn.Module):
    """Channel gating: ``x * sigmoid(fc2(silu(fc1(mean_hw(x)))))``; ``[B, H, W, C] -> [B, H, W, C]``."""

    squeeze_channels: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        channels = x.shape[-1]
        s = jnp.mean(x, axis=(1, 2), keepdims=True)
        s = make_conv(self.squeeze_channels, 1, 1, 0, self.dtype, "fc1", use_bias=True)(s)
        s = nn.silu(s)
        s = make_conv(channels, 1, 1, 0, self.dtype, "fc2", use_bias=True)(s)
        return x * nn.sigmoid(s)


class MBConv(nn.Module):
    """Inverted-residual block with squeeze-excitation (torchvision's MBConv):
    ``[B, H, W, in_channels] -> [B, ceil(H/stride), ceil(W/stride), out_channels]``."""

    in_channels: int
    out_channels: int
    expand_ratio: int
    kernel: int
    stride: int
    stochastic_depth_prob: float = 0.0
    norm: str = "group"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        expanded = make_divisible(self.in_channels * self.expand_ratio)
        y = x
        if expanded != self.in_channels:
            y = make_conv(expanded, 1, 1, 0, self.dtype, "expand_conv")(y)
            y = nn.silu(make_norm(self.norm, expanded, self.dtype, "expand_norm")(y))
        pad = (self.kernel - 1) // 2
        y = make_conv(expanded, self.kernel, self.stride, pad, self.dtype, "dw_conv", groups=expanded)(y)
        y = nn.silu(make_norm(self.norm, expanded, self.dtype, "dw_norm")(y))
        y = SqueezeExcitation(max(1, self.in_channels // 4), self.dtype, name="se")(y)
        y = make_conv(self.out_channels, 1, 1, 0, self.dtype, "project_conv")(y)
        y = make_norm(self.norm, self.out_channels, self.dtype, "project_norm")(y)
        if self.stride == 1 and self.in_channels == self.out_channels:
            if train and self.stochastic_depth_prob > 0.0:
                survive = 1.0 - self.stochastic_depth_prob
                keep = jax.random.bernoulli(self.make_rng("dropout"), survive, (y.shape[0], 1, 1, 1))
                y = y * (keep.astype(y.dtype) / jnp.asarray(survive, y.dtype))
            y = y + x
        return y


class EfficientNetB0(nn.Module):
    """EfficientNet-B0 features + global average pool: normalised ``[B, H, W, 3]`` -> ``[B, F]``.

    ``F = efficientnet_b0_features(width_mult)``; ``pool=False`` returns the head's map
    ``[B, ceil(H/32), ceil(W/32), F]``. ``norm``: see ``wavelet_jax.models.common``; ``dtype``: compute
    and output dtype (parameters float32); ``stochastic_depth_prob`` (torchvision's maximum, 0.2 in
    its training) and ``dropout_rate`` (pooled features): 0 = off.
    """

    width_mult: float = 1.0
    depth_mult: float = 1.0
    norm: str = "group"
    dtype: Any = jnp.float32
    stochastic_depth_prob: float = 0.0
    dropout_rate: float = 0.0
    pool: bool = True

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        check_norm(self.norm, "EfficientNetB0")
        check_image_input(x, "EfficientNetB0")
        stages = efficientnet_b0_stages(self.width_mult, self.depth_mult)
        stem = stages[0].in_channels
        x = make_conv(stem, 3, 2, 1, self.dtype, "stem_conv")(x)
        x = nn.silu(make_norm(self.norm, stem, self.dtype, "stem_norm")(x))
        total_blocks = sum(s.blocks for s in stages)
        block_index = 0
        for stage_index, stage in enumerate(stages):
            for block in range(stage.blocks):
                x = MBConv(stage.in_channels if block == 0 else stage.out_channels, stage.out_channels,
                           stage.expand_ratio, stage.kernel, stage.stride if block == 0 else 1,
                           self.stochastic_depth_prob * block_index / total_blocks, self.norm, self.dtype,
                           name=f"stage{stage_index + 1}_{block}")(x, train)
                block_index += 1
        head = 4 * stages[-1].out_channels
        x = make_conv(head, 1, 1, 0, self.dtype, "head_conv")(x)
        x = nn.silu(make_norm(self.norm, head, self.dtype, "head_norm")(x))
        if not self.pool:
            return x
        x = jnp.mean(x, axis=(1, 2))
        if self.dropout_rate > 0.0:
            x = nn.Dropout(self.dropout_rate, deterministic=not train)(x)
        return x
