"""Wavelet Policy (Linen): visual tokens + World Prior Memory -> shared encoder -> horizon queries
-> wavelet subbands -> SE2MD decoders -> inverse transform -> action chunk.

  images [B, C, H, W, 3] -> trunk + auxiliary map -> condensed tokens -> X_t [B, L, d]
  backgrounds -> EfficientNet-B0 -> M_wp [B, K, d]                  (once per rollout)
  H_t = Enc([M_wp; X_t] + P_enc); Z = CrossAttn(Q, H_t)             [B, H, d]
  subbands of Z along the horizon -> per-subband decoders -> inverse transform -> actions [B, H, D]

Entry points: ``encode_world`` (backgrounds -> memory) and ``act`` (images, qpos, memory ->
actions; never touches the background encoder), and ``__call__`` for training (both).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from wavelet_jax import wavelets
from wavelet_jax.models.common import ModelConfigMixin
from wavelet_jax.models.efficientnet import EfficientNetB0
from wavelet_jax.models.resnet import camera_features, camera_trunks, normalize_imagenet, shares_trunk
from wavelet_jax.models.tokens import AuxiliaryMap, VisualTokenizer, WorldPriorMemory
from wavelet_jax.models.transformer import (
    CrossAttentionBlock,
    ParallelDecoders,
    TransformerDecoder,
    TransformerEncoder,
    sine_encoding_1d,
)
from wavelet_jax.models.weights import graft_variables

__all__ = ["PolicyConfig", "WaveletPolicy", "backbone_paths", "with_pretrained_backbones"]


@dataclasses.dataclass(frozen=True)
class PolicyConfig(ModelConfigMixin):
    """Every size of the Wavelet Policy. Frozen and hashable (it is a Linen attribute).

    Defaults are the paper's (Table "Key hyperparameters") and, where it is silent, the authors'
    public release (d, heads, feed-forward, encoder depth) or our choice (K, decoder depth, the
    auxiliary-map split), picked so the one-camera model has the paper's 18.20 M parameters. Several
    cameras share the ResNet18, tokenizer and EfficientNet-B0 (the paper's one ``E_bg``); only the camera
    embeddings, ``view_proj`` and ``W_f`` grow (the paper's 25.31 M for two fits no structure it describes).
    """

    # Observation / action sizes.
    image_size: tuple[int, int] = (480, 640)  # (H, W) of every camera image and background
    num_cameras: int = 1
    qpos_dim: int = 14
    action_dim: int = 14  # D
    horizon: int = 40  # H
    # Wavelet transform along the horizon.
    levels: int = 3  # S
    wavelet: str = "haar"  # one of wavelets.WAVELET_BASES (periodised filter banks)
    # Visual trunk and tokens.
    backbone_width: int = 64  # ResNet18 stem width (64 = standard; 8 * width channels out)
    # One ResNet18 over every camera (True) or one per camera (False: each view its own features, +11.2 M a
    # camera). None: shared when num_cameras > 1, as in the paper (its 2-camera count has no room for a second
    # ResNet18) and ACT; one camera's trunk is then ``backbones_0`` (False is stored as None there).
    shared_backbone: bool | None = None
    norm: str = "group"  # "group" (from scratch) or "frozen_bn" (imported ImageNet weights)
    token_dim: int = 512  # channels after the 1x1 projection of [trunk map; aux map]
    aux_pos_dim: int = 128  # 2-D sine positional encoding channels of the aux map
    aux_cam_dim: int = 32  # learned camera-view embedding channels
    aux_qpos_dim: int = 56  # robot-state embedding channels (128 + 32 + 56 = 216)
    num_tokens: int = 39  # L
    condense_kernel: int = 3  # 0: no condensation, the h*w trunk positions are the tokens (L = h*w)
    view_dim: int = 64  # d_v
    qpos_token: bool = False  # also give the encoder the robot state as one token of its own (as ACT does)
    # Diagnostic: the decoders' positions (P_R, or the no_wavelet decoder's) also added to the queries
    # (and self-attention keys) of every decoder layer, DETR's / ACT's placement; the paper adds them once.
    query_pos_every_layer: bool = False
    # Diagnostic: False forms Z = LayerNorm(CrossAttn(Q, H_t)) without the residual from Q, so the
    # horizon tokens carry only what they read from H_t (the paper writes Z = CrossAttn(Q, H_t)).
    query_residual: bool = True
    # World Prior Memory.
    use_wpm: bool = True
    memory_tokens: int = 8  # K
    memory_fused_dim: int = 128  # width of m_wp (output of W_f)
    bg_width_mult: float = 1.0  # EfficientNet-B0 multipliers (tiny presets shrink them)
    bg_depth_mult: float = 1.0
    # Transformer.
    d_model: int = 64  # d
    num_heads: int = 16
    ff_dim: int = 2048
    enc_layers: int = 4
    dec_layers: int = 1  # layers of each SE2MD subband decoder
    dropout: float = 0.1
    # Ablations.
    use_wavelet: bool = True  # False: one decoder on Z, no transform
    use_se2md: bool = True  # False: one shared decoder over all subbands (concatenated)
    # Compute.
    dtype: str = "float32"  # compute dtype; parameters are always float32
    remat: bool = False  # rematerialise transformer layers (saves activation memory)

    def __post_init__(self):
        self._check_common(("num_cameras", "qpos_dim", "action_dim", "horizon", "levels", "num_tokens", "view_dim",
                            "d_model", "num_heads", "ff_dim", "token_dim", "backbone_width", "memory_tokens",
                            "memory_fused_dim", "dec_layers"))
        if int(self.condense_kernel) < 0:
            raise ValueError(f"PolicyConfig.condense_kernel must be >= 1 (or 0: no condensation), got {self.condense_kernel}")
        if self.condense_kernel == 0:
            h, w = self.feature_grid
            if self.num_tokens != h * w:
                raise ValueError(f"PolicyConfig.condense_kernel = 0 passes the {h}x{w} trunk positions of a "
                                 f"{self.image_size[0]}x{self.image_size[1]} image as tokens, so num_tokens must be "
                                 f"{h * w}, got {self.num_tokens}")
        if self.horizon % (2**self.levels):
            raise ValueError(f"PolicyConfig.horizon H = {self.horizon} is not divisible by 2**S = {2**self.levels} "
                             f"(levels S = {self.levels})")
        if self.wavelet not in wavelets.WAVELET_BASES:
            raise ValueError(f"PolicyConfig.wavelet {self.wavelet!r} is not one of {wavelets.WAVELET_BASES}")
        if self.shared_backbone not in (None, True, False):
            raise ValueError(f"PolicyConfig.shared_backbone must be True, False or None, got {self.shared_backbone!r}")
        if self.num_cameras == 1 and self.shared_backbone is False:  # the same network as None: one form,
            object.__setattr__(self, "shared_backbone", None)  # so a config stored with False still matches
        if self.aux_pos_dim % 4:
            raise ValueError(f"PolicyConfig.aux_pos_dim {self.aux_pos_dim} must be divisible by 4")

    @property
    def band_lengths(self) -> list[int]:
        """Horizon lengths of [U_S, V_S, ..., V_1] (5, 5, 10, 20 for H = 40, S = 3)."""
        return wavelets.band_lengths(self.horizon, self.levels)


class WaveletPolicy(nn.Module):
    """The Wavelet Policy. ``init(rngs, images, qpos, backgrounds)``; see the module docstring.

    Inputs: images / backgrounds uint8 (or float 0..255) ``[B, C, H, W, 3]``; qpos normalised
    float ``[B, qpos_dim]``. Output: actions float32 ``[B, H, D]`` (normalised action space).
    Randomness: ``rngs={"dropout": key}`` when ``train=True``.
    """

    cfg: PolicyConfig

    def setup(self):
        cfg = self.cfg
        dt = cfg.compute_dtype
        for name, trunk in camera_trunks(cfg).items():
            setattr(self, name, trunk)
        self.auxiliary = AuxiliaryMap(cfg.num_cameras, cfg.aux_pos_dim, cfg.aux_cam_dim, cfg.aux_qpos_dim, dtype=dt)
        self.tokenizer = VisualTokenizer(cfg.token_dim, cfg.num_tokens, cfg.condense_kernel, cfg.view_dim, dtype=dt)
        self.view_proj = nn.Dense(cfg.d_model, dtype=dt)
        if cfg.qpos_token:
            self.qpos_proj = nn.Dense(cfg.d_model, dtype=dt)
        if cfg.use_wpm:
            self.world_memory = WorldPriorMemory(
                background_encoder=EfficientNetB0(
                    width_mult=cfg.bg_width_mult, depth_mult=cfg.bg_depth_mult, norm=cfg.norm, dtype=dt),
                num_tokens=cfg.memory_tokens,
                d_model=cfg.d_model,
                fused_dim=cfg.memory_fused_dim,
                dtype=dt,
            )
        tf = dict(d_model=cfg.d_model, num_heads=cfg.num_heads, ff_dim=cfg.ff_dim, dropout=cfg.dropout,
                  remat=cfg.remat, dtype=dt)
        self.encoder = TransformerEncoder(cfg.enc_layers, **tf)
        self.horizon_queries = self.param(
            "horizon_queries", nn.initializers.normal(stddev=1.0), (cfg.horizon, cfg.d_model)
        )
        self.query_attn = CrossAttentionBlock(cfg.d_model, cfg.num_heads, cfg.dropout, dtype=dt,
                                              residual=cfg.query_residual)
        pos_init = nn.initializers.normal(stddev=0.02)
        if not cfg.use_wavelet:
            self.decoder = TransformerDecoder(cfg.dec_layers, **tf)
            self.decoder_pos = self.param("decoder_pos", pos_init, (cfg.horizon, cfg.d_model))
            self.decoder_proj = nn.Dense(cfg.d_model, dtype=dt)
        else:
            lengths = cfg.band_lengths
            # Scale-specific positional encodings P_R, one per subband (also in the shared-decoder
            # ablation, so the one decoder can tell the scales apart).
            self.band_pos = [self.param(f"band_pos_{r}", pos_init, (n, cfg.d_model)) for r, n in enumerate(lengths)]
            if cfg.use_se2md:
                # One decoder per subband (own weights), run as one vmapped computation over the
                # subbands padded to the longest; leading parameter axis = [U_S, V_S, ..., V_1].
                self.se2md_decoders = ParallelDecoders(len(lengths), cfg.dec_layers, **tf)
                self.band_proj = nn.vmap(  # Pi_R, one Dense per subband
                    nn.Dense, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=0, out_axes=0,
                    axis_size=len(lengths),
                )(cfg.d_model, dtype=dt)
            else:
                self.shared_decoder = TransformerDecoder(cfg.dec_layers, **tf)
                self.shared_proj = nn.Dense(cfg.d_model, dtype=dt)
        self.action_head = nn.Dense(cfg.action_dim, dtype=dt)  # g_a

    # World Prior Memory (once per rollout)

    def encode_world(self, backgrounds: jax.Array, train: bool = False) -> jax.Array:
        """Background images ``[B, C, H, W, 3]`` -> memory tokens ``M_wp [B, K, d]`` (``[B, 0, d]`` without WPM)."""
        cfg = self.cfg
        cfg.check_images(backgrounds, "backgrounds")
        b = backgrounds.shape[0]
        if not cfg.use_wpm:
            return jnp.zeros((b, 0, cfg.d_model), jnp.float32)
        x = normalize_imagenet(backgrounds, dtype=cfg.compute_dtype)
        memory = self.world_memory(x, train=train)
        self.sow("intermediates", "M_wp", memory)
        return memory.astype(jnp.float32)

    # Per-step path

    def visual_tokens(self, images: jax.Array, qpos: jax.Array) -> jax.Array:
        """Camera images ``[B, C, H, W, 3]`` and qpos ``[B, D_q]`` -> ``X_t [B, L, d]``."""
        cfg = self.cfg
        b, c = images.shape[:2]
        feats = camera_features(self, images)  # [B, C, h, w, F]
        self.sow("intermediates", "trunk_map", feats)
        aux = self.auxiliary(qpos, cfg.feature_grid)  # [B, C, h, w, 216]
        self.sow("intermediates", "aux_map", aux)
        flat = lambda t: t.reshape((b * c,) + t.shape[2:])  # noqa: E731
        tokens = self.tokenizer(flat(feats), flat(aux))  # [B*C, L, d_v]
        # Views side by side along the width: [B, L, C * d_v] (camera-major within a token).
        tokens = tokens.reshape(b, c, cfg.num_tokens, cfg.view_dim).transpose(0, 2, 1, 3)
        tokens = tokens.reshape(b, cfg.num_tokens, c * cfg.view_dim)
        self.sow("intermediates", "view_tokens", tokens)
        x_t = self.view_proj(tokens)
        self.sow("intermediates", "X_t", x_t)
        return x_t

    def decode(self, z: jax.Array, h_t: jax.Array, deterministic: bool) -> jax.Array:
        """Latent action tokens ``Z [B, H, d]`` -> reconstructed latent ``U_hat^(0) [B, H, d]``."""
        cfg = self.cfg
        if not cfg.use_wavelet:
            pos = self.decoder_pos.astype(z.dtype)
            y = self.decoder(z + pos, h_t, deterministic=deterministic,
                             pos=pos if cfg.query_pos_every_layer else None)
            return self.decoder_proj(y)
        bands = wavelets.analysis(z, cfg.wavelet, cfg.levels, axis=1)
        self.sow("intermediates", "subbands", tuple(bands))
        queries = [r + p.astype(r.dtype) for r, p in zip(bands, self.band_pos)]
        lengths = cfg.band_lengths
        if cfg.use_se2md:
            longest = max(lengths)
            padded = jnp.stack([jnp.pad(q, ((0, 0), (0, longest - q.shape[1]), (0, 0))) for q in queries])
            valid = jnp.asarray(np.arange(longest)[None, :] < np.asarray(lengths)[:, None])  # [R, longest]
            pos = None
            if cfg.query_pos_every_layer:
                pos = jnp.stack([jnp.pad(p.astype(padded.dtype), ((0, longest - p.shape[0]), (0, 0)))
                                 for p in self.band_pos])  # [R, longest, d]
            y = self.band_proj(self.se2md_decoders(padded, h_t, valid, deterministic=deterministic, pos=pos))
            preds = [y[r, :, :n] for r, n in enumerate(lengths)]
        else:
            pos = jnp.concatenate([p.astype(h_t.dtype) for p in self.band_pos]) if cfg.query_pos_every_layer else None
            y = self.shared_proj(self.shared_decoder(jnp.concatenate(queries, axis=1), h_t, deterministic=deterministic,
                                                     pos=pos))
            splits = [sum(lengths[: r + 1]) for r in range(len(lengths) - 1)]
            preds = jnp.split(y, splits, axis=1)
        self.sow("intermediates", "decoded_subbands", tuple(preds))
        return wavelets.synthesis(preds, cfg.wavelet, axis=1)

    def act(self, images: jax.Array, qpos: jax.Array, memory: jax.Array | None, train: bool = False) -> jax.Array:
        """One control step: ``images [B, C, H, W, 3]``, ``qpos [B, D_q]``, ``memory [B, K, d]``
        (from ``encode_world``; None or ``[B, 0, d]`` without WPM) -> actions ``[B, H, D]`` float32."""
        cfg = self.cfg
        cfg.check_images(images, "images")
        b = images.shape[0]
        cfg.check_qpos(qpos, b)
        dt = cfg.compute_dtype
        k = cfg.memory_tokens if cfg.use_wpm else 0
        if memory is None:
            if k:
                raise ValueError(f"act: memory is None but the config uses WPM (expected [B, K, d] = [{b}, {k}, {cfg.d_model}])")
            memory = jnp.zeros((b, 0, cfg.d_model), dt)
        if tuple(memory.shape) != (b, k, cfg.d_model):
            raise ValueError(f"act: memory has shape {tuple(memory.shape)}; expected [B, K, d] = [{b}, {k}, {cfg.d_model}] (from encode_world)")
        deterministic = not train

        x_t = self.visual_tokens(images, qpos)
        parts = [memory.astype(dt), x_t]  # [M_wp; X_t]
        if cfg.qpos_token:  # [M_wp; q_t; X_t]
            parts.insert(1, self.qpos_proj(qpos.astype(dt))[:, None])
        x = jnp.concatenate(parts, axis=1)
        x = x + jnp.asarray(sine_encoding_1d(x.shape[1], cfg.d_model), dt)  # P_enc
        h_t = self.encoder(x, deterministic=deterministic)
        self.sow("intermediates", "H_t", h_t)
        q = jnp.broadcast_to(self.horizon_queries.astype(dt), (b, cfg.horizon, cfg.d_model))
        z = self.query_attn(q, h_t, deterministic=deterministic)
        self.sow("intermediates", "Z", z)
        u0 = self.decode(z, h_t, deterministic)
        self.sow("intermediates", "U0_hat", u0)
        return self.action_head(u0).astype(jnp.float32)

    def __call__(self, images: jax.Array, qpos: jax.Array, backgrounds: jax.Array | None = None,
                 train: bool = False, background_index: jax.Array | None = None) -> jax.Array:
        """Training / full forward: ``encode_world`` then ``act`` -> actions ``[B, H, D]``.

        ``backgrounds`` may be None only without WPM. With ``background_index`` (int ``[B]``) it holds
        U distinct images ``[U, C, H, W, 3]``, sample b using ``background_index[b]`` (encoded once each).
        """
        if backgrounds is None:
            if self.cfg.use_wpm:
                raise ValueError("backgrounds is None but the config uses WPM (expected [B, C, H, W, 3] images)")
            memory = None
        else:
            memory = self.encode_world(backgrounds, train=train)
            if background_index is not None:
                memory = memory[background_index]
        return self.act(images, qpos, memory, train=train)


def backbone_paths(cfg) -> dict[str, tuple[tuple[str, ...], ...]]:
    """Module paths of the CNNs in a ``PolicyConfig``'s or ``ACTConfig``'s variable collections:
    ``{"resnet18": (("backbones_0",), ...) or (("backbone",),), "efficientnet_b0": (...) or ()}``."""
    resnets = (("backbone",),) if shares_trunk(cfg) else tuple((f"backbones_{i}",) for i in range(cfg.num_cameras))
    effnets = (("world_memory", "background_encoder"),) if getattr(cfg, "use_wpm", False) else ()
    return {"resnet18": resnets, "efficientnet_b0": effnets}


def with_pretrained_backbones(variables: Mapping[str, Any], cfg, resnet18=None, efficientnet_b0=None) -> dict:
    """``variables`` with ``resnet18`` grafted into every camera's trunk and ``efficientnet_b0`` into the
    background encoder (``weights.graft_variables``: a mismatch is a ValueError naming the path)."""
    out = dict(variables)
    for arch, src in (("resnet18", resnet18), ("efficientnet_b0", efficientnet_b0)):
        if src is None:
            continue
        paths = backbone_paths(cfg)[arch]
        if not paths:
            raise ValueError(f"with_pretrained_backbones: {arch} weights given but the config has no such network (use_wpm=False)")
        for path in paths:
            out = graft_variables(out, src, path)
    return out
