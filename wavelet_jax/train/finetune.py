"""Fine-tuning from another run (the paper's Q2: Transfer Cube -> Transfer Plus) and its metrics.

With ``config.finetune.from_workdir`` seed i starts from source seed i's parameters (and frozen
collections) at ``config.finetune.checkpoint`` (every seed from a one-seed source); optimizer, step,
PRNG and best tracking start fresh, and the WPA reference becomes the source's background encoder.
The models must match (``model_differences``), checked before any work. The loop drives the object
``setup`` returns: ``begin``, ``on_validation`` (metrics row + finetune.json history), ``finish``.
The metrics (``whole_rel``, ``decoder_rel``, per-subband norms and shares, ``r_fine``, times to the
best and to convergence) are defined in ``DEFINITIONS`` (written into finetune.json) and
docs/finetune.md.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from wavelet_jax import checkpoint as ckpt
from wavelet_jax.data.stats import write_json_atomic
from wavelet_jax.flat import FlatParams
from wavelet_jax.train.config import ConfigError, config_fingerprint

__all__ = ["FINE_SUBBANDS", "ALLOWED_MODEL_DIFFERENCES", "DecoderLayout", "FineTuning", "decoder_layout",
           "method_label", "model_differences", "r_fine", "setup", "subband_names", "summarize", "update_sq_norms"]

log = logging.getLogger(__name__)

FINE_SUBBANDS = ("D1", "D2")
# Model fields that may differ between the source and the fine-tuning run: they change neither the
# parameter tree nor what a parameter means (compute dtype, rematerialisation, dropout rate).
ALLOWED_MODEL_DIFFERENCES = ("model.dtype", "model.remat", "model.dropout")
FILENAME = "finetune.json"


def subband_names(levels: int) -> tuple[str, ...]:
    """Names of the subbands in the order of the SE2MD parameter axis: [A_S, D_S, ..., D_1]."""
    levels = int(levels)
    return (f"A{levels}",) + tuple(f"D{s}" for s in range(levels, 0, -1))


@dataclasses.dataclass(frozen=True)
class DecoderLayout:
    """Top-level ``variables["params"]`` keys of the decoder group, and those of them (``subbands``)
    whose leaves carry a leading subband axis in the order ``names`` (empty without SE2MD)."""

    decoder: tuple[str, ...]
    subbands: tuple[str, ...] = ()
    names: tuple[str, ...] = ()

    @property
    def has_subbands(self) -> bool:
        return bool(self.names)


def decoder_layout(config: ml_collections.ConfigDict) -> DecoderLayout:
    """The decoder group of a run config's model (see the module docstring)."""
    if config.policy == "act":
        return DecoderLayout(decoder=("decoder",))
    m = config.model
    if not m.get("use_wavelet", True):
        return DecoderLayout(decoder=("decoder", "decoder_proj"))
    if not m.get("use_se2md", True):
        return DecoderLayout(decoder=("shared_decoder", "shared_proj"))
    keys = ("se2md_decoders", "band_proj")
    return DecoderLayout(decoder=keys, subbands=keys, names=subband_names(int(m.levels)))


def method_label(config: Mapping[str, Any]) -> str:
    """Short name of a run's method for tables and plots: ACT, Wavelet Policy, w/o WT, ..."""
    if config.get("policy", "wavelet") == "act":
        return "ACT"
    m = config["model"]
    off = [name for key, name in (("use_wavelet", "WT"), ("use_se2md", "SE2MD"), ("use_wpm", "WPM")) if not m.get(key, True)]
    label = "Wavelet Policy" if not off else "w/o " + ", ".join(off)
    wavelet = m.get("wavelet", "haar")
    return label if wavelet == "haar" or not m.get("use_wavelet", True) else f"{label} ({wavelet})"


def update_sq_norms(params, init, layout: DecoderLayout, trainable=None) -> dict[str, jax.Array]:
    """Squared norms of ``delta = params - init`` and of ``init`` for ONE seed (jit / vmap it).

    ``trainable``: optional bool tree like ``params``; False leaves count in no group. ->
    {"delta_model", "init_model", "delta_decoder", "init_decoder"} (float32 scalars) and, with
    subbands, {"delta_subband", "init_subband"} (float32 [R]).
    """
    for key in layout.decoder:
        if key not in params:
            raise ValueError(f"update_sq_norms: the parameters have no decoder entry {key!r} (top-level keys: {sorted(params)})")
    mask = trainable if trainable is not None else jax.tree.map(lambda _: True, params)
    R = len(layout.names)
    out = {k: jnp.zeros((), jnp.float32) for k in ("delta_model", "init_model", "delta_decoder", "init_decoder")}
    if R:
        out["delta_subband"] = out["init_subband"] = jnp.zeros((R,), jnp.float32)
    leaves = zip(jax.tree_util.tree_flatten_with_path(params)[0], jax.tree.leaves(init), jax.tree.leaves(mask))
    for (path, p), p0, keep in leaves:
        if not keep:
            continue
        top = getattr(path[0], "key", str(path[0]))
        p0 = jnp.asarray(p0, jnp.float32)
        d = jnp.asarray(p, jnp.float32) - p0
        groups = ("model", "decoder") if top in layout.decoder else ("model",)
        for g in groups:
            out[f"delta_{g}"] += jnp.sum(d * d)
            out[f"init_{g}"] += jnp.sum(p0 * p0)
        if top in layout.subbands:
            if np.ndim(p) < 1 or np.shape(p)[0] != R:
                name = "/".join(str(getattr(k, "key", k)) for k in path)
                raise ValueError(f"update_sq_norms: {name} has shape {np.shape(p)}; expected a leading subband axis "
                                 f"of size {R} ({', '.join(layout.names)})")
            axes = tuple(range(1, np.ndim(p)))
            out["delta_subband"] += jnp.sum(d * d, axis=axes)
            out["init_subband"] += jnp.sum(p0 * p0, axis=axes)
    return out


def r_fine(subband_sq: Sequence[float], names: Sequence[str]) -> float:
    """(||delta_D1||^2 + ||delta_D2||^2) / sum_R ||delta_R||^2 from per-subband squared update
    norms in the order ``names``; the fine subbands that exist count (only D1 for S = 1).
    NaN when nothing changed."""
    sq = np.asarray(subband_sq, np.float64)
    if sq.shape != (len(names),):
        raise ValueError(f"r_fine: {sq.shape[0] if sq.ndim else sq} squared norms for subbands {tuple(names)}")
    total = float(sq.sum())
    if total <= 0.0:
        return math.nan
    return float(sum(sq[i] for i, n in enumerate(names) if n in FINE_SUBBANDS) / total)


def _ratio(a: float, b: float) -> float:
    return float(a / b) if b > 0 else math.nan


def summarize(sq: Mapping[str, Any], layout: DecoderLayout) -> list[dict[str, Any]]:
    """One metrics dict per seed from ``update_sq_norms`` output with a leading seed axis: whole_/decoder_
    norm and rel, and subband_norm / _rel / _share ({name: value}) and r_fine (None without subbands)."""
    get = {k: np.asarray(jax.device_get(v), np.float64) for k, v in sq.items()}
    rows = []
    for i in range(get["delta_model"].shape[0]):
        row = {}
        for group, name in (("model", "whole"), ("decoder", "decoder")):
            row[f"{name}_norm"] = math.sqrt(get[f"delta_{group}"][i])
            row[f"{name}_rel"] = _ratio(row[f"{name}_norm"], math.sqrt(get[f"init_{group}"][i]))
        row.update(subband_norm=None, subband_rel=None, subband_share=None, r_fine=None)
        if layout.has_subbands:
            dsq, isq = get["delta_subband"][i], get["init_subband"][i]
            total = float(dsq.sum())
            row["subband_norm"] = {n: math.sqrt(dsq[r]) for r, n in enumerate(layout.names)}
            row["subband_rel"] = {n: _ratio(math.sqrt(dsq[r]), math.sqrt(isq[r])) for r, n in enumerate(layout.names)}
            row["subband_share"] = {n: _ratio(dsq[r], total) for r, n in enumerate(layout.names)}
            row["r_fine"] = r_fine(dsq, layout.names)
        rows.append(row)
    return rows


def _writer_metrics(rows: list[dict], layout: DecoderLayout) -> dict[str, np.ndarray]:
    """Per-seed rows -> {name: [S]} for ``MetricsWriter`` (subband entries only where they apply)."""
    out = {k: np.asarray([r[k] for r in rows]) for k in ("whole_rel", "decoder_rel", "whole_norm", "decoder_norm")}
    if layout.has_subbands:
        out["r_fine"] = np.asarray([r["r_fine"] for r in rows], np.float64)
        for n in layout.names:
            out[f"subband_norm_{n}"] = np.asarray([r["subband_norm"][n] for r in rows])
            out[f"subband_share_{n}"] = np.asarray([r["subband_share"][n] for r in rows])
    return out


def _clean(obj):
    """JSON-safe: NaN / inf -> None, numpy scalars -> Python."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _architecture(config: Mapping[str, Any]) -> dict[str, Any]:
    """Flat {field: value} of everything that decides the parameter tree and its meaning."""
    out = {
        "policy": config.get("policy", "wavelet"),
        "cameras": list(config["cameras"]),
        "image_size": list(config["image_size"]),
        "horizon": int(config["horizon"]),
    }
    model = config_fingerprint(config)["model"]  # as the policy builds it, defaults filled in
    out.update({f"model.{k}": v for k, v in model.items() if k not in ckpt.REMOVED_MODEL_KEYS})
    return json.loads(json.dumps(out))  # tuples and lists compare equal


def model_differences(source: Mapping[str, Any], target: Mapping[str, Any]) -> list[str]:
    """Fields (policy, cameras, image_size, horizon, model.*) where two run configs differ, each as
    "field (source X, here Y)"; ``ALLOWED_MODEL_DIFFERENCES`` are ignored."""
    a, b = _architecture(source), _architecture(target)
    diffs = []
    for k in sorted(set(a) | set(b)):
        if k in ALLOWED_MODEL_DIFFERENCES:
            continue
        va, vb = a.get(k, "<absent>"), b.get(k, "<absent>")
        if va != vb:
            diffs.append(f"{k} (source {va!r}, here {vb!r})")
    return diffs


def _source_seed_index(num_source: int, num_target: int, source_dir) -> list[int]:
    if num_source == 1:
        return [0] * num_target
    if num_source >= num_target:
        return list(range(num_target))
    raise ConfigError(
        f"config.num_seeds = {num_target} but the fine-tuning source {source_dir} trained {num_source} seeds: "
        "seed i starts from source seed i, so the source needs one seed or at least as many as this run"
    )


class NoFineTuning:
    """What ``setup`` returns for an ordinary run: every hook does nothing."""

    def begin(self, state, start_step, pdef, tx):
        return state

    def on_validation(self, step, state, writer) -> None:
        return None

    def finish(self, step, state, writer, stats) -> None:
        return None


def setup(config: ml_collections.ConfigDict, workdir: str | os.PathLike, make_evaluator=None):
    """``FineTuning`` if the config has ``finetune.from_workdir``, else a no-op ``NoFineTuning``.
    Raises ``ConfigError`` (before any work) for a missing source or a mismatched model."""
    ft = config.get("finetune")
    if ft is None or not ft.get("from_workdir"):
        return NoFineTuning()
    return FineTuning(config, workdir, make_evaluator)


class FineTuning:
    """Starts a run from a source workdir's parameters and records the adaptation metrics in
    ``finetune.json`` (source, definitions, one ``history`` entry per validation, ``final``)."""

    def __init__(self, config: ml_collections.ConfigDict, workdir: str | os.PathLike, make_evaluator=None):
        self.config = config
        self.make_evaluator = make_evaluator
        self.workdir = Path(workdir)
        ft = config.finetune
        self.source_dir = Path(ft.from_workdir)
        self.checkpoint = ft.checkpoint
        self.converge_tol = float(ft.converge_tol)
        self.eval_at_end = bool(ft.eval_at_end)
        where = f"config.finetune.from_workdir = {str(self.source_dir)!r}"
        if self.eval_at_end and int(config.eval.episodes) > 0 and make_evaluator is None:
            raise ConfigError("config.finetune.eval_at_end needs an evaluator: pass make_evaluator (e.g. "
                              "wavelet_jax.evaluation.harness.TrainingEvaluator) or set it False")
        if not self.source_dir.is_dir():
            raise ConfigError(f"{where}: no such directory (train the source run first, e.g. on Transfer Cube)")
        try:
            meta = ckpt.load_meta(self.source_dir)
        except ckpt.CheckpointError as e:
            raise ConfigError(f"{where}: {e}") from None
        self.source_config = ml_collections.ConfigDict(meta["config"])
        diffs = model_differences(self.source_config, config)
        if diffs:
            raise ConfigError(f"{where}: its model differs from this run's in {len(diffs)} field(s): "
                              + "; ".join(diffs) + ". Fine-tuning needs the same architecture (only "
                              + f"{', '.join(ALLOWED_MODEL_DIFFERENCES)} may differ)")
        if self.checkpoint not in ("best", "latest"):
            try:
                self.checkpoint = int(self.checkpoint)
            except (TypeError, ValueError):
                raise ConfigError("config.finetune.checkpoint must be 'best', 'latest' or a step number, "
                                  f"got {self.checkpoint!r}") from None
        sub = "best" if self.checkpoint == "best" else "checkpoints"
        d = self.source_dir / sub
        steps = sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []
        if not steps:
            raise ConfigError(f"{where}: no {sub}/ checkpoint to start from (config.finetune.checkpoint = {self.checkpoint!r})")
        if isinstance(self.checkpoint, int) and self.checkpoint not in steps:
            raise ConfigError(f"{where}: no checkpoint at step {self.checkpoint}; available: {steps}")
        self.source_seeds = list(meta["seeds"])
        self.seeds = [int(config.seed) + i for i in range(int(config.num_seeds))]
        self.seed_index = _source_seed_index(len(self.source_seeds), len(self.seeds), self.source_dir)
        self.layout = decoder_layout(config)
        self.path = self.workdir / FILENAME
        self.record = self._t0 = self._norms = self._init_params = self._pdef = None

    def begin(self, state, start_step: int, pdef, tx):
        """Loads the source parameters; a fresh run (``start_step`` == 0) starts its TrainState from them."""
        t_begin = time.time()
        try:
            src = ckpt.load_policy(self.source_dir, self.checkpoint, seeds=self.seed_index)
        except ckpt.CheckpointError as e:
            raise ConfigError(f"config.finetune.from_workdir = {str(self.source_dir)!r}: {e}") from None
        params = src.variables["params"]
        want, have = (_shapes(t) for t in (jax.eval_shape(FlatParams.tree, state.params), params))
        if want != have:
            k = next(k for k in sorted(set(want) | set(have)) if want.get(k) != have.get(k))
            raise ConfigError(f"config.finetune.from_workdir = {str(self.source_dir)!r}: its parameters do not fit "
                              f"this model ({k}: source {have.get(k, 'absent')}, this model {want.get(k, 'absent')})")
        previous = self._load_record()
        if previous is not None:
            was = previous.get("source", {})
            if was.get("workdir") != str(self.source_dir.absolute()) or was.get("step") != int(src.step):
                raise ConfigError(
                    f"{self.path} records fine-tuning from {was.get('workdir')} step {was.get('step')}, but the config "
                    f"now names {self.source_dir.absolute()} whose {self.checkpoint} checkpoint is step {src.step}; "
                    "use another --workdir"
                )
        source_seeds = [self.source_seeds[i] for i in self.seed_index]
        shardings = jax.tree.map(lambda x: x.sharding, state)
        init_params = jax.device_put(params, shardings.params.flat)  # the vector's one sharding
        if int(start_step) == 0:
            frozen = {k: v for k, v in src.variables.items() if k != "params"}

            def start(st, p, other):
                fp = FlatParams.of(p, st.params.layout)
                return st.replace(params=fp, opt_state=jax.vmap(tx.init)(fp.flat), best_params=jax.tree.map(jnp.copy, fp),
                                  consts=jax.vmap(pdef.consts)(dict(other, params=p)))

            state = jax.jit(start, out_shardings=shardings, donate_argnums=0)(state, init_params, frozen)
            print(f"fine-tuning from {self.source_dir} ({self.checkpoint} checkpoint, step {src.step}; "
                  f"seeds {source_seeds})", flush=True)
        self._init_params = init_params
        self._pdef = pdef
        trainable = pdef.trainable(src.seed_variables(0))
        self._norms = jax.jit(jax.vmap(lambda p, p0: update_sq_norms(p, p0, self.layout, trainable)))
        history = [h for h in (previous or {}).get("history", []) if h["step"] <= int(start_step)]
        elapsed = history[-1]["wall_time_s"] if history and int(start_step) > 0 else 0.0
        self._t0 = t_begin - elapsed
        source = {"workdir": str(self.source_dir.absolute()), "task": self.source_config.get("task"),
                  "checkpoint": self.checkpoint, "step": int(src.step),
                  "seeds": source_seeds}
        self.record = {
            "method": method_label(self.config), "policy": self.config.policy, "task": self.config.task,
            "seeds": self.seeds, "source": source, "subbands": list(self.layout.names),
            "fine_subbands": [n for n in self.layout.names if n in FINE_SUBBANDS],
            "decoder_params": list(self.layout.decoder), "definitions": DEFINITIONS, "machine": _machine(),
            "history": history,
        }
        return state

    def _load_record(self) -> dict | None:
        try:
            return json.loads(self.path.read_text()) if self.path.exists() else None
        except json.JSONDecodeError:  # written atomically, so a hand edit
            log.warning("%s is not valid JSON; starting its history anew", self.path)
            return None

    def _write(self) -> None:
        if jax.process_index() == 0:
            write_json_atomic(self.path, _clean(self.record))

    def _metrics(self, params) -> list[dict]:
        return summarize(self._norms(params, self._init_params), self.layout)

    def on_validation(self, step: int, state, writer) -> None:
        """After each validation (``state`` already holds the updated best): a ``finetune`` row in
        metrics.jsonl and an entry in finetune.json's history."""
        rows = self._metrics(state.params.tree())
        now = time.time() - self._t0
        best_val = np.asarray(jax.device_get(state.best_val), np.float64)
        best_step = np.asarray(jax.device_get(state.best_step)).astype(int)
        writer.write(step, "finetune", dict(_writer_metrics(rows, self.layout), wall_time_s=now))
        hist = [h for h in self.record["history"] if h["step"] < step]
        hist.append({"step": int(step), "wall_time_s": now, "best_val_l1": best_val.tolist(),
                     "best_step": best_step.tolist(), "seeds": rows})
        self.record["history"] = hist
        self._write()

    def finish(self, step: int, state, writer, stats) -> None:
        """After the last step: final metrics (final and best-validation parameters), times,
        final success; written to finetune.json ``final`` and a ``finetune_final`` row."""
        wall = time.time() - self._t0
        final = self._metrics(state.params.tree())
        best = self._metrics(state.best_params.tree())
        best_val = np.asarray(jax.device_get(state.best_val), np.float64)
        best_step = np.asarray(jax.device_get(state.best_step)).astype(int)
        hist = self.record["history"]
        S = len(self.seeds)
        to_best, steps_conv, to_conv = [None] * S, [None] * S, [None] * S
        for i in range(S):
            for h in hist:
                if h["step"] == best_step[i]:
                    to_best[i] = h["wall_time_s"]
            if math.isfinite(best_val[i]):
                limit = best_val[i] * (1.0 + self.converge_tol)
                for h in hist:
                    v = h["best_val_l1"][i]
                    if v is not None and v <= limit:
                        steps_conv[i], to_conv[i] = h["step"], h["wall_time_s"]
                        break
        old = self.record.get("final") or (self._load_record() or {}).get("final") or {}
        if old.get("step") == step and old.get("wall_time_s") is not None:
            wall = old["wall_time_s"]  # a finished run started again: nothing was trained
        success = self._known_success(step, old)
        self.record["final"] = {
            "step": int(step), "wall_time_s": wall, "best_val_l1": best_val.tolist(),
            "steps_to_best": best_step.tolist(), "time_to_best_s": to_best, "steps_to_converge": steps_conv,
            "time_to_converge_s": to_conv, "converge_tol": self.converge_tol, "seeds": final, "best": best,
        }
        if success is None:
            # Written before the rollouts, so a failing simulator loses no metric; a later run of
            # the same workdir evaluates again.
            self.record["final"].update(success=None, final_success=None, success_source="evaluation did not finish")
            self._write()
            success = self._evaluate(state, stats)
        self.record["final"].update(success)
        self._write()
        out = dict(_writer_metrics(final, self.layout), wall_time_s=wall)
        if success.get("final_success") is not None:
            out["final_success"] = np.asarray(success["final_success"], np.float64)
        writer.write(step, "finetune_final", out)

    def _known_success(self, step: int, old: dict) -> dict | None:
        """The success entry ({"success": {stage: [S]} | None, "final_success": [S] | None,
        "success_source": str}) without running rollouts, or None when they must run."""
        none = lambda why: {"success": None, "final_success": None, "success_source": why}  # noqa: E731
        if old.get("step") == step and old.get("final_success") is not None:
            return {k: old[k] for k in ("success", "final_success", "success_source")}
        if not self.eval_at_end:
            return none("not evaluated (config.finetune.eval_at_end = False)")
        if int(self.config.eval.episodes) <= 0:
            return none("not evaluated (config.eval.episodes = 0)")
        return None

    def _evaluate(self, state, stats) -> dict:
        """Rollouts of the final parameters (``make_evaluator``'s, ``config.eval`` settings)."""
        try:
            evaluator = self.make_evaluator(self.config, self._pdef, stats)
        except Exception as e:  # no simulator here, or the task has no env: report, do not fail the run
            msg = f"not evaluated (no environment for task {self.config.task!r}: {type(e).__name__}: {e})"
            print(f"warning: {msg}", flush=True)
            return {"success": None, "final_success": None, "success_source": msg}
        print(f"evaluating the fine-tuned parameters: {self.config.eval.episodes} episodes per seed", flush=True)
        res = evaluator(self._pdef.variables(state.params.tree(), state.consts))
        return success_entry({k: np.asarray(v).tolist() for k, v in res.items()},
                             f"{self.config.eval.episodes} rollouts per seed of the final parameters after training "
                             "(config.finetune.eval_at_end)")


def success_entry(row: Mapping[str, Any], source: str) -> dict:
    stages = {k[len("success_"):]: (v if isinstance(v, list) else [v]) for k, v in row.items() if k.startswith("success_")}
    if not stages:
        return {"success": None, "final_success": None, "success_source": f"{source}: no success_* values"}
    last = list(stages)[-1]  # stages are logged in task order; the last one is task completion
    return {"success": stages, "final_success": stages[last], "success_source": f"{source}; final = stage {last!r}"}


def _shapes(tree) -> dict:
    return {jax.tree_util.keystr(p): tuple(np.shape(x)) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _machine() -> dict:
    import platform

    return {"platform": platform.platform(), "backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
            "device_count": jax.device_count(), "jax": jax.__version__}


DEFINITIONS = {
    "theta_0": "the source run's parameters loaded at the start of fine-tuning (per seed)",
    "whole_rel": "||theta - theta_0|| / ||theta_0|| over every trainable parameter",
    "decoder_rel": "the same over the action decoder(s) and their output projections (decoder_params)",
    "subband_norm": "||delta_R|| over Dec_R and Pi_R of subband R",
    "subband_rel": "||delta_R|| / ||theta_0,R||",
    "subband_share": "||delta_R||^2 / sum_R' ||delta_R'||^2 (sums to 1)",
    "r_fine": "(||delta_D1||^2 + ||delta_D2||^2) / sum_R ||delta_R||^2; null without per-subband decoders",
    "wall_time_s": "wall clock from loading the source to the last step (compilation, validation, checkpoints included)",
    "time_to_converge_s": "wall clock at the first validation within converge_tol of the run's best validation L1",
    "final_success": "% of rollouts reaching the task's last stage, parameters of the last step",
}
