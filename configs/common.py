"""Shared configuration (ml_collections): the model presets and the run config of every task.

``model_config()`` is the paper's Wavelet Policy and ``act_model_config()`` the ACT baseline, both
the defaults of their dataclass (``PolicyConfig`` / ``ACTConfig``, where each field is described);
``tiny_model_config()`` / ``tiny_act_model_config()`` change only the sizes for tests and smoke runs.

``get_config(task, arg)`` is the run config that every ``configs/<task>.py`` returns: the paper's
training setting, changed by variants in ``arg`` (``smoke``, ``cpu``, ``act``, ``no_wavelet``,
``no_se2md``, ``no_wpm``, ``finetune``) and ``key=value`` pairs. Image size, camera list and
horizon live once at the top level of a run config (they also size the data and the env).
"""

from __future__ import annotations

import ml_collections

from wavelet_jax import losses
from wavelet_jax.models.act import ACTConfig
from wavelet_jax.models.policy import PolicyConfig


def _from_dataclass(cls) -> ml_collections.ConfigDict:
    d = cls().to_dict()
    d["image_size"] = tuple(d["image_size"])
    return ml_collections.ConfigDict(d)


def model_config() -> ml_collections.ConfigDict:
    """The paper's Wavelet Policy: ``PolicyConfig``'s defaults (one camera, 480x640, H = 40, D = 14,
    S = 3; 18.2 M parameters)."""
    return _from_dataclass(PolicyConfig)


def tiny_model_config() -> ml_collections.ConfigDict:
    """Tiny preset: 64x64 images (2x2 trunk grid), narrow CNNs, d = 32, H = 16 (bands 2, 2, 4, 8)."""
    c = model_config()
    c.image_size = (64, 64)
    c.horizon = 16
    c.backbone_width = 8
    c.token_dim = 32
    c.aux_pos_dim = 16
    c.aux_cam_dim = 8
    c.aux_qpos_dim = 8
    c.num_tokens = 8
    c.view_dim = 16
    c.memory_tokens = 2
    c.memory_fused_dim = 32
    c.bg_width_mult = 0.25
    c.bg_depth_mult = 0.25
    c.d_model = 32
    c.num_heads = 4
    c.ff_dim = 64
    c.enc_layers = 1
    c.dec_layers = 1
    return c


# --------------------------------------------------------------------------------------------------
# Run configs (one per task file; ``get_config(task, arg)`` is what every configs/<task>.py calls)
# --------------------------------------------------------------------------------------------------

# Episode lengths are the env's; the data directory is derived from the task, image size and
# cameras unless set, so variants never overwrite each other's demonstrations.
VARIANTS = ("act", "smoke", "cpu", "no_wavelet", "no_se2md", "no_wpm", "finetune")
# Variants apply in phases, whatever their order in the argument: the policy (act), then the size
# (smoke, cpu; they pick the preset of the chosen policy), then the ablations, then key=value pairs
# in the order given. So "smoke,act", "act,smoke" and "no_wpm,smoke" all mean what they say.
_PHASES = {"act": 0, "smoke": 1, "cpu": 1, "no_wavelet": 2, "no_se2md": 2, "no_wpm": 2, "finetune": 3}


def act_model_config() -> ml_collections.ConfigDict:
    """The ACT baseline: ``ACTConfig``'s defaults (one camera, H = 40, shared ResNet18: 51.59 M
    parameters; ``dec_layers=7, horizon=100`` is ACT's nominal decoder and chunk)."""
    return _from_dataclass(ACTConfig)


def tiny_act_model_config() -> ml_collections.ConfigDict:
    """Tiny ACT for tests and smoke runs: 64x64, d = 32, one layer everywhere, 8-D latent."""
    c = act_model_config()
    c.image_size = (64, 64)
    c.horizon = 16
    c.backbone_width = 8
    c.d_model = 32
    c.num_heads = 4
    c.ff_dim = 64
    c.enc_layers = 1
    c.dec_layers = 1
    c.cvae_layers = 1
    c.latent_dim = 8
    return c


def _top_level_removed(m: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    for k in ("image_size", "num_cameras", "horizon"):  # set once, at the top level of a run config
        del m[k]
    return m


def run_config(task: str) -> ml_collections.ConfigDict:
    """The paper's setting for ``task`` (Table "Key hyperparameters"; 100 demonstrations)."""
    c = ml_collections.ConfigDict()
    c.task = task
    c.policy = "wavelet"  # wavelet | act
    c.seed = 0  # seeds are seed, seed + 1, ..., seed + num_seeds - 1
    c.num_seeds = 1  # seed-parallel: one process, vmapped over parameters, optimizer, PRNG, data
    c.cameras = ("top",)  # the paper's single camera
    c.image_size = (480, 640)  # (H, W) RGB
    c.horizon = 40  # H
    c.model = _top_level_removed(model_config())
    c.batch_size = 32
    c.num_steps = 100_000
    c.optim = ml_collections.ConfigDict(
        dict(lr=1e-4, weight_decay=1e-4, b1=0.9, b2=0.999, eps=1e-8, warmup_steps=0, schedule="constant",
             final_lr_ratio=0.0, grad_clip=0.0)
    )
    c.loss = ml_collections.ConfigDict(
        dict(wpa_weight=losses.LAMBDA_WPA, rho_l=losses.RHO_L, rho_u=losses.RHO_U, kl_weight=10.0))
    c.data = ml_collections.ConfigDict(
        dict(
            dir="",  # "" -> data/<task>_<H>x<W>_<cameras>[_<non-default recording settings>]
            episodes=100,  # demonstrations recorded (and used); validation split taken from them
            val_fraction=0.1,
            split_seed=0,
            record_seed=0,
            record_batch=25,  # episodes simulated at once while recording
            record_if_missing=True,
            loader="grain",  # grain (host workers) | device (sample from accelerator memory)
            num_workers=2,
        )
    )
    # envs.make overrides, for recording and evaluation. Table colours: names sampled per episode (the
    # paper's table-colour shift trains on ("black", "purple")); "env.table_color=black" means ("black",).
    c.env = ml_collections.ConfigDict(dict(table_color=("default",), bg_occlusion=(0.0, 0.0)))
    c.log_every = 100
    c.val_every = 2_000
    c.val_batches = 20  # 0 = the whole validation split
    c.checkpoint_every = 2_000
    c.keep_checkpoints = 3
    c.eval = ml_collections.ConfigDict(
        dict(every=0, episodes=50, batch_size=50, execution="ensemble", ensemble_k=0.01, chunk_steps=10, seed=10_000)
    )
    c.pretrained = ml_collections.ConfigDict(dict(resnet18="", efficientnet_b0=""))
    c.sharding = "auto"  # auto | seeds | data
    # The train step compiled in a thread while the initial state is made (device loader only):
    # on | off | auto (on where the device is not a CPU).
    c.compile_ahead = "auto"
    c.distributed = ml_collections.ConfigDict(
        dict(enabled=False, coordinator_address="", num_processes=-1, process_id=-1)
    )
    c.progress = True
    c.max_train_seconds = 0.0  # wall-clock budget of one command (0 = none); the next resumes
    return c


def _apply_smoke(c: ml_collections.ConfigDict) -> None:
    """Tiny model, 64x64, a few hundred steps: minutes on a CPU, demonstrations included."""
    tiny = tiny_act_model_config() if c.policy == "act" else tiny_model_config()
    c.model = _top_level_removed(tiny)
    c.image_size = (64, 64)
    c.horizon = 16
    c.batch_size = 8
    c.num_steps = 300
    c.optim.lr = 3e-4
    c.data.episodes = 10
    c.data.val_fraction = 0.2
    c.data.record_batch = 10
    c.data.num_workers = 0
    c.log_every = 20
    c.val_every = 100
    c.val_batches = 4
    c.checkpoint_every = 100
    c.eval.episodes = 4
    c.eval.batch_size = 4


def _apply_cpu(c: ml_collections.ConfigDict) -> None:
    """Sized for a 2-core CPU while still learning: 96x128, narrow CNNs."""
    c.image_size = (96, 128)
    c.model.backbone_width = 16
    if c.policy == "act":
        c.model.d_model = 256
        c.model.ff_dim = 1024
        c.optim.lr = 1e-4
    else:
        c.model.bg_width_mult = 0.5
        c.model.bg_depth_mult = 0.5
        c.model.ff_dim = 512
        c.model.token_dim = 128
        c.optim.lr = 2e-4
    c.batch_size = 16
    c.num_steps = 6_000
    c.data.episodes = 50
    c.data.record_batch = 25
    c.log_every = 50
    c.val_every = 500
    c.checkpoint_every = 500


def set_path(c: ml_collections.ConfigDict, dotted: str, raw: str) -> None:
    """Sets the field ``dotted`` (e.g. "model.d_model") of ``c`` from the text ``raw`` (a Python
    literal, else the text itself); a field ``c`` lacks is a KeyError."""
    import ast

    node = c
    parts = dotted.split(".")
    for p in parts[:-1]:
        if p not in node:
            raise KeyError(f"config override {dotted}={raw}: no field {p!r}")
        node = node[p]
    if parts[-1] not in node:
        raise KeyError(f"config override {dotted}={raw}: no field {parts[-1]!r} (known: {sorted(node.keys())})")
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw  # a bare string
    old = node[parts[-1]]
    if isinstance(old, tuple) and isinstance(value, (list, str)):
        value = (value,) if isinstance(value, str) else tuple(value)
    if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    node[parts[-1]] = value


def get_config(task: str, arg: str | None = None) -> ml_collections.ConfigDict:
    """``arg``: comma-separated variants and key=value pairs, e.g.
    "smoke,num_seeds=2,model.dec_layers=2" (tuples as "image_size=(240,320)").

    Variants: ``act`` (the ACT baseline), ``smoke`` / ``cpu`` (sizes), ``no_wavelet``,
    ``no_se2md``, ``no_wpm`` (the paper's ablations), ``finetune``; the wavelet-basis study is
    ``model.wavelet=sym5`` etc. They apply in phases (see ``_PHASES``), key=value pairs last.
    ``pretrained.resnet18=PATH`` (or ``pretrained.efficientnet_b0=PATH``) also sets
    ``model.norm=frozen_bn`` unless the argument sets ``model.norm``; with ``act`` it is ACT's own
    trunk (torchvision's ImageNet ResNet18, BatchNorm frozen).
    """
    c = run_config(task)
    items = _split_arg(arg)
    for item in items:
        if "=" not in item and item not in _PHASES:
            raise ValueError(f"unknown config variant {item!r}; known: {VARIANTS} or key=value")
    ordered = sorted(items, key=lambda i: _PHASES.get(i, len(VARIANTS)))  # stable: k=v keep their order
    keys = {i.split("=", 1)[0].strip() for i in items if "=" in i}
    for item in ordered:
        if "=" in item:
            k, v = item.split("=", 1)
            set_path(c, k.strip(), v.strip())
            if k.strip().startswith("pretrained.") and v.strip() and "model.norm" not in keys:
                c.model.norm = "frozen_bn"  # the ImageNet files carry BatchNorm statistics
        elif item == "act":
            _apply_act(c)
        elif item == "smoke":
            _apply_smoke(c)
        elif item == "cpu":
            _apply_cpu(c)
        elif item in _ABLATIONS:
            _apply_ablation(c, item)
        elif item == "finetune":
            _apply_finetune(c)
    return c


def _apply_act(c: ml_collections.ConfigDict) -> None:
    """The ACT baseline trained and evaluated by the same commands: L1 + 10 KL, AdamW lr 1e-5
    (backbone too), weight decay 1e-4, batch 8, temporal ensembling with k = 0.01."""
    c.policy = "act"
    c.model = _top_level_removed(act_model_config())
    c.batch_size = 8
    c.optim.lr = 1e-5
    c.optim.weight_decay = 1e-4
    c.loss.kl_weight = 10.0
    c.eval.execution = "ensemble"
    c.eval.ensemble_k = 0.01


# The paper's ablations of the Wavelet Policy: the PolicyConfig switch each one turns off.
_ABLATIONS = {"no_wavelet": "use_wavelet", "no_se2md": "use_se2md", "no_wpm": "use_wpm"}


def _apply_ablation(c: ml_collections.ConfigDict, name: str) -> None:
    if c.policy != "wavelet":
        raise ValueError(f"config variant {name!r} ablates the Wavelet Policy; it does not apply to policy {c.policy!r}")
    c.model[_ABLATIONS[name]] = False


def _apply_finetune(c: ml_collections.ConfigDict) -> None:
    """The paper's Q2: start every seed from a Transfer Cube run (``wavelet_jax.train.finetune``).

    A fifth of the from-scratch schedule (paper silent; 20k steps at the paper's size, 60 for
    ``smoke``), validating five times as often so the time to convergence is resolved. Success is
    measured once after the timed span (``eval_at_end``), not by rollouts during it.
    ``from_workdir`` must hold a run of the same model (e.g. ``configs/transfer_cube.py`` with the
    same variants); ``checkpoint``: best | latest | a step; ``converge_tol``: relative tolerance
    of "converged" on the best validation L1.
    """
    c.finetune = ml_collections.ConfigDict(
        dict(from_workdir="runs/transfer_cube", checkpoint="best", eval_at_end=True, converge_tol=0.05)
    )
    c.num_steps = max(1, c.num_steps // 5)
    c.val_every = max(1, c.val_every // 5)
    c.eval.every = 0


def _split_arg(arg: str | None) -> list[str]:
    """Splits on commas outside brackets ("image_size=(240,320),smoke" -> two items)."""
    if not arg:
        return []
    items, depth, cur = [], 0, ""
    for ch in arg:
        if ch in "([":
            depth += 1
        elif ch in ")]":
            depth -= 1
        if ch == "," and depth == 0:
            items.append(cur)
            cur = ""
        else:
            cur += ch
    items.append(cur)
    return [i.strip() for i in items if i.strip()]
