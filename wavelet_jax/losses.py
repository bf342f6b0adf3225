"""Training losses: masked L1 on the action chunk and the world-prior adaptation (WPA) loss.

Paper, "Optimization Objective":
  L_act = mean |A_hat - A|                 (over valid, i.e. not padded, chunk entries)
  r_bg  = ||theta_bg - theta_bg0||_2 / (||theta_bg0||_2 + eps)
  L_wpa = max(0, rho_l - r_bg)**2 + max(0, r_bg - rho_u)**2
  L     = L_act + lambda_wpa * L_wpa,  rho_l = 0.05, rho_u = 0.20, eps = 1e-8, lambda_wpa = 0.01

ACT baseline: L = L_act + beta * KL(N(mu, diag(exp(logvar))) || N(0, I)), beta = 10.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["masked_l1", "safe_norm", "flatten_leaves", "relative_drift", "wpa_loss", "background_params", "policy_loss", "kl_standard_normal"]

RHO_L = 0.05
RHO_U = 0.20
WPA_EPS = 1e-8
LAMBDA_WPA = 0.01


def masked_l1(pred: jax.Array, target: jax.Array, is_pad: jax.Array | None = None) -> jax.Array:
    """float32 ``sum(|pred - target| * valid) / (D * #valid steps)`` over ``[B, H, D]`` chunks (0 if none
    is valid); ``is_pad`` (bool ``[B, H]``, None = all valid) marks steps past the episode end."""
    if pred.shape != target.shape:
        raise ValueError(f"masked_l1: pred shape {pred.shape} differs from target shape {target.shape}")
    err = jnp.abs(pred.astype(jnp.float32) - target.astype(jnp.float32))
    if is_pad is None:
        return jnp.mean(err)
    if is_pad.shape != pred.shape[:-1]:
        raise ValueError(f"masked_l1: is_pad shape {is_pad.shape}; expected {pred.shape[:-1]} (pred is {pred.shape})")
    valid = jnp.logical_not(is_pad).astype(jnp.float32)[..., None]
    count = jnp.sum(valid) * pred.shape[-1]
    return jnp.sum(err * valid) / jnp.maximum(count, 1.0)


def safe_norm(sq: jax.Array) -> jax.Array:
    """``sqrt(sq)`` with a zero (not NaN) gradient at ``sq == 0`` (the double ``where``)."""
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def flatten_leaves(tree) -> jax.Array:
    """All leaves as one float32 vector (one op per leaf instead of several: cheaper to compile)."""
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return jnp.zeros((0,), jnp.float32)
    return jnp.concatenate([jnp.ravel(x).astype(jnp.float32) for x in leaves])


def relative_drift(params, params_init, eps: float = WPA_EPS) -> jax.Array:
    """``r = ||theta - theta0||_2 / (||theta0||_2 + eps)`` over all leaves flattened together.

    ``params_init`` is the same tree, or its leaves already flattened (one vector in tree order, as
    the train state keeps theta_bg^(0): then no step concatenates it again)."""
    theta = flatten_leaves(params)
    if isinstance(params_init, jax.Array | np.ndarray) and np.ndim(params_init) == 1:
        if params_init.shape[0] != theta.shape[0]:
            raise ValueError(f"relative_drift: params_init holds {params_init.shape[0]} values for {theta.shape[0]} parameters")
    elif jax.tree.structure(params) != jax.tree.structure(params_init):
        raise ValueError("relative_drift: params and params_init have different tree structures")
    theta0 = jax.lax.stop_gradient(flatten_leaves(params_init))
    return safe_norm(jnp.sum(jnp.square(theta - theta0))) / (jnp.sqrt(jnp.sum(jnp.square(theta0))) + eps)


def wpa_loss(bg_params, bg_params_init, rho_l: float = RHO_L, rho_u: float = RHO_U, eps: float = WPA_EPS) -> jax.Array:
    """World-prior adaptation loss ``max(0, rho_l - r)**2 + max(0, r - rho_u)**2`` of the background
    encoder's parameters against their initial values (constants)."""
    return _band_penalty(relative_drift(bg_params, bg_params_init, eps), rho_l, rho_u)


def _band_penalty(r: jax.Array, rho_l: float, rho_u: float) -> jax.Array:
    return jnp.square(jnp.maximum(0.0, rho_l - r)) + jnp.square(jnp.maximum(0.0, r - rho_u))


def background_params(params: Mapping[str, Any]):
    """The WPA loss's parameters: ``params["world_memory"]["background_encoder"]``, or None (no WPM)."""
    wm = params.get("world_memory") if isinstance(params, Mapping) else None
    if wm is None:
        return None
    return wm.get("background_encoder")


def policy_loss(pred: jax.Array, target: jax.Array, is_pad: jax.Array | None, params: Mapping[str, Any], bg_params_init,
                lambda_wpa: float = LAMBDA_WPA, rho_l: float = RHO_L, rho_u: float = RHO_U,
                eps: float = WPA_EPS) -> tuple[jax.Array, dict[str, jax.Array]]:
    """``L = L_act + lambda_wpa * L_wpa`` -> (loss, metrics); r_bg over ``background_params(params)``
    against ``bg_params_init`` (None without WPM: L_wpa = 0)."""
    l_act = masked_l1(pred, target, is_pad)
    bg = background_params(params)
    if bg is None or bg_params_init is None:
        if (bg is None) != (bg_params_init is None):
            raise ValueError(
                "policy_loss: the model has " + ("no" if bg is None else "a")
                + " background encoder but bg_params_init is " + ("given" if bg is None else "None")
            )
        zero = jnp.zeros((), jnp.float32)
        return l_act, {"loss": l_act, "l1": l_act, "wpa": zero, "r_bg": zero}
    r = relative_drift(bg, bg_params_init, eps)
    l_wpa = _band_penalty(r, rho_l, rho_u)
    loss = l_act + lambda_wpa * l_wpa
    return loss, {"loss": loss, "l1": l_act, "wpa": l_wpa, "r_bg": r}


def kl_standard_normal(mu: jax.Array, logvar: jax.Array) -> jax.Array:
    """KL(N(mu, diag(exp(logvar))) || N(0, I)) of the posterior ``mu, logvar [B, Z]`` (ACT's CVAE, Z = 32):
    the float32 scalar ``mean_b sum_z -0.5 * (1 + logvar - mu**2 - exp(logvar))`` (ACT's reduction)."""
    if mu.shape != logvar.shape or mu.ndim != 2:
        raise ValueError(f"kl_standard_normal: mu {mu.shape} and logvar {logvar.shape} must both be [B, Z]")
    mu, logvar = mu.astype(jnp.float32), logvar.astype(jnp.float32)
    per_dim = -0.5 * (1.0 + logvar - jnp.square(mu) - jnp.exp(logvar))
    return jnp.mean(jnp.sum(per_dim, axis=-1))
