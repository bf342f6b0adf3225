"""Train a policy: ``python train.py --config configs/insertion.py --workdir runs/insertion``.

The config file's ``get_config(arg)`` builds the run; ``--config configs/insertion.py:smoke``
passes "smoke" as arg (variants: smoke, cpu, finetune, and key=value pairs joined by commas), and
any field can be overridden afterwards with ``--config.<field>=<value>`` (e.g.
``--config.num_seeds=10 --config.optim.lr=3e-4``). If the dataset named by the config is missing
it is recorded first with the scripted policy. A workdir that already holds checkpoints is resumed.
To end a running command early without losing work, create a file named STOP in the workdir: the
run stops at its next step as at the end of ``--config.max_train_seconds`` (a budget from the step
loop's start) or at ``--config.train_until`` (a deadline, Unix time): validated, checkpointed, the
file removed, and the same command resumes it later.
Outputs in the workdir: checkpoints/ (latest), best/ (best validation), config.json,
metrics.jsonl, tensorboard/, summary.json, and for the finetune variant finetune.json
(parameter change from the source run, R_fine, time, success: ``wavelet_jax/train/finetune.py``).
"""

from __future__ import annotations

import sys

from wavelet_jax.xla_flags import apply_default_flags

apply_default_flags()  # before JAX starts a backend: XLA reads XLA_FLAGS once (wavelet_jax/xla_flags.py)

from absl import app, flags, logging  # noqa: E402
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Run config file (configs/<task>.py[:variant,key=value,...]).", lock_config=True
)
_WORKDIR = flags.DEFINE_string("workdir", None, "Directory for checkpoints and metrics (resumed if it exists).")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if not flags.FLAGS["verbosity"].present:  # orbax's per-save INFO lines would bury the progress bar
        logging.set_verbosity(logging.WARNING)
    from wavelet_jax.train import ConfigError, NonFiniteLossError, train_and_evaluate
    from wavelet_jax.train.checkpoint import CheckpointError

    try:
        summary = train_and_evaluate(_CONFIG.value, _WORKDIR.value)
    except (ConfigError, NonFiniteLossError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    best = ", ".join(f"{v:.4f}" for v in summary["best_val_l1"])
    print(f"done: {summary['steps']} steps in {summary['wall_time_s']:.0f} s; best validation L1 per seed: {best}")
    return 0


if __name__ == "__main__":
    app.run(main)
