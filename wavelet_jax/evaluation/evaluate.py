"""Evaluation of workdirs (``evaluate.py``): per-stage success tables, videos, charts, sweeps.

  evaluate_workdir("runs/insertion", episodes=100, seeds="all", checkpoint="best")
  evaluate_scripted("insertion", episodes=100)
  sweep("runs/*")

Every input is checked before any simulation starts (workdir, checkpoint, task and camera set,
table colour, occlusion range).
"""

from __future__ import annotations

import glob
import os
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from wavelet_jax import checkpoint as ckpt
from wavelet_jax.cli import UserError
from wavelet_jax.data.stats import write_json_atomic
from wavelet_jax.evaluation import report
from wavelet_jax.evaluation.harness import (Execution, PolicyController, execution_of, make_env,
                                            make_rollout, run_episodes)

__all__ = ["EvaluationError", "evaluate_workdir", "evaluate_scripted", "sweep",
           "parse_occlusion", "parse_execution", "execution_tag"]


class EvaluationError(UserError, ValueError):
    """Bad evaluation input; raised before any work starts."""


def _table_colors() -> tuple[str, ...]:
    from envs import scene

    return tuple(scene.TABLE_COLORS)


def parse_occlusion(text) -> tuple[float, float] | None:
    """"0.06:0.10" or a (lo, hi) pair -> (0.06, 0.10); a single number means a fixed fraction."""
    if text is None or (isinstance(text, str) and text.strip() == ""):
        return None
    shown = repr(tuple(text)) if isinstance(text, (tuple, list)) else repr(text)
    try:
        parts = [float(p) for p in (text if isinstance(text, (tuple, list)) else str(text).split(":"))]
    except (TypeError, ValueError):
        parts = []
    if isinstance(text, (tuple, list)) and len(parts) != 2 or not 1 <= len(parts) <= 2:
        raise EvaluationError(f"--wpm_occlusion {shown}: expected LO:HI fractions, e.g. 0.06:0.10")
    lo, hi = parts[0], parts[-1]
    if not (0.0 <= lo <= hi <= 1.0):
        raise EvaluationError(f"--wpm_occlusion {shown}: need 0 <= LO <= HI <= 1 (area fractions of the background image)")
    return lo, hi


def _check_color(color: str | None) -> None:
    if color is not None and color not in _table_colors():
        raise EvaluationError(f"--table_color {color!r} is not one of {_table_colors()}")


def parse_execution(text: str) -> Execution:
    """``ensemble`` | ``ensemble:K`` (temporal ensembling, weights exp(-K i)) | ``chunk:N`` (execute
    N actions of each predicted chunk, then query again; ``chunk:1`` queries every step and executes
    the first action) -> ``Execution``."""
    mode, _, arg = str(text).strip().partition(":")
    try:
        if mode == "ensemble":
            return Execution(mode="ensemble", k=float(arg) if arg else 0.01)
        if mode == "chunk":
            return Execution(mode="chunk", chunk_steps=int(arg) if arg else 10)
    except ValueError as e:
        raise EvaluationError(f"--execution {text!r}: {e}") from None
    raise EvaluationError(f"--execution {text!r}: give ensemble, ensemble:K or chunk:N (e.g. chunk:1)")


def execution_tag(e: Execution) -> str:
    """A short name of an execution for output directories: ensemble0.01, chunk10."""
    return f"ensemble{e.k:g}" if e.mode == "ensemble" else f"chunk{e.chunk_steps}"


def parse_seeds(seeds: str | Sequence[int] | None, available: int) -> list[int] | None:
    if seeds in (None, "all"):
        return None
    try:
        idx = [int(s) for s in seeds.split(",")] if isinstance(seeds, str) else [int(s) for s in seeds]
    except (TypeError, ValueError):
        raise EvaluationError(f"--seeds {seeds!r}: expected 'all' or comma-separated seed indices, e.g. 0,3") from None
    for i in idx:
        if not 0 <= i < available:
            raise EvaluationError(f"--seeds {seeds}: seed index {i} out of range (the run trained {available} seeds)")
    return idx


def _impl_overrides(physics_impl: str, batch_size: int) -> dict:
    """envs.make arguments for MJX's implementation of the physics (``envs/warp_impl.py``)."""
    from envs import warp_impl

    try:
        warp_impl.check_impl(physics_impl)
    except (ValueError, RuntimeError) as e:
        raise EvaluationError(f"--physics_impl: {e}") from None
    return {} if physics_impl == "jax" else {"impl": physics_impl, "max_worlds": int(batch_size)}


def write_outputs(out: Path, title: str, table: dict, extra: dict, frames=None, curves=None, stage_names=(), fps=20) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    result = dict(extra, title=title, table=table)
    write_json_atomic(out / "eval.json", result)
    (out / "eval.md").write_text(report.table_markdown(title, table))
    report.bar_chart(out / "success.png", title, {title: table})
    videos = []
    if frames is not None:
        vdir = out / "videos"
        vdir.mkdir(exist_ok=True)
        for i in range(frames.shape[1]):
            path = vdir / f"episode_{i}.mp4"
            try:
                n = report.write_video(path, frames[:, i], curves[:, i], stage_names, fps)
            except (ImportError, RuntimeError, OSError) as e:
                # No H.264 encoder here (imageio-ffmpeg missing, say): the table is kept, the videos skipped.
                path.unlink(missing_ok=True)
                result["video_error"] = f"{type(e).__name__}: {e}"
                warnings.warn(f"videos not written to {vdir}: {result['video_error']}", stacklevel=2)
                break
            videos.append({"path": str(path), "frames": n})
        result["videos"] = videos
        write_json_atomic(out / "eval.json", result)
    return result


def evaluate_workdir(
    workdir: str | os.PathLike,
    *,
    episodes: int = 100,
    seeds: str | Sequence[int] | None = "all",
    checkpoint: str | int = "best",
    table_color: str | None = None,
    wpm_occlusion: str | tuple | None = None,
    video: int = 0,
    out: str | os.PathLike | None = None,
    batch_size: int | None = None,
    task: str | None = None,
    cameras: Sequence[str] | None = None,
    eval_seed: int | None = None,
    episode_length: int | None = None,
    progress: bool = True,
    execution: str | None = None,
    physics_impl: str = "jax",
    evaluator=None,
) -> dict:
    """Evaluates each selected seed of a workdir on the same ``episodes`` test episodes.

    ``episode_length``: control steps per test episode (default: the run config's ``env``, else
    the task's own length). ``execution``: how predicted chunks become actions (``parse_execution``;
    default: the run config's ``eval.execution``); an override writes to ``eval/<checkpoint>_<tag>``
    unless ``out`` is given. ``physics_impl``: MJX's implementation of the physics, ``jax`` or
    ``warp`` (MuJoCo Warp's kernels on an NVIDIA GPU; ``envs/warp_impl.py``). ``evaluator``: the
    run's own ``harness.TrainingEvaluator`` (its config's environment, execution and test episodes),
    whose program, compiled during training, then plays the episodes instead of a second compile;
    only without videos or overrides. Raises ``EvaluationError`` for bad input before any simulation.
    """
    if evaluator is not None and (video or table_color or wpm_occlusion or episode_length or execution
                                  or physics_impl != "jax"):
        raise EvaluationError("evaluate_workdir: a training run's evaluator plays its config's own episodes: it "
                              "records no videos and takes no table_color, wpm_occlusion, episode_length, "
                              "execution or physics_impl")
    p = _prepare(workdir, episodes=episodes, seeds=seeds, checkpoint=checkpoint, table_color=table_color,
                 wpm_occlusion=wpm_occlusion, video=video, batch_size=batch_size, task=task, cameras=cameras,
                 eval_seed=eval_seed, episode_length=episode_length, execution=execution,
                 physics_impl=physics_impl)
    workdir, config, pol, env = p["workdir"], p["config"], p["pol"], p["env"]
    ours = (episodes, p["batch_size"], p["eval_seed"])
    if evaluator is not None and ours != (theirs := (evaluator.episodes, evaluator.batch_size, evaluator.seed)):
        raise EvaluationError(f"evaluate_workdir: episodes, batch_size, eval_seed = {ours} differ from the evaluator's {theirs}")
    per_seed, frames, curves, t0 = [], None, None, time.time()
    bar = tqdm(total=episodes * len(pol.seeds), desc=f"eval {workdir.name}", unit="ep", disable=not progress)
    seed_wall = []
    for i, seed in enumerate(pol.seeds):
        t_seed = time.time()
        v = pol.seed_variables(i)
        res = evaluator.run(v, bar) if evaluator is not None else run_episodes(p["rollout"], v, *ours, progress=bar)
        seed_wall.append(time.time() - t_seed)  # the first seed's includes compiling the rollout
        per_seed.append(res["stages"])
        if i == 0 and video:
            frames = res.get("frames")
            curves = res.get("stage_curve")
    bar.close()
    table = report.stage_table(per_seed, env.stage_names)
    title = f"{config.policy} / {config.task} ({pol.source} checkpoint, step {pol.step})"
    occlusion, override = p["occlusion"], p["override"]
    extra = {
        "workdir": str(workdir), "task": config.task, "method": config.policy, "seeds": pol.seeds,
        "checkpoint": pol.source, "step": pol.step, "episodes": episodes, "eval_seed": p["eval_seed"],
        "execution": p["execution"].__dict__, "table_color": table_color or config.env.table_color,
        "wpm_occlusion": list(occlusion) if occlusion else None, "wall_time_s": time.time() - t0,
        "seed_wall_time_s": seed_wall, "device": jax.devices()[0].device_kind, "physics_impl": env.impl,
    }
    if out is None:
        out = workdir / "eval" / (pol.source if override is None else f"{pol.source}_{execution_tag(override)}")
    out = Path(out)
    return write_outputs(out, title, table, extra, frames, curves, env.stage_names,
                          fps=int(round(1.0 / env.control_dt)))


def _prepare(workdir, *, episodes, seeds="all", checkpoint="best", table_color=None, wpm_occlusion=None, video=0,
             batch_size=None, task=None, cameras=None, eval_seed=None, episode_length=None, execution=None,
             physics_impl="jax") -> dict:
    """Checks the arguments, loads the policy and builds the env and the jitted rollout of an evaluation."""
    _check_color(table_color)
    occlusion = parse_occlusion(wpm_occlusion)
    if episodes < 1:
        raise EvaluationError(f"--episodes must be >= 1, got {episodes}")
    if episode_length is not None and int(episode_length) < 1:
        raise EvaluationError(f"--episode_length must be >= 1, got {episode_length}")
    if video < 0:
        raise EvaluationError(f"--video must be >= 0, got {video}")
    override = None if execution is None else parse_execution(execution)  # fails before any loading
    workdir = Path(workdir)
    try:
        meta = ckpt.load_meta(workdir)
    except ckpt.CheckpointError as e:
        raise EvaluationError(str(e)) from None
    import ml_collections

    config = ml_collections.ConfigDict(meta["config"])
    import envs

    if config.get("task") not in envs.TASKS:
        raise EvaluationError(f"{workdir / 'config.json'}: unknown task {config.get('task')!r}; known: {tuple(envs.TASKS)}")
    if task is not None and task != config.task:
        raise EvaluationError(f"{workdir} holds a '{config.task}' policy; it cannot be evaluated on task '{task}'")
    if cameras is not None and tuple(cameras) != tuple(config.cameras):
        raise EvaluationError(
            f"{workdir} was trained on cameras {tuple(config.cameras)}; asked to evaluate on {tuple(cameras)}"
        )
    seed_idx = parse_seeds(seeds, len(meta["seeds"]))
    try:
        pol = ckpt.load_policy(workdir, checkpoint, seed_idx)
    except ckpt.CheckpointError as e:
        raise EvaluationError(str(e)) from None

    run_exec = override or execution_of(config)
    bs = int(batch_size or min(episodes, config.eval.batch_size))
    overrides = dict(episode_length=episode_length and int(episode_length), table_color=table_color,
                     bg_occlusion=occlusion)
    env = make_env(config, **{k: v for k, v in overrides.items() if v is not None}, **_impl_overrides(physics_impl, bs))
    ctrl = PolicyController(pol.pdef, pol.stats, tuple(config.cameras))
    rollout = make_rollout(env, ctrl, run_exec, video_episodes=min(video, bs))
    eval_seed = int(config.eval.seed if eval_seed is None else eval_seed)
    return {"workdir": workdir, "config": config, "pol": pol, "env": env, "rollout": rollout, "batch_size": bs,
            "eval_seed": eval_seed, "execution": run_exec, "override": override, "occlusion": occlusion}


def evaluate_scripted(task: str, *, episodes: int = 100, image_size=(120, 160), cameras=("top",), video: int = 0,
                      out=None, batch_size: int = 50, eval_seed: int = 10_000, table_color=None,
                      episode_length: int | None = None, recorder_seed: int | None = None, progress=True,
                      physics_impl: str = "jax") -> dict:
    """The scripted policy through the same harness (the upper bound).

    ``cameras=()`` runs physics only (no images, no video). ``recorder_seed``: run the recorder's
    attempts 0 .. episodes-1 of that seed (``envs.attempt_keys``) instead of the test
    episodes of ``eval_seed``, so the rates compare episode by episode with the recorder's.
    """
    import envs
    from envs import scripted

    _check_color(table_color)
    if task not in envs.TASKS:
        raise EvaluationError(f"--task {task!r} is not one of {tuple(envs.TASKS)}")
    if episodes < 1:
        raise EvaluationError(f"--episodes must be >= 1, got {episodes}")
    if video and not cameras:
        raise EvaluationError("--video needs rendering (at least one camera)")
    overrides = {"table_color": table_color} if table_color else {}
    if episode_length is not None:
        overrides["episode_length"] = int(episode_length)
    bs = min(batch_size, episodes)
    env = envs.make(task, image_size=tuple(image_size), cameras=tuple(cameras), render=bool(cameras), **overrides,
                    **_impl_overrides(physics_impl, bs))
    ctrl = scripted.ScriptedController(env)
    rollout = make_rollout(env, ctrl, Execution("chunk", chunk_steps=1), video_episodes=min(video, bs))
    keys = None
    if recorder_seed is not None:
        keys = envs.attempt_keys(int(recorder_seed), 0, episodes)
    bar = tqdm(total=episodes, desc=f"eval scripted {task}", unit="ep", disable=not progress)
    t0 = time.time()
    res = run_episodes(rollout, None, episodes, bs, eval_seed, progress=bar, keys=keys)
    bar.close()
    table = report.stage_table([res["stages"]], env.stage_names)
    extra = {"task": task, "method": "scripted", "episodes": episodes, "eval_seed": eval_seed,
             "recorder_seed": recorder_seed, "episode_length": env.episode_length, "table_color": table_color or "default",
             "image_size": list(image_size) if cameras else None, "cameras": list(cameras),
             "failures": [int(i) for i in np.flatnonzero(~res["stages"].all(axis=1))],
             "wall_time_s": time.time() - t0, "device": jax.devices()[0].device_kind,
             "physics_impl": env.impl}
    out = Path(out) if out is not None else Path("runs") / f"scripted_{task}" / "eval"
    return write_outputs(out, f"scripted / {task}", table, extra, res.get("frames"), res.get("stage_curve"),
                          env.stage_names, fps=int(round(1.0 / env.control_dt)))


def sweep(pattern: str, out: str | os.PathLike = "runs/sweep", **kwargs) -> dict:
    """Evaluates every workdir matching ``pattern`` -> one method x task x stage table."""
    dirs = sorted(p for p in glob.glob(pattern) if (Path(p) / "config.json").exists())
    if not dirs:
        raise EvaluationError(f"--sweep {pattern!r} matches no workdir (a directory with config.json)")
    rows = []
    for d in dirs:
        r = evaluate_workdir(d, **kwargs)
        rows.append({"method": r["method"], "task": r["task"], "workdir": d, "table": r["table"]})
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "sweep.json", {"pattern": pattern, "rows": rows})
    (out / "sweep.md").write_text(report.sweep_markdown(rows))
    return {"rows": rows, "out": str(out)}
