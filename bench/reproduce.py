"""From nothing to the paper's simulation table: record, train seed-parallel, evaluate, tabulate.

    # one GPU: three tasks, both methods on the same demonstrations (bfloat16), two processes at a
    # time (one compiles while the other trains); the success of the best-validation parameters
    # every 5000 steps gives the equal-step learning curves; the same command again resumes from
    # the checkpoints
    python -m bench.reproduce --tasks insertion,transfer_plus,stack_two_blocks --methods wavelet,act \\
        --seeds 3 --image 120x160 --steps 20000 --eval-every 5000 --jobs 2 --record-batch 100 \\
        --video 0 --out runs/reproduce
    # a CPU smoke run of the whole pipeline (tiny models, minutes)
    python -m bench.reproduce --tasks transfer_cube --methods wavelet --seeds 2 --smoke --out /tmp/repro

Per task: the scripted demonstrations are recorded once (``wavelet_jax.data.record.record_dataset``,
batched on the default device) and shared by every method; per method: ``train_and_evaluate`` trains
all seeds in one vmapped run (``config.num_seeds``) with batches sampled from accelerator memory
(``data.loader=device``), then ``evaluate_workdir`` runs every seed on the same ``--eval-episodes``
test episodes. Every phase is timed. Re-running the same command resumes: existing demonstrations
are completed rather than re-recorded, training resumes from the workdir's latest checkpoint, and an
evaluation is redone only if its checkpoint step changed.

Writes ``<out>/reproduce.json`` (per task, method and stage: mean and std over seeds, the paper's
numbers, phase wall times, the machine, the exact settings) and ``<out>/reproduce.md`` after every
phase, so a run stopped at a time limit keeps what it finished.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import machine, write_json
from envs import TASKS
from wavelet_jax.cli import hw_type

METHODS = ("wavelet", "act")

# The paper's Table (success %, mean over 10 seeds) for the two methods reproduced here.
PAPER = {
    "wavelet": {
        "transfer_cube": (99.5, 98.3, 97.1), "insertion": (89.5, 88.4, 82.2),
        "transfer_plus": (81.8, 72.4, 72.4), "stack_two_blocks": (92.4, 74.3, 68.4),
    },
    "act": {
        "transfer_cube": (98.4, 96.2, 94.8), "insertion": (81.3, 73.5, 68.1),
        "transfer_plus": (66.7, 57.5, 57.5), "stack_two_blocks": (85.8, 67.3, 50.4),
    },
}


def _list(choices):
    def parse(text: str) -> list[str]:
        items = [t.strip() for t in text.split(",") if t.strip()]
        bad = [t for t in items if t not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"unknown {bad or text!r}; choose from {','.join(choices)}")
        return items

    return parse


def run_config(task: str, method: str, args):
    """The run config of one (task, method): the paper's settings, resized by the arguments, then
    ``--set``'s overrides."""
    from configs import common

    variants = [v for v in ("act" if method == "act" else "", "smoke" if args.smoke else "") if v]
    c = common.get_config(task, ",".join(variants))
    if args.image is not None:
        c.image_size = tuple(args.image)
    c.num_seeds = args.seeds
    c.seed = args.seed
    c.model.dtype = args.dtype
    if args.steps is not None:
        c.num_steps = args.steps
    c.data.episodes = args.episodes
    c.data.dir = str(Path(args.out) / "data" / task)
    c.data.record_batch = args.record_batch
    c.data.loader = args.loader
    c.eval.every = args.eval_every
    c.max_train_seconds = train_budget(args)
    c.eval.episodes = args.eval_episodes
    c.eval.batch_size = min(args.eval_batch, args.eval_episodes)
    steps = int(c.num_steps)
    c.val_every = max(1, min(int(c.val_every), steps // 5 or 1))
    c.checkpoint_every = max(1, min(int(c.checkpoint_every), steps // 5 or 1))
    c.log_every = max(1, min(int(c.log_every), steps // 20 or 1))
    for item in args.set:  # last: --set wins over the settings above
        key, _, value = item.partition("=")
        common.set_path(c, key.strip(), value.strip())
    return c


def train_budget(args, now: float | None = None) -> float:
    """``config.max_train_seconds`` of a run starting now: ``--max-train-seconds``, cut to what is
    left of ``--train-until``'s deadline (``args.train_deadline``, Unix time; 0 = none). The budget
    counts from the run's step loop, so its setup before that comes on top."""
    budget = float(args.max_train_seconds)
    if args.train_deadline:
        left = max(args.train_deadline - (time.time() if now is None else now), 1e-3)  # 0 would be no limit
        budget = min(budget, left) if budget > 0 else left
    return budget


def _write(out: Path, results: dict) -> None:
    write_json(out / "reproduce.json", results)
    tmp = out / ".reproduce.md.tmp"
    tmp.write_text(markdown(results))
    os.replace(tmp, out / "reproduce.md")


def markdown(results: dict) -> str:
    lines = [
        f"Machine: {results['machine'].get('device')} ({results['machine'].get('backend')}), "
        f"jax {results['machine'].get('jax')}; settings: {json.dumps(results['settings'])}",
        "",
        "| task | method | seeds | steps | stage | ours, % (mean +- std over seeds) | 95% over seeds (t) | paper, % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task, per_method in results["tasks"].items():
        for method, r in per_method.items():
            if not isinstance(r, dict) or "stages" not in r:
                continue
            paper = PAPER.get(method, {}).get(task, ())
            for j, (name, st) in enumerate(r["stages"].items()):
                p = f"{paper[j]:.1f}" if j < len(paper) else "-"
                ci = "[{:.0f}, {:.0f}]".format(*st["ci95_seeds"]) if st.get("ci95_seeds") else "-"
                lines.append(
                    f"| {task} | {method} | {r['seeds']} | {r['steps']} | {name} | "
                    f"{st['mean']:.1f} +- {st['std']:.1f} | {ci} | {p} |"
                )
    curves = [(task, method, r["curve"]) for task, per_method in results["tasks"].items()
              for method, r in per_method.items() if isinstance(r, dict) and r.get("curve")]
    if curves:
        lines += ["", "Success of the best-validation parameters during training (--eval-every; the last "
                  "stage, mean +- std over seeds):", "", "| task | method | step | best-validation steps | last stage |",
                  "|---|---|---|---|---|"]
        for task, method, curve in curves:
            for point in curve:
                last = list(point["stages"].values())[-1] if point["stages"] else [float("nan")]
                mean, std = float(np.mean(last)), float(np.std(last))
                steps = ", ".join(str(x) for x in point["params_step"])
                lines.append(f"| {task} | {method} | {point['step']} | {steps} | {mean:.1f} +- {std:.1f} |")
    cmds = results.get("commands") or []
    if cmds:
        lines += ["", "Commands run on this directory (with --jobs > 1 the phases of different runs overlap, "
                  "so the command's wall time is less than the sum of its phases):", "",
                  "| started | jobs | tasks | methods | max train s | train until s | wall s |",
                  "|---|---|---|---|---|---|---|"]
        lines += [f"| {c['started']} | {c['jobs']} | {','.join(c['tasks'])} | {','.join(c['methods'])} | "
                  f"{c['max_train_seconds']:g} | {c.get('train_until', 0):g} | {c['wall_s']:.0f} |" for c in cmds]
    lines += ["", "Wall time per phase (s):", "", "| task | phase | seconds |", "|---|---|---|"]
    for task, phases in results["wall_time_s"].items():
        for phase, s in phases.items():
            lines.append(f"| {task} | {phase} | {s:.0f} |")
    rows = []
    for task, per_method in results["tasks"].items():
        for method, r in per_method.items():
            t = r.get("train_timing_s") if isinstance(r, dict) else None
            if not t:
                continue
            first = t.get("first_step_s", 0.0)
            val = t.get("validation_s", 0.0)
            rest = max(t.get("loop_s", 0.0) - first - val, 0.0)
            ev = r.get("eval_seed_wall_time_s") or []
            setup = f"{t.get('setup_s', 0.0):.0f}"
            if "setup_state_s" in t:
                setup += f" ({t['setup_state_s']:.0f} / {t.get('setup_input_s', 0.0):.0f})"
            first_cell = f"{first:.0f}"
            if "ahead_train_compile_s" in t:  # compiled in a thread during setup (config.compile_ahead)
                first_cell += f" (compiled ahead in {t['ahead_train_compile_s']:.0f})"
            rows.append(f"| {task} | {method} | {setup} | {t.get('wait_s', 0.0):.0f} | "
                        f"{first_cell} | {val:.0f} | {rest:.0f} | "
                        f"{t.get('finish_s', 0.0):.0f} | "
                        f"{ev[0] if ev else 0.0:.0f} | {sum(ev[1:]):.0f} |")
    if rows:
        lines += ["", "Where the training and evaluation time went (s; the last command's run, compiles included "
                  "where named):", "",
                  "| task | method | train setup (initial state / data) | wait for the first run's compile | "
                  "first step (compile) | validation | other steps and checkpoints | final checkpoint writes | "
                  "eval, first seed (compile) | eval, other seeds |",
                  "|---|---|---|---|---|---|---|---|---|---|", *rows]
    return "\n".join(lines) + "\n"


def record_task(task: str, c0, args) -> dict:
    """Records (or completes) the demonstrations of ``task`` shared by every method."""
    from wavelet_jax.data.record import record_dataset

    t0 = time.time()
    rec = record_dataset(
        task=task, out=c0.data.dir, episodes=int(c0.data.episodes), seed=int(c0.data.get("seed", 0)),
        image_size=tuple(c0.image_size), cameras=tuple(c0.cameras), batch_size=args.record_batch, resume=True,
    )
    return {"task": task, "record_s": time.time() - t0, "success_rate": rec.get("success_rate")}


def run_method(task: str, method: str, c, args, on_first_step=None, before_first_step=None) -> dict:
    """Trains (or resumes) all seeds of one (task, method) and evaluates each seed."""
    from wavelet_jax.evaluation.evaluate import evaluate_workdir
    from wavelet_jax.evaluation.harness import TrainingEvaluator
    from wavelet_jax.train import train_and_evaluate

    wd = Path(args.out) / "runs" / f"{task}_{method}"
    t0 = time.time()
    c.max_train_seconds = train_budget(args, t0)  # what is left of the deadline now
    evaluators = []

    def make_evaluator(config, pdef, stats):
        evaluators.append(TrainingEvaluator(config, pdef, stats))
        return evaluators[-1]

    summary = train_and_evaluate(c, wd, on_first_step=on_first_step, before_first_step=before_first_step,
                                 make_evaluator=make_evaluator)
    train_s = time.time() - t0
    t0 = time.time()
    # The final evaluation plays the same test episodes as the run's own (--eval-every) with its
    # compiled program, where there is one and no videos are asked for.
    ev = evaluate_workdir(wd, episodes=args.eval_episodes, checkpoint=args.checkpoint,
                          batch_size=min(args.eval_batch, args.eval_episodes), video=args.video,
                          evaluator=evaluators[0] if evaluators and not args.video else None)
    entry = {
        "seeds": int(c.num_seeds), "steps": summary["steps"], "target_steps": int(c.num_steps),
        "train_complete": summary.get("complete", True), "best_val_l1": summary["best_val_l1"],
        "checkpoint_step": ev.get("step"), "stages": ev["table"]["stages"],
        "train_timing_s": summary.get("timing_s"), "eval_seed_wall_time_s": ev.get("seed_wall_time_s"),
        "curve": learning_curve(wd / "metrics.jsonl"), "workdir": str(wd),
    }
    return {"task": task, "method": method, "entry": entry, "train_s": train_s, "eval_s": time.time() - t0}


def learning_curve(path: Path) -> list[dict]:
    """The ``--eval-every`` rows of a run's metrics.jsonl, in step order: ``{"step", "params_step"
    (per seed: the best-validation step whose parameters ran), "stages": {name: per-seed %}}``."""
    rows = [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
    return [{"step": r["step"], "params_step": [int(x) for x in np.atleast_1d(r.get("params_step", []))],
             "stages": {k[len("success_"):]: v for k, v in r.items() if k.startswith("success_")}}
            for r in rows if r.get("split") == "eval"]


def merge_part(results: dict, part: dict) -> None:
    """Adds one finished phase (a recording or a method's run) to the results."""
    task = part["task"]
    times = results["wall_time_s"].setdefault(task, {})
    results["tasks"].setdefault(task, {})
    if "method" not in part:
        times["record"] = times.get("record", 0.0) + part["record_s"]
        results["scripted_success_rate"][task] = part["success_rate"]
        return
    m = part["method"]
    times[f"train_{m}"] = times.get(f"train_{m}", 0.0) + part["train_s"]
    times[f"eval_{m}"] = part["eval_s"]  # an evaluation is redone, not continued
    results["tasks"][task][m] = part["entry"]


def run_jobs(specs: list[dict], jobs: int, out: Path, on_done, launch=None, env=None) -> list[str]:
    """Runs ``specs`` (one phase each) as at most ``jobs`` concurrent child processes of this script;
    calls ``on_done(part)`` as each succeeds and returns the names of those that failed. Each child
    logs to ``<out>/logs/<name>.log`` and writes its result to ``<out>/parts/<name>.json``.

    A spec with a ``group`` (its policy) compiles its first step only once the first-started run
    of that group has finished its first train step (it writes ``<out>/parts/<name>.ready``; this
    function writes it when that run ends without): runs of one policy have the same
    convolutions, so the later ones find their autotuning results in the compilation cache
    instead of autotuning them again while the first does, and the first autotunes on a device
    the others do not yet crowd. Such a spec is started early, to set itself up meanwhile and
    then wait (its spec file names the file in ``wait_for``), only when a slot is free that no
    unblocked spec takes; otherwise it stays queued and specs of other groups start first.
    ``env``: the children's environment (``child_env``); ``launch(spec_file, log) -> Popen`` starts
    one child (a test hook; default: this script)."""
    import subprocess

    (out / "logs").mkdir(parents=True, exist_ok=True)
    (out / "parts").mkdir(parents=True, exist_ok=True)

    def ready_file(name):
        return out / "parts" / f"{name}.ready"

    def start(spec, wait_for=None):
        part = out / "parts" / f"{spec['name']}.json"
        part.unlink(missing_ok=True)
        ready_file(spec["name"]).unlink(missing_ok=True)
        spec_file = out / "parts" / f"{spec['name']}.spec.json"
        spec_file.write_text(json.dumps({**spec, "part": str(part), "ready": str(ready_file(spec["name"])),
                                         "wait_for": str(wait_for) if wait_for else None}))
        log = open(out / "logs" / f"{spec['name']}.log", "a")
        log.write(f"\n==== {time.strftime('%Y-%m-%d %H:%M:%S')} {spec['name']}\n")
        log.flush()
        if launch is not None:
            proc = launch(spec_file, log)
        else:
            proc = subprocess.Popen([sys.executable, "-m", "bench.reproduce", "--child", str(spec_file)],
                                    stdout=log, stderr=subprocess.STDOUT, env=env)
        return proc, log, part, time.time()

    def stamp():
        return time.strftime("%H:%M:%S")

    queue, running, failed, leaders, waiting = list(specs), {}, [], {}, set()
    try:
        while queue or running:
            # First the specs free to run; then, in slots still free, gated ones that set up early.
            for early in (False, True):
                for spec in list(queue):
                    if len(running) >= jobs:
                        break
                    group, name = spec.get("group"), spec["name"]
                    lead = leaders.get(group)
                    gated = lead is not None and lead in running and not ready_file(lead).exists()
                    if gated and not early:
                        continue
                    queue.remove(spec)
                    running[name] = start(spec, wait_for=ready_file(lead) if gated else None)
                    if group is not None:
                        leaders.setdefault(group, name)
                    how = f"; it sets up, then waits for {lead}'s first train step" if gated else ""
                    print(f"[{stamp()}] started {name} (log: {out / 'logs' / (name + '.log')}){how}", flush=True)
            for spec in queue:
                lead = leaders.get(spec.get("group"))
                if lead in running and not ready_file(lead).exists() and spec["name"] not in waiting:
                    waiting.add(spec["name"])
                    print(f"[{stamp()}] {spec['name']} waits for a free slot, then for {lead}'s first train step",
                          flush=True)
            time.sleep(0.2)
            for name, (proc, log, part, t0) in list(running.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                log.close()
                del running[name]
                if name in leaders.values() and not ready_file(name).exists():  # ended before its first step:
                    ready_file(name).write_text("ended\n")  # its followers go on
                dt = time.time() - t0
                if rc == 0 and part.exists():
                    print(f"[{stamp()}] {name} finished in {dt:.0f} s", flush=True)
                    on_done(json.loads(part.read_text()))
                else:
                    failed.append(name)
                    tail = (out / "logs" / f"{name}.log").read_text().splitlines()[-15:]
                    print(f"[{stamp()}] {name} FAILED (exit code {rc}) after {dt:.0f} s; "
                          f"the end of its log:\n" + "\n".join("    " + t for t in tail), flush=True)
    finally:
        for proc, log, _, _ in running.values():  # stopped (a signal, an error here): end the children too
            proc.terminate()
        for proc, log, _, _ in running.values():
            try:
                proc.wait(timeout=30)
            except Exception:
                proc.kill()
            log.close()
    return failed


def child_env(base, jobs: int) -> dict:
    """The children's environment: ``base`` (this command's, before it changed its own memory
    settings) with each child's share of each accelerator's memory, unless ``base`` sets one."""
    env = dict(base)
    if not any(k in env for k in ("XLA_PYTHON_CLIENT_MEM_FRACTION", "XLA_PYTHON_CLIENT_PREALLOCATE")):
        env["XLA_PYTHON_CLIENT_MEM_FRACTION"] = f"{0.9 / max(jobs, 1):.3f}"
    env.setdefault("TQDM_MININTERVAL", "10")  # the logs are files: fewer progress-bar lines
    return env


def _child(spec_file: str) -> int:
    """One phase of a ``--jobs`` run, in its own process: writes its result to the spec's part file."""
    spec = json.loads(Path(spec_file).read_text())
    args = argparse.Namespace(**spec["args"])
    args.image = tuple(args.image) if args.image is not None else None
    task = spec["task"]
    if spec["phase"] == "record":
        part = record_task(task, run_config(task, args.methods[0], args), args)
    else:
        ready = Path(spec["ready"])
        wait_for = Path(spec["wait_for"]) if spec.get("wait_for") else None

        def wait():
            if wait_for is not None and not wait_for.exists():
                print(f"waiting for {wait_for} (another run's first train step) before compiling", flush=True)
                while not wait_for.exists():
                    time.sleep(1.0)

        # A run not held back passes no wait, so it may compile its train step ahead (config.compile_ahead).
        part = run_method(task, spec["method"], run_config(task, spec["method"], args), args,
                          on_first_step=lambda seconds: ready.write_text(f"{seconds}\n"),
                          before_first_step=wait if wait_for is not None else None)
    write_json(spec["part"], part)
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--child"] and len(argv) == 2:
        return _child(argv[1])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", type=_list(TASKS), default=["transfer_cube", "insertion"])
    p.add_argument("--methods", type=_list(METHODS), default=list(METHODS))
    p.add_argument("--seeds", type=int, default=3, help="seeds per method, trained in one vmapped run")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--dtype", choices=("auto", "float32", "bfloat16"), default="auto",
                   help="compute dtype; auto: bfloat16 on a GPU, float32 elsewhere (parameters stay float32)")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: the config's, 100k)")
    p.add_argument("--image", type=hw_type(), default=None, help="camera image HxW (default: the config's; paper: 480x640)")
    p.add_argument("--episodes", type=int, default=100, help="demonstration episodes per task (paper: 100)")
    p.add_argument("--record-batch", type=int, default=50, help="episodes simulated at once while recording")
    p.add_argument("--eval-episodes", type=int, default=100, help="test episodes per seed")
    p.add_argument("--eval-batch", type=int, default=100, help="test episodes simulated at once")
    p.add_argument("--video", type=int, default=2, help="test episodes of the first seed written to MP4 (0: none)")
    p.add_argument("--checkpoint", default="best", help="checkpoint evaluated: best | latest | STEP")
    p.add_argument("--eval-every", type=int, default=0, metavar="N",
                   help="also evaluate during training, every N steps (0: only at the end): the best-validation "
                        "parameters so far, on the same --eval-episodes test episodes; the learning curve of "
                        "equal-step comparisons, from one run")
    p.add_argument("--loader", choices=("device", "grain"), default="device")
    p.add_argument("--max-train-seconds", type=float, default=0.0,
                   help="wall-clock budget of each training run in this command, from the start of its "
                        "step loop (the first step's compile included; 0 = none); the same command again "
                        "resumes the runs from their checkpoints")
    p.add_argument("--train-until", type=float, default=0.0, metavar="SECONDS",
                   help="a deadline for every training run of this command, SECONDS after its start "
                        "(0 = none): each run's --max-train-seconds is cut to what is left of it when the run "
                        "starts, so runs that start late (after the demonstrations, or after their policy's "
                        "first run compiled) stop near the same moment and a whole pipeline fits a known "
                        "budget, less the evaluations' time. Each run's setup before its step loop (and, "
                        "with --jobs, the wait for its policy's first compile) comes on top")
    p.add_argument("--jobs", type=int, default=1,
                   help="run up to N (task, method) runs at once, each in its own process on the same "
                        "device(s) with 0.9/N of each accelerator's memory (unless XLA_PYTHON_CLIENT_* is "
                        "set): concurrent runs overlap their compiles (host work), but their steps share "
                        "the accelerator by time-slicing, so keep N small (nine runs on one H100 each "
                        "trained at a fifth to a seventh of a lone run's speed). The demonstrations are "
                        "recorded first, one process per task; each process logs to <out>/logs/. 1: "
                        "everything in this process, in order")
    p.add_argument("--compilation-cache", default=None, metavar="DIR",
                   help="JAX's persistent compilation cache, on CPUs only: a resumed command and the later runs "
                        "of one policy skip their compiles (default: $JAX_COMPILATION_CACHE_DIR, else "
                        "<out>/jax_cache; 'none': off). On a GPU it is off: there a train step read back from "
                        "the cache fails its first run (CUDNN_STATUS_EXECUTION_FAILED while XLA records its "
                        "cuDNN convolutions into a CUDA graph; jax 0.11.2, H100)")
    p.add_argument("--smoke", action="store_true", help="tiny models and short episodes (a CPU check)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="further config overrides for every run, e.g. --set optim.lr=3e-4")
    p.add_argument("--out", default="runs/reproduce", help="root of data, workdirs and the tables")
    args = p.parse_args(argv)
    if not args.train_until >= 0:
        p.error(f"--train-until must be a number of seconds >= 0 (0: none), got {args.train_until}")
    # The deadline as a Unix time, computed once here: the children of --jobs get it in their spec.
    args.train_deadline = time.time() + args.train_until if args.train_until > 0 else 0.0
    if args.video < 0:
        p.error(f"--video must be >= 0, got {args.video}")
    for name in ("seeds", "episodes", "eval_episodes", "eval_batch", "record_batch", "jobs"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.eval_every < 0:
        p.error(f"--eval-every must be >= 0, got {args.eval_every}")
    if args.steps is not None and args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")
    base_env = dict(os.environ)
    if args.jobs > 1:
        # The children share the accelerators: this process takes no memory ahead (it only names
        # the machine), and each child gets its share (child_env, from the environment before this).
        os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    if args.dtype == "auto":
        import jax

        args.dtype = "bfloat16" if jax.default_backend() == "gpu" else "float32"

    from wavelet_jax.train.config import check_config

    out = Path(args.out)
    try:
        configs = {(t, m): run_config(t, m, args) for t in args.tasks for m in args.methods}
    except (KeyError, ValueError) as e:
        p.error(f"--set: {e.args[0] if e.args else e}")
    for c in configs.values():
        check_config(c)  # every config error before any work
    out.mkdir(parents=True, exist_ok=True)
    import jax

    cache = args.compilation_cache or os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(out / "jax_cache")
    if jax.default_backend() == "gpu":
        if args.compilation_cache not in (None, "none"):
            p.error("--compilation-cache: the persistent compilation cache is off on GPUs (see --help)")
        cache = "none"
    if cache == "none":
        base_env.pop("JAX_COMPILATION_CACHE_DIR", None)
        jax.config.update("jax_enable_compilation_cache", False)  # also where the variable was set
    else:
        base_env["JAX_COMPILATION_CACHE_DIR"] = cache  # the children's
        jax.config.update("jax_compilation_cache_dir", cache)  # this process's (jax read the variable at import)
    args.cached = cache != "none"
    previous = {}
    if (out / "reproduce.json").exists():
        previous = json.loads((out / "reproduce.json").read_text())
    results = {
        "benchmark": "reproduce",
        "machine": machine(),
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()},
        "tasks": previous.get("tasks", {}),
        "wall_time_s": previous.get("wall_time_s", {}),
        "scripted_success_rate": previous.get("scripted_success_rate", {}),
        # One row per command of this output directory: its settings' gist and its wall time.
        "commands": previous.get("commands", []),
    }
    t_command = time.time()
    command = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "jobs": args.jobs, "tasks": args.tasks,
               "methods": args.methods, "max_train_seconds": args.max_train_seconds,
               "train_until": args.train_until, "wall_s": 0.0}
    results["commands"].append(command)

    def done(part):
        merge_part(results, part)
        command["wall_s"] = time.time() - t_command
        _write(out, results)
        if "method" in part:
            print(markdown(results), flush=True)

    if args.jobs == 1:
        for task in args.tasks:
            done(record_task(task, configs[(task, args.methods[0])], args))
            for method in args.methods:
                done(run_method(task, method, configs[(task, method)], args))
        return 0
    import signal

    # A SIGTERM to this process alone (not its group) still ends the children (run_jobs' finally).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    env = child_env(base_env, args.jobs)
    spec_args = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()}
    specs = [dict(name=f"record_{t}", phase="record", task=t, args=spec_args) for t in args.tasks]
    failed = run_jobs(specs, args.jobs, out, done, env=env)
    recorded = [t for t in args.tasks if f"record_{t}" not in failed]
    # Runs of one policy wait for its first run's first step only where the cache gives them its compile.
    specs = [dict(name=f"{t}_{m}", phase="run", task=t, method=m, group=m if args.cached else None, args=spec_args)
             for t in recorded for m in args.methods]
    failed += run_jobs(specs, args.jobs, out, done, env=env)
    command["wall_s"] = time.time() - t_command
    _write(out, results)
    if failed:
        print(f"failed: {', '.join(failed)} (logs in {out / 'logs'})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
