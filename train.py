"""Train a policy: ``python train.py --config configs/insertion.py --workdir runs/insertion``.

The config file's ``get_config(arg)`` builds the run; ``--config configs/insertion.py:smoke``
passes "smoke" as arg (variants: smoke, cpu, finetune, and key=value pairs joined by commas), and
any field can be overridden afterwards with ``--config.<field>=<value>`` (e.g.
``--config.num_seeds=10 --config.optim.lr=3e-4``). If the dataset named by the config is missing
(or short of ``config.data.episodes``) it is recorded first with the scripted policy
(``wavelet_jax.data.record``), unless ``config.data.record_if_missing`` is False; a directory of
episodes written by other software (ACT's, say) is only read, all its episodes unless
``config.data.episodes`` is given. Bad input (config, dataset, workdir) is one line ``error: ...`` on
stderr and exit code 2, before anything is written (``--debug``: a traceback). A workdir that
already holds checkpoints is resumed; ``--config.max_train_seconds`` ends a command early
(validated, checkpointed) and the same command resumes it later.
Outputs in the workdir: checkpoints/ (latest), best/ (best validation), config.json,
metrics.jsonl, tensorboard/, summary.json, and for the finetune variant finetune.json
(parameter change from the source run, R_fine, time, success: ``wavelet_jax/train/finetune.py``).
"""

from __future__ import annotations

import sys

from absl import app, flags, logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Run config file (configs/<task>.py[:variant,key=value,...]).", lock_config=True
)
_WORKDIR = flags.DEFINE_string("workdir", None, "Directory for checkpoints and metrics (resumed if it exists).")
_DEBUG = flags.DEFINE_bool("debug", False, "A traceback for input errors too (printed as one line otherwise).")
flags.mark_flags_as_required(["config", "workdir"])


def record_missing(config, episodes_given: bool = True) -> None:
    """Validates the episodes the config's dataset holds, then records the scripted demonstrations it
    lacks (process 0; the others wait). A directory with episodes not written by the recorder is only
    read: without ``episodes_given`` (``config.data.episodes`` named by the user), all its episodes."""
    import jax

    from wavelet_jax.data import episodes
    from wavelet_jax.train.config import ConfigError
    from wavelet_jax.train.loop import data_dir_of, dataset_shortfall

    data_dir = data_dir_of(config)
    if have := len(episodes.list_episodes(data_dir, require=False)):  # every episode, before any recording
        episodes.validate_dataset(data_dir, tuple(config.cameras))
    if not episodes.written_by_recorder(data_dir):
        if not episodes_given:
            config.data.episodes = have
        return  # train_and_evaluate refuses a shortfall
    missing = dataset_shortfall(config)
    if not missing:
        return
    if not config.data.record_if_missing:
        raise ConfigError(f"config.data.dir {data_dir} lacks {missing} of config.data.episodes = "
                          f"{config.data.episodes} episodes, and config.data.record_if_missing is False; "
                          "record them (python -m wavelet_jax.data.record --resume) or lower config.data.episodes")
    if jax.process_index() == 0:
        from wavelet_jax.data import record

        print(f"recording {missing} scripted '{config.task}' episodes into {data_dir}", flush=True)
        record.record_dataset(
            task=config.task, out=data_dir, episodes=int(config.data.episodes), seed=int(config.data.record_seed),
            image_size=tuple(config.image_size), cameras=tuple(config.cameras),
            batch_size=int(config.data.record_batch), resume=True, env_overrides=dict(config.env.to_dict()),
        )
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("dataset recorded")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if not flags.FLAGS["verbosity"].present:  # orbax's per-save INFO lines would bury the progress bar
        logging.set_verbosity(logging.WARNING)
    from wavelet_jax.cli import UserError, report
    from wavelet_jax.evaluation.harness import TrainingEvaluator
    from wavelet_jax.train import train_and_evaluate
    from wavelet_jax.train.config import check_config
    from wavelet_jax.train.loop import check_workdir

    try:  # everything checked before anything is written (the dataset, then the workdir)
        check_config(_CONFIG.value)
        check_workdir(_CONFIG.value, _WORKDIR.value)
        record_missing(_CONFIG.value, episodes_given=any("data.episodes" in a for a in sys.argv[1:]))
        summary = train_and_evaluate(_CONFIG.value, _WORKDIR.value, make_evaluator=TrainingEvaluator)
    except UserError as e:
        if _DEBUG.value:
            raise
        return report(e)
    best = ", ".join(f"{v:.4f}" for v in summary["best_val_l1"])
    print(f"done: {summary['steps']} steps in {summary['wall_time_s']:.0f} s; best validation L1 per seed: {best}")
    return 0


if __name__ == "__main__":
    from wavelet_jax.cli import absl_flags_parser

    app.run(main, flags_parser=absl_flags_parser)
