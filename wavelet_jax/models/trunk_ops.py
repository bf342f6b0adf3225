"""The CNN trunks' memory-bound layers: GroupNorm with its gradient written out, and ResNet18's max-pool.

Both compute Flax's functions with Flax's parameters (``flax.linen.GroupNorm``,
``flax.linen.max_pool``) in fewer passes over full-resolution feature maps:

* ``group_norm``: per-channel sums of ``x`` and ``x**2`` over the pixels, added up per group on
  ``[B, C]``; float32 statistics, ``var = E[x^2] - E[x]^2`` clipped at 0. The gradient takes one
  reduction pass (sums of ``dy`` and ``dy * (x - mean)``) and one element-wise pass for ``dx``.
* ``max_pool_3x3s2``: the maximum of the nine strided slices, recording the first winner (the
  element XLA's select-and-scatter picks); the gradient is built per 2x2 phase of the input
  (``_pool_backward``) and equals XLA's up to the summation order of shared winners.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["GroupNorm", "group_norm", "max_pool_3x3s2"]


def _layout(x: jax.Array, groups: int):
    """``x [B, ..., C]``'s GroupNorm geometry: channels per group, the pixel axes, the elements
    per group, and the shape that broadcasts a ``[B, C]`` array over the pixels."""
    c = x.shape[-1]
    if c % groups:
        raise ValueError(f"group_norm: {groups} groups do not divide {c} channels")
    size = c // groups
    pixel_axes = tuple(range(1, x.ndim - 1))
    return size, pixel_axes, math.prod(x.shape[1:-1]) * size, (x.shape[0],) + (1,) * len(pixel_axes) + (c,)


def _group_stats(xf: jax.Array, groups: int, eps: float):
    """Per-sample group statistics of ``xf [B, ..., C]`` (float32): ``mean``, ``rstd`` ``[B, C]`` (each
    channel given its group's value) and ``varies [B, C]``: whether the variance was above the
    clip at 0 (where it is not, the variance is a constant and passes no gradient)."""
    b = xf.shape[0]
    size, pixel_axes, count, _ = _layout(xf, groups)
    s1 = jnp.sum(xf, axis=pixel_axes).reshape(b, groups, size).sum(-1)
    s2 = jnp.sum(xf * xf, axis=pixel_axes).reshape(b, groups, size).sum(-1)
    mean = s1 / count
    raw = s2 / count - mean * mean
    rstd = lax.rsqrt(jnp.maximum(0.0, raw) + eps)
    per_channel = lambda a: jnp.repeat(a, size, axis=-1)  # noqa: E731
    return per_channel(mean), per_channel(rstd), per_channel(raw > 0.0)


def group_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, groups: int, eps: float, dtype: Any) -> jax.Array:
    """GroupNorm of ``x [B, ..., C]`` over all axes but the batch, ``groups`` groups of channels:
    ``(x - mean) * rsqrt(var + eps) * scale + bias`` cast to ``dtype``, with the written gradient."""
    return _group_norm_for(groups, float(eps), jnp.dtype(dtype))(x, scale, bias)


@functools.lru_cache(maxsize=None)
def _group_norm_for(groups: int, eps: float, dtype):
    def forward(x, scale, bias):
        xf = x.astype(jnp.float32)
        mean, rstd, varies = _group_stats(xf, groups, eps)
        shape = _layout(x, groups)[3]
        mul = rstd * scale.astype(jnp.float32)
        y = (xf - mean.reshape(shape)) * mul.reshape(shape) + bias.astype(jnp.float32)
        return y.astype(dtype), (x, scale, bias, mean, rstd, varies)

    @jax.custom_vjp
    def norm(x, scale, bias):
        return forward(x, scale, bias)[0]

    def backward(res, ct):
        x, scale, bias, mean, rstd, varies = res  # bias for its dtype only
        b = x.shape[0]
        size, pixel_axes, count, shape = _layout(x, groups)
        g = ct.astype(jnp.float32)
        centred = x.astype(jnp.float32) - mean.reshape(shape)
        # The one pass over the map: per sample and channel, sum(dy) and sum(dy * (x - mean)).
        sum_g = jnp.sum(g, axis=pixel_axes)
        sum_gxhat = rstd * jnp.sum(g * centred, axis=pixel_axes)  # sum(dy * x_hat)
        sf = scale.astype(jnp.float32)
        group_mean = lambda a: jnp.repeat(a.reshape(b, groups, size).sum(-1) / count, size, axis=-1)  # noqa: E731
        m1 = group_mean(sf * sum_g)  # mean over the group of d x_hat
        m2 = jnp.where(varies, group_mean(sf * sum_gxhat), 0.0)  # mean of d x_hat * x_hat
        # dx = rstd * (d x_hat - m1 - x_hat * m2), d x_hat = dy * scale, x_hat = (x - mean) * rstd.
        k1 = (rstd * sf).reshape(shape)
        k2 = (rstd * rstd * m2).reshape(shape)
        k3 = (rstd * m1).reshape(shape)
        dx = (k1 * g - k2 * centred - k3).astype(x.dtype)
        return dx, jnp.sum(sum_gxhat, axis=0).astype(scale.dtype), jnp.sum(sum_g, axis=0).astype(bias.dtype)

    norm.defvjp(forward, backward)
    return norm


class GroupNorm(nn.Module):
    """``group_norm`` as a layer with ``flax.linen.GroupNorm``'s parameters (``scale``, ``bias``
    ``[C]``, initialised to ones and zeros)."""

    num_groups: int
    epsilon: float
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        channels = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (channels,), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (channels,), self.param_dtype)
        return group_norm(x, scale, bias, self.num_groups, self.epsilon, self.dtype)


def _pool_taps(x: jax.Array):
    """The nine strided slices of the -inf padded input, in row-major window order."""
    b, h, w, c = x.shape
    ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1  # ceil(n / 2): window 3, stride 2, pad 1
    xp = lax.pad(x, jnp.array(-jnp.inf, x.dtype), ((0, 0, 0), (1, 1, 0), (1, 1, 0), (0, 0, 0)))
    return [
        lax.slice(xp, (0, i, j, 0), (b, i + 2 * (ho - 1) + 1, j + 2 * (wo - 1) + 1, c), (1, 2, 2, 1))
        for i in range(3) for j in range(3)
    ]


def _pool_forward(x):
    taps = _pool_taps(x)
    best, arg = taps[0], jnp.zeros(taps[0].shape, jnp.int8)
    for k, tap in enumerate(taps[1:], start=1):
        better = tap > best  # strict: a tie keeps the earlier tap, as XLA's select-and-scatter does
        best = jnp.where(better, tap, best)
        arg = jnp.where(better, jnp.int8(k), arg)
    return best, arg


def _pool_backward(arg: jax.Array, ct: jax.Array, h: int, w: int) -> jax.Array:
    """The input cotangent ``[B, h, w, C]`` of the pool from its outputs' cotangents ``ct`` and the
    winning tap ``arg`` of each window, written as the four 2x2 phases of the input grid.

    Output ``(r, s)``'s tap ``(i, j)`` read input pixel ``(2r - 1 + i, 2s - 1 + j)``. So an even
    input row ``2k`` is read only by output row ``k`` (tap row 1), an odd row ``2k + 1`` by output
    rows ``k`` (tap row 2) and ``k + 1`` (tap row 0); columns alike. Each phase is then a sum of at
    most four picked cotangents, shifted by at most one output pixel, and the input grid is the
    phases interleaved.
    """
    b, ho, wo, c = ct.shape
    zero = jnp.zeros((), ct.dtype)

    def picked(k: int, down: int = 0, right: int = 0) -> jax.Array:
        """Cotangents of the windows whose winner is tap ``k``, read ``down`` rows and ``right``
        columns further on (zero past the last window)."""
        p = jnp.where(arg == k, ct, zero)
        if down or right:
            p = lax.pad(p[:, down:, right:], zero, ((0, 0, 0), (0, down, 0), (0, right, 0), (0, 0, 0)))
        return p

    even_even = picked(4)
    even_odd = picked(5) + picked(3, right=1)
    odd_even = picked(7) + picked(1, down=1)
    odd_odd = picked(8) + picked(6, right=1) + picked(2, down=1) + picked(0, down=1, right=1)
    even_rows = jnp.stack([even_even, even_odd], axis=3).reshape(b, ho, 2 * wo, c)
    odd_rows = jnp.stack([odd_even, odd_odd], axis=3).reshape(b, ho, 2 * wo, c)
    grid = jnp.stack([even_rows, odd_rows], axis=2).reshape(b, 2 * ho, 2 * wo, c)
    return grid[:, :h, :w]  # an odd size's last phase row or column lies past the input


def max_pool_3x3s2(x: jax.Array) -> jax.Array:
    """ResNet's max-pool (window 3, stride 2, padding 1 of -inf, as PyTorch's) of ``x [B, H, W, C]``.

    ``-> [B, ceil(H/2), ceil(W/2), C]``, equal to ``flax.linen.max_pool(x, (3, 3), (2, 2),
    ((1, 1), (1, 1)))``; the gradient goes to the first maximum of each window (module docstring).
    """
    if x.ndim != 4:
        raise ValueError(f"max_pool_3x3s2: expected [B, H, W, C], got shape {tuple(x.shape)}")
    return _max_pool_for(x.shape[1], x.shape[2])(x)


@functools.lru_cache(maxsize=None)
def _max_pool_for(h: int, w: int):
    """The custom-gradient pool of ``h x w`` maps (the input size fixes the gradient's padding)."""

    @jax.custom_vjp
    def pool(x):
        return _pool_forward(x)[0]

    pool.defvjp(_pool_forward, lambda arg, ct: (_pool_backward(arg, ct, h, w),))  # residual: the winning taps
    return pool
