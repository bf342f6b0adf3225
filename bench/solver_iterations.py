"""How many Newton iterations MJX's constraint solver makes per substep, per env and per batch.

MJX's solver loop ends when every env of the batch has converged (or ``iterations`` is reached), so
a batched step costs the batch's largest trip count, each substep; a fixed trip count
(``WAVELET_JAX_SOLVER_LOOP=fixed``) always pays ``iterations``. This script steps a batch of envs
under the random actions of ``bench/sim_throughput.py`` (``--policy random``) or through whole
scripted demonstrations (``--policy scripted``: grasps, hand-overs, contacts) with the solver loop counted
(``envs.solver_loop.fixed_trip_loop(..., count=...)``: the while loop's own trips, capped at
``iterations``) and writes, per task, the histogram of the trips per env and per batch (each
substep's largest), their means, and the ratio of a fixed loop's iterations to the while loop's.

A count, not a timing: every env's count of every substep goes to the host through a callback, which
makes the run slow. Runs on the CPU as on a GPU (the counts do not depend on the device, up to
floating point):
  python bench/solver_iterations.py --tasks insertion --batch 64,1024 --calls 4 \\
      --out bench/results/solver_iterations_cpu_random.json
  python bench/solver_iterations.py --policy scripted --tasks transfer_cube,insertion,transfer_plus,stack_two_blocks \\
      --batch 16 --out bench/results/solver_iterations_cpu_scripted.json
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import machine, parse_physics, write_result  # noqa: E402
from bench.sim_throughput import random_rollout  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import envs  # noqa: E402
from envs import record, scripted, solver_loop  # noqa: E402


def count_trips(task: str, batch: int, calls: int, steps_per_call: int, physics: dict,
                policy: str = "random") -> dict:
    """Step ``batch`` envs of ``task``, counting the solver's trips; the row of the JSON. ``random``:
    ``calls`` x ``steps_per_call`` control steps of random actions; ``scripted``: one whole scripted
    episode per env (the recorder's first ``batch`` attempts of seed 0)."""
    env = envs.make(task, render=False, **physics)
    iterations = int(env.mjx_model.opt.iterations)
    seen: list[int] = []
    if policy == "scripted":
        keys, replay = record._attempt_keys(0, 0, batch), scripted.no_replay(env, batch)
    else:
        keys = jax.random.split(jax.random.key(1), batch)
        state = jax.jit(jax.vmap(env.reset))(keys)
    with solver_loop.fixed_trip_loop(iterations, count=lambda n: seen.append(int(n))):  # traced in here
        if policy == "scripted":
            fn = jax.jit(scripted.make_rollout(env, record=False)).lower(keys, replay).compile()
        else:
            fn = jax.jit(jax.vmap(random_rollout(env, steps_per_call))).lower(state, keys).compile()
    if policy == "scripted":
        calls, steps_per_call = 1, env.episode_length
        jax.block_until_ready(fn(keys, replay))
    else:
        for c in tqdm(range(calls), desc=f"{task} B={batch}", leave=False):
            state = jax.block_until_ready(fn(state, jax.random.split(jax.random.key(100 + c), batch)))
    if len(seen) != batch * calls * steps_per_call * env.n_substeps:
        raise RuntimeError(f"{len(seen)} solver counts for {batch} envs x {calls * steps_per_call} control steps "
                           f"x {env.n_substeps} substeps: the counter missed or repeated loops")
    trips = np.asarray(seen, np.int64).reshape(-1, batch)  # rows: solver calls (substeps), columns: envs
    per_env = np.bincount(trips.ravel(), minlength=iterations + 1)
    per_batch = np.bincount(trips.max(axis=1), minlength=iterations + 1)
    batch_mean = float(trips.max(axis=1).mean())
    return {
        "task": task,
        "policy": policy,
        "batch": batch,
        "iterations": iterations,
        "substeps_counted": int(trips.shape[0]),
        "control_steps": calls * steps_per_call,
        "substeps_per_control_step": env.n_substeps,
        "physics_overrides": dict(physics),
        "per_env_trips_histogram": per_env.tolist(),
        "per_env_mean_trips": float(trips.mean()),
        "per_batch_trips_histogram": per_batch.tolist(),
        "per_batch_mean_trips": batch_mean,
        "fixed_over_while_iterations": iterations / batch_mean if batch_mean else None,
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--tasks", default="insertion", help="comma list of tasks")
    p.add_argument("--batch", default="64", help="comma list of batch sizes (number of envs)")
    p.add_argument("--policy", choices=("random", "scripted"), default="random",
                   help="random actions (as bench/sim_throughput.py) or whole scripted episodes")
    p.add_argument("--calls", type=int, default=4, help="jitted calls per row (random policy)")
    p.add_argument("--steps-per-call", type=int, default=10, help="control steps per call (random policy)")
    p.add_argument("--physics", type=parse_physics, default={}, metavar="K=V,...",
                   help="scalar scene.Physics fields to override, e.g. iterations=4")
    args = p.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    unknown = [t for t in tasks if t not in envs.TASKS]
    if unknown:
        p.error(f"--tasks: unknown task(s) {unknown}; known: {list(envs.TASKS)}")
    try:
        batches = [int(b) for b in args.batch.split(",")]
    except ValueError:
        p.error(f"--batch must be a comma list of integers, got {args.batch!r}")
    if min(batches) < 1 or args.calls < 1 or args.steps_per_call < 1:
        p.error(f"--batch {args.batch}, --calls {args.calls} and --steps-per-call {args.steps_per_call} must be >= 1")
    if solver_loop.choice_from_env() != "while":
        p.error(f"{solver_loop.ENV_VAR}=fixed would replace the counted loop; unset it")
    info = machine()
    results = []
    for task in tasks:
        for batch in batches:
            row = count_trips(task, batch, args.calls, args.steps_per_call, args.physics, args.policy)
            results.append(row)
            tqdm.write(f"{task} B={batch}: trips per env {row['per_env_mean_trips']:.2f}, per batch "
                       f"{row['per_batch_mean_trips']:.2f} of {row['iterations']} "
                       f"(histogram per batch {row['per_batch_trips_histogram']})")
            write_result(args.out, {"machine": info, "args": vars(args), "results": results})


if __name__ == "__main__":
    main()
