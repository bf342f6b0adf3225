"""ACT (Action Chunking with Transformers), the paper's baseline, in Flax Linen.

ACT's DETR-style conditional VAE (Zhao et al., 2023), rebuilt from its published description: a
CVAE encoder (training only) over [CLS; qpos; actions] gives (mu, logvar) [B, 32] (z = 0 at test
time); a shared ResNet18 trunk turns each camera into tokens (1x1 conv to d, cameras side by side,
2-D sine positions), preceded by latent and qpos tokens, through 4 post-norm encoder layers; H
learned queries through the decoder -> LayerNorm -> Dense -> actions [B, H, D].

ACT nominally builds 7 decoder layers but reads only the first one's output; ``dec_layers = 1`` is
the default and ``dec_layers = 7`` reproduces the nominal stack (and parameter count).

Same contract as ``WaveletPolicy``: ``encode_world`` returns an empty memory [B, 0, d], ``act(images,
qpos, memory)`` is deterministic (z = 0); ``__call__(images, qpos, actions, is_pad, train)`` returns
``(actions_hat, mu, logvar)``.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from wavelet_jax.models import seed_conv
from wavelet_jax.models.common import ModelConfigMixin
from wavelet_jax.models.resnet import camera_features, camera_trunks
from wavelet_jax.models.transformer import FeedForward, attention, sine_encoding_1d, sine_encoding_2d

__all__ = ["ACTConfig", "ACT", "ACT_PAPER_PARAMS"]

# The ACT parameter count the Wavelet Policy paper reports (its Table of params and latency).
ACT_PAPER_PARAMS = 83.92e6

# DETR initialises every transformer matrix with Xavier-uniform; embeddings as torch.nn.Embedding.
_xavier = nn.initializers.xavier_uniform()
_embed_init = nn.initializers.normal(stddev=1.0)


@dataclasses.dataclass(frozen=True)
class ACTConfig(ModelConfigMixin):
    """Every size of the ACT baseline (frozen, hashable). Defaults are ACT's with the paper's chunk
    H = 40 (ACT's own: 100)."""

    # Observation / action sizes.
    image_size: tuple[int, int] = (480, 640)  # (H, W) of every camera image
    num_cameras: int = 1
    qpos_dim: int = 14
    action_dim: int = 14  # D
    horizon: int = 40  # chunk length (the paper's comparison); ACT: 100
    # Visual trunk.
    backbone_width: int = 64  # ResNet18 stem width (8 * width channels out)
    shared_backbone: bool = True  # ACT runs one trunk over every camera; False: one per camera
    norm: str = "group"  # "group" (from scratch) | "frozen_bn" (ACT, with imported ImageNet weights)
    # Transformer.
    d_model: int = 512
    num_heads: int = 8
    ff_dim: int = 3200
    enc_layers: int = 4
    dec_layers: int = 1  # ACT nominally 7, only the first one's output is used (see module doc)
    cvae_layers: int = 4  # CVAE (action-sequence) encoder depth
    latent_dim: int = 32
    use_cvae: bool = True  # False: no CVAE encoder; z = 0 in training as at test time, so the KL is 0
    dropout: float = 0.1
    # Compute.
    dtype: str = "float32"  # compute dtype; parameters are always float32
    remat: bool = False  # rematerialise transformer layers (saves activation memory)

    def __post_init__(self):
        self._check_common(("num_cameras", "qpos_dim", "action_dim", "horizon", "backbone_width", "d_model",
                            "num_heads", "ff_dim", "enc_layers", "dec_layers", "cvae_layers", "latent_dim"))
        if self.d_model % 4:
            raise ValueError(f"ACTConfig.d_model {self.d_model} must be divisible by 4 (2-D sine encoding)")


# DETR-style post-norm layers: positions are added to queries and keys of every attention, never to
# the values (unlike ``transformer.py``, where the encoding is added once to the input).


def _mha(name: str, cfg: ACTConfig, deterministic: bool) -> nn.MultiHeadDotProductAttention:
    return attention(name, cfg.num_heads, cfg.d_model, cfg.dropout, deterministic, cfg.compute_dtype, _xavier)


def _feed_forward(cfg: ACTConfig, deterministic: bool) -> FeedForward:
    return FeedForward(cfg.d_model, cfg.ff_dim, cfg.dropout, deterministic, cfg.compute_dtype, _xavier, name="ff")


class DetrEncoderLayer(nn.Module):
    """``(x [B, N, d], pos [B|1, N, d], mask [B, 1, 1, N] | None) -> [B, N, d]``."""

    cfg: ACTConfig
    deterministic: bool

    @nn.compact
    def __call__(self, x, pos, mask=None):
        cfg, det = self.cfg, self.deterministic
        drop = lambda y: nn.Dropout(cfg.dropout)(y, deterministic=det)  # noqa: E731
        qk = x + pos
        a = _mha("self_attn", cfg, det)(qk, qk, x, mask=mask)
        x = nn.LayerNorm(dtype=cfg.compute_dtype, name="norm1")(x + drop(a))
        f = _feed_forward(cfg, det)(x)
        return nn.LayerNorm(dtype=cfg.compute_dtype, name="norm2")(x + drop(f))


class DetrDecoderLayer(nn.Module):
    """``(tgt [B, n, d], query_pos [1, n, d], memory [B, N, d], pos [1, N, d]) -> [B, n, d]``."""

    cfg: ACTConfig
    deterministic: bool

    @nn.compact
    def __call__(self, tgt, query_pos, memory, pos):
        cfg, det = self.cfg, self.deterministic
        drop = lambda y: nn.Dropout(cfg.dropout)(y, deterministic=det)  # noqa: E731
        q = tgt + query_pos
        tgt = nn.LayerNorm(dtype=cfg.compute_dtype, name="norm1")(tgt + drop(_mha("self_attn", cfg, det)(q, q, tgt)))
        a = _mha("cross_attn", cfg, det)(tgt + query_pos, memory + pos, memory)
        tgt = nn.LayerNorm(dtype=cfg.compute_dtype, name="norm2")(tgt + drop(a))
        f = _feed_forward(cfg, det)(tgt)
        return nn.LayerNorm(dtype=cfg.compute_dtype, name="norm3")(tgt + drop(f))


def _layer(cls, cfg: ACTConfig):
    return nn.remat(cls) if cfg.remat else cls


class DetrEncoder(nn.Module):
    """``num_layers`` ``DetrEncoderLayer``s (no final norm, as DETR's post-norm encoder)."""

    cfg: ACTConfig
    num_layers: int

    @nn.compact
    def __call__(self, x, pos, mask=None, deterministic: bool = True):
        layer = _layer(DetrEncoderLayer, self.cfg)
        for i in range(self.num_layers):
            x = layer(self.cfg, deterministic, name=f"layer_{i}")(x, pos, mask)
        return x


class DetrDecoder(nn.Module):
    """``num_layers`` ``DetrDecoderLayer``s; returns ``norm(output of layer 0)`` as ACT does (the
    later layers only count as parameters: under ``jit`` XLA removes their unused computation)."""

    cfg: ACTConfig
    num_layers: int

    @nn.compact
    def __call__(self, tgt, query_pos, memory, pos, deterministic: bool = True):
        layer = _layer(DetrDecoderLayer, self.cfg)
        norm = nn.LayerNorm(dtype=self.cfg.compute_dtype, name="norm")
        first = None
        for i in range(self.num_layers):
            tgt = layer(self.cfg, deterministic, name=f"layer_{i}")(tgt, query_pos, memory, pos)
            if i == 0:
                first = norm(tgt)
        return first


# The model


class ACT(nn.Module):
    """ACT baseline. ``init(rngs, images, qpos, actions, is_pad)``; see the module docstring.

    Inputs: images uint8 (or float 0..255) ``[B, C, H, W, 3]``; qpos normalised ``[B, qpos_dim]``;
    actions normalised ``[B, H, D]``; is_pad bool ``[B, H]`` (True = past the episode end).
    Randomness when ``train=True``: ``rngs={"dropout": key, "latent": key}``.
    """

    cfg: ACTConfig

    def setup(self):
        cfg = self.cfg
        dt = cfg.compute_dtype
        for name, trunk in camera_trunks(cfg).items():
            setattr(self, name, trunk)
        self.input_proj = nn.Conv(cfg.d_model, (1, 1), dtype=dt, conv_general_dilated=seed_conv.conv_general_dilated,
                                  name="input_proj")  # 1x1 projection
        self.qpos_proj = nn.Dense(cfg.d_model, dtype=dt)  # proprioception token
        self.latent_out_proj = nn.Dense(cfg.d_model, dtype=dt)  # latent token
        self.extra_pos = self.param("extra_pos", _embed_init, (2, cfg.d_model))  # [latent, qpos] positions
        self.query_embed = self.param("query_embed", _embed_init, (cfg.horizon, cfg.d_model))
        self.encoder = DetrEncoder(cfg, cfg.enc_layers)
        self.decoder = DetrDecoder(cfg, cfg.dec_layers)
        self.action_head = nn.Dense(cfg.action_dim, dtype=dt)
        if not cfg.use_cvae:
            return
        # CVAE encoder over [CLS, qpos, action sequence].
        self.cls_embed = self.param("cls_embed", _embed_init, (1, cfg.d_model))
        self.cvae_qpos_proj = nn.Dense(cfg.d_model, dtype=dt)
        self.cvae_action_proj = nn.Dense(cfg.d_model, dtype=dt)
        self.cvae_encoder = DetrEncoder(cfg, cfg.cvae_layers)
        self.latent_proj = nn.Dense(2 * cfg.latent_dim, dtype=dt)

    def posterior(self, qpos: jax.Array, actions: jax.Array, is_pad: jax.Array | None, train: bool = False):
        """CVAE encoder: qpos ``[B, D_q]``, actions ``[B, H, D]``, is_pad ``[B, H]`` ->
        ``(mu, logvar)``, float32 ``[B, latent_dim]`` each."""
        cfg = self.cfg
        if not cfg.use_cvae:
            raise ValueError("ACT.posterior: this ACTConfig has use_cvae=False, so there is no CVAE encoder")
        dt = cfg.compute_dtype
        b = qpos.shape[0]
        if tuple(actions.shape) != (b, cfg.horizon, cfg.action_dim):
            raise ValueError(
                f"actions have shape {tuple(actions.shape)}; expected [B, H, D] = [{b}, {cfg.horizon}, {cfg.action_dim}]"
            )
        cls = jnp.broadcast_to(self.cls_embed.astype(dt)[None], (b, 1, cfg.d_model))
        q = self.cvae_qpos_proj(qpos.astype(dt))[:, None]
        a = self.cvae_action_proj(actions.astype(dt))
        x = jnp.concatenate([cls, q, a], axis=1)  # [B, 2 + H, d]
        pos = jnp.asarray(sine_encoding_1d(2 + cfg.horizon, cfg.d_model), dt)[None]
        mask = None
        if is_pad is not None:
            if tuple(is_pad.shape) != (b, cfg.horizon):
                raise ValueError(f"is_pad has shape {tuple(is_pad.shape)}; expected [B, H] = [{b}, {cfg.horizon}]")
            valid = jnp.concatenate([jnp.ones((b, 2), bool), jnp.logical_not(is_pad)], axis=1)
            mask = valid[:, None, None, :]  # keys only: padded steps are never attended to
        h = self.cvae_encoder(x, pos, mask, deterministic=not train)
        stats = self.latent_proj(h[:, 0]).astype(jnp.float32)
        return stats[:, : cfg.latent_dim], stats[:, cfg.latent_dim :]

    def decode(self, images: jax.Array, qpos: jax.Array, z: jax.Array, train: bool = False) -> jax.Array:
        """Observation + latent ``z [B, latent_dim]`` -> actions ``[B, H, D]`` float32."""
        cfg = self.cfg
        dt = cfg.compute_dtype
        b, c = images.shape[:2]
        feats = self.input_proj(camera_features(self, images))  # [B, C, h, w, d]
        h, w = cfg.feature_grid
        # Cameras side by side along the width (ACT concatenates the maps on the width axis).
        src = feats.transpose(0, 2, 1, 3, 4).reshape(b, h * c * w, cfg.d_model)
        grid_pos = jnp.asarray(sine_encoding_2d(h, w, cfg.d_model), dt)  # [h, w, d], same per camera
        grid_pos = jnp.broadcast_to(grid_pos[:, None], (h, c, w, cfg.d_model)).reshape(h * c * w, cfg.d_model)
        latent = self.latent_out_proj(z.astype(dt))[:, None]
        prop = self.qpos_proj(qpos.astype(dt))[:, None]
        src = jnp.concatenate([latent, prop, src], axis=1)  # [B, 2 + C h w, d]
        pos = jnp.concatenate([self.extra_pos.astype(dt), grid_pos], axis=0)[None]
        memory = self.encoder(src, pos, None, deterministic=not train)
        tgt = jnp.zeros((b, cfg.horizon, cfg.d_model), dt)
        hs = self.decoder(tgt, self.query_embed.astype(dt)[None], memory, pos, deterministic=not train)
        return self.action_head(hs).astype(jnp.float32)

    def __call__(self, images, qpos, actions, is_pad=None, train: bool = False):
        """Training forward -> ``(actions_hat [B, H, D], mu [B, Z], logvar [B, Z])``. ``train=True``
        samples z from the posterior (rng stream "latent"); ``train=False`` decodes the deployed
        policy's z = 0 (mu and logvar still returned for the KL)."""
        cfg = self.cfg
        cfg.check_images(images, "images")
        b = images.shape[0]
        cfg.check_qpos(qpos, b)
        if not cfg.use_cvae:  # no posterior: mu = logvar = 0 (N(0, I) itself, KL 0) and z = 0 always
            mu = jnp.zeros((b, cfg.latent_dim), jnp.float32)
            return self.decode(images, qpos, mu, train=train), mu, mu
        mu, logvar = self.posterior(qpos, actions, is_pad, train=train)
        if train:
            eps = jax.random.normal(self.make_rng("latent"), mu.shape, jnp.float32)
            z = mu + jnp.exp(0.5 * logvar) * eps
        else:
            z = jnp.zeros_like(mu)
        return self.decode(images, qpos, z, train=train), mu, logvar

    # Rollout entry points (the WaveletPolicy contract)

    def encode_world(self, backgrounds: jax.Array) -> jax.Array:
        """ACT has no world prior: ``[B, C, H, W, 3]`` -> empty memory ``[B, 0, d]`` float32."""
        return jnp.zeros((backgrounds.shape[0], 0, self.cfg.d_model), jnp.float32)

    def act(self, images: jax.Array, qpos: jax.Array, memory: jax.Array | None = None) -> jax.Array:
        """One control step with the prior mean z = 0 (deterministic): -> actions ``[B, H, D]``."""
        cfg = self.cfg
        cfg.check_images(images, "images")
        b = images.shape[0]
        cfg.check_qpos(qpos, b)
        if memory is not None and (memory.ndim != 3 or memory.shape[0] != b or memory.shape[1] != 0):
            raise ValueError(
                f"act: ACT takes an empty memory [B, 0, d] (from encode_world) or None, got shape {tuple(memory.shape)}"
            )
        z = jnp.zeros((b, cfg.latent_dim), jnp.float32)
        return self.decode(images, qpos, z, train=False)
