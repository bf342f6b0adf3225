"""Batched Cholesky and triangular solves on the CPU without LAPACK's thread-pool batching.

MJX factorises the mass matrix and the Newton solver's Hessian with ``jax.scipy.linalg.cho_factor``
and ``cho_solve``; under ``jax.vmap`` over environments these become one batched LAPACK call each
(``potrf`` / ``trsm``). On the CPU, jaxlib 0.10 splits a large enough batch over XLA's intra-op
thread pool and blocks the calling pool thread until the pieces finish. When two such calls run
concurrently (the scheduler runs independent operations in parallel) and the pool has as many threads
as there are calls, every thread waits for work that no thread is free to run: the program hangs
in ``block_until_ready`` with the CPU idle. On a 2-core machine that happens from about 64
environments of a task (``tests/envs/test_cpu_linalg.py`` holds the program that shows it).

``install()`` lowers both operations on the CPU to XLA's own HLO ``cholesky`` and
``triangular_solve`` (expanded into plain loops by the compiler), as every other backend without a
vendor library does. The results agree with LAPACK to float rounding (tested to 1e-5). GPU
lowerings are untouched. ``envs`` installs this
on import; set ``WAVELET_JAX_CPU_LAPACK=1`` to keep JAX's LAPACK lowerings instead.
"""

from __future__ import annotations

import os

_installed = False


def install() -> bool:
    """Route CPU Cholesky / triangular solves through HLO (idempotent). Returns whether installed."""
    global _installed
    if _installed:
        return True
    if os.environ.get("WAVELET_JAX_CPU_LAPACK", "") == "1":
        return False
    from jax._src.interpreters import mlir
    from jax._src.lax import linalg

    generic = {
        linalg.cholesky_p: getattr(linalg, "_cholesky_lowering", None),
        linalg.triangular_solve_p: getattr(linalg, "_triangular_solve_lowering", None),
    }
    if any(rule is None for rule in generic.values()):
        return False  # a JAX without these rules: keep its own lowerings
    for prim, rule in generic.items():
        mlir.register_lowering(prim, rule, platform="cpu")
    _installed = True
    return True


def installed() -> bool:
    return _installed
