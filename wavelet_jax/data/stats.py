"""Normalisation statistics of qpos and actions, stored beside the data as ``dataset_stats.json``.

Mean and std per dimension over every timestep of the training episodes, the std clipped below at
1e-2 as in ACT. The JSON file also records each episode's name, length and a SHA-256 of its qpos
and actions, so a changed dataset is detected (recomputed, or an error with ``on_change="error"``).
``NormStats`` is a JAX pytree (arrays are leaves); its methods are jit-safe.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from wavelet_jax.data import episodes as ep

STATS_FILENAME = "dataset_stats.json"
STD_FLOOR = 1e-2
_FORMAT = 1

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, eq=False)
class NormStats:
    """Per-dimension statistics; arrays float32 [Dq] (qpos_*) and [Da] (action_*)."""

    qpos_mean: Any
    qpos_std: Any
    action_mean: Any
    action_std: Any
    num_episodes: int = 0
    num_steps: int = 0
    std_floor: float = STD_FLOOR

    def normalize_qpos(self, qpos):
        """qpos [..., Dq] -> normalised [..., Dq]."""
        return (qpos - self.qpos_mean) / self.qpos_std

    def normalize_actions(self, actions):
        """actions [..., Da] -> normalised [..., Da]."""
        return (actions - self.action_mean) / self.action_std

    def unnormalize_actions(self, actions):
        """Normalised actions [..., Da] -> raw [..., Da] (policy output -> env action)."""
        return actions * self.action_std + self.action_mean

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (lists of floats); float32 values round-trip exactly."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return out | {k: np.asarray(out[k], np.float32).tolist() for k in _ARRAY_FIELDS}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NormStats":
        missing = [k for k in _ARRAY_FIELDS if k not in d]
        if missing:
            raise ValueError(f"normalisation statistics lack field(s) {missing}; got keys {sorted(d)}")
        kw = {k: np.asarray(d[k], np.float32) for k in _ARRAY_FIELDS}
        casts = {"num_episodes": int, "num_steps": int, "std_floor": float}
        kw.update({k: cast(d[k]) for k, cast in casts.items() if k in d})
        return cls(**kw)


_ARRAY_FIELDS = ("qpos_mean", "qpos_std", "action_mean", "action_std")
jax.tree_util.register_dataclass(
    NormStats,
    data_fields=list(_ARRAY_FIELDS),
    meta_fields=["num_episodes", "num_steps", "std_floor"],
)


def _read_series(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with ep.open_episode(path) as f:
        for key in (ep.QPOS, ep.ACTION):
            if key not in f:
                raise ep.EpisodeError(f"{path}: missing key '/{key}'")
        return f[ep.QPOS][()].astype(np.float32), f[ep.ACTION][()].astype(np.float32)


def episode_fingerprint(path: str | os.PathLike) -> dict[str, Any]:
    """{"name", "length", "sha256"} of an episode; the hash covers exactly what the stats use."""
    path = Path(path)
    qpos, action = _read_series(path)
    h = hashlib.sha256()
    for x in (qpos, action):
        h.update(str(x.shape).encode())
        h.update(np.ascontiguousarray(x).tobytes())
    return {"name": path.name, "length": int(qpos.shape[0]), "sha256": h.hexdigest()}


def compute_stats(paths: Sequence[str | os.PathLike], std_floor: float = STD_FLOOR) -> NormStats:
    """Mean/std of qpos and actions over all timesteps of ``paths`` (float64 accumulation)."""
    if not paths:
        raise ValueError("cannot compute normalisation statistics from zero episodes")
    qs, acts = zip(*(_read_series(Path(p)) for p in paths))
    for p, q, a in zip(paths, qs, acts):
        if q.shape[1] != qs[0].shape[1] or a.shape[1] != acts[0].shape[1]:
            raise ep.EpisodeError(
                f"{p}: qpos/action dims {q.shape[1]}/{a.shape[1]} differ from "
                f"{Path(paths[0]).name}'s {qs[0].shape[1]}/{acts[0].shape[1]}"
            )
    q = np.concatenate(qs).astype(np.float64)
    a = np.concatenate(acts).astype(np.float64)
    return NormStats(
        qpos_mean=q.mean(0).astype(np.float32),
        qpos_std=np.maximum(q.std(0), std_floor).astype(np.float32),
        action_mean=a.mean(0).astype(np.float32),
        action_std=np.maximum(a.std(0), std_floor).astype(np.float32),
        num_episodes=len(paths),
        num_steps=int(q.shape[0]),
        std_floor=float(std_floor),
    )


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Writes JSON atomically (see ``episodes.atomic_path``)."""
    with ep.atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1))


def _describe_change(stored: list[dict], current: list[dict]) -> str:
    old = {e["name"]: e for e in stored}
    new = {e["name"]: e for e in current}
    parts = []
    if added := sorted(set(new) - set(old)):
        parts.append(f"added {added}")
    if removed := sorted(set(old) - set(new)):
        parts.append(f"removed {removed}")
    if changed := sorted(n for n in set(old) & set(new) if old[n] != new[n]):
        parts.append(f"changed {changed}")
    return "; ".join(parts) or "episode order differs"


def load_or_compute_stats(data_dir: str | os.PathLike, episodes: Sequence[str | os.PathLike], *,
                          on_change: str = "recompute", std_floor: float = STD_FLOOR,
                          filename: str = STATS_FILENAME) -> NormStats:
    """Statistics of ``episodes`` (normally the training split), cached in ``data_dir/filename``: the
    cache is used when its episode names, lengths, hashes and std floor match, else recomputed and
    rewritten atomically (``on_change="error"``: an ``EpisodeError`` says what changed)."""
    if on_change not in ("recompute", "error"):
        raise ValueError(f"on_change must be 'recompute' or 'error', got {on_change!r}")
    stats_path = Path(data_dir) / filename
    current = [episode_fingerprint(p) for p in episodes]
    if stats_path.exists():
        try:
            stored = json.loads(stats_path.read_text())
            stored_eps, stored_floor = stored["episodes"], float(stored["std_floor"])
            stats = NormStats.from_dict(stored["stats"])
        except (ValueError, KeyError, TypeError) as e:
            raise ep.EpisodeError(f"{stats_path}: unreadable statistics file: {e}") from e
        if stored_eps == current and stored_floor == float(std_floor):
            return stats
        reason = _describe_change(stored_eps, current) if stored_eps != current else (
            f"std floor {stored_floor} != {std_floor}"
        )
        if on_change == "error":
            raise ep.EpisodeError(f"{stats_path}: statistics are stale: {reason}")
        log.info("%s: recomputing statistics (%s)", stats_path, reason)
    stats = compute_stats(episodes, std_floor)
    write_json_atomic(
        stats_path,
        {"format": _FORMAT, "std_floor": float(std_floor), "episodes": current, "stats": stats.to_dict()},
    )
    return stats
