"""Cholesky factorisation and triangular solves of small matrices as plain element-wise code.

MJX factorises the mass matrix once per physics substep and the Newton solver's Hessian once per
solver iteration (``jax.scipy.linalg.cho_factor`` / ``cho_solve``; nv x nv, nv = 28 for Insertion).
On a GPU these lower to vendor-library calls (cuSOLVER ``potrf``, cuBLAS ``trsm``): separate
launches that XLA cannot fuse with their neighbours and that keep the solver's loop from being
captured whole as a CUDA graph (a command buffer). On the CPU they are LAPACK calls or, with
``envs/cpu_linalg.py``, loops that XLA expands. For matrices this small the factorisation is a few
thousand multiply-adds per environment, which XLA can fuse when it is written out column by column.

``install()`` re-routes the lowering of JAX's ``cholesky`` and ``triangular_solve`` primitives, for
matrices up to ``max_n`` rows, to the unrolled versions below; larger ones keep the lowering that was
registered before. The results agree with LAPACK to float rounding (``tests/envs/test_small_linalg.py``).
The sums are chains of element-wise multiply-subtracts, not matrix products, so no TensorFloat-32
rounding applies on GPUs.

``envs`` applies ``WAVELET_JAX_LINALG`` when it is imported (set it before the import):
``library`` (the default) keeps JAX's own lowerings (on the CPU that is ``envs/cpu_linalg.py``'s
HLO); ``unrolled`` unrolls on every platform. On the 2-core CPU, unrolling doubles batched MJX
physics (64 Insertion envs: 67 -> 146 control steps/s) but lengthens each compile of a program that
steps the env (51 -> 82 s for that one): with it as the default the test suite took 48 minutes there,
against 24 without it. So it is opt-in, for long simulation jobs (``docs/benchmarks.md``).
"""

from __future__ import annotations

import os

import jax.numpy as jnp

ENV_VAR = "WAVELET_JAX_LINALG"
PLATFORMS = {"library": (), "unrolled": ("cpu", "cuda", "rocm")}  # choice -> platforms unrolled
CHOICES = tuple(PLATFORMS)
_installed: list[str] = []  # platforms unrolled so far, in install order


def cholesky(a):
    """Lower Cholesky factor of the symmetric positive definite ``a`` (..., n, n), reading its lower
    triangle only; zeros above the diagonal. A matrix that is not positive definite gives NaNs.

    Column by column, each column a separate (..., n) array: column j is a[:, j] minus a sum of j
    scaled earlier columns, all element-wise, so XLA fuses it (no reductions or in-place updates,
    which on the 2-core CPU ran 5x slower)."""
    n = a.shape[-1]
    rows = jnp.arange(n)
    cols = []
    for j in range(n):
        v = a[..., :, j]
        for col in cols:
            v = v - col * col[..., j : j + 1]
        d = jnp.sqrt(v[..., j : j + 1])
        cols.append(jnp.where(rows > j, v / d, jnp.where(rows == j, d, 0)))
    return jnp.stack(cols, axis=-1)


def _solve_left(a, b, lower, unit_diagonal):
    """X with A X = B for triangular A (..., m, m) and B (..., m, k); the other triangle is never read.
    Row by row (forward substitution for lower A, backward for upper), element-wise like cholesky."""
    m = a.shape[-1]
    b = jnp.broadcast_to(b, jnp.broadcast_shapes(a.shape[:-2], b.shape[:-2]) + b.shape[-2:])
    b = b.astype(jnp.result_type(a, b))
    x = [None] * m
    order = range(m) if lower else range(m - 1, -1, -1)
    for i in order:
        r = b[..., i, :]
        for k in (range(i) if lower else range(i + 1, m)):
            r = r - a[..., i, k : k + 1] * x[k]
        x[i] = r if unit_diagonal else r / a[..., i, i : i + 1]
    return jnp.stack(x, axis=-2)


def triangular_solve(a, b, *, left_side=False, lower=False, transpose_a=False, conjugate_a=False,
                     unit_diagonal=False):
    """``jax.lax.linalg.triangular_solve`` semantics: op(A) X = B (left) or X op(A) = B (right), with
    op(A) = A, A^T or A^H."""
    if conjugate_a and jnp.iscomplexobj(a):
        a = jnp.conj(a)
    if transpose_a:
        a, lower = jnp.swapaxes(a, -1, -2), not lower
    if left_side:
        return _solve_left(a, b, lower, unit_diagonal)
    # X A = B  <=>  A^T X^T = B^T
    x = _solve_left(jnp.swapaxes(a, -1, -2), jnp.swapaxes(b, -1, -2), not lower, unit_diagonal)
    return jnp.swapaxes(x, -1, -2)


def install(platforms: tuple[str, ...] = ("cpu", "cuda", "rocm"), max_n: int = 64) -> tuple[str, ...]:
    """Lower ``cholesky`` and ``triangular_solve`` of matrices with at most ``max_n`` rows to the
    unrolled code on ``platforms`` (idempotent per platform: a platform already installed keeps its
    first ``max_n``). Returns the platforms installed."""
    if max_n < 1:
        raise ValueError(f"small_linalg.install: max_n must be >= 1, got {max_n}")
    from jax._src.interpreters import mlir
    from jax._src.lax import linalg

    table = getattr(mlir, "_platform_specific_lowerings", None)
    generic = getattr(mlir, "_lowerings", None)
    if table is None or generic is None:
        return tuple(_installed)  # a JAX without these tables: keep its own lowerings
    for platform in platforms:
        if platform in _installed:
            continue
        for prim, fun in ((linalg.cholesky_p, cholesky), (linalg.triangular_solve_p, triangular_solve)):
            entry = table.get(platform, {}).get(prim) or generic.get(prim)
            previous = getattr(entry, "rule", entry)  # newer JAX stores LoweringRuleEntry(rule, inline)
            unrolled = mlir.lower_fun(fun, multiple_results=False)

            def rule(ctx, *args, _previous=previous, _unrolled=unrolled, **params):
                if ctx.avals_in[0].shape[-1] <= max_n or _previous is None:
                    return _unrolled(ctx, *args, **params)
                return _previous(ctx, *args, **params)

            mlir.register_lowering(prim, rule, platform=platform)
        _installed.append(platform)
    return tuple(_installed)


def installed() -> tuple[str, ...]:
    return tuple(_installed)


def choice_from_env() -> str:
    """``WAVELET_JAX_LINALG`` (unset or empty means ``library``), checked."""
    choice = os.environ.get(ENV_VAR, "") or "library"
    if choice not in CHOICES:
        raise ValueError(f"{ENV_VAR}={choice!r} is not one of {CHOICES}")
    return choice


def install_from_env() -> tuple[str, ...]:
    """Install on the platforms that ``WAVELET_JAX_LINALG`` names. Returns the platforms installed."""
    return install(PLATFORMS[choice_from_env()])
