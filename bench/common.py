"""Shared helpers of the benchmark scripts: machine description, timing, JSON output, and the
seed-stacked train-step set-up of the training benchmarks."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import statistics
import time
from pathlib import Path


def machine() -> dict:
    """What ran the benchmark: platform, CPU model and count, accelerator, library versions."""
    import jax

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    dev = jax.devices()[0]
    info = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "backend": jax.default_backend(),
        "device": dev.device_kind,
        "device_count": jax.device_count(),
        "jax": jax.__version__,
        # Other processes may share a CPU machine; the load average says how much of it this run had.
        "load_average_1m_at_start": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        # XLA reads this variable itself; recorded so that a run made with extra flags says so.
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    try:
        import mujoco

        info["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    info["git_commit"] = git_commit()
    return info


def git_commit() -> str | None:
    """The short commit of this checkout; None where it is no git checkout (a copy of the tree)."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "--show-toplevel", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    lines = out.stdout.split()
    # A tree copied without its .git would report an enclosing repository's commit: refuse that.
    return lines[1] if out.returncode == 0 and len(lines) == 2 and Path(lines[0]).resolve() == root else None


@contextlib.contextmanager
def timing_turn(what: str = "", lock: str | os.PathLike | None = None):
    """Hold the machine's timing turn while timing: with ``lock`` (a file path; the scripts'
    ``--timing-lock``), an exclusive ``flock`` on that file, so benchmark processes that share one
    accelerator compile side by side but time one at a time (a compile can still overlap another's
    timing). Yields a dict whose ``wait_s`` says how long the turn took to come; without ``lock`` it
    does nothing (``wait_s`` 0)."""
    info = {"wait_s": 0.0}
    if not lock:
        yield info
        return
    import fcntl

    t0 = time.perf_counter()
    try:
        f = open(lock, "a")
    except OSError as e:
        raise SystemExit(f"timing lock {str(lock)!r}: cannot open the lock file ({e.strerror})") from e
    with f:
        fcntl.flock(f, fcntl.LOCK_EX)
        info["wait_s"] = time.perf_counter() - t0
        if info["wait_s"] > 1:
            print(f"timing turn{' for ' + what if what else ''} came after {info['wait_s']:.0f} s", flush=True)
        try:
            yield info
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def time_fn(fn, *, warmup: int = 2, repeats: int = 10, min_time: float = 0.0) -> dict:
    """Median / p10 / p90 wall time (s) of ``fn()`` (which must block until its result is ready)."""
    for _ in range(warmup):
        fn()
    times = []
    t_end = time.perf_counter() + min_time
    while len(times) < repeats or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    q = lambda f: times[min(len(times) - 1, int(f * len(times)))]  # noqa: E731
    return {"median_s": statistics.median(times), "p10_s": q(0.1), "p90_s": q(0.9), "runs": len(times)}


def write_json(path: str | os.PathLike, obj) -> None:
    """``obj`` as JSON at ``path`` (its folder made), replaced at once: a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def write_result(path: str | os.PathLike, result: dict) -> None:
    """A benchmark's result JSON (``write_json``), and a line saying where it went."""
    write_json(path, result)
    print(f"wrote {path}")


def seed_stacked_train_setup(config, num_seeds: int, batch: int, backgrounds: int = 0):
    """What a train-step benchmark needs for ``num_seeds`` seeds of ``config`` at batch ``batch``:
    ``(step, state, host_batch)``. ``step`` is the one-seed train step (unit normalisation stats);
    ``state`` holds the seeds' initial train states stacked on a leading axis, and ``host_batch`` one
    random batch repeated per seed, both as numpy arrays for the caller to place on its devices.
    ``backgrounds``: 0 = one background image per sample; U in 1..batch-1 = U distinct images and a
    per-sample "background_index", as the device loader batches a dataset with U distinct backgrounds
    (a simulated task has one)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from wavelet_jax.data.stats import NormStats
    from wavelet_jax.policies import build_policy, zeros_batch
    from wavelet_jax.models.xla import compile_options
    from wavelet_jax.train.state import create_train_state, host_device, make_optimizer, make_train_step

    stats = NormStats(*(f(14, np.float32) for f in (np.zeros, np.ones, np.zeros, np.ones)))
    pdef = build_policy(config)
    example = zeros_batch(config, 1)
    abstract = jax.eval_shape(pdef.init, jax.random.key(0), example)
    tx = make_optimizer(config, pdef.trainable(abstract), abstract["params"])
    host = host_device()  # on the host's CPU backend, as train.py's loop makes initial states
    init = jax.jit(lambda s: create_train_state(pdef, tx, s, example),
                   compiler_options=compile_options(host.platform if host else None))
    with jax.default_device(host):
        states = [jax.device_get(init(jnp.int32(s))) for s in range(num_seeds)]
    state = jax.tree.map(lambda *xs: np.stack(xs), *states)
    rng = np.random.default_rng(0)
    z = zeros_batch(config, batch)
    one = {
        "images": rng.integers(0, 256, z["images"].shape, dtype=np.uint8),
        "background": rng.integers(0, 256, z["background"].shape, dtype=np.uint8),
        "qpos": rng.normal(size=z["qpos"].shape).astype(np.float32),
        "actions": rng.normal(size=z["actions"].shape).astype(np.float32),
        "is_pad": np.zeros(z["is_pad"].shape, bool),
    }
    if 0 < backgrounds < batch:
        one["background"] = one["background"][:backgrounds]
        one["background_index"] = (np.arange(batch) % backgrounds).astype(np.int32)
    host_batch = {k: np.broadcast_to(v, (num_seeds,) + v.shape).copy() for k, v in one.items()}
    return make_train_step(pdef, tx, stats), state, host_batch


def parse_physics(text: str) -> dict:
    """The --physics argument of the sim benches: "iterations=4,solver=CG" -> {"iterations": 4,
    "solver": "CG"} (scalar scene.Physics fields, passed to envs.make as overrides)."""
    from wavelet_jax.cli import parse_pairs, parse_value

    pairs = parse_pairs(filter(None, text.split(",")), "--physics item")
    return {key: parse_value(value) for key, value in pairs.items()}
