"""Size and speed table: parameters, per-frame latency and batched throughput of the Wavelet Policy
and the ACT baseline (the paper's Table of params and latency), with one and two cameras.

    python -m bench.latency                                        # 480x640, f32 + bf16, batch 1 / 8 / 32
    python -m bench.latency --models wavelet1,act1 --dtypes bfloat16
    python -m bench.latency --repeats 5 --warmup 1 --batches 8     # a quick CPU run at 480x640
    python -m bench.latency --image-size 96x128 --repeats 20       # smaller frames

What is timed: one control step, ``act(images, qpos, memory)`` (jitted, inputs already on the
device, ``block_until_ready``). The World Prior Memory is computed once per rollout, so it is an
input here (the background encoder never runs per step); ACT has no memory. Each case runs
``--warmup`` calls after compiling, then ``--repeats`` timed calls, taken round-robin over the
models and dtypes so that load from other processes hits them alike; latency is the median (and p90)
per call at batch 1, throughput is frames/s = batch / median call time at each ``--batches``
size. Parameters are random (the values do not change the cost); parameter counts come from
``jax.eval_shape`` of the full-size model, so they need no compilation.

Models: ``wavelet1`` / ``wavelet2`` (the paper's configuration; two cameras share one ResNet18) and
``act1`` / ``act2`` (d = 512, 8 heads, ff 3200, 4 encoder layers, 1 decoder layer, H = 40, one
ResNet18 shared by the cameras as in ACT). The table also lists ACT's nominal size (7 decoder layers,
H = 100), which ACT's 83.92 M refers to; its extra decoder layers never reach the output, so they
cost no time. Writes JSON naming the machine to ``--out``.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from bench.common import machine as _machine, write_result
from wavelet_jax.cli import hw_type
from wavelet_jax.models.act import ACT, ACT_PAPER_PARAMS, ACTConfig
from wavelet_jax.models.common import count_params, trainable_mask
from wavelet_jax.models.policy import PolicyConfig, WaveletPolicy
from wavelet_jax.models.xla import compile_options

MODELS = ("wavelet1", "wavelet2", "act1", "act2")
# The paper's Table (one camera / two cameras), GTX 1650: parameters (M) and ms per frame.
PAPER = {
    "wavelet1": {"params_m": 18.20, "latency_ms": 30.8},
    "wavelet2": {"params_m": 25.31, "latency_ms": 33.1},
    "act1": {"params_m": ACT_PAPER_PARAMS / 1e6, "latency_ms": 39.0},
    "act2": {"params_m": ACT_PAPER_PARAMS / 1e6, "latency_ms": 48.0},
}


def _list(kind, choices=None):
    def parse(text: str):
        items = [kind(v) for v in text.split(",") if v]
        for v in items:
            if choices is not None and v not in choices:
                raise argparse.ArgumentTypeError(f"{v!r} is not one of {choices}")
            if kind is int and v < 1:
                raise argparse.ArgumentTypeError(f"batch size {v} must be >= 1")
        return items

    return parse


# --------------------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------------------


def build(name: str, image_size, dtype: str):
    """-> (module, config, init-args builder, act-args builder)."""
    cams = int(name[-1])
    if name.startswith("wavelet"):
        cfg = PolicyConfig(image_size=image_size, num_cameras=cams, dtype=dtype)
        model = WaveletPolicy(cfg)

        def init_args(b):
            img = jnp.zeros((b, cams, *image_size, 3), jnp.uint8)
            return (img, jnp.zeros((b, cfg.qpos_dim)), img)

        def act_args(b):
            memory = jnp.zeros((b, cfg.memory_tokens if cfg.use_wpm else 0, cfg.d_model), jnp.float32)
            return (_images(b, cams, image_size), jnp.zeros((b, cfg.qpos_dim)), memory)

    else:
        cfg = ACTConfig(image_size=image_size, num_cameras=cams, dtype=dtype)
        model = ACT(cfg)

        init_args = _act_init_args(cfg)

        def act_args(b):
            return (_images(b, cams, image_size), jnp.zeros((b, cfg.qpos_dim)), None)

    return model, cfg, init_args, act_args


def _act_init_args(cfg: ACTConfig):
    def init_args(b):
        img = jnp.zeros((b, cfg.num_cameras, *cfg.image_size, 3), jnp.uint8)
        return (img, jnp.zeros((b, cfg.qpos_dim)), jnp.zeros((b, cfg.horizon, cfg.action_dim)),
                jnp.zeros((b, cfg.horizon), bool))

    return init_args


def _images(b, cams, image_size):
    rng = np.random.default_rng(0)
    return jnp.asarray(rng.integers(0, 256, (b, cams, *image_size, 3), dtype=np.uint8))


def abstract_variables(model, init_args):
    return jax.eval_shape(lambda: model.init({"params": jax.random.key(0)}, *init_args(1)))


def random_variables(abstract) -> dict:
    """Concrete variables of the abstract shapes without compiling an init: kernels ~ N(0, 1/fan_in),
    norm scales 1, biases and running means 0, running variances 1 (finite, representative values)."""
    rng = np.random.default_rng(0)

    def leaf(path, s):
        name = str(getattr(path[-1], "key", path[-1]))
        if name in ("scale", "var"):
            return np.ones(s.shape, s.dtype)
        if name in ("bias", "mean") or len(s.shape) < 2:
            return np.zeros(s.shape, s.dtype)
        fan_in = math.prod(s.shape[:-1]) or 1
        return (rng.standard_normal(s.shape) / math.sqrt(fan_in)).astype(s.dtype)

    return jax.tree_util.tree_map_with_path(leaf, abstract)


def param_counts(abstract) -> dict:
    mask = trainable_mask(abstract)
    trainable = sum(
        math.prod(x.shape) for x, t in zip(jax.tree.leaves(abstract["params"]), jax.tree.leaves(mask)) if t
    )
    return {"params": count_params(abstract["params"]), "trainable": int(trainable)}


# --------------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------------


def _summary(times_s, compile_s: float) -> dict:
    ms = np.asarray(times_s) * 1e3
    return {
        "compile_s": round(compile_s, 2),
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "min_ms": float(ms.min()),
        "repeats": int(ms.size),
    }


def time_interleaved(cases: list[dict], warmup: int, repeats: int, desc: str) -> None:
    """Times every case's compiled call ``repeats`` times, round-robin over the cases, so load from
    other processes (a shared CPU) or clock changes hit all cases alike. Writes ``times`` into each."""
    for c in cases:
        for _ in range(warmup):
            jax.block_until_ready(c["fn"](*c["args"]))
        c["times"] = []
    for _ in tqdm(range(repeats), desc=desc, leave=False):
        for c in cases:
            t = time.perf_counter()
            jax.block_until_ready(c["fn"](*c["args"]))
            c["times"].append(time.perf_counter() - t)


def _compile(fn, args) -> tuple[Any, float]:
    t0 = time.perf_counter()
    compiled = jax.jit(fn, compiler_options=compile_options()).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def run(args, save=None) -> dict:
    """Times every model; ``save(partial_result)`` is called after each batch size."""
    sizes, variables = {}, {}
    for name in args.models:
        model, cfg, init_args, _ = build(name, args.image_size, "float32")
        abstract = abstract_variables(model, init_args)
        sizes[name] = param_counts(abstract)
        # Parameters are float32 whatever the compute dtype, so the dtypes share them.
        variables[name] = jax.device_put(random_variables(abstract))
    # ACT as its authors built it: 7 decoder layers, chunk 100, frozen BatchNorm (not trained).
    nominal = ACTConfig(image_size=args.image_size, dec_layers=7, horizon=100, norm="frozen_bn")
    sizes["act_nominal"] = param_counts(abstract_variables(ACT(nominal), _act_init_args(nominal)))

    rows = []
    for b in [1] + list(args.batches):
        cases = []
        for name, dtype in tqdm([(m, d) for m in args.models for d in args.dtypes], desc=f"compile b{b}", leave=False):
            model, cfg, _, act_args = build(name, args.image_size, dtype)

            def step(v, images, qpos, memory, model=model):
                return model.apply(v, images, qpos, memory, method="act")

            call_args = (variables[name], *act_args(b))
            fn, compile_s = _compile(step, call_args)
            cases.append({"model": name, "dtype": dtype, "cameras": cfg.num_cameras, "fn": fn, "args": call_args,
                          "compile_s": compile_s})
        reps = args.repeats if b == 1 else max(2, args.repeats // 4)
        time_interleaved(cases, args.warmup, reps, f"time b{b}")
        for c in cases:
            t = _summary(c["times"], c["compile_s"])
            if b == 1:
                rows.append({"model": c["model"], "dtype": c["dtype"], "cameras": c["cameras"], **sizes[c["model"]],
                             "latency_b1": t, "batches": {}})
            else:
                t["frames_per_s"] = b / (t["median_ms"] / 1e3)
                next(r for r in rows if (r["model"], r["dtype"]) == (c["model"], c["dtype"]))["batches"][str(b)] = t
        del cases
        if save is not None:
            save({"sizes": sizes, "rows": rows})
    return {"sizes": sizes, "rows": rows}


def _table(result, machine) -> str:
    lines = [f"machine: {machine['backend']} {machine['device']} x{machine['device_count']} | cpu {machine['cpu']} "
             f"x{machine['cpu_count']} | jax {machine['jax']}"]
    lines.append("sizes (M parameters; trainable in brackets; paper's in the last column):")
    for name, s in result["sizes"].items():
        paper = PAPER.get(name, {}).get("params_m", ACT_PAPER_PARAMS / 1e6 if name == "act_nominal" else float("nan"))
        lines.append(f"  {name:12s} {s['params'] / 1e6:8.2f} ({s['trainable'] / 1e6:.2f})   paper {paper:.2f}")
    lines.append(f"{'model':9s} {'dtype':9s} {'b1 median ms':>13s} {'b1 p90 ms':>10s}  throughput (frames/s)")
    for r in result["rows"]:
        thr = "  ".join(f"b{b} {t['frames_per_s']:.1f}" for b, t in r["batches"].items())
        lines.append(f"{r['model']:9s} {r['dtype']:9s} {r['latency_b1']['median_ms']:13.2f} {r['latency_b1']['p90_ms']:10.2f}  {thr}")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", type=_list(str, MODELS), default=list(MODELS), help=f"comma-separated subset of {MODELS}")
    p.add_argument("--dtypes", type=_list(str, ("float32", "bfloat16")), default=["float32", "bfloat16"],
                   help="compute dtypes (parameters stay float32)")
    p.add_argument("--image-size", type=hw_type(minimum=32), default=(480, 640), help="HxW of every camera image, each side at least 32, the trunk stride (default 480x640)")
    p.add_argument("--batches", type=_list(int), default=[8, 32], help="batch sizes for throughput (default 8,32)")
    p.add_argument("--repeats", type=int, default=200, help="timed calls at batch 1 (a quarter of that, >= 2, per batch size)")
    p.add_argument("--warmup", type=int, default=10, help="untimed calls after compiling")
    p.add_argument("--out", default="", help="JSON path (default bench/results/latency_<backend>.json)")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.warmup < 0:
        p.error(f"--repeats must be >= 1 and --warmup >= 0, got {args.repeats} and {args.warmup}")

    machine = _machine()
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items() if k != "out"}
    path = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", f"latency_{machine['backend']}.json")

    def save(result):  # after every batch size: a run stopped at a time limit keeps the rest
        out = {"benchmark": "latency", "machine": machine, "settings": settings, "git_commit": machine["git_commit"],
               "paper": PAPER, **result}
        write_result(path, out)
        return out

    result = run(args, save)
    out = save(result)
    print(_table(result, machine))
    # The paper's target: the one-camera Wavelet Policy at <= 2 ms per frame and faster than ACT.
    for dtype in args.dtypes:
        lat = {r["model"]: r["latency_b1"]["median_ms"] for r in result["rows"] if r["dtype"] == dtype}
        if "wavelet1" in lat and "act1" in lat:
            print(f"{dtype}: wavelet1 {lat['wavelet1']:.2f} ms vs act1 {lat['act1']:.2f} ms "
                  f"(x{lat['act1'] / lat['wavelet1']:.2f}); <= 2 ms: {lat['wavelet1'] <= 2.0}")
    return out


if __name__ == "__main__":
    main()
