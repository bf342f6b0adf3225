"""Checkpoints of a workdir, and rebuilding a policy from a workdir alone.

Layout of a workdir::

    config.json            the run config (also inside every checkpoint)
    checkpoints/<step>/    latest checkpoints (orbax): state, data_iter (grain), meta (JSON)
    best/<step>/           best-validation parameters of every seed (orbax): params, meta
    metrics.jsonl, tensorboard/

``meta`` holds the config, the normalisation statistics, the seeds and the per-seed best steps, so
``load_policy(workdir)`` needs no dataset and no training code. Saves are synchronous (a failed write
raises in its call), each step into a temporary folder renamed when complete. An unreadable step is
reported and the next older one used. Latest checkpoints hold the parameters as one flat vector
(``wavelet_jax.flat``); ``restore_latest`` refuses one that holds the tree (an older layout).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from wavelet_jax.cli import UserError
from wavelet_jax.data import episodes
from wavelet_jax.data.stats import NormStats
from wavelet_jax.flat import FlatLayout
from wavelet_jax.models.common import REMOVED_KEYS as REMOVED_MODEL_KEYS
from wavelet_jax.policies import build_policy, zeros_batch

log = logging.getLogger(__name__)


class CheckpointError(UserError, RuntimeError):
    """No usable checkpoint (missing, of an older layout, of another run, or every step unreadable), or
    a checkpoint write that failed."""

    hint = "pass the workdir of a train.py run of this config, or train in a new --workdir"


_READ_ONLY_NOTICE = "Given directory is read only"  # orbax warns so for every read-only manager


def _not_read_only_notice(record: logging.LogRecord) -> bool:
    return not str(record.msg).startswith(_READ_ONLY_NOTICE)


class _StepFolder(ocp.path.atomicity.AtomicRenameTemporaryPath):
    """Orbax's step folder, renamed when complete; ``at_boundary`` is called before the rename."""

    async def finalize(self):
        episodes.at_boundary("checkpoint_rename", self.get_final())
        await super().finalize()


def _manager(directory: Path, keep: int, read_only: bool = False) -> ocp.CheckpointManager:
    # A read-only manager keeps nothing and saves nothing; saying so up front spares orbax's
    # warnings that it overrode those options.
    options = ocp.CheckpointManagerOptions(
        max_to_keep=None if read_only else keep, save_interval_steps=0 if read_only else 1,
        create=not read_only, read_only=read_only, enable_async_checkpointing=False, temporary_path_class=_StepFolder,
    )
    absl_log = logging.getLogger("absl")
    absl_log.addFilter(_not_read_only_notice)
    try:
        return ocp.CheckpointManager(directory.absolute(), options=options)
    finally:
        absl_log.removeFilter(_not_read_only_notice)


def latest_manager(workdir: str | os.PathLike, keep: int = 2, read_only: bool = False) -> ocp.CheckpointManager:
    return _manager(Path(workdir) / "checkpoints", keep, read_only)


def best_manager(workdir: str | os.PathLike, read_only: bool = False) -> ocp.CheckpointManager:
    return _manager(Path(workdir) / "best", 1, read_only)


def _item_metadata(mngr: ocp.CheckpointManager, step: int, item: str):
    """The array metadata tree of ``item`` of a step (read from the item folder itself: the
    checkpointer would also look there for the step folder's metadata file and warn it is missing)."""
    md = ocp.StandardCheckpointHandler().metadata(Path(mngr.directory) / str(step) / item)
    tree = getattr(md, "item_metadata", md)
    return getattr(tree, "tree", tree)


def _local_restore(mngr: ocp.CheckpointManager, step: int, item: str) -> ocp.args.StandardRestore:
    """Restore arguments that place every array of ``item`` whole on this process's first device.

    Without a target, orbax rebuilds the shardings the checkpoint was saved with, which fails when
    the run trained on another device count (data- or seed-parallel) than the one reading it.
    """
    tree = _item_metadata(mngr, step, item)
    dev = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = jax.tree.map(
        lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=dev), tree,
        is_leaf=lambda m: hasattr(m, "shape") and hasattr(m, "dtype"),
    )
    return ocp.args.StandardRestore(target)


def _try_steps(mngr: ocp.CheckpointManager, restore_fn, what: str):
    """Restores the newest readable step; reports each unreadable one. -> (step, restored)."""
    steps = sorted(mngr.all_steps(), reverse=True)
    if not steps:
        raise CheckpointError(f"no {what} checkpoints in {mngr.directory}")
    errors = []
    for step in steps:
        try:
            return step, restore_fn(step)
        except UserError:  # not a damaged step: a checkpoint of another run, say
            raise
        except Exception as e:  # orbax raises many types for a damaged step
            msg = f"{what} checkpoint step {step} in {mngr.directory} is unreadable ({type(e).__name__}: {e})"
            print(f"warning: {msg}; trying an older step", flush=True)
            errors.append(msg)
    raise CheckpointError("; ".join(errors) + f"; no {what} step is readable: train in a new --workdir")


def restore_latest(mngr: ocp.CheckpointManager, abstract_state, data_iter=None, check=None):
    """-> (step, state, meta) of the newest readable checkpoint (restoring ``data_iter`` in place).
    ``check(meta, step folder)`` sees each step's meta before its state is read (it raises
    ``CheckpointError`` for a checkpoint of another run)."""
    import grain

    def restore(step):
        if check is not None:
            check(mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"],
                  Path(mngr.directory) / str(step))
        try:
            params = _item_metadata(mngr, step, "state")["params"]
        except Exception:  # noqa: BLE001 -- an unreadable step: the restore below reports it
            params = {"flat": None}
        if not (isinstance(params, dict) and set(params) == {"flat"}):
            raise CheckpointError(
                f"workdir {Path(mngr.directory).parent}: its latest checkpoint (step {step}) holds the parameters "
                "as a tree, a train-state layout this version no longer reads (the parameters are one flat "
                "vector now); evaluate it as it is, or train in a new --workdir"
            )
        items = dict(state=ocp.args.StandardRestore(abstract_state), meta=ocp.args.JsonRestore())
        if data_iter is not None:
            items["data_iter"] = grain.checkpoint.CheckpointRestore(data_iter)
        out = mngr.restore(step, args=ocp.args.Composite(**items))
        return out["state"], out["meta"]

    step, (state, meta) = _try_steps(mngr, restore, "latest")
    return step, state, meta


def load_meta(workdir: str | os.PathLike) -> dict:
    """The run's ``config.json`` content (written before training starts), without the model
    fields of ``REMOVED_MODEL_KEYS``."""
    path = Path(workdir) / "config.json"
    if not path.exists():
        raise CheckpointError(f"{workdir}: not a training workdir (no config.json); pass the workdir of a train.py run")
    meta = json.loads(path.read_text())
    for key in REMOVED_MODEL_KEYS:
        meta.get("config", {}).get("model", {}).pop(key, None)
    return meta


class LoadedPolicy:
    """A policy rebuilt from a workdir: ``pdef``, per-seed ``variables`` (leading seed axis S),
    ``stats``, ``config``, the checkpoint ``step`` and which ``seeds`` were loaded."""

    def __init__(self, pdef, variables, stats: NormStats, config, step: int, seeds: Sequence[int], source: str):
        self.pdef, self.variables, self.stats, self.config = pdef, variables, stats, config
        self.step, self.seeds, self.source = step, list(seeds), source

    def seed_variables(self, i: int):
        """Variables of the i-th loaded seed (no seed axis)."""
        return jax.tree.map(lambda x: x[i], self.variables)


# Fields of a run config that a checkpoint must share with its workdir's config.json to be
# evaluated as that run (another task, camera set, image size or method cannot be).
_RUN_FIELDS = ("task", "cameras", "image_size", "policy", "horizon")


def _check_same_run(config, ck_meta: dict, where: Path, workdir: Path) -> None:
    ck_config = ck_meta.get("config") or {}
    for key in _RUN_FIELDS:
        if key not in ck_config or key not in config:
            continue
        ours, theirs = config[key], ck_config[key]
        if isinstance(ours, (list, tuple)):
            ours, theirs = list(ours), list(theirs) if isinstance(theirs, (list, tuple)) else theirs
        if ours != theirs:
            raise CheckpointError(
                f"checkpoint {where} was trained with {key} = {theirs!r}, but {workdir / 'config.json'} "
                f"says {key} = {ours!r}: it is a checkpoint of another run"
            )


def _param_tree(pdef, config, params):
    """The parameter tree of a latest checkpoint's ``params``: the state holds them as one vector
    (``FlatParams``: ``{"flat": [S, P]}`` once restored without a target), laid out as the model's
    initial parameters; a tree (checkpoints written before the flat vector) is returned as it is."""
    if not (isinstance(params, dict) and set(params) == {"flat"}):
        return params
    abstract = jax.eval_shape(pdef.init, jax.random.key(0), zeros_batch(config, 1))
    layout = FlatLayout.of(abstract["params"])
    flat = np.asarray(params["flat"])
    if flat.shape[-1] != layout.size:
        raise CheckpointError(f"its parameter vector holds {flat.shape[-1]} values, but the model of its config has {layout.size}")
    return jax.tree.map(np.asarray, layout.unflatten(jnp.asarray(flat)))


def load_policy(
    workdir: str | os.PathLike, checkpoint: str | int = "best", seeds: Sequence[int] | None = None
) -> LoadedPolicy:
    """Rebuilds the policy of a workdir: config + statistics + parameters of ``checkpoint``.

    ``checkpoint``: "best" (best validation, per seed), "latest", or a step number of the latest
    checkpoints. ``seeds``: indices into the run's seed list (None = all).
    """
    workdir = Path(workdir)
    if not workdir.is_dir():
        raise CheckpointError(f"workdir {workdir} does not exist")
    meta = load_meta(workdir)
    config = ml_collections.ConfigDict(meta["config"])
    pdef = build_policy(config)
    run_seeds = list(meta["seeds"])
    index = list(range(len(run_seeds))) if seeds is None else list(seeds)
    for i in index:
        if not 0 <= i < len(run_seeds):
            raise CheckpointError(f"seed index {i} out of range: {workdir} trained {len(run_seeds)} seed(s)")

    if checkpoint == "best":
        mngr = best_manager(workdir, read_only=True)
        if not (workdir / "best").exists() or not mngr.all_steps():
            raise CheckpointError(f"{workdir}: no best checkpoint yet (no validation has run)")
        step, out = _try_steps(
            mngr, lambda s: mngr.restore(s, args=ocp.args.Composite(params=_local_restore(mngr, s, "params"), meta=ocp.args.JsonRestore())), "best"
        )
        tree, ck_meta = out["params"], out["meta"]
    else:
        mngr = latest_manager(workdir, read_only=True)
        if not (workdir / "checkpoints").exists() or not mngr.all_steps():
            raise CheckpointError(f"{workdir}: no checkpoints")
        if checkpoint != "latest":
            try:
                want = int(checkpoint)
            except (TypeError, ValueError):
                raise CheckpointError(f"checkpoint must be 'best', 'latest' or a step number, got {checkpoint!r}") from None
            if want not in mngr.all_steps():
                raise CheckpointError(f"{workdir}: no checkpoint at step {want}; available: {sorted(mngr.all_steps())}")

        def restore(s):
            return mngr.restore(s, args=ocp.args.Composite(state=_local_restore(mngr, s, "state"), meta=ocp.args.JsonRestore()))

        step, out = _try_steps(mngr, restore, "latest") if checkpoint == "latest" else (want, restore(want))
        state, ck_meta = out["state"], out["meta"]
        tree = {"params": state["params"], "consts": state["consts"]}
    _check_same_run(config, ck_meta, Path(mngr.directory) / str(step), workdir)
    tree["params"] = _param_tree(pdef, config, tree["params"])  # after the check: it names a changed config
    stats = NormStats.from_dict(ck_meta["stats"])
    sel = lambda x: np.asarray(x)[np.asarray(index)]  # noqa: E731
    params = jax.tree.map(sel, tree["params"])
    consts = jax.tree.map(sel, tree["consts"]) if tree.get("consts") is not None else {}
    variables = jax.vmap(pdef.variables)(params, consts) if consts else {"params": params}
    return LoadedPolicy(pdef, variables, stats, config, int(step), [run_seeds[i] for i in index], str(checkpoint))
