"""Post-norm Transformer blocks (ReLU feed-forward, dropout) and fixed sine positional encodings.

Layers are arranged as PyTorch's ``nn.TransformerEncoderLayer`` / ``nn.TransformerDecoderLayer`` (as
in ACT); a stack is a fully unrolled ``nn.scan`` (parameters on a leading axis under ``layers``).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

Dtype = Any

__all__ = ["attention", "sine_encoding_1d", "sine_encoding_2d", "FeedForward", "EncoderLayer", "DecoderLayer",
           "TransformerEncoder", "TransformerDecoder", "ParallelDecoders", "CrossAttentionBlock"]


def sine_encoding_1d(length: int, dim: int, temperature: float = 10000.0) -> np.ndarray:
    """Fixed sinusoidal encoding, float32 ``[length, dim]`` (sin on even channels, cos on odd)."""
    if dim % 2:
        raise ValueError(f"sine_encoding_1d: dim must be even, got {dim}")
    pos = np.arange(length, dtype=np.float64)[:, None]
    freq = temperature ** (-np.arange(0, dim, 2, dtype=np.float64) / dim)[None, :]
    out = np.zeros((length, dim), np.float64)
    out[:, 0::2] = np.sin(pos * freq)
    out[:, 1::2] = np.cos(pos * freq)
    return out.astype(np.float32)


def sine_encoding_2d(height: int, width: int, dim: int, temperature: float = 10000.0) -> np.ndarray:
    """DETR-style 2-D sine encoding, float32 ``[height, width, dim]``.

    Half the channels encode the row, half the column; positions are normalised to (0, 2*pi] so the
    encoding does not depend on the grid size's absolute scale.
    """
    if dim % 4:
        raise ValueError(f"sine_encoding_2d: dim must be divisible by 4, got {dim}")
    half = dim // 2
    freq = temperature ** (2 * (np.arange(half) // 2) / half)
    ys = (np.arange(1, height + 1, dtype=np.float64) / height * 2 * np.pi)[:, None] / freq
    xs = (np.arange(1, width + 1, dtype=np.float64) / width * 2 * np.pi)[:, None] / freq

    def interleave(a):  # [n, half] -> sin on even channels, cos on odd ones
        out = np.empty_like(a)
        out[:, 0::2] = np.sin(a[:, 0::2])
        out[:, 1::2] = np.cos(a[:, 1::2])
        return out

    rows = np.broadcast_to(interleave(ys)[:, None, :], (height, width, half))
    cols = np.broadcast_to(interleave(xs)[None, :, :], (height, width, half))
    return np.concatenate([rows, cols], axis=-1).astype(np.float32)


class FeedForward(nn.Module):
    """Dense(ff) -> ReLU -> dropout -> Dense(d)."""

    d_model: int
    ff_dim: int
    dropout: float
    deterministic: bool
    dtype: Dtype = jnp.float32
    kernel_init: Any = nn.linear.default_kernel_init

    @nn.compact
    def __call__(self, x):
        y = nn.Dense(self.ff_dim, dtype=self.dtype, kernel_init=self.kernel_init, name="linear1")(x)
        y = nn.Dropout(self.dropout)(nn.relu(y), deterministic=self.deterministic)
        return nn.Dense(self.d_model, dtype=self.dtype, kernel_init=self.kernel_init, name="linear2")(y)


def attention(name, num_heads, d_model, dropout, deterministic, dtype, kernel_init=nn.linear.default_kernel_init):
    """Multi-head attention of width ``d_model`` (queries, keys, values and output)."""
    if d_model % num_heads:
        raise ValueError(f"transformer width d = {d_model} is not divisible by num_heads = {num_heads}")
    return nn.MultiHeadDotProductAttention(num_heads=num_heads, qkv_features=d_model, out_features=d_model,
                                           dropout_rate=dropout, deterministic=deterministic, dtype=dtype,
                                           kernel_init=kernel_init, name=name)


class _LayerFields(nn.Module):
    d_model: int
    num_heads: int
    ff_dim: int
    dropout: float
    deterministic: bool
    dtype: Dtype = jnp.float32


class EncoderLayer(_LayerFields):
    """Post-norm self-attention layer; ``__call__(x [B, N, d], _) -> (x, None)`` (scan-shaped)."""

    @nn.compact
    def __call__(self, x, _=None):
        drop = lambda y: nn.Dropout(self.dropout)(y, deterministic=self.deterministic)  # noqa: E731
        a = attention("self_attn", self.num_heads, self.d_model, self.dropout, self.deterministic, self.dtype)(x, x)
        x = nn.LayerNorm(dtype=self.dtype, name="norm1")(x + drop(a))
        f = FeedForward(self.d_model, self.ff_dim, self.dropout, self.deterministic, self.dtype, name="ff")(x)
        x = nn.LayerNorm(dtype=self.dtype, name="norm2")(x + drop(f))
        return x, None


class DecoderLayer(_LayerFields):
    """Post-norm decoder layer: self-attention, cross-attention to ``memory``, feed-forward.

    ``__call__(x [B, n, d], (memory [B, N, d], valid [n] bool or None, pos [n, d] or None)) -> (x, None)``.
    Padded queries (``valid`` False) are hidden from the self-attention keys; ``pos`` is added to the
    self-attention queries and keys and the cross-attention queries (DETR's placement).
    """

    @nn.compact
    def __call__(self, x, context):
        memory, valid, pos = context
        drop = lambda y: nn.Dropout(self.dropout)(y, deterministic=self.deterministic)  # noqa: E731
        att = functools.partial(attention, num_heads=self.num_heads, d_model=self.d_model, dropout=self.dropout,
                                deterministic=self.deterministic, dtype=self.dtype)
        mask = None if valid is None else valid[None, None, None, :]  # [1, 1, 1(q), n(k)]
        if pos is None:
            x = nn.LayerNorm(dtype=self.dtype, name="norm1")(x + drop(att("self_attn")(x, x, mask=mask)))
            x = nn.LayerNorm(dtype=self.dtype, name="norm2")(x + drop(att("cross_attn")(x, memory)))
        else:
            qk = x + pos.astype(x.dtype)
            x = nn.LayerNorm(dtype=self.dtype, name="norm1")(x + drop(att("self_attn")(qk, qk, x, mask=mask)))
            x = nn.LayerNorm(dtype=self.dtype, name="norm2")(
                x + drop(att("cross_attn")(x + pos.astype(x.dtype), memory)))
        f = FeedForward(self.d_model, self.ff_dim, self.dropout, self.deterministic, self.dtype, name="ff")(x)
        x = nn.LayerNorm(dtype=self.dtype, name="norm3")(x + drop(f))
        return x, None


def _run_layers(layer_cls, num_layers: int, remat: bool, args: tuple, x, context):
    """Apply ``num_layers`` copies of ``layer_cls(*args)`` to ``x`` (each also gets ``context``), their
    parameters stacked under ``layers`` on a leading axis. Must be called inside a compact method."""
    stack = nn.scan(
        nn.remat(layer_cls) if remat else layer_cls,
        variable_axes={"params": 0},
        split_rngs={"params": True, "dropout": True},
        in_axes=nn.broadcast,  # the context (memory, mask) is shared by all layers
        length=num_layers,
        # Fully unrolled: no device loop (on a GPU each loop iteration waits on the host for its
        # condition), and XLA may fuse across layers.
        unroll=num_layers,
    )
    x, _ = stack(*args, name="layers")(x, context)
    return x


class _StackFields(nn.Module):
    num_layers: int
    d_model: int
    num_heads: int
    ff_dim: int
    dropout: float = 0.1
    remat: bool = False
    dtype: Dtype = jnp.float32


class TransformerEncoder(_StackFields):
    """``num_layers`` post-norm ``EncoderLayer``s: ``[B, N, d] -> [B, N, d]``; parameters under
    ``layers`` (leading axis ``num_layers``)."""

    @nn.compact
    def __call__(self, x, deterministic: bool = True):
        if self.num_layers < 1:
            return x
        args = (self.d_model, self.num_heads, self.ff_dim, self.dropout, deterministic, self.dtype)
        return _run_layers(EncoderLayer, self.num_layers, self.remat, args, x, None)


class TransformerDecoder(_StackFields):
    """``num_layers`` post-norm ``DecoderLayer``s: ``(x [B, n, d], memory [B, N, d]) -> [B, n, d]``;
    ``valid`` (bool ``[n]``, optional) marks real query tokens when ``x`` is padded."""

    @nn.compact
    def __call__(self, x, memory, deterministic: bool = True, valid=None, pos=None):
        if self.num_layers < 1:
            raise ValueError(f"TransformerDecoder needs at least one layer, got num_layers = {self.num_layers}")
        args = (self.d_model, self.num_heads, self.ff_dim, self.dropout, deterministic, self.dtype)
        return _run_layers(DecoderLayer, self.num_layers, self.remat, args, x, (memory, valid, pos))


class _DecoderWithMode(nn.Module):
    """A ``TransformerDecoder`` with the train/eval mode fixed as an attribute (for ``nn.vmap``)."""

    num_layers: int
    d_model: int
    num_heads: int
    ff_dim: int
    dropout: float
    remat: bool
    deterministic: bool
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x, memory, valid, pos=None):
        dec = TransformerDecoder(self.num_layers, self.d_model, self.num_heads, self.ff_dim, self.dropout,
                                 self.remat, self.dtype, name="decoder")
        return dec(x, memory, deterministic=self.deterministic, valid=valid, pos=pos)


class ParallelDecoders(nn.Module):
    """``num_decoders`` independent decoders (own weights each) run as one vmapped computation.

    ``__call__(x [n, B, L, d], memory [B, N, d], valid [n, L] bool) -> [n, B, L, d]``: decoder ``i`` reads
    ``x[i]`` (padded to ``L``), equal to separate decoders on the unpadded sequences. Parameters sit
    under ``decoders/decoder`` with a leading axis of size ``num_decoders``.
    """

    num_decoders: int
    num_layers: int
    d_model: int
    num_heads: int
    ff_dim: int
    dropout: float = 0.1
    remat: bool = False
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x, memory, valid, deterministic: bool = True, pos=None):
        """``pos`` (optional, ``[n, L, d]``): decoder i's positions in every layer (``DecoderLayer``)."""
        if x.shape[0] != self.num_decoders or valid.shape != x.shape[:1] + x.shape[2:3]:
            raise ValueError(
                f"ParallelDecoders: x {x.shape} / valid {valid.shape} do not match num_decoders = {self.num_decoders}"
            )
        vmapped = nn.vmap(
            _DecoderWithMode,
            variable_axes={"params": 0},
            split_rngs={"params": True, "dropout": True},
            in_axes=(0, None, 0, 0),  # pos None: an empty tree, nothing mapped
            out_axes=0,
            axis_size=self.num_decoders,
        )
        return vmapped(self.num_layers, self.d_model, self.num_heads, self.ff_dim, self.dropout, self.remat,
                       deterministic, self.dtype, name="decoders")(x, memory, valid, pos)


class CrossAttentionBlock(nn.Module):
    """``LayerNorm(q + dropout(CrossAttn(q, memory)))``: queries ``[B, n, d]`` read ``memory [B, N, d]``
    (``residual=False``: without the ``q +``)."""

    d_model: int
    num_heads: int
    dropout: float = 0.1
    dtype: Dtype = jnp.float32
    residual: bool = True

    @nn.compact
    def __call__(self, q, memory, deterministic: bool = True):
        a = attention("cross_attn", self.num_heads, self.d_model, self.dropout, deterministic, self.dtype)(q, memory)
        a = nn.Dropout(self.dropout)(a, deterministic=deterministic)
        return nn.LayerNorm(dtype=self.dtype, name="norm")(q + a if self.residual else a)
