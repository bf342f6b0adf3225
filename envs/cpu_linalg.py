"""Batched Cholesky factorisations and triangular solves on the CPU without LAPACK's batch splitting.

Under ``jax.vmap`` MJX's ``cho_factor`` / ``cho_solve`` become batched LAPACK calls, which jaxlib
splits over XLA's intra-op thread pool while blocking the calling pool thread; enough concurrent
calls deadlock the pool (docs/envs.md, ``tests/envs/test_cpu_linalg.py``). ``install()`` lowers both
on the CPU to XLA's HLO ``cholesky`` and ``triangular_solve`` (equal to LAPACK to float rounding;
GPU lowerings untouched). ``envs.make`` calls it; other programs may call it themselves.
"""

from __future__ import annotations

import jax
from jax.extend.mlir import ir
from jax.extend.mlir.dialects import chlo
from jax.extend.mlir.dialects import stablehlo as hlo
from jax.interpreters import mlir


def _cholesky(ctx, x):
    del ctx
    return [hlo.cholesky(x, lower=ir.BoolAttr.get(True))]


def _triangular_solve(ctx, a, b, *, left_side, lower, transpose_a, conjugate_a, unit_diagonal):
    del ctx
    if conjugate_a and not transpose_a:
        a, conjugate_a = chlo.conj(a), False
    transpose = ("ADJOINT" if conjugate_a else "TRANSPOSE") if transpose_a else "NO_TRANSPOSE"
    return [hlo.triangular_solve(a, b, ir.BoolAttr.get(left_side), ir.BoolAttr.get(lower),
                                 ir.BoolAttr.get(unit_diagonal), hlo.TransposeAttr.get(transpose))]


def install() -> None:
    """Route CPU Cholesky factorisations and triangular solves through HLO (idempotent; affects
    programs lowered afterwards)."""
    mlir.register_lowering(jax.lax.linalg.cholesky_p, _cholesky, platform="cpu")
    mlir.register_lowering(jax.lax.linalg.triangular_solve_p, _triangular_solve, platform="cpu")
