"""Checks of a run config, made before any work starts (no data read, nothing compiled)."""

from __future__ import annotations

import json
import math

import ml_collections
from envs import CAMERAS, TASKS

from wavelet_jax.cli import UserError
from wavelet_jax.policies import POLICIES, build_policy
from wavelet_jax.train.pretrained import load_pretrained

__all__ = ["ConfigError", "check_config", "config_fingerprint"]

MIN_IMAGE = 32  # one cell of the stride-32 trunk


class ConfigError(UserError, ValueError):
    """A run config that cannot work; the message names the field and the value."""

    hint = "fix that field (--config.<field>=<value>; configs/common.py lists them)"


def _positive(config, name: str) -> None:
    value = config
    for part in name.split("."):
        value = value[part]
    if not isinstance(value, (int, float)) or isinstance(value, bool) or value <= 0:
        raise ConfigError(f"config.{name} must be a positive number, got {value!r}")


def check_config(config: ml_collections.ConfigDict) -> None:
    """Raises ``ConfigError`` naming the field for: unknown task, policy or camera (of a simulated
    dataset or evaluation), non-positive sizes and rates, an image size the model cannot take, a
    horizon not divisible by 2**S, a ``config.pretrained`` file that is missing or does not fit the
    model (its first bad key named)."""
    if config.task not in TASKS:
        raise ConfigError(f"config.task = {config.task!r} is not a known task; choose one of {tuple(TASKS)}")
    if config.policy not in POLICIES:
        raise ConfigError(f"config.policy = {config.policy!r} is not one of {sorted(POLICIES)}")
    cams = tuple(config.cameras)
    if not cams:
        raise ConfigError("config.cameras is empty; name at least one of " + ", ".join(CAMERAS))
    simulated = not config.data.dir or int(config.eval.every) > 0  # recorded or evaluated in envs
    for c in cams:
        if simulated and c not in CAMERAS:
            raise ConfigError(f"config.cameras contains unknown camera {c!r}; known: {CAMERAS} (the dataset "
                              "of a config.data.dir, trained without rollouts, may name its own)")
    if len(set(cams)) != len(cams):
        raise ConfigError(f"config.cameras {cams} names a camera twice")
    for name in ("batch_size", "num_steps", "num_seeds", "horizon", "optim.lr", "data.episodes"):
        _positive(config, name)
    if config.optim.weight_decay < 0:
        raise ConfigError(f"config.optim.weight_decay must be >= 0, got {config.optim.weight_decay}")
    size = tuple(config.image_size)
    if len(size) != 2 or any((not isinstance(s, int)) or s < MIN_IMAGE for s in size):
        raise ConfigError(
            f"config.image_size = {size} cannot be taken by the model: need (height, width), both "
            f"integers >= {MIN_IMAGE} (the visual trunk has stride 32)"
        )
    levels = int(config.model.get("levels", 0)) if config.policy == "wavelet" else 0
    if levels and config.horizon % (2**levels):
        raise ConfigError(
            f"config.horizon = {config.horizon} is not divisible by 2**S = {2**levels} (config.model.levels = {levels})"
        )
    if not 0.0 < config.data.val_fraction < 1.0:
        raise ConfigError(f"config.data.val_fraction must be in (0, 1), got {config.data.val_fraction}")
    if config.data.loader not in ("grain", "device"):
        raise ConfigError(f"config.data.loader must be 'grain' or 'device', got {config.data.loader!r}")
    if config.compile_ahead not in ("auto", "on", "off"):
        raise ConfigError(f"config.compile_ahead must be 'auto', 'on' or 'off', got {config.compile_ahead!r}")
    if config.sharding not in ("auto", "seeds", "data"):
        raise ConfigError(f"config.sharding must be 'auto', 'seeds' or 'data', got {config.sharding!r}")
    for name in ("log_every", "val_every", "checkpoint_every", "keep_checkpoints"):
        if int(config[name]) < 0:
            raise ConfigError(f"config.{name} must be >= 0, got {config[name]}")
    v = float(config.max_train_seconds or 0)
    if not (math.isfinite(v) and v >= 0):
        raise ConfigError(f"config.max_train_seconds must be a finite number >= 0 (0: none), got {config.max_train_seconds}")
    if int(config.keep_checkpoints) < 1:
        raise ConfigError(f"config.keep_checkpoints must be >= 1, got {config.keep_checkpoints}")
    # The model's own checks (dtype, norm, head counts, ...) raise ValueError naming the field.
    try:
        pdef = build_policy(config)
    except ValueError as e:
        raise ConfigError(f"config.model: {e}") from e
    try:
        load_pretrained(config, pdef)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if not math.isfinite(float(config.optim.lr)):
        raise ConfigError(f"config.optim.lr must be finite, got {config.optim.lr}")


# Fields that define what a workdir's checkpoints are; changing them makes a different run.
_RUN_FIELDS = ("task", "policy", "cameras", "image_size", "horizon", "seed", "num_seeds", "batch_size", "model")


def config_fingerprint(config: ml_collections.ConfigDict) -> dict:
    """The fields of ``config`` that define a run, for comparing a workdir's ``config.json`` with
    the config a resumed run is given. The model section is compared as the policy resolves it,
    field defaults filled in, so a ``config.json`` written before a model field existed matches
    a config holding that field at its default (the checkpoints are the same network)."""
    out = {}
    for k in _RUN_FIELDS:
        if k in config:
            v = config[k]
            v = v.to_dict() if hasattr(v, "to_dict") else v
            out[k] = v
    if "model" in out:
        out["model"] = _resolved_model(config, out["model"])
    # A JSON round trip makes tuples and lists compare equal (config.json holds lists).
    return json.loads(json.dumps(out))


def _resolved_model(config: ml_collections.ConfigDict, raw: dict) -> dict:
    """``config.model`` as its policy builds it (defaults filled in); the raw fields where the
    policy cannot be built (``check_config`` reports why)."""
    try:
        return build_policy(config).cfg.to_dict()
    except (ValueError, TypeError, KeyError, AttributeError):
        return raw
