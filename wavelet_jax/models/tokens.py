"""Visual tokens (per camera) and World Prior Memory tokens.

Per camera: the trunk's ``[h, w, C]`` map ++ a 216-channel auxiliary map (128 fixed 2-D sine
positions, 32 learned camera-view and 56 qpos embedding channels, the paper giving only the total)
-> 1x1 to 512 -> ``h*w`` tokens -> condensed to ``L`` -> ``d_v``. Condensation, as in the authors'
release: the ``h*w`` tokens are the input channels of a 1-D convolution (``L`` outputs, kernel 3,
replicate padding) sliding along the feature axis.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from wavelet_jax.models import seed_conv
from wavelet_jax.models.transformer import sine_encoding_2d

Dtype = Any

__all__ = ["AuxiliaryMap", "VisualTokenizer", "TokenCondenser", "WorldPriorMemory"]


class AuxiliaryMap(nn.Module):
    """``(qpos [B, D_q], grid=(h, w)) -> [B, C, h, w, pos_dim + cam_dim + qpos_dim]``: 2-D sine grid
    positions, a learned embedding per camera and a Dense qpos embedding, broadcast over the grid."""

    num_cameras: int
    pos_dim: int = 128
    cam_dim: int = 32
    qpos_dim: int = 56
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, qpos: jax.Array, grid: tuple[int, int]) -> jax.Array:
        h, w = grid
        b, c = qpos.shape[0], self.num_cameras
        shape = (b, c, h, w)
        parts = []
        if self.pos_dim:
            pos = jnp.asarray(sine_encoding_2d(h, w, self.pos_dim), self.dtype)
            parts.append(jnp.broadcast_to(pos, shape + (self.pos_dim,)))
        if self.cam_dim:
            cam = self.param("camera_embedding", nn.initializers.normal(stddev=1.0), (c, self.cam_dim))
            parts.append(jnp.broadcast_to(cam.astype(self.dtype)[None, :, None, None, :], shape + (self.cam_dim,)))
        if self.qpos_dim:
            q = nn.Dense(self.qpos_dim, dtype=self.dtype, name="qpos_embedding")(qpos.astype(self.dtype))
            parts.append(jnp.broadcast_to(q[:, None, None, None, :], shape + (self.qpos_dim,)))
        return jnp.concatenate(parts, axis=-1)


class TokenCondenser(nn.Module):
    """``[B, N, F] -> [B, L, F]``: tokens as channels of a kernel-``k`` 1-D conv along the feature axis
    (replicate padding keeps ``F``)."""

    num_tokens: int
    kernel: int = 3
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        left = (self.kernel - 1) // 2
        right = self.kernel - 1 - left
        y = jnp.swapaxes(x, 1, 2)  # [B, F, N]: F is the conv's spatial axis, N its channels
        y = jnp.pad(y, ((0, 0), (left, right), (0, 0)), mode="edge")
        y = nn.Conv(self.num_tokens, (self.kernel,), padding="VALID", dtype=self.dtype,
                    conv_general_dilated=seed_conv.conv_general_dilated, name="conv")(y)
        return jnp.swapaxes(y, 1, 2)


class VisualTokenizer(nn.Module):
    """Trunk map + auxiliary map -> ``[B, L, d_v]`` tokens for one camera (shared by all cameras).

    ``__call__(features [B, h, w, C], aux [B, h, w, A])``: concat -> 1x1 conv to ``token_dim`` ->
    flatten ``h*w`` tokens -> condense to ``L`` -> Dense to ``d_v`` -> LayerNorm.
    ``condense_kernel = 0`` skips the condensation (an ablation): the ``h*w`` positions are the tokens.
    """

    token_dim: int = 512
    num_tokens: int = 39
    condense_kernel: int = 3
    view_dim: int = 64
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, features: jax.Array, aux: jax.Array) -> jax.Array:
        x = jnp.concatenate([features.astype(self.dtype), aux.astype(self.dtype)], axis=-1)
        x = nn.Conv(self.token_dim, (1, 1), dtype=self.dtype,
                    conv_general_dilated=seed_conv.conv_general_dilated, name="input_proj")(x)
        b, h, w, f = x.shape
        self.sow("intermediates", "fused_map", x)
        x = x.reshape(b, h * w, f)
        if self.condense_kernel:  # 0: PolicyConfig has checked that num_tokens == h * w
            x = TokenCondenser(self.num_tokens, self.condense_kernel, self.dtype, name="condense")(x)
        x = nn.Dense(self.view_dim, dtype=self.dtype, name="view_proj")(x)
        return nn.LayerNorm(dtype=self.dtype, name="norm")(x)


class WorldPriorMemory(nn.Module):
    """World Prior Memory: normalised backgrounds ``[B, C, H, W, 3]`` -> ``K`` tokens ``[B, K, d]``.

    ``m_wp = W_f [E_bg(B^(1)) || ... || E_bg(B^(C))] + b_f``; ``M_wp = reshape(W_m m_wp + b_m)``, with
    the unbound ``background_encoder`` shared by all views (parameters under its name here).
    """

    background_encoder: nn.Module
    num_tokens: int
    d_model: int
    fused_dim: int = 256
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, backgrounds: jax.Array, train: bool = False) -> jax.Array:
        b, c = backgrounds.shape[:2]
        x = backgrounds.reshape((b * c,) + backgrounds.shape[2:])
        m = self.background_encoder(x, train=train)  # [B*C, F]
        m = m.reshape(b, c * m.shape[-1])  # views concatenated in camera order
        self.sow("intermediates", "view_descriptors", m)
        m_wp = nn.Dense(self.fused_dim, dtype=self.dtype, name="W_f")(m)
        self.sow("intermediates", "m_wp", m_wp)
        tokens = nn.Dense(self.num_tokens * self.d_model, dtype=self.dtype, name="W_m")(m_wp)
        return tokens.reshape(b, self.num_tokens, self.d_model)
