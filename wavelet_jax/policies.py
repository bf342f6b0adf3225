"""Policy adapters: one ``PolicyDef`` per policy family, what training and evaluation drive.

``init(key, example_batch)``, ``loss(params, consts, batch, key, train)`` (normalised batch),
``encode_world(variables, backgrounds)`` (once per rollout), ``act(variables, images, qpos,
memory)`` ([B, H, D] normalised). ``consts`` holds the non-trained collections and the world-prior
reference ``bg_init``. Families register in ``POLICIES``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
from flax import traverse_util

from wavelet_jax import losses
from wavelet_jax.models.act import ACT, ACTConfig
from wavelet_jax.models.common import trainable_mask
from wavelet_jax.models.policy import PolicyConfig, WaveletPolicy

FROZEN_COLLECTIONS = ("batch_stats",)


def attention_key_bias(path: tuple) -> bool:
    """True for the bias of an attention key projection (a parameter path ending in key/bias).

    Softmax is shift-invariant, so the key bias's exact gradient is zero; autodiff returns rounding
    noise, which Adam would scale up to full learning-rate steps. Training keeps these biases at zero.
    """
    return len(path) >= 2 and path[-2] == "key" and path[-1] == "bias"


def model_config_from(config: ml_collections.ConfigDict) -> dict[str, Any]:
    """The model fields of a run config with the run-level sizes filled in.

    ``config.model`` carries the architecture; image size, camera count and horizon live once at
    the top level of a run config (they also size the data and the env) and are copied in here.
    """
    d = dict(config.model.to_dict())
    d["image_size"] = tuple(config.image_size)
    d["num_cameras"] = len(config.cameras)
    d["horizon"] = int(config.horizon)
    return d


@dataclasses.dataclass(frozen=True)
class PolicyDef:
    """Interface shared by every policy family (see the module docstring)."""

    name: str

    def init(self, key: jax.Array, batch: Mapping[str, jax.Array]) -> dict:
        raise NotImplementedError

    def loss(self, params, consts, batch, key, train: bool = True):
        raise NotImplementedError

    def encode_world(self, variables, backgrounds):
        return self.module.apply(variables, backgrounds, method="encode_world")

    def act(self, variables, images, qpos, memory):
        return self.module.apply(variables, images, qpos, memory, method="act")

    def consts(self, variables) -> dict:
        """Non-trained values the loss needs (frozen collections, references)."""
        return {k: v for k, v in variables.items() if k in FROZEN_COLLECTIONS}

    def trainable(self, variables) -> Any:
        """A bool pytree over ``variables["params"]``: False for parameters that must not change
        (frozen-BatchNorm scale/bias) and for the attention key biases (see ``attention_key_bias``)."""
        mask = traverse_util.flatten_dict(dict(trainable_mask(variables)))
        return traverse_util.unflatten_dict({k: v and not attention_key_bias(k) for k, v in mask.items()})

    def variables(self, params, consts) -> dict:
        out = {"params": params}
        out.update({k: v for k, v in consts.items() if k in FROZEN_COLLECTIONS})
        return out


@dataclasses.dataclass(frozen=True)
class WaveletPolicyDef(PolicyDef):
    """The Wavelet Policy: masked L1 on the chunk + lambda_wpa * WPA on the background encoder."""

    cfg: PolicyConfig = None
    wpa_weight: float = losses.LAMBDA_WPA
    rho_l: float = losses.RHO_L
    rho_u: float = losses.RHO_U

    @property
    def module(self) -> WaveletPolicy:
        return WaveletPolicy(self.cfg)

    def init(self, key, batch):
        pkey, dkey = jax.random.split(key)
        return self.module.init(
            {"params": pkey, "dropout": dkey}, batch["images"], batch["qpos"], batch["background"], train=False
        )

    def consts(self, variables):
        out = super().consts(variables)
        if self.cfg.use_wpm:
            # theta_bg^(0): the background encoder as initialised (or as imported), the WPA reference.
            # Kept as one vector: the WPA loss compares it with the encoder's leaves flattened.
            out["bg_init"] = losses.flatten_leaves(losses.background_params(variables["params"]))
        return out

    def loss(self, params, consts, batch, key, train=True):
        variables = self.variables(params, consts)
        pred = self.module.apply(
            variables, batch["images"], batch["qpos"], batch["background"], train=train,
            background_index=batch.get("background_index"), rngs={"dropout": key} if train else None,
        )
        return losses.policy_loss(
            pred, batch["actions"], batch["is_pad"], params, consts.get("bg_init"),
            lambda_wpa=self.wpa_weight, rho_l=self.rho_l, rho_u=self.rho_u,
        )

def _build_wavelet(config: ml_collections.ConfigDict) -> WaveletPolicyDef:
    loss = config.loss
    return WaveletPolicyDef(name="wavelet", cfg=PolicyConfig.from_dict(model_config_from(config)),
                            wpa_weight=float(loss.wpa_weight), rho_l=float(loss.rho_l), rho_u=float(loss.rho_u))


@dataclasses.dataclass(frozen=True)
class ACTPolicyDef(PolicyDef):
    """The ACT baseline: masked L1 on the chunk + kl_weight * KL(q(z | qpos, actions) || N(0, I)).

    Training samples z from the posterior; ``train=False`` (validation) and ``act`` decode with the
    prior mean z = 0, the path used in rollouts.
    """

    cfg: ACTConfig = None
    kl_weight: float = 10.0

    @property
    def module(self) -> ACT:
        return ACT(self.cfg)

    def init(self, key, batch):
        pkey, dkey, zkey = jax.random.split(key, 3)
        return self.module.init(
            {"params": pkey, "dropout": dkey, "latent": zkey},
            batch["images"], batch["qpos"], batch["actions"], batch["is_pad"], train=False,
        )

    def loss(self, params, consts, batch, key, train=True):
        variables = self.variables(params, consts)
        dkey, zkey = jax.random.split(key)
        pred, mu, logvar = self.module.apply(
            variables, batch["images"], batch["qpos"], batch["actions"], batch["is_pad"], train=train,
            rngs={"dropout": dkey, "latent": zkey} if train else None,
        )
        l1 = losses.masked_l1(pred, batch["actions"], batch["is_pad"])
        kl = losses.kl_standard_normal(mu, logvar)
        loss = l1 + self.kl_weight * kl
        return loss, {"loss": loss, "l1": l1, "kl": kl}


def _build_act(config: ml_collections.ConfigDict) -> ACTPolicyDef:
    return ACTPolicyDef(name="act", cfg=ACTConfig.from_dict(model_config_from(config)),
                        kl_weight=float(config.loss.kl_weight))


POLICIES: dict[str, Callable[[ml_collections.ConfigDict], PolicyDef]] = {"wavelet": _build_wavelet, "act": _build_act}


def build_policy(config: ml_collections.ConfigDict) -> PolicyDef:
    """The ``PolicyDef`` named by ``config.policy`` (``wavelet`` or ``act``)."""
    name = config.policy
    if name not in POLICIES:
        raise ValueError(f"config.policy = {name!r} is not one of {sorted(POLICIES)}")
    return POLICIES[name](config)


def zeros_batch(config: ml_collections.ConfigDict, batch_size: int = 1) -> dict[str, jax.Array]:
    """A batch of zeros with the shapes of ``config`` (for init and eval_shape)."""
    h, w = config.image_size
    c = len(config.cameras)
    d = int(config.model.action_dim)
    return {
        "images": jnp.zeros((batch_size, c, h, w, 3), jnp.uint8),
        "background": jnp.zeros((batch_size, c, h, w, 3), jnp.uint8),
        "qpos": jnp.zeros((batch_size, int(config.model.qpos_dim)), jnp.float32),
        "actions": jnp.zeros((batch_size, int(config.horizon), d), jnp.float32),
        "is_pad": jnp.zeros((batch_size, int(config.horizon)), bool),
    }
