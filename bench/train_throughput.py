"""Training-step throughput: samples/s of the jitted train step, and the cost of vmapped seeds.

  python -m bench.train_throughput [--image 480x640] [--batch 32] [--dtypes float32,bfloat16]
      [--seeds 1,4,10] [--backgrounds 0|U] [--repeats 20] [--variant cpu] [--count-only]
      [--profile N [--profile-dir DIR]] [--timing-lock FILE] [--out bench/results/train_throughput.json]
      [--loop [--loop-steps 2000] [--loop-episodes 20] [--loop-data DIR] [--keep]] [--task insertion]

The step is train.py's (configs/<task>.py, insertion by default, compiled with
``wavelet_jax.models.compile_options()``) with the batch in device memory (as with
``config.data.loader = "device"``), so this measures the model and the optimizer, not the input
pipeline. Reports, per compute dtype, samples/s at one seed and, per seed count S, the wall time
of one vmapped step of S seeds and its ratio to one seed.
Each row also carries XLA's floating-point operation count of the lowered step and the rate it
implies (TFLOP/s), and counts the step's convolutions, all and distinct: XLA's GPU backend
autotunes every distinct one while compiling, so the distinct count tracks the step's compile time
there. ``--profile N`` adds to each row where N traced steps spent their time (``bench.profile_trace``).

Each row is timed two ways. ``median_s`` times one step at a time, waiting for each to finish
before the next starts (so the host's dispatch and the device's start-up are in every step);
``pipelined`` runs ``--pipeline K`` steps back to back and waits once, as train.py's loop does
(it reads metrics only every ``log_every`` steps), so the host prepares a step while the device
still runs the one before. ``samples_per_s`` is the first; ``pipelined.samples_per_s`` the rate
a training run sees. XLA's GPU runtime launches a step's kernels and graphs before the call
returns, so the time until a call returns is the host's share of a step: ``call_return_s`` (median,
one step at a time, the device idle before it) and ``pipelined.dispatch_s_per_step`` (until the
K-th pipelined call returned, per step; about ``pipelined.s_per_step`` where the host sets the pace).

``--loop`` first runs train.py's whole loop (``train_and_evaluate`` in a temporary workdir, the
data sampled on the device, validation and checkpoints at the config's periods) for ``--loop-steps``
steps on ``--loop-episodes`` scripted demonstrations, recorded as train.py records them unless
``--loop-data`` holds them. Its row ``loop`` takes its times from the run's summary.json and rates
from metrics.jsonl: ``start_to_first_step_s`` (from this process's start to the first step's end,
the recording left out), the first step (compile included), ``steps_per_s`` (the metrics rows after
the first, none holding a validation or checkpoint) and ``loop_steps_per_s`` (every step after the
first, validation and checkpoints included), and the time of validation and of checkpoints and other.
"""

from __future__ import annotations

import argparse
import os
import re
import time

from bench.common import machine, seed_stacked_train_setup, time_fn, timing_turn, write_result
from bench.profile_trace import format_summary, profile_calls
from wavelet_jax.cli import hw_type

T_PROCESS = time.perf_counter()  # near the process's start: the loop's start_to_first_step_s counts from here
RING = 10  # rows of the step's metrics ring (train.py's has config.log_every)


def step_flops(program) -> float | None:
    """XLA's count of floating-point operations in one call of ``program`` (a lowered step: the
    model's arithmetic, before the backend's rewrites; None where no estimate is given).
    Convolutions and matmuls count 2 per multiply-add. XLA counts a loop body once."""
    try:
        cost = program.cost_analysis()
    except Exception:  # some backends do not implement it
        return None
    flops = (cost or {}).get("flops")
    return float(flops) if flops and flops > 0 else None


def memory_use(compiled) -> dict | None:
    """XLA's device-memory plan of a compiled step, in GiB (None where the backend gives none)."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    if m is None:
        return None
    gib = {k: getattr(m, f"{k}_size_in_bytes", None) for k in ("argument", "output", "temp", "alias", "generated_code")}
    return {f"{k}_gib": v / 2**30 for k, v in gib.items() if v is not None}


def conv_counts(lowered) -> dict:
    """The convolutions of a lowered step: how many, and how many distinct ones (operand types and
    attributes): XLA's GPU backend autotunes each distinct convolution, so the distinct count is a
    measure of the step's compile cost on a GPU."""
    sigs = [line.split("=", 1)[1].strip() for line in lowered.as_text().splitlines()
            if "stablehlo.convolution" in line and "=" in line]
    sigs = [re.sub(r"%[\w#.]+", "%", s) for s in sigs]  # operand names apart, the same convolution
    return {"convolutions": len(sigs), "distinct_convolutions": len(set(sigs))}


def loop_config(args, cams, workdir):
    """train.py's config of the task for the loop (``--tiny``/``--variant`` as for the step rows)
    at the benchmark's image size, cameras, batch and seed dtype, data sampled on the device."""
    from configs import common

    c = common.get_config(args.task, ",".join(v for v in ("smoke" if args.tiny else "", args.variant) if v))
    c.image_size, c.cameras, c.batch_size, c.model.dtype = tuple(args.image), cams, args.batch, args.seed_dtype
    c.num_seeds, c.num_steps, c.data.loader = args.loop_seeds, args.loop_steps, "device"
    c.data.episodes = args.loop_episodes
    c.data.record_batch = min(int(c.data.record_batch), args.loop_episodes)
    c.data.dir = str(args.loop_data or workdir / "data")
    c.log_every = max(1, min(int(c.log_every), args.loop_steps // 10))  # rows enough to leave out the first
    c.val_every = c.val_every if args.loop_val_every is None else args.loop_val_every
    c.checkpoint_every = c.checkpoint_every if args.loop_checkpoint_every is None else args.loop_checkpoint_every
    return c


def measure_loop(args, cams) -> dict:
    """Records the dataset the loop lacks, then runs ``train_and_evaluate`` on it in a temporary
    workdir; the rates and times come from the run's summary.json and metrics.jsonl."""
    import json
    import shutil
    import tempfile
    from pathlib import Path

    import jax

    from train import record_missing
    from wavelet_jax.train import train_and_evaluate
    from wavelet_jax.train.config import check_config

    tmp = Path(tempfile.mkdtemp(prefix="train_loop_"))
    try:
        config = loop_config(args, cams, tmp)
        check_config(config)  # before anything is recorded
        t_record = time.perf_counter()
        record_missing(config)  # train.py's recording: nothing where --loop-data holds the episodes
        t_call = time.perf_counter()
        first = []
        s = train_and_evaluate(config, tmp / "run", on_first_step=lambda _: first.append(time.perf_counter()))
        rows = [json.loads(line) for line in (tmp / "run" / "metrics.jsonl").read_text().splitlines()]
    finally:
        if args.keep:
            print(f"kept the loop's workdir {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    t = s["timing_s"]
    steps, per_step = s["steps"], args.batch * args.loop_seeds
    val_steps = {r["step"] for r in rows if r["split"] == "val"}
    every = int(config.checkpoint_every)
    ckpt_steps = {steps} | (set(range(every, steps + 1, every)) if every > 0 else set())
    train = [r for r in rows if r["split"] == "train"]
    # Rows after the first (its interval holds the compile), and none whose interval holds a
    # validation or a checkpoint save: the steps alone.
    clean = [(r["step"] - p["step"], r["steps_per_sec"]) for p, r in zip(train, train[1:])
             if p["step"] not in val_steps | ckpt_steps]
    sps = sum(n for n, _ in clean) / sum(n / v for n, v in clean) if clean else None
    after_first = t["loop_s"] - t["first_step_s"]
    loop_sps = (steps - 1) / after_first if steps > 1 else None
    return {"task": args.task, "steps": steps, "seeds": args.loop_seeds, "dtype": args.seed_dtype,
           "episodes": args.loop_episodes, "record_s": t_call - t_record,
           "start_to_first_step_s": first[0] - T_PROCESS - (t_call - t_record),
           "call_to_first_step_s": first[0] - t_call,
           "first_step_s": t["first_step_s"], "steps_per_s": sps, "samples_per_s": sps and sps * per_step,
           "loop_steps_per_s": loop_sps, "loop_samples_per_s": loop_sps and loop_sps * per_step,
           "validations": len(val_steps), "validation_s": t.get("validation_s", 0.0),
           "first_validation_s": t.get("first_validation_s"), "checkpoints": len(ckpt_steps),
           "checkpoint_and_other_s": after_first - t.get("validation_s", 0.0) - (steps - 1) / sps if sps else None,
           "compilation_cache_dir": jax.config.jax_compilation_cache_dir, "timing_s": t}


def loop_line(r: dict) -> str:
    """The loop's one-line summary."""
    rate = lambda v: f"{v:.1f}" if v else "-"  # noqa: E731
    other = r["checkpoint_and_other_s"]
    return (f"{'loop ' + r['task']:>22} {r['steps']} steps: start to first step {r['start_to_first_step_s']:.1f} s "
            f"(first step {r['first_step_s']:.1f} s), {rate(r['steps_per_s'])} steps/s {rate(r['samples_per_s'])} "
            f"samples/s; with validation and checkpoints {rate(r['loop_steps_per_s'])} steps/s; validation "
            f"{r['validation_s']:.1f} s ({r['validations']}), checkpoints and other "
            f"{'-' if other is None else f'{other:.1f}'} s ({r['checkpoints']})")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--image", type=hw_type(), default="480x640", help="HxW of the camera image")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--cameras", default="top", help="comma list of the cameras the policy sees")
    p.add_argument("--dtypes", default="float32,bfloat16",
                   help="compute dtypes of the one-seed samples/s rows ('' for none: the seed rows only)")
    p.add_argument("--seeds", default="1,4,10", help="seed counts S for the vmapped-seed timing ('' for none)")
    p.add_argument("--seed-dtype", default="bfloat16", help="compute dtype of the seed timing")
    p.add_argument("--backgrounds", type=int, default=0,
                   help="distinct background images per batch: 0 = one per sample; 1 = a simulated task's "
                        "dataset, as the device loader batches it (the background encoder runs once)")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--pipeline", type=int, default=10, metavar="K",
                   help="steps dispatched back to back per pipelined timing, waited for once (0: no pipelined timing)")
    p.add_argument("--pipeline-repeats", type=int, default=5, help="pipelined timings of K steps per row (median taken)")
    p.add_argument("--task", default="insertion", help="the task of the config (configs/<task>.py)")
    p.add_argument("--tiny", action="store_true", help="tiny model (quick check on a CPU)")
    p.add_argument("--variant", default="",
                   help="config variants / key=value pairs as after configs/<task>.py: (e.g. 'act' or "
                        "'model.norm=frozen_bn'); --image and --batch still apply")
    p.add_argument("--count-only", action="store_true",
                   help="only count the step's floating-point operations (XLA's estimate of the lowered "
                        "program): no compile, no timing; quick on any machine, even at 480x640")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="after timing each row, trace N more steps with the JAX profiler and store where their "
                        "time goes (per kind of XLA op, per model scope, heaviest ops; bench.profile_trace)")
    p.add_argument("--profile-dir", help="keep the raw traces of --profile here (default: deleted)")
    p.add_argument("--profile-top", type=int, default=25, help="heaviest ops and scopes --profile lists (default 25)")
    p.add_argument("--profile-scope-depth", type=int, default=3,
                   help="module-path components a --profile scope keeps (default 3; 6 or so names single layers)")
    p.add_argument("--dump-hlo", metavar="DIR",
                   help="write each row's compiled (optimised) HLO here, gzipped, as <dtype>_seeds<S>.hlo.txt.gz")
    p.add_argument("--timing-lock", metavar="FILE",
                   help="time while holding an exclusive lock on FILE, so processes sharing the accelerator "
                        "time one at a time (bench.common.timing_turn)")
    p.add_argument("--loop", action="store_true",
                   help="first, train.py's whole loop on a recorded dataset (validation, checkpoints, data path)")
    p.add_argument("--loop-steps", type=int, default=2000)
    p.add_argument("--loop-episodes", type=int, default=20, help="scripted demonstrations the loop trains on")
    p.add_argument("--loop-seeds", type=int, default=1, help="seeds of the loop's run (in --seed-dtype)")
    p.add_argument("--loop-data", help="the loop's dataset, recorded there if short of episodes (default: temporary)")
    p.add_argument("--loop-val-every", type=int, help="the loop's validation period (default: the config's)")
    p.add_argument("--loop-checkpoint-every", type=int, help="the loop's checkpoint period (default: the config's)")
    p.add_argument("--keep", action="store_true", help="keep the loop's temporary workdir (and dataset)")
    p.add_argument("--out", default="bench/results/train_throughput.json")
    args = p.parse_args(argv)
    from envs import TASKS

    if args.task not in TASKS:
        p.error(f"--task must be one of {', '.join(TASKS)}, got {args.task!r}")
    if args.loop and args.count_only:
        p.error("--loop trains and times; --count-only compiles nothing: give one of them")
    if args.loop and (args.loop_steps < 1 or args.loop_episodes < 2 or args.loop_seeds < 1):
        p.error(f"--loop-steps and --loop-seeds must be >= 1 and --loop-episodes >= 2 (a validation split), got "
                f"{args.loop_steps}, {args.loop_seeds} and {args.loop_episodes}")
    if args.profile_top < 1 or args.profile_scope_depth < 1:
        p.error(f"--profile-top and --profile-scope-depth must be positive, got {args.profile_top} and {args.profile_scope_depth}")
    if args.profile < 0:
        p.error(f"--profile must be a number of steps >= 0, got {args.profile}")
    if args.pipeline < 0 or args.pipeline_repeats < 1:
        p.error(f"--pipeline must be >= 0 and --pipeline-repeats >= 1, got {args.pipeline} and {args.pipeline_repeats}")
    if args.profile_dir and not args.profile:
        p.error("--profile-dir keeps the traces of --profile N: give --profile too")
    if not 0 <= args.backgrounds < args.batch:
        p.error(f"--backgrounds must be 0 (one per sample) or 1..{args.batch - 1}, got {args.backgrounds}")

    import jax
    from tqdm.auto import tqdm

    from configs import common
    from wavelet_jax.models.xla import compile_options
    from wavelet_jax.train.sharding import make_layout, over_seeds
    from wavelet_jax.train.state import metrics_ring, with_metrics_ring

    h, w = args.image
    cams = tuple(args.cameras.split(","))

    def setup(dtype: str, num_seeds: int):
        config = common.get_config(args.task, ",".join(v for v in ("smoke" if args.tiny else "", args.variant) if v))
        config.image_size = (h, w)
        config.cameras = cams
        config.model.dtype = dtype
        config.batch_size = args.batch
        one_step, state, batch = seed_stacked_train_setup(config, num_seeds, args.batch, args.backgrounds)
        layout = make_layout(num_seeds, args.batch, "data")  # one device: no sharding
        seeds_step = over_seeds(one_step, layout)
        # The metrics go to a donated ring on the device, as in train.py's loop (RING rows).
        ring = metrics_ring(seeds_step, RING, state, batch)
        step = jax.jit(with_metrics_ring(seeds_step, RING), donate_argnums=(0, 1), compiler_options=compile_options())
        return jax.device_put(state), jax.device_put(ring), jax.device_put(batch), step

    def measure(dtype: str, num_seeds: int) -> dict:
        t0 = time.perf_counter()
        state, ring, batch, step = setup(dtype, num_seeds)
        t1 = time.perf_counter()
        lowered = step.lower(state, ring, batch)
        if args.count_only:
            flops = step_flops(lowered)
            convs = conv_counts(lowered)
            tqdm.write(f"{dtype} x{num_seeds} seeds: {flops or 0:.4g} FLOP per step, {convs['convolutions']} "
                       f"convolutions ({convs['distinct_convolutions']} distinct)")
            return dict(flops_per_step=flops, flops_per_sample=flops / (num_seeds * args.batch) if flops else None,
                        **convs)
        step = lowered.compile()  # compiled ahead, so its time is reported apart
        t2 = time.perf_counter()
        hlo_text = step.as_text() if (args.dump_hlo or args.profile) else None  # once: megabytes at 480x640
        if args.dump_hlo:
            import gzip

            os.makedirs(args.dump_hlo, exist_ok=True)
            with gzip.open(os.path.join(args.dump_hlo, f"{dtype}_seeds{num_seeds}.hlo.txt.gz"), "wt") as f:
                f.write(hlo_text)
        tqdm.write(f"{dtype} x{num_seeds} seeds: set-up {t1 - t0:.1f} s, compile {t2 - t1:.1f} s")
        holder = [state, ring]

        call_s, dispatch = [], []

        def run():
            t_start = time.perf_counter()
            holder[:] = step(*holder, batch)
            call_s.append(time.perf_counter() - t_start)  # until the call returned: the host's launches
            jax.block_until_ready(holder[1]["loss"])

        def run_pipelined():  # K steps dispatched back to back, one wait: train.py's loop
            t_start = time.perf_counter()
            for _ in range(args.pipeline):
                holder[:] = step(*holder, batch)
            dispatch.append(time.perf_counter() - t_start)  # the host's part: until the K-th call returned
            jax.block_until_ready(holder[1]["loss"])

        profile = pipelined = pipelined_profile = None
        with timing_turn(f"{dtype} x{num_seeds} seeds", args.timing_lock) as turn:  # the device runs only: no host-side counting
            t = time_fn(run, warmup=2, repeats=args.repeats)
            call_return = sorted(call_s)[len(call_s) // 2]  # before the traced calls below add theirs
            if args.pipeline:
                tp = time_fn(run_pipelined, warmup=1, repeats=args.pipeline_repeats)
                per_step = tp["median_s"] / args.pipeline
                timed = sorted(dispatch[1:])  # the timed runs, the warm-up left out
                dispatch_per_step = timed[len(timed) // 2] / args.pipeline
                pipelined = {"steps": args.pipeline, "runs": tp["runs"], "s_per_step": per_step,
                             "dispatch_s_per_step": dispatch_per_step,
                             "p10_s_per_step": tp["p10_s"] / args.pipeline, "p90_s_per_step": tp["p90_s"] / args.pipeline,
                             "samples_per_s": num_seeds * args.batch / per_step}
            if args.profile:
                keep = os.path.join(args.profile_dir, f"{dtype}_seeds{num_seeds}") if args.profile_dir else None
                profile = profile_calls(run, args.profile, hlo_text=hlo_text, keep_dir=keep,
                                        top=args.profile_top, scope_depth=args.profile_scope_depth)
                if args.pipeline:
                    keep = keep and keep + "_pipelined"
                    pipelined_profile = profile_calls(run_pipelined, 1, hlo_text=hlo_text, keep_dir=keep,
                                                      top=args.profile_top, scope_depth=args.profile_scope_depth,
                                                      steps_per_call=args.pipeline)
        flops = step_flops(lowered)
        row = dict(t, samples_per_s=num_seeds * args.batch / t["median_s"], pipelined=pipelined,
                   call_return_s=call_return, setup_s=t1 - t0, compile_s=t2 - t1,
                   flops_per_step=flops, tflops_per_s=flops / t["median_s"] / 1e12 if flops else None,
                   timing_turn_wait_s=turn["wait_s"], memory=memory_use(step), **conv_counts(lowered))
        if profile is not None:
            row["profile"] = profile
            tqdm.write(format_summary(profile))
        if pipelined_profile is not None:
            row["pipelined"]["profile"] = pipelined_profile
            tqdm.write("pipelined " + format_summary(pipelined_profile))
        return row

    result = {"machine": machine(), "task": args.task, "image": [h, w], "batch": args.batch, "cameras": list(cams),
              "tiny_model": args.tiny, "variant": args.variant, "compile_options": compile_options(),
              "timing_lock": args.timing_lock, "backgrounds": args.backgrounds, "count_only": args.count_only,
              "dtypes": {}, "seeds": {}}
    if args.loop:  # first: its first step compiles as a fresh train.py's does
        with timing_turn("the loop", args.timing_lock):
            result["loop"] = measure_loop(args, cams)
        write_result(args.out, result)
    jobs = [("dtype", d, 1) for d in args.dtypes.split(",") if d] + [("seeds", args.seed_dtype, int(s)) for s in args.seeds.split(",") if s]
    done = {}
    for kind, dtype, s in tqdm(jobs, desc="train throughput"):
        if (dtype, s) not in done:  # one seed in the seed dtype is also that dtype's row: measured once
            done[(dtype, s)] = measure(dtype, s)
        if kind == "dtype":
            result["dtypes"][dtype] = done[(dtype, s)]
        else:
            result["seeds"][str(s)] = done[(dtype, s)]
        write_result(args.out, result)  # after every job, so a run stopped at a time limit keeps the rest
    if args.count_only:
        return 0  # written after the last job
    one = result["seeds"].get("1") or result["dtypes"].get(args.seed_dtype)  # one seed in the seed dtype
    if one:
        for s, r in result["seeds"].items():
            r["cost_vs_one_seed"] = r["median_s"] / one["median_s"]
    print(f"{'what':>22} {'ms/step':>9} {'samples/s':>10} {'TFLOP/s':>8} {'pipelined ms/step':>18} {'samples/s':>10}")
    for d, r in result["dtypes"].items():
        tf = f"{r['tflops_per_s']:8.2f}" if r.get("tflops_per_s") else f"{'-':>8}"
        pl = r.get("pipelined")
        pipe = f" {1e3 * pl['s_per_step']:18.2f} {pl['samples_per_s']:10.1f}" if pl else ""
        print(f"{'1 seed ' + d:>22} {1e3 * r['median_s']:9.2f} {r['samples_per_s']:10.1f} {tf}{pipe}")
    for s, r in result["seeds"].items():
        cost = f"x{r['cost_vs_one_seed']:.2f}" if "cost_vs_one_seed" in r else "(no one-seed row)"
        pl = r.get("pipelined")
        pipe = f"  pipelined {1e3 * pl['s_per_step']:.2f} ms/step, {pl['samples_per_s']:.1f} samples/s" if pl else ""
        print(f"{s + ' seeds ' + args.seed_dtype:>22} {1e3 * r['median_s']:9.2f} {r['samples_per_s']:10.1f}  {cost}{pipe}")
    if "loop" in result:
        print(loop_line(result["loop"]))
    write_result(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
