"""MJX's small dense linear algebra alone: cho_factor + cho_solve of a batch of n x n SPD matrices,
with each lowering JAX and this project offer (compile seconds and microseconds per call).

    python bench/small_linalg.py --batch 64 --n 28 --out bench/results/small_linalg_cpu.json

Lowerings (each measured in its own process, since a lowering is chosen process-wide):
  * lapack:   JAX's own LAPACK calls (WAVELET_JAX_CPU_LAPACK=1; CPU only; can hang batched on 2 cores)
  * library:  the default of envs (on the CPU, XLA's HLO cholesky / triangular_solve, envs/cpu_linalg.py)
  * unrolled: WAVELET_JAX_LINALG=unrolled (envs/small_linalg.py)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import machine, write_result  # noqa: E402

_CHILD = """
import json, sys, time
import numpy as np, jax, jax.numpy as jnp, jax.scipy.linalg as jsl
import envs  # noqa: F401  (applies WAVELET_JAX_CPU_LAPACK / WAVELET_JAX_LINALG)
batch, n, repeats = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
rng = np.random.default_rng(0)
m = rng.normal(size=(batch, n, n))
a = jnp.asarray(m @ m.transpose(0, 2, 1) + n * np.eye(n), jnp.float32)
b = jnp.asarray(rng.normal(size=(batch, n, 1)), jnp.float32)
fn = jax.jit(lambda a, b: jsl.cho_solve(jsl.cho_factor(a, lower=True), b))
t0 = time.perf_counter(); compiled = fn.lower(a, b).compile(); compile_s = time.perf_counter() - t0
x = compiled(a, b).block_until_ready()
err = float(np.abs(np.asarray(x, np.float64) - np.linalg.solve(np.asarray(a, np.float64), np.asarray(b, np.float64))).max())
t0 = time.perf_counter()
for _ in range(repeats):
    x = compiled(a, b)
x.block_until_ready()
print(json.dumps({"compile_s": compile_s, "us_per_call": (time.perf_counter() - t0) / repeats * 1e6,
                  "max_abs_error_vs_float64": err}))
"""

_ENV = {
    "lapack": {"WAVELET_JAX_CPU_LAPACK": "1", "WAVELET_JAX_LINALG": "library"},
    "library": {"WAVELET_JAX_LINALG": "library"},
    "unrolled": {"WAVELET_JAX_LINALG": "unrolled"},
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=64, help="matrices per call (envs)")
    p.add_argument("--n", type=int, default=28, help="matrix size (nv; 28 for Insertion)")
    p.add_argument("--repeats", type=int, default=200, help="timed calls per lowering")
    p.add_argument("--lowerings", default="lapack,library,unrolled", help=f"comma list of {sorted(_ENV)}")
    p.add_argument("--out", required=True, help="JSON file to write")
    args = p.parse_args(argv)
    lowerings = args.lowerings.split(",")
    unknown = sorted(set(lowerings) - set(_ENV))
    if unknown:
        p.error(f"unknown --lowerings {unknown}; choose from {sorted(_ENV)}")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    rows = []
    for name in lowerings:
        env = {**os.environ, **_ENV[name]}
        proc = subprocess.run([sys.executable, "-c", _CHILD, str(args.batch), str(args.n), str(args.repeats)],
                              cwd=root, env=env, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            rows.append({"lowering": name, "failed": proc.stderr[-1500:]})
            print(f"{name:9s} failed:\n{proc.stderr[-1500:]}")
            continue
        row = {"lowering": name, **json.loads(proc.stdout.strip().splitlines()[-1])}
        rows.append(row)
        print(f"{name:9s} compile {row['compile_s']:6.2f} s   {row['us_per_call']:9.1f} us/call   "
              f"max error {row['max_abs_error_vs_float64']:.1e}")
    write_result(args.out, {"benchmark": "small_linalg", "machine": machine(),
                            "settings": {"batch": args.batch, "n": args.n, "repeats": args.repeats},
                            "results": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
