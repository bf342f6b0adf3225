"""Record scripted demonstrations of the simulated tasks as ACT-layout episode files.

    python -m wavelet_jax.data.record --task insertion --episodes 50 --out data/insertion
    python -m wavelet_jax.data.record --task transfer_cube --episodes 50 --out data/tc --image 240x320 \\
        --cameras top,angle --batch 16 --resume

Episodes are rolled out in batches (one jitted `lax.scan` per batch); attempt i uses the env key
`envs.attempt_key(seed, i)`. Successful attempts (all three stages reached) are kept, in attempt
order, until `episodes` files exist. `--resume` removes leftover temporary files, checks that the
existing episodes have the same settings and continues after the last kept attempt, so an
interrupted run and an uninterrupted one write the same files.

Files follow wavelet_jax.data.episodes (qpos, qvel and images observed before each action, the
executed actions, the object-free backgrounds), with /spawn/objects f32 [n_obj, 7] (env.object_names
order), /spawn/qpos0 f32 [nq] (the full reset qpos), /spawn/object_names, and root attrs scripted,
attempt, env_key (uint32 key data), env_overrides (JSON), image_size, cameras, control_hz,
episode_length, physics (JSON), stage_names, stages and stage_steps (first step each stage was reached).

`replay`: `env.reset_to(split(env_key)[1], qpos0)` followed by the stored actions reproduces the
episode (the reset key's second half sets the table colour and occlusion).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import h5py
import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import scripted
from wavelet_jax.cli import UserError, parse_hw, report
from wavelet_jax.data import episodes as episodes_lib
from wavelet_jax.data.stats import write_json_atomic

LOG_NAME = "record_log.json"
# Settings that must match between a directory's episodes and a --resume run.
_MATCHED = ("task", "seed", "image_size", "cameras", "env_overrides")


class RecordError(UserError, ValueError):
    """Bad recorder input or an output directory that cannot be used; the message says why."""


def _json_overrides(overrides: Mapping[str, Any] | None) -> str:
    """Canonical JSON of env overrides (tuples as lists, sorted keys)."""

    def plain(v):
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, np.generic):
            return v.item()
        return v

    try:
        return json.dumps({k: plain(v) for k, v in dict(overrides or {}).items()}, sort_keys=True)
    except TypeError as e:
        raise RecordError(f"env_overrides must be JSON-serialisable (numbers, strings, lists): {e}") from None


def _overrides_from_json(text: str) -> dict:
    """Env overrides from their stored JSON (lists back to tuples, as envs.make expects)."""

    def tup(v):
        return tuple(tup(x) for x in v) if isinstance(v, list) else v

    return {k: tup(v) for k, v in json.loads(text).items()}


def _check_args(task, episodes, batch_size, image_size, cameras, env_overrides):
    if task not in envs.TASKS:
        raise RecordError(f"unknown task {task!r}; expected one of {envs.TASKS}")
    if not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise RecordError(f"episodes must be a positive integer, got {episodes!r}")
    if not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise RecordError(f"batch_size must be a positive integer, got {batch_size!r}")
    try:
        h, w = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise RecordError(f"image_size must be a pair (H, W), got {image_size!r}") from None
    if h < 1 or w < 1:
        raise RecordError(f"image_size must be positive, got {image_size!r}")
    cameras = tuple(cameras)
    if not cameras:
        raise RecordError("cameras: at least one camera is needed (episode files always hold images)")
    bad = [c for c in cameras if c not in envs.CAMERAS]
    if bad:
        raise RecordError(f"unknown camera(s) {bad}; expected some of {envs.CAMERAS}")
    if len(set(cameras)) != len(cameras):
        raise RecordError(f"cameras {cameras} name a camera twice")
    reserved = {"image_size", "cameras", "render"} & set(env_overrides or {})
    if reserved:
        raise RecordError(
            f"env_overrides may not set {sorted(reserved)}: image_size and cameras are arguments of their "
            "own, and recording always renders"
        )
    return (h, w), cameras


def _existing(out: Path, settings: dict) -> tuple[int, int]:
    """Checks the episodes already in `out`; -> (number of episodes, next attempt index)."""
    paths = episodes_lib.list_episodes(out, require=False)
    indices = [int(episodes_lib.EPISODE_PATTERN.match(p.name).group(1)) for p in paths]
    if indices != list(range(len(indices))):
        missing = sorted(set(range(max(indices) + 1)) - set(indices))
        raise RecordError(
            f"{out}: episode files are not numbered 0..{len(indices) - 1} (missing {missing[:5]}); "
            "--resume only continues a directory this recorder wrote"
        )
    next_attempt = 0
    for p in paths:
        try:
            e = read_stored(p)
            stored = dict(zip(_MATCHED, (e.task, e.seed, e.image_size, e.cameras, e.env_overrides_json)))
            for k in _MATCHED:
                if stored[k] != settings[k]:
                    raise RecordError(
                        f"{p}: recorded with {k}={stored[k]!r}, but this run asks for {k}={settings[k]!r}; "
                        "record into another directory or repeat the original settings"
                    )
            episodes_lib.validate_episode(p, settings["cameras"])  # NaNs, a cut file
        except episodes_lib.EpisodeError as err:
            raise RecordError(f"{err}; delete it and --resume again") from None
        next_attempt = max(next_attempt, e.attempt + 1)
    return len(paths), next_attempt


def _prepare_out(out: Path, resume: bool, settings: dict) -> tuple[int, int]:
    if out.exists() and not out.is_dir():
        raise RecordError(f"{out}: output path exists and is not a directory")
    if not resume:
        if out.exists() and any(out.iterdir()):
            raise RecordError(
                f"{out}: output directory is not empty; pass --resume (resume=True) to complete it, or choose "
                "an empty directory"
            )
        out.mkdir(parents=True, exist_ok=True)
        return 0, 0
    out.mkdir(parents=True, exist_ok=True)
    episodes_lib.remove_temp_files(out)
    return _existing(out, settings)


@functools.lru_cache(maxsize=8)
def compiled_rollout(task: str, image_size: tuple, cameras: tuple, overrides_json: str, batch_size: int):
    """(env, the compiled recording rollout(keys [B], replay) -> dict, see scripted.make_rollout) for
    these settings, cached per process: recording, resuming and replaying with them compile once."""
    try:
        env = envs.make(task, image_size=image_size, cameras=cameras, **_overrides_from_json(overrides_json))
    except (TypeError, ValueError) as e:
        raise RecordError(f"envs.make({task!r}, ...) rejected the settings: {e}") from e
    fn = jax.jit(scripted.make_rollout(env, record=True))
    return env, fn.lower(envs.attempt_keys(0, 0, batch_size), scripted.no_replay(env, batch_size)).compile()


def record_dataset(
    *,
    task: str,
    out: str | os.PathLike,
    episodes: int,
    seed: int = 0,
    image_size: Sequence[int] = (480, 640),
    cameras: Sequence[str] = ("top",),
    batch_size: int = 25,
    resume: bool = False,
    env_overrides: Mapping[str, Any] | None = None,
    progress: bool = True,
    max_attempts: int | None = None,
) -> dict:
    """Records `episodes` successful scripted episodes of `task` into `out`; returns a summary.

    `out` must be empty unless `resume`; `episodes` counts the files already there. `env_overrides` are
    further envs.make keyword arguments. `max_attempts` (default 5 x the missing episodes + one batch)
    bounds this run's attempts. Returns a summary dict (episodes now in `out`, written, attempts,
    successes, success_rate, stage_success_rate, first_attempt / next_attempt, wall_time_s,
    compile_time_s, settings); raises RecordError on bad arguments, an unusable directory, or too many
    failed attempts.
    """
    t_start = time.perf_counter()
    image_size, cameras = _check_args(task, episodes, batch_size, image_size, cameras, env_overrides)
    overrides_json = _json_overrides(env_overrides)
    out = Path(out)
    settings = dict(task=task, seed=int(seed), image_size=tuple(image_size), cameras=tuple(cameras),
                    env_overrides=overrides_json)
    have, attempt = _prepare_out(out, resume, settings)
    summary = dict(task=task, out=str(out), seed=int(seed), image_size=list(image_size), cameras=list(cameras),
                   env_overrides=json.loads(overrides_json), episodes=have, written=0, attempts=0, successes=0,
                   first_attempt=attempt)
    if have >= episodes:
        summary.update(
            success_rate=float("nan"), stage_success_rate={}, next_attempt=attempt, wall_time_s=0.0, compile_time_s=0.0
        )
        if progress:
            print(f"{out}: already holds {have} >= {episodes} episodes; nothing to record")
        return summary

    t0 = time.perf_counter()
    env, run = compiled_rollout(task, tuple(image_size), tuple(cameras), overrides_json, int(batch_size))
    compile_time = time.perf_counter() - t0  # ~0 when this process compiled it before
    missing = episodes - have
    if max_attempts is None:
        max_attempts = 5 * missing + batch_size
    plan_all = scripted.no_replay(env, batch_size)

    static_attrs = {
        episodes_lib.RECORDED_ATTR: True,
        "env_overrides": overrides_json,
        "image_size": np.asarray(image_size, np.int32),
        "cameras": np.asarray(cameras, dtype=h5py.string_dtype()),
        "control_hz": float(1.0 / env.control_dt),
        "episode_length": int(env.episode_length),
        "physics": json.dumps(dataclasses.asdict(env.physics), sort_keys=True),
        "stage_names": np.asarray(env.stage_names, dtype=h5py.string_dtype()),
    }
    object_names = np.asarray(env.object_names, dtype=h5py.string_dtype())
    stage_hits = np.zeros(3, np.int64)
    attempts = successes = written = 0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes, initial=have, desc=f"record {task}", unit="ep")
    try:
        while have < episodes:
            if attempts >= max_attempts:
                raise RecordError(
                    f"{task}: only {successes} successes in {attempts} scripted attempts (limit {max_attempts}); "
                    "the scripted policy fails too often with these settings"
                )
            keys = envs.attempt_keys(seed, attempt, batch_size)
            result = jax.device_get(run(keys, plan_all))
            key_data = np.asarray(jax.random.key_data(keys))
            stages = np.asarray(result["stages"])
            attempts += batch_size
            stage_hits += stages.sum(axis=0)
            ok = stages.all(axis=1)
            successes += int(ok.sum())
            last_kept = None
            for i in np.flatnonzero(ok):
                if have >= episodes:
                    break
                attrs = dict(static_attrs, attempt=int(attempt + i), env_key=key_data[i].astype(np.uint32),
                             stages=stages[i], stage_steps=np.asarray(result["stage_steps"][i], np.int32))
                spawn = {"objects": np.asarray(result["objects"][i], np.float32),
                         "qpos0": np.asarray(result["qpos0"][i], np.float32), "object_names": object_names}
                episodes_lib.write_episode(
                    episodes_lib.episode_path(out, have), spawn=spawn, seed=int(seed), task=task, attrs=attrs,
                    qpos=result["obs_qpos"][:, i], qvel=result["obs_qvel"][:, i], action=result["actions"][i],
                    images={c: result["images"][c][:, i] for c in cameras},
                    background={c: result["background"][c][i] for c in cameras},
                )
                have += 1
                written += 1
                last_kept = attempt + i
                if bar is not None:
                    bar.update(1)
            attempt = attempt + batch_size if have < episodes or last_kept is None else int(last_kept) + 1
            if bar is not None:
                bar.set_postfix(success=f"{successes}/{attempts}")
    finally:
        if bar is not None:
            bar.close()

    wall = time.perf_counter() - t_start
    summary.update(
        episodes=have, written=written, attempts=attempts, successes=successes, success_rate=successes / attempts,
        stage_success_rate={n: float(stage_hits[k] / attempts) for k, n in enumerate(env.stage_names)},
        next_attempt=int(attempt), wall_time_s=wall, compile_time_s=compile_time,
    )
    log = out / LOG_NAME
    try:
        runs = json.loads(log.read_text()) if log.exists() else []
    except (OSError, json.JSONDecodeError):
        runs = []
    write_json_atomic(log, runs + [summary])
    if progress:
        rates = ", ".join(f"{n} {100 * r:.1f}%" for n, r in summary["stage_success_rate"].items())
        print(
            f"{task}: scripted success {successes}/{attempts} = {100 * successes / attempts:.1f}% ({rates}); "
            f"wrote {written} episodes to {out} in {wall:.1f} s (compile {compile_time:.1f} s)"
        )
    return summary


@dataclasses.dataclass(frozen=True)
class StoredEpisode:
    """What replay needs from an episode file (see `read_stored`)."""

    path: Path
    task: str
    seed: int
    attempt: int
    image_size: tuple
    cameras: tuple
    env_overrides_json: str
    env_key: np.ndarray  # uint32 key data of the attempt's env key
    qpos0: np.ndarray  # f32 [nq]
    actions: np.ndarray  # f32 [T, 14]
    stages: np.ndarray  # bool [3]

    @property
    def settings(self) -> tuple:
        return (self.task, self.image_size, self.cameras, self.env_overrides_json)


def read_stored(path: str | os.PathLike) -> StoredEpisode:
    """Reads the replay information of an episode written by `record_dataset`."""
    path = Path(path)
    with episodes_lib.open_episode(path) as f:
        for key in ("attempt", "env_key", "env_overrides", "stages", "image_size", "cameras"):
            if key not in f.attrs:
                raise RecordError(f"{path}: attribute {key!r} missing (not written by this recorder)")
        spawn = f.get(episodes_lib.SPAWN)
        if spawn is None or "qpos0" not in spawn:
            raise RecordError(f"{path}: '/spawn/qpos0' missing (not written by this recorder)")
        return StoredEpisode(
            path=path,
            task=str(spawn.attrs["task"]),
            seed=int(spawn.attrs["seed"]),
            attempt=int(f.attrs["attempt"]),
            image_size=tuple(int(v) for v in f.attrs["image_size"]),
            cameras=tuple(str(c) for c in f.attrs["cameras"]),
            env_overrides_json=str(f.attrs["env_overrides"]),
            env_key=np.asarray(f.attrs["env_key"], np.uint32),
            qpos0=spawn["qpos0"][()].astype(np.float32),
            actions=f[episodes_lib.ACTION][()].astype(np.float32),
            stages=np.asarray(f.attrs["stages"], bool),
        )


def replay(paths: Sequence[str | os.PathLike], batch_size: int | None = None, actions=None) -> dict:
    """Replays recorded episodes open loop: each starts from its stored reset state (qpos0 and the
    key that set its table colour) and executes its stored actions (or `actions` [N, T, 14] given
    instead), through the recorder's compiled program for the files' settings.

    Returns the rollout's outputs for the N episodes (numpy; see scripted.make_rollout): stages
    [N, 3], stage_steps, obs_qpos [T, N, 14], images {cam: [T, N, H, W, 3]}, ...
    """
    eps = [read_stored(p) for p in paths]
    if not eps:
        raise RecordError("replay: no episode files given")
    for e in eps[1:]:
        if e.settings != eps[0].settings:
            raise RecordError(f"{e.path}: recorded with other settings than {eps[0].path}; replay them separately")
    task, image_size, cameras, overrides_json = eps[0].settings
    n = len(eps)
    batch = int(batch_size or n)
    if batch < n:
        raise RecordError(f"replay: batch_size {batch} is smaller than the {n} episodes given")
    env, run = compiled_rollout(task, image_size, cameras, overrides_json, batch)
    acts = np.stack([e.actions for e in eps]) if actions is None else np.asarray(actions, np.float32)
    if acts.shape != (n, env.episode_length, 14):
        raise RecordError(f"replay: actions have shape {acts.shape}, expected {(n, env.episode_length, 14)}")
    pad = lambda x: np.concatenate([x, np.repeat(x[-1:], batch - n, axis=0)]) if batch > n else x  # noqa: E731
    keys = jax.vmap(jax.random.wrap_key_data)(jnp.asarray(pad(np.stack([e.env_key for e in eps]))))
    request = {
        "mask": jnp.ones((batch,), bool),
        "qpos0": jnp.asarray(pad(np.stack([e.qpos0 for e in eps]))),
        "actions": jnp.asarray(pad(acts)),
    }
    out = jax.device_get(run(keys, request))

    def trim(k, v):
        if isinstance(v, dict):
            return {c: trim(k, x) for c, x in v.items()}
        time_major = k in ("obs_qpos", "obs_qvel", "images")
        return v[:, :n] if time_major else v[:n]

    return {k: trim(k, v) for k, v in out.items()}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m wavelet_jax.data.record",
        description="Record successful scripted episodes of a task as episode_{i}.hdf5 files in ACT's layout "
        "(plus backgrounds, spawn and replay information); prints the scripted success rate.",
    )
    parser.add_argument("--task", required=True, choices=envs.TASKS, help="task to record")
    parser.add_argument("--episodes", type=int, required=True, help="number of successful episodes wanted")
    parser.add_argument("--out", required=True, help="output directory (must be empty unless --resume)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the attempt sequence (default 0)")
    parser.add_argument("--image", default="480x640", help="image size HxW (default 480x640, ACT's)")
    parser.add_argument("--cameras", default="top", help=f"comma-separated cameras from {','.join(envs.CAMERAS)}")
    parser.add_argument("--batch", type=int, default=25, help="episodes per jitted rollout (default 25)")
    parser.add_argument("--resume", action="store_true", help="complete a partly written output directory")
    parser.add_argument(
        "--env", default="{}", metavar="JSON",
        help='extra envs.make overrides as JSON, e.g. \'{"table_color": ["default", "white"]}\'',
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--debug", action="store_true", help="a traceback for input errors too")
    args = parser.parse_args(argv)
    try:
        overrides = json.loads(args.env)
    except json.JSONDecodeError as e:
        parser.error(f"--env: not valid JSON ({e})")
    if not isinstance(overrides, dict):
        parser.error(f"--env: expected a JSON object, got {args.env!r}")
    try:
        cameras = tuple(c for c in args.cameras.split(",") if c)
        record_dataset(task=args.task, out=args.out, episodes=args.episodes, seed=args.seed, cameras=cameras,
                       image_size=parse_hw(args.image, "--image"), batch_size=args.batch, resume=args.resume,
                       env_overrides=_overrides_from_json(json.dumps(overrides)), progress=not args.no_progress)
    except UserError as e:
        if args.debug:
            raise
        return report(e)
    return 0


if __name__ == "__main__":
    sys.exit(main())
