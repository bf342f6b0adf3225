"""Success tables (JSON + Markdown), 95% binomial intervals, MP4 videos and bar charts.

Per stage: each seed's success rate over its test episodes; the table gives mean +- std over
seeds (population std; 0 for one seed) and a 95% Wilson score interval on the episodes of all
seeds pooled.
"""

from __future__ import annotations

import contextlib
import math
import os
import warnings
from collections.abc import Sequence

import numpy as np

__all__ = ["wilson_interval", "seed_interval", "stage_table", "table_markdown", "sweep_markdown", "write_video", "ffmpeg_fork_allowed", "bar_chart"]

Z95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (in [0, 1]); (0, 1) for no trials."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


# Student t's 0.975 quantiles for 1..9 degrees of freedom (the paper runs 10 seeds).
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262)


def seed_interval(rates: Sequence[float]) -> tuple[float, float] | None:
    """95% interval of the mean over seeds (Student t on the seeds' rates, clipped to [0, 100]): it
    carries the seed-to-seed variance that the pooled Wilson interval leaves out. None for one seed."""
    n = len(rates)
    if n < 2:
        return None
    df, z = n - 1, Z95
    # Beyond the table, the Cornish-Fisher expansion of the t quantile (within 0.3% from 10 on).
    t = T975[df - 1] if df <= len(T975) else z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)
    half = t * float(np.std(rates, ddof=1)) / math.sqrt(n)
    mean = float(np.mean(rates))
    return max(0.0, mean - half), min(100.0, mean + half)


def stage_table(stages_per_seed: Sequence[np.ndarray], stage_names: Sequence[str]) -> dict:
    """``stages_per_seed``: one bool array [N_episodes, 3] per seed -> the table dict.

    Percentages: ``{"stages": {name: {"mean", "std", "per_seed", "ci95": [lo, hi] (pooled episodes,
    Wilson), "ci95_seeds": [lo, hi] | None (``seed_interval``), "successes", "episodes"}},
    "num_seeds", "episodes_per_seed"}``.
    """
    table = {}
    for j, name in enumerate(stage_names):
        rates = [100.0 * float(np.mean(s[:, j])) for s in stages_per_seed]
        succ = int(sum(int(np.sum(s[:, j])) for s in stages_per_seed))
        trials = int(sum(s.shape[0] for s in stages_per_seed))
        lo, hi = wilson_interval(succ, trials)
        table[name] = {
            "mean": float(np.mean(rates)),
            "std": float(np.std(rates)),
            "per_seed": rates,
            "ci95": [100.0 * lo, 100.0 * hi],
            "ci95_seeds": None if (si := seed_interval(rates)) is None else list(si),
            "successes": succ,
            "episodes": trials,
        }
    return {
        "stages": table,
        "num_seeds": len(stages_per_seed),
        "episodes_per_seed": [int(s.shape[0]) for s in stages_per_seed],
    }


def table_markdown(title: str, table: dict) -> str:
    names = list(table["stages"])
    lines = [f"### {title}", "", "| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    lines.append("| success % (mean ± std over seeds) | " + " | ".join(
        f"{table['stages'][n]['mean']:.1f} ± {table['stages'][n]['std']:.1f}" for n in names) + " |")
    lines.append("| 95% CI (pooled episodes) | " + " | ".join(
        f"[{table['stages'][n]['ci95'][0]:.1f}, {table['stages'][n]['ci95'][1]:.1f}]" for n in names) + " |")
    if table["num_seeds"] > 1:
        lines.append("| 95% CI over seeds (Student t) | " + " | ".join(
            "[{:.1f}, {:.1f}]".format(*table["stages"][n]["ci95_seeds"]) for n in names) + " |")
    lines.append("")
    lines.append(f"{table['num_seeds']} seed(s), {table['episodes_per_seed']} episodes per seed.")
    return "\n".join(lines) + "\n"


def sweep_markdown(rows: Sequence[dict]) -> str:
    """One comparison table: rows of {"method", "task", "table"} -> Markdown."""
    lines = ["| method | task | stage 1 | stage 2 | stage 3 | seeds | workdir |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        cells = [f"{n}: {v['mean']:.1f} ± {v['std']:.1f}" for n, v in r["table"]["stages"].items()]
        lines.append(
            f"| {r['method']} | {r['task']} | " + " | ".join(cells) + f" | {r['table']['num_seeds']} | {r['workdir']} |"
        )
    return "\n".join(lines) + "\n"


def _overlay(frame: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    h = max(10, frame.shape[0] // 16)
    draw.rectangle([0, 0, frame.shape[1], h + 4], fill=(0, 0, 0))
    draw.text((3, 2), text, fill=(255, 255, 255))
    return np.asarray(img)


@contextlib.contextmanager
def ffmpeg_fork_allowed():
    """Within: no JAX fork warning for the ffmpeg child that imageio starts (``preexec_fn`` makes it
    a plain fork); the child only calls setpgrp and execs ffmpeg, so it runs no JAX code."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        yield


def write_video(path: str | os.PathLike, frames: np.ndarray, stage_curve: np.ndarray, stage_names: Sequence[str], fps: int) -> int:
    """Writes one episode to MP4: ``frames`` uint8 [T, C, H, W, 3] (cameras side by side),
    ``stage_curve`` bool [T, 3] (cumulative stages), overlaid as text. Returns the frame count."""
    import imageio.v2 as imageio

    T = frames.shape[0]
    tiles = np.concatenate(list(frames.transpose(1, 0, 2, 3, 4)), axis=2)  # [T, H, C*W, 3]
    # H.264 wants even sizes.
    h, w = tiles.shape[1] - tiles.shape[1] % 2, tiles.shape[2] - tiles.shape[2] % 2
    tiles = tiles[:, :h, :w]
    with ffmpeg_fork_allowed(), imageio.get_writer(str(path), fps=fps, codec="libx264", quality=7, macro_block_size=1) as writer:
        for t in range(T):
            reached = [n for n, r in zip(stage_names, stage_curve[t]) if r]
            writer.append_data(_overlay(np.ascontiguousarray(tiles[t]), f"t={t}  " + (" > ".join(reached) or "-")))
    return T


def bar_chart(path: str | os.PathLike, title: str, groups: dict[str, dict]) -> None:
    """Grouped bars of per-stage success: ``groups`` maps a label to a ``stage_table`` dict."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(groups)
    stage_names = list(next(iter(groups.values()))["stages"])
    x = np.arange(len(stage_names))
    width = 0.8 / max(len(labels), 1)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(stage_names), 3.2))
    for i, label in enumerate(labels):
        st = groups[label]["stages"]
        means = [st[n]["mean"] for n in stage_names]
        err = [st[n]["std"] for n in stage_names]
        ax.bar(x + (i - (len(labels) - 1) / 2) * width, means, width, yerr=err, capsize=3, label=label)
    ax.set_xticks(x, stage_names)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    ax.set_title(title)
    if len(labels) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
