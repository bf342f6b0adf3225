"""Pieces shared by the CNN backbones: input normalisation, norm layers, initialisers, masks.

``norm=``: ``"group"`` (default, from scratch): GroupNorm with ``group_count`` groups (the largest
divisor of the channels at most 32); ``"frozen_bn"``: BatchNorm on its fixed running statistics
(``batch_stats``, eps 1e-5 as torchvision) for imported ImageNet weights, whose scale/bias stay in
``params`` (freeze them with ``with_frozen_norms`` / ``trainable_mask``). Both give the same
``params`` tree. Parameters are float32; ``dtype`` is the compute dtype; norm statistics are reduced
in float32.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util

from wavelet_jax.models import seed_conv, trunk_ops

NORM_KINDS = ("group", "frozen_bn")

# ImageNet channel statistics used by every torchvision classification model.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# torchvision's BatchNorm2d default; used for GroupNorm too so that the two norms agree on eps.
NORM_EPS = 1e-5

# torchvision initialises every backbone convolution with kaiming_normal_(mode="fan_out", relu gain).
conv_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def normalize_imagenet(images: jax.Array, dtype: Any = jnp.float32) -> jax.Array:
    """ImageNet input normalisation of uint8 or float images ``[..., 3]`` in [0, 255]:
    ``(images / 255 - mean) / std`` per RGB channel, computed in float32, returned as ``dtype``."""
    images = jnp.asarray(images)
    if images.ndim < 1 or images.shape[-1] != 3:
        raise ValueError(f"normalize_imagenet expects RGB images with a last axis of 3, got shape {images.shape}")
    if not (jnp.issubdtype(images.dtype, jnp.integer) or jnp.issubdtype(images.dtype, jnp.floating)):
        raise ValueError(f"normalize_imagenet expects uint8 or float images, got dtype {images.dtype}")
    x = images.astype(jnp.float32) / 255.0
    return ((x - jnp.asarray(IMAGENET_MEAN, jnp.float32)) / jnp.asarray(IMAGENET_STD, jnp.float32)).astype(dtype)


def check_norm(norm: str, where: str) -> None:
    """Raises a ValueError naming ``where`` if ``norm`` is not one of ``NORM_KINDS``."""
    if norm not in NORM_KINDS:
        raise ValueError(f"{where}: norm={norm!r} is not supported; expected one of {NORM_KINDS}")


def group_count(channels: int, max_groups: int = 32) -> int:
    """Largest divisor of ``channels`` that is <= ``max_groups`` (GroupNorm's group count)."""
    if channels < 1:
        raise ValueError(f"group_count: channels must be positive, got {channels}")
    return next(g for g in range(min(max_groups, channels), 0, -1) if channels % g == 0)


def make_norm(norm: str, channels: int, dtype: Any, name: str) -> nn.Module:
    """A norm layer over the last axis of an NHWC tensor with ``channels`` channels."""
    if norm == "group":
        return trunk_ops.GroupNorm(num_groups=group_count(channels), epsilon=NORM_EPS, dtype=dtype, name=name)
    if norm == "frozen_bn":
        return nn.BatchNorm(use_running_average=True, momentum=0.9, epsilon=NORM_EPS, dtype=dtype,
                            param_dtype=jnp.float32, name=name)
    raise ValueError(f"norm layer {name!r}: norm={norm!r} is not supported; expected one of {NORM_KINDS}")


def make_conv(features: int, kernel: int, stride: int, padding: int, dtype: Any, name: str, use_bias: bool = False,
              groups: int = 1) -> nn.Module:
    """A square convolution with PyTorch's symmetric explicit zero padding (XLA's "SAME" pads strided
    convolutions asymmetrically). ``groups = features`` is depthwise (kernel ``[k, k, 1, C]``); the
    convolution is ``seed_conv.conv_general_dilated``."""
    return nn.Conv(features, (kernel, kernel), (stride, stride), ((padding, padding), (padding, padding)),
                   use_bias=use_bias, feature_group_count=groups, dtype=dtype, param_dtype=jnp.float32,
                   kernel_init=conv_init, conv_general_dilated=seed_conv.conv_general_dilated, name=name)


def space_to_depth_conv7x7s2(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """ResNet's stem convolution (7x7, stride 2, zero padding 3) as a 4x4 stride-1 convolution.

    ``x [B, H, W, C]``, ``kernel [7, 7, C, F]`` -> ``[B, ceil(H/2), ceil(W/2), F]``, the sums of
    ``lax.conv_general_dilated(x, kernel, (2, 2), ((3, 3), (3, 3)))`` in another order: 2x2 pixel
    blocks of the padded input stacked as channels against the 8x8-padded kernel cut the same way
    (a 3-channel stride-2 convolution uses a GPU's tensor cores poorly).
    """
    b, h, w, c = x.shape
    kh, kw, kc, f = kernel.shape
    if (kh, kw) != (7, 7) or kc != c:
        raise ValueError(f"space_to_depth_conv7x7s2: kernel {tuple(kernel.shape)} is not [7, 7, {c}, F] for input {tuple(x.shape)}")
    # Pad 3 on each side (PyTorch's padding), plus one row/column where needed to make the size even.
    x = jnp.pad(x, ((0, 0), (3, 3 + h % 2), (3, 3 + w % 2), (0, 0)))
    hb, wb = x.shape[1] // 2, x.shape[2] // 2
    x = x.reshape(b, hb, 2, wb, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, hb, wb, 4 * c)
    k = jnp.pad(kernel, ((0, 1), (0, 1), (0, 0), (0, 0)))
    k = k.reshape(4, 2, 4, 2, c, f).transpose(0, 2, 1, 3, 4, 5).reshape(4, 4, 4 * c, f)
    extra = -(4 * c) % 8  # zero channels up to a multiple of 8 (12 -> 16 for RGB), as cuDNN's
    if extra:  # tensor-core kernels take them; it would otherwise pad the input itself every step
        x = jnp.pad(x, ((0, 0), (0, 0), (0, 0), (0, extra)))
        k = jnp.pad(k, ((0, 0), (0, 0), (0, extra), (0, 0)))
    return seed_conv.conv_general_dilated(x, k, (1, 1), ((0, 0), (0, 0)), dimension_numbers=("NHWC", "HWIO", "NHWC"))


def check_image_input(x: jax.Array, where: str) -> None:
    """Validates a backbone input: normalised float images ``[B, H, W, 3]``."""
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"{where}: expected normalised images [B, H, W, 3], got shape {tuple(x.shape)}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{where}: expected float images normalised with normalize_imagenet, got dtype {x.dtype}")


def count_params(params: Mapping[str, Any]) -> int:
    """Total number of scalar entries in a parameter pytree (arrays or ShapeDtypeStructs)."""
    return int(sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(params)))


def trainable_mask(variables: Mapping[str, Any]) -> dict:
    """Bool pytree shaped like ``variables["params"]``: False for the scale/bias of modules that also
    have ``batch_stats`` (frozen BatchNorm). Use it with ``optax.multi_transform`` (``with_frozen_norms``),
    not ``optax.masked``, which passes the raw gradient of masked-out leaves through."""
    params = variables["params"]
    stats = variables.get("batch_stats", {})
    frozen_modules = {path[:-1] for path in traverse_util.flatten_dict(dict(stats))}
    flat = traverse_util.flatten_dict(dict(params))
    return traverse_util.unflatten_dict({path: path[:-1] not in frozen_modules for path in flat})


def with_frozen_norms(tx: optax.GradientTransformation, variables: Mapping[str, Any]) -> optax.GradientTransformation:
    """``tx`` with zero updates (no weight decay either) for frozen-BatchNorm scale/bias, applied on
    ``variables["params"]``; ``variables`` holds ``params`` and ``batch_stats``."""
    labels = jax.tree.map(lambda trainable: "trainable" if trainable else "frozen", trainable_mask(variables))
    return optax.multi_transform({"trainable": tx, "frozen": optax.set_to_zero()}, labels)


# ---- shared by the model config dataclasses (PolicyConfig, ACTConfig) ---------------------------

COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}
BACKBONE_STRIDE = 32
# Fields of earlier model configs whose choices now have one form; a stored config that holds them loads.
REMOVED_KEYS = ("stem", "depthwise", "scan_layers")


class ModelConfigMixin:
    """Dict round trip, compute dtype, trunk grid and the common checks of a frozen config dataclass."""

    def _check_common(self, positive: tuple[str, ...]) -> None:
        """Makes ``image_size`` a tuple (lists come from JSON) and checks the fields every config has;
        each of ``positive`` must be >= 1."""
        name = type(self).__name__
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"{name}.image_size must be (height, width) > 0, got {self.image_size}")
        for field in positive:
            if int(getattr(self, field)) < 1:
                raise ValueError(f"{name}.{field} must be >= 1, got {getattr(self, field)}")
        if self.norm not in NORM_KINDS:
            raise ValueError(f"{name}.norm {self.norm!r} is not one of {NORM_KINDS}")
        if self.dtype not in COMPUTE_DTYPES:
            raise ValueError(f"{name}.dtype {self.dtype!r} is not one of {tuple(COMPUTE_DTYPES)}")
        if self.d_model % self.num_heads:
            raise ValueError(f"{name}.d_model {self.d_model} is not divisible by num_heads {self.num_heads}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"{name}.dropout {self.dropout} must be in [0, 1)")

    def check_images(self, x, what: str) -> None:
        """``x`` must be ``[B, num_cameras, H, W, 3]`` at this config's image size."""
        shape = tuple(x.shape)
        h, w = self.image_size
        name = type(self).__name__
        if len(shape) != 5:
            raise ValueError(f"{what} must have shape [B, C, H, W, 3] = [B, {self.num_cameras}, {h}, {w}, 3], got {shape}")
        if shape[1] != self.num_cameras:
            raise ValueError(f"{what} has {shape[1]} cameras (shape {shape}); {name} expects num_cameras = {self.num_cameras}")
        if shape[2:4] != (h, w):
            raise ValueError(f"{what} image size {shape[2]}x{shape[3]} (shape {shape}) does not match {name}.image_size {h}x{w}")
        if shape[4] != 3:
            raise ValueError(f"{what} must have 3 colour channels last, got shape {shape}")

    def check_qpos(self, qpos, batch: int) -> None:
        """``qpos`` must be ``[batch, qpos_dim]``."""
        if tuple(qpos.shape) != (batch, self.qpos_dim):
            raise ValueError(f"qpos has shape {tuple(qpos.shape)}; expected [B, qpos_dim] = [{batch}, {self.qpos_dim}]")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        """Build from a mapping (e.g. an ml_collections ``ConfigDict``); unknown keys raise, except
        ``REMOVED_KEYS`` (an older workdir's stored config), which are dropped."""
        d = dict(d.to_dict() if hasattr(d, "to_dict") else d)
        for key in REMOVED_KEYS:
            d.pop(key, None)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{cls.__name__}.from_dict: unknown keys {unknown}; known keys: {sorted(known)}")
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["image_size"] = list(self.image_size)
        return d

    @property
    def compute_dtype(self):
        return COMPUTE_DTYPES[self.dtype]

    @property
    def feature_grid(self) -> tuple[int, int]:
        """(h, w) of the trunk map: ceil(H / 32), ceil(W / 32) (15 x 20 at 480 x 640)."""
        return tuple(math.ceil(s / BACKBONE_STRIDE) for s in self.image_size)
