"""The training run: ``train_and_evaluate(config, workdir)``: config checks, data (which must
exist), model and state, resume, the loop (train step, validation, best parameters, rollout
evaluation, checkpoints, metrics), final save.

The seeds ``config.seed, config.seed + 1, ...`` train in one process: every state leaf carries a
leading seed axis and the steps are ``jax.vmap``-ed, while each seed's parameters, optimizer, PRNG
and data order depend only on its own seed.
"""

from __future__ import annotations

import functools
import itertools
import json
import logging
import os
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from tqdm.auto import tqdm

from wavelet_jax import checkpoint as ckpt
from wavelet_jax.cli import UserError
from wavelet_jax.data import episodes, lerobot
from wavelet_jax.data import memory as data_memory
from wavelet_jax.data import pipeline
from wavelet_jax.data.stats import compute_stats, load_or_compute_stats, write_json_atomic
from wavelet_jax.models.common import count_params
from wavelet_jax.models.xla import compile_options
from wavelet_jax.policies import build_policy, zeros_batch
from wavelet_jax.train import finetune
from wavelet_jax.train.config import ConfigError, check_config, config_fingerprint
from wavelet_jax.train.metrics import MetricsWriter
from wavelet_jax.train.pretrained import load_pretrained
from wavelet_jax.train.sharding import make_layout, over_seeds, over_seeds_eval
from wavelet_jax.train.state import (create_train_state, host_device, make_eval_step, make_optimizer, make_train_step,
                                      metrics_ring, update_best, with_metrics_ring)

__all__ = ["train_and_evaluate", "NonFiniteLossError", "ConfigError", "data_dir_of", "dataset_shortfall",
           "episode_kwargs", "loader_kwargs", "write_config", "check_workdir"]

log = logging.getLogger(__name__)


class NonFiniteLossError(UserError, RuntimeError):
    """The loss became NaN or inf; the run stopped and the last good checkpoint is intact."""


def data_dir_of(config: ml_collections.ConfigDict) -> Path:
    """``config.data.dir`` (a LeRobot dataset's hdf5 copy: ``lerobot.episode_dir``), or (when empty) ``data/<task>_<H>x<W>_<cameras>`` followed by every
    recording setting that is not its default, so that demonstrations recorded under other settings
    are never reused: table colours (``_table-black-purple``), background occlusion
    (``_occlusion-0.06-0.1``), any other ``config.env`` override (``_episode_length-24``) and the
    recorder's seed (``_seed-3``)."""
    if config.data.dir:
        return lerobot.episode_dir(config.data.dir)
    h, w = config.image_size
    name = f"{config.task}_{h}x{w}_{'-'.join(config.cameras)}"
    env = config.env.to_dict()
    colors = env.pop("table_color", "default")
    colors = (colors,) if isinstance(colors, str) else tuple(colors)
    if colors != ("default",):
        name += "_table-" + "-".join(colors)
    lo, hi = env.pop("bg_occlusion", (0.0, 0.0))
    if hi > 0:
        name += f"_occlusion-{lo:g}-{hi:g}"
    name += "".join(f"_{k}-{v}" for k, v in sorted(env.items()))
    if int(config.data.record_seed):
        name += f"_seed-{int(config.data.record_seed)}"
    return Path("data") / name


def dataset_shortfall(config: ml_collections.ConfigDict) -> int:
    """How many episodes the config's dataset lacks (0: it holds ``config.data.episodes`` or is LeRobot's)."""
    if lerobot.is_lerobot(config.data.dir):
        return 0
    data_dir = data_dir_of(config)
    have = len(episodes.list_episodes(data_dir, require=False)) if data_dir.exists() else 0
    return max(0, int(config.data.episodes) - have)


def episode_kwargs(config) -> dict:
    """The episodes (the first ``config.data.episodes``) and their split, as ``pipeline.select_episodes``
    takes them: what every reader of a run's dataset must share with training."""
    return dict(val_fraction=float(config.data.val_fraction), split_seed=int(config.data.split_seed),
                episodes=int(config.data.episodes))


def loader_kwargs(config) -> dict:
    """``episode_kwargs`` and the image size, as the loaders (grain, device arrays) take them."""
    return dict(episode_kwargs(config), image_size=tuple(config.image_size))


def _data_keys(seeds) -> jax.Array:
    # Apart from the init/dropout keys: the device sampler's key of step t is fold_in(data_key, t).
    return jnp.stack([jax.random.key_data(jax.random.fold_in(jax.random.key(int(s)), 0x0DA7A)) for s in seeds])


def _host(tree) -> Any:
    return jax.tree.map(lambda x: np.asarray(jax.device_get(x)), tree)


def _meta(config, stats, seeds, extra=None) -> dict:
    out = dict(config=config.to_dict(), stats=stats.to_dict(), seeds=list(seeds), **(extra or {}))
    return json.loads(json.dumps(out, default=_json_default))


def _json_default(o):
    if isinstance(o, (np.generic, np.ndarray)):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _same_run(old: dict, config, where: str) -> None:
    old_fp, new_fp = config_fingerprint(ml_collections.ConfigDict(old)), config_fingerprint(config)
    if old_fp != new_fp:
        diff = sorted(k for k in set(old_fp) | set(new_fp) if old_fp.get(k) != new_fp.get(k))
        raise ConfigError(f"{where} holds a run with a different config (fields {diff}); "
                          "use another --workdir or the same config")


def check_workdir(config, workdir: str | os.PathLike) -> None:
    """Raises ``ConfigError`` unless ``workdir`` is new or holds this run (its ``config.json`` describes
    the same run); checkpoints without a ``config.json`` are refused. Reads only."""
    workdir = Path(workdir)
    if (workdir / "config.json").exists():
        _same_run(ckpt.load_meta(workdir)["config"], config, f"workdir {workdir}")
    elif any(p.is_dir() and any(p.iterdir()) for p in (workdir / "checkpoints", workdir / "best")):
        raise ConfigError(f"{workdir / 'config.json'}: missing, but the workdir holds checkpoints; put the run's "
                          "config.json back or use another --workdir")


def write_config(workdir: Path, config, stats, seeds) -> None:
    """Writes ``config.json`` (atomically); an existing one must describe the same run."""
    check_workdir(config, workdir)
    if jax.process_index() == 0:
        write_json_atomic(workdir / "config.json", _meta(config, stats, seeds))


def _init_distributed(config) -> None:
    dist = config.distributed
    if dist.enabled:
        keys = ("coordinator_address", "num_processes", "process_id")
        jax.distributed.initialize(**{k: dist[k] for k in keys if dist[k] not in (None, "", -1)})


def _compile_ahead(config) -> bool:
    """``config.compile_ahead``: "on", "off" or "auto" (on where the device is not a CPU)."""
    v = config.compile_ahead
    return jax.default_backend() != "cpu" if v == "auto" else v == "on"


class _AheadCompile:
    """Compiles ``jobs`` = [(name, jitted, args_fn)] one after another in a thread, each as
    ``jitted.lower(*args_fn()).compile()``. ``call(name, jitted, *args)`` waits for that program,
    runs it and returns its output with the function for later calls: the compiled program, or
    ``jitted`` where compiling ahead failed or the program refuses the actual arguments."""

    def __init__(self, jobs):
        import threading

        self.exes, self.errors, self.seconds = {}, {}, {}
        self.done = {name: threading.Event() for name, _, _ in jobs}
        self.pending = set(self.done)  # the programs not called yet

        def run():
            for name, jitted, args_fn in jobs:
                t0 = time.time()
                try:
                    self.exes[name] = jitted.lower(*args_fn()).compile()
                except Exception as e:  # noqa: BLE001 -- that program compiles as without this
                    self.errors[name] = f"{type(e).__name__}: {e}"
                self.seconds[name] = time.time() - t0
                self.done[name].set()

        self.thread = threading.Thread(target=run, name="ahead-compile", daemon=True)
        self.thread.start()

    def wait(self, name, timing=None):
        """Waits for program ``name`` -> it compiled, or None where compiling it failed."""
        self.pending.discard(name)
        t0 = time.time()
        self.done[name].wait()
        if timing is not None:
            timing[f"ahead_{name}_compile_s"] = self.seconds[name]
            timing[f"ahead_{name}_wait_s"] = time.time() - t0  # of its first call, waiting for that compile
        if name in self.errors:
            log.warning("compiling the %s program ahead failed (%s); compiling it now", name, self.errors[name])
        return self.exes.get(name)

    def call(self, name, jitted, *args, timing=None):
        exe = self.wait(name, timing)
        if exe is not None:
            try:
                return exe(*args), exe
            except Exception as e:  # arguments unlike the abstract ones are refused before running
                if any(x.is_deleted() for x in jax.tree.leaves(args) if isinstance(x, jax.Array)):
                    raise  # it ran (the state was donated): a failure of the step itself
                log.warning("the %s program compiled ahead refused its arguments (%s: %s); compiling it now",
                            name, type(e).__name__, e)
        return jitted(*args), jitted


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike,
                       on_first_step: Callable[[float], None] | None = None,
                       before_first_step: Callable[[], None] | None = None,
                       make_evaluator: Callable[..., Callable[[dict], dict]] | None = None) -> dict:
    """Trains (or resumes) the run of ``config`` in ``workdir``; returns a summary dict.

    ``on_first_step(seconds)`` is called once this command's first step has run (compile included);
    ``before_first_step()`` once the run is set up, before its first step is compiled (its time is
    ``timing_s["wait_s"]``, outside ``max_train_seconds``). ``make_evaluator(config, pdef, stats)``
    -> ``evaluator(variables of every seed) -> {name: [S]}``, the rollouts that ``config.eval.every``
    > 0 (of the best-validation parameters so far) and fine-tuning's ``eval_at_end`` (of the final
    ones) need (train.py passes ``harness.TrainingEvaluator``).

    Everything is checked before anything is written: ``ConfigError`` for a bad config, a short dataset
    or a workdir of another run, ``EpisodeError`` for a bad episode, ``CheckpointError`` for a checkpoint
    that cannot be resumed. ``NonFiniteLossError`` when the loss stops being finite, ``CheckpointError``
    when a checkpoint write fails (the run stops; the last good checkpoint stays intact).
    """
    check_config(config)
    if int(config.eval.every) > 0 and make_evaluator is None:
        raise ConfigError("config.eval.every > 0 needs an evaluator: pass make_evaluator (e.g. "
                          "wavelet_jax.evaluation.harness.TrainingEvaluator) or set config.eval.every = 0")
    ft = finetune.setup(config, workdir, make_evaluator)  # a no-op without config.finetune; checks it now
    pdef = build_policy(config)
    pretrained = load_pretrained(config, pdef)  # None without config.pretrained files; checks them now
    data_dir = data_dir_of(config)
    ours = episodes.written_by_recorder(data_dir)
    if missing := dataset_shortfall(config):
        how = ("train.py records them" if ours else "they are not the recorder's, so nothing is recorded there: "
               "lower config.data.episodes")
        raise ConfigError(f"config.data.dir {data_dir} lacks {missing} of config.data.episodes = "
                          f"{config.data.episodes} episodes; {how}")
    workdir = Path(workdir)
    check_workdir(config, workdir)
    _init_distributed(config)
    t_start = time.time()
    seeds = [int(config.seed) + i for i in range(int(config.num_seeds))]
    S, B, H = len(seeds), int(config.batch_size), int(config.horizon)
    cameras = tuple(config.cameras)

    # Where a command's time goes (summary.json "timing_s").
    timing = {"data_s": time.time() - t_start}
    train_paths = [i.path for i in pipeline.select_episodes(data_dir, cameras, "train", **episode_kwargs(config))]
    stats = load_or_compute_stats(data_dir, train_paths) if ours else compute_stats(train_paths)

    example = zeros_batch(config, 1)
    abstract_vars = jax.eval_shape(pdef.init, jax.random.key(0), example)
    num_params = count_params(abstract_vars["params"])
    if jax.process_index() == 0:
        print(f"{pdef.name} policy: {num_params / 1e6:.2f} M parameters; {S} seed(s) {seeds}, batch {B}, "
              f"{int(config.num_steps)} steps", flush=True)
    tx = make_optimizer(config, pdef.trainable(abstract_vars), abstract_vars["params"])

    def init_one(seed):
        variables = None
        if pretrained is not None:
            variables = pretrained(pdef.init(jax.random.key(seed, impl="rbg"), example))
        return create_train_state(pdef, tx, seed, example, variables=variables)

    layout = make_layout(S, B, config.sharding if jax.process_count() == 1 else "data")
    abstract_one = jax.eval_shape(init_one, jnp.int32(0))
    abstract_state = jax.tree.map(lambda x: jax.ShapeDtypeStruct((S,) + x.shape, x.dtype), abstract_one)
    state_sharding = jax.tree.map(lambda _: layout.state, abstract_state)
    abstract_state = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=layout.state),
                                  abstract_state)

    def fresh_state():
        # One seed at a time on the host: a seed's initial state does not depend on how many seeds
        # the run has, nor on the accelerator.
        host = host_device()
        init_jit = jax.jit(init_one, compiler_options=compile_options(host.platform if host else None))
        with jax.default_device(host):
            states = [jax.device_get(init_jit(jnp.int32(s))) for s in seeds]
        stacked = jax.tree.map(lambda *xs: np.stack(xs), *states)
        return jax.device_put(stacked, state_sharding)

    on_device = config.data.loader == "device"
    nproc, pid = jax.process_count(), jax.process_index()
    t_input = time.time()
    data_iter = None
    if on_device:
        arrays = jax.device_put(data_memory.load_arrays(data_dir, cameras, "train", **loader_kwargs(config)),
                                layout.replicated)
        data_keys = jax.device_put(_data_keys(seeds), layout.state)
    else:
        data_iter = pipeline.make_loader(data_dir, cameras, H, B // nproc, seed=seeds, split="train",
                                         num_workers=int(config.data.num_workers),
                                         shard=(pid, nproc) if nproc > 1 else None, **loader_kwargs(config))
    timing["setup_input_s"] = time.time() - t_input

    options = compile_options()
    seeds_step = over_seeds(make_train_step(pdef, tx, stats), layout)
    # Each step's metrics stay on the device, in a ring of log_every rows that every flush reads.
    log_every = max(1, int(config.log_every))
    if on_device:
        def step_fn(state, data_keys, arrays):
            bkeys = jax.vmap(lambda k, t: jax.random.fold_in(jax.random.wrap_key_data(k), t))(data_keys, state.step)
            batch = jax.vmap(data_memory.sample_batch, in_axes=(0, None, None, None))(bkeys, arrays, B, H)
            batch = jax.lax.with_sharding_constraint(batch, layout.batch_tree(batch))
            return seeds_step(state, batch)

        ring = metrics_ring(step_fn, log_every, abstract_state, data_keys, arrays)
        train_step = jax.jit(with_metrics_ring(step_fn, log_every),
                             in_shardings=(state_sharding, layout.replicated, layout.state, layout.replicated),
                             out_shardings=(state_sharding, layout.replicated), donate_argnums=(0, 1),
                             compiler_options=options)
    else:
        ring = metrics_ring(seeds_step, log_every, abstract_state, jax.tree.map(
            lambda x: jax.ShapeDtypeStruct((S,) + np.shape(x), np.asarray(x).dtype), example))
        train_step = jax.jit(with_metrics_ring(seeds_step, log_every),
                             in_shardings=(state_sharding, layout.replicated, layout.batch),
                             out_shardings=(state_sharding, layout.replicated), donate_argnums=(0, 1),
                             compiler_options=options)
    ring = jax.device_put(ring, layout.replicated)
    eval_step = jax.jit(over_seeds_eval(make_eval_step(pdef, stats), layout), compiler_options=options)
    best_step_fn = jax.jit(jax.vmap(update_best), out_shardings=state_sharding, donate_argnums=0)

    @functools.cache
    def val_batches() -> list:
        """The validation batches on the host, read once per run (the split's order is fixed)."""
        val_ds = pipeline.make_dataset(data_dir, cameras, H, B, split="val", **loader_kwargs(config))
        return list(itertools.islice(val_ds, int(config.val_batches) or None))

    # The train step (device loader only: grain's first batch is not at hand yet), then the
    # validation step, then the evaluation rollout, compiled in a thread while the initial state is
    # made or restored (and the first steps run); not for a run that waits in before_first_step (it
    # compiles after the wait).
    ahead, evaluator = None, None
    if before_first_step is None and _compile_ahead(config):
        jobs = []
        if on_device:
            jobs.append(("train", train_step, lambda: (abstract_state, ring, data_keys, arrays)))
        if int(config.val_every) > 0:
            def val_args():
                vb = val_batches()[0]
                put = jax.tree.map(lambda x: jax.ShapeDtypeStruct(
                    np.shape(x), jax.dtypes.canonicalize_dtype(np.asarray(x).dtype), sharding=layout.replicated), vb)
                return abstract_state, put

            jobs.append(("val", eval_step, val_args))
        if int(config.eval.every) > 0:  # the in-training rollouts' program, last: one seed's episodes
            evaluator = make_evaluator(config, pdef, stats)
            if hasattr(evaluator, "program_args"):
                jobs.append(("eval", evaluator.rollout, lambda: evaluator.program_args(jax.eval_shape(
                    lambda s: pdef.variables(s.best_params.tree(), s.consts), abstract_one))))
        if jobs:
            ahead = _AheadCompile(jobs)
            if "eval" in ahead.done:  # the first rollouts (in the loop or after it) take it
                evaluator.use_program(lambda: ahead.wait("eval", timing))

    t_state = time.time()
    mngr = ckpt.latest_manager(workdir, int(config.keep_checkpoints)) if (workdir / "checkpoints").is_dir() else None
    last_saved = None
    if mngr is not None and mngr.all_steps():  # the newest readable step of this run
        last_saved, state, _ = ckpt.restore_latest(
            mngr, abstract_state, data_iter, check=lambda meta, where: _same_run(meta["config"], config, f"checkpoint {where}"))
        print(f"resuming {workdir} from step {last_saved}", flush=True)
    start_step = int(last_saved or 0)
    state = fresh_state() if last_saved is None else state
    state = jax.block_until_ready(ft.begin(state, start_step, pdef, tx))
    timing["setup_state_s"] = time.time() - t_state
    workdir.mkdir(parents=True, exist_ok=True)  # every check is done: the first write
    write_config(workdir, config, stats, seeds)
    mngr = ckpt.latest_manager(workdir, int(config.keep_checkpoints)) if mngr is None else mngr
    best_mngr = ckpt.best_manager(workdir)

    def commit(manager, step, what, **items):
        """Writes one checkpoint step synchronously; a failed write stops the run, naming the last good one."""
        try:
            manager.save(step, args=ocp.args.Composite(**items), force=True)
        except Exception as e:  # noqa: BLE001 -- orbax and the file system raise many types
            raise ckpt.CheckpointError(
                f"{manager.directory}: writing the {what} checkpoint of step {step} failed ({type(e).__name__}: {e}); "
                f"the run stopped with its last good checkpoint at step {last_saved} in {mngr.directory}; free space "
                "or fix the folder, then run the same command again") from e
        episodes.at_boundary(what, step)

    def save_best(step):
        best = {"params": state.best_params.tree(), "consts": state.consts}  # the tree, as load_policy reads it
        commit(best_mngr, step, "best", params=ocp.args.StandardSave(best), meta=ocp.args.JsonSave(_meta(
            config, stats, seeds, {"best_step": _host(state.best_step).tolist(), "best_val": _host(state.best_val).tolist()})))

    # Steps past the resumed one (unreadable latest ones; best ones written before a kill that came
    # ahead of their latest checkpoint) are written again on the way; the best parameters of the
    # resumed state are written where the kill came between the two.
    for m in (mngr, best_mngr):
        for s in [s for s in m.all_steps() if s > start_step]:
            m.delete(s)
    last_best = int(np.max(_host(state.best_step)))
    if last_best >= 0 and last_best not in best_mngr.all_steps():
        save_best(last_best)

    writer = MetricsWriter(workdir, start_step)
    num_steps = int(config.num_steps)
    val_every = int(config.val_every)
    ckpt_every = int(config.checkpoint_every)
    eval_every = int(config.eval.every)

    def save_latest(step):
        items = dict(state=ocp.args.StandardSave(state),
                     meta=ocp.args.JsonSave(_meta(config, stats, seeds, {"step": step})))
        if data_iter is not None:
            import grain

            items["data_iter"] = grain.checkpoint.CheckpointSave(data_iter)
        commit(mngr, step, "latest", **items)

    def validate(step):
        nonlocal state, eval_step
        t_val = time.time()
        l1_sum, count = np.zeros(S), np.zeros(S)
        for vb in val_batches():
            vb = jax.device_put(vb, layout.replicated)
            if ahead is not None and "val" in ahead.pending:  # it serves every later validation too
                out, eval_step = ahead.call("val", eval_step, state, vb, timing=timing)
            else:
                out = eval_step(state, vb)
            out = _host(out)
            l1_sum, count = l1_sum + out["l1_sum"], count + out["count"]
        if not count.any():
            raise ConfigError(f"{data_dir}: the validation split yields no batch of {B}")
        val = l1_sum / np.maximum(count, 1)
        prev_best = _host(state.best_val)
        state = best_step_fn(state, jnp.asarray(val, jnp.float32))
        improved = val < prev_best
        writer.write(step, "val", {"l1": val, "best_l1": np.minimum(val, prev_best)})
        ft.on_validation(step, state, writer)
        if improved.any():
            save_best(step)
        dt = time.time() - t_val
        timing.setdefault("first_validation_s", dt)
        timing["validation_s"] = timing.get("validation_s", 0.0) + dt
        return val

    pending: list[int] = []  # steps whose metrics are in the ring, not yet read
    t_last, steps_last = time.time(), start_step

    def flush(step):
        """Fetches the metrics of the steps since the last flush; stops on a non-finite loss."""
        nonlocal t_last, steps_last
        if not pending:
            return
        host_ring = _host(ring)
        rows = [(s, {k: v[(s - 1) % log_every] for k, v in host_ring.items()}) for s in pending]
        pending.clear()
        for s, m in rows:
            bad = ~np.isfinite(m["loss"])
            if bad.any():
                mngr.wait_until_finished()
                good = f"step {last_saved}" if last_saved is not None else "none yet"
                raise NonFiniteLossError(
                    f"non-finite loss {m['loss'].tolist()} at step {s} (seeds {[seeds[i] for i in np.flatnonzero(bad)]}); "
                    f"the run stopped. Last good checkpoint in {workdir / 'checkpoints'}: {good}"
                )
        mean = {k: np.mean([m[k] for _, m in rows], axis=0) for k in rows[-1][1]}
        now = time.time()
        sps = (step - steps_last) / max(now - t_last, 1e-9)
        t_last, steps_last = now, step
        writer.write(step, "train", dict(mean, steps_per_sec=sps))
        return mean, sps

    pbar = tqdm(total=num_steps, initial=start_step, desc=f"train {config.task}", unit="step",
                disable=jax.process_index() != 0 or not config.progress, dynamic_ncols=True)
    pbar.set_postfix_str("compiling the train step", refresh=True)  # until the first step's metrics
    step = start_step
    # max_train_seconds from the loop's start (0 = none): the run stops at the first step past it,
    # as at a boundary (validate, checkpoint), and the next command resumes it.
    time_limit = float(config.max_train_seconds or 0)
    t_wait = time.time()
    if before_first_step is not None:
        before_first_step()
    t_loop = time.time()
    timing["wait_s"] = t_loop - t_wait
    timing["setup_s"] = t_wait - t_start - timing["data_s"]
    stop_at = t_loop + time_limit if time_limit > 0 else float("inf")
    stopped_early = False
    try:
        while step < num_steps:
            if ahead is not None and "train" in ahead.pending:  # it serves every later step too
                (state, ring), train_step = ahead.call("train", train_step, state, ring, data_keys, arrays,
                                                       timing=timing)
            elif on_device:
                state, ring = train_step(state, ring, data_keys, arrays)
            else:
                state, ring = train_step(state, ring, layout.put_batch(next(data_iter)))
            step += 1
            if step == start_step + 1:
                jax.block_until_ready(ring)
                timing["first_step_s"] = time.time() - t_loop
                pbar.set_postfix_str("")
                if jax.process_index() == 0:
                    tqdm.write(f"first step (compile included): {timing['first_step_s']:.1f} s")
                if on_first_step is not None:
                    on_first_step(timing["first_step_s"])
            pending.append(step)
            pbar.update(1)
            stopped_early = step < num_steps and time.time() >= stop_at
            boundary = step == num_steps or stopped_early
            do_val = val_every > 0 and (step % val_every == 0 or boundary)
            do_ckpt = (ckpt_every > 0 and step % ckpt_every == 0) or boundary
            do_eval = eval_every > 0 and (step % eval_every == 0 or boundary)
            if step % log_every == 0 or do_val or do_ckpt or do_eval:
                out = flush(step)
                if out:
                    mean, sps = out
                    pbar.set_postfix(loss=f"{float(np.mean(mean['loss'])):.4f}", sps=f"{sps:.2f}")
            if do_val:
                if "first_validation_s" not in timing:
                    pbar.set_postfix_str("first validation (compiling it)", refresh=True)
                val = validate(step)
                pbar.set_postfix(loss=f"{float(np.mean(mean['loss'])):.4f}", val=f"{float(np.mean(val)):.4f}")
            if do_eval:
                pbar.set_postfix_str(f"rollouts of the best parameters ({int(config.eval.episodes)} a seed)", refresh=True)
                if evaluator is None:
                    evaluator = make_evaluator(config, pdef, stats)
                # The parameters the run would pick now (the paper's protocol): the best validation so far.
                row = evaluator(pdef.variables(state.best_params.tree(), state.consts))
                writer.write(step, "eval", {**row, "params_step": _host(state.best_step)})
            if do_ckpt:
                save_latest(step)
                last_saved = step
            if stopped_early:
                print(f"stopping at step {step} of {num_steps}: max_train_seconds={time_limit:g} reached; "
                      f"the same command resumes from {workdir / 'checkpoints'}", flush=True)
                break
        if not stopped_early:
            ft.finish(step, state, writer, stats)
    finally:
        timing["loop_s"] = time.time() - t_loop
        pbar.close()
        mngr.wait_until_finished()
        best_mngr.wait_until_finished()
        writer.close()
        if data_iter is not None and hasattr(data_iter, "close"):
            data_iter.close()

    timing["finish_s"] = time.time() - t_loop - timing["loop_s"]  # the last checkpoints written
    summary = {"workdir": str(workdir), "params": num_params, "steps": step, "seeds": seeds,
               "best_val_l1": _host(state.best_val).tolist(), "best_step": _host(state.best_step).tolist(),
               "wall_time_s": time.time() - t_start, "timing_s": timing, "complete": step >= num_steps}
    if jax.process_index() == 0:
        write_json_atomic(workdir / "summary.json", summary)
    return summary
