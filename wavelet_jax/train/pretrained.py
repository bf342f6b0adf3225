"""ImageNet weights for the policy's CNNs from local torchvision-named files (``config.pretrained``).

``config.pretrained.resnet18`` (every ResNet18 trunk) and ``config.pretrained.efficientnet_b0``
(the Wavelet Policy's background encoder) name ``.safetensors`` / ``.npz`` / ``.pth`` files read by
``wavelet_jax.models.weights``; the model needs ``model.norm = "frozen_bn"`` (the files carry
BatchNorm statistics). Every seed starts its trunks from the same file; its other parameters are
its own. ``check_config`` reads the files too, so a bad one is refused before any work.
"""

from __future__ import annotations

from collections.abc import Callable

import ml_collections

from wavelet_jax.models import weights
from wavelet_jax.models.policy import backbone_paths, with_pretrained_backbones

__all__ = ["load_pretrained"]


def load_pretrained(config: ml_collections.ConfigDict, pdef) -> Callable[[dict], dict] | None:
    """Reads the files of ``config.pretrained`` -> ``graft(variables) -> variables`` with them in
    place, or None where no file is named. A missing file, a wrong name or shape (the message names
    the first bad key) or a model that cannot take the weights is a ValueError whose message names
    the field (``check_config`` raises it as a ``ConfigError``)."""
    files = {arch: str(config.pretrained[arch]) for arch in weights.ARCHS if config.pretrained.get(arch)}
    if not files:
        return None
    cfg = pdef.cfg
    if cfg.norm != "frozen_bn":
        raise ValueError(f"config.pretrained.{next(iter(files))} needs config.model.norm = 'frozen_bn' "
                         f"(the weights carry BatchNorm statistics), got {cfg.norm!r}")
    paths = backbone_paths(cfg)
    loaded = {}
    for arch, path in files.items():
        where = f"config.pretrained.{arch} = {path!r}"
        if not paths[arch]:
            raise ValueError(f"{where}: this model has no {arch} (ACT has none; the Wavelet Policy none with "
                             "config.model.use_wpm = False)")
        if arch == "resnet18":
            kwargs, sized_by = dict(width=cfg.backbone_width), "config.model.backbone_width"
        else:
            kwargs = dict(width_mult=cfg.bg_width_mult, depth_mult=cfg.bg_depth_mult)
            sized_by = "config.model.bg_width_mult, bg_depth_mult"
        try:
            loaded[arch] = weights.load_variables(path, arch, **kwargs)
        except (OSError, ValueError, ImportError) as e:
            raise ValueError(f"{where} (its network sized by {sized_by}): {e}") from None
    return lambda variables: with_pretrained_backbones(variables, cfg, **loaded)
