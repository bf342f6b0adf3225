"""envs/small_linalg.py: the unrolled Cholesky and triangular solves against numpy, and the lowering
switch WAVELET_JAX_LINALG (in subprocesses, so that each starts from JAX's own lowerings)."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from envs import small_linalg

ROOT = Path(__file__).resolve().parents[2]


def _spd(rng, batch, n):
    m = rng.normal(size=(batch, n, n))
    return m @ np.swapaxes(m, -1, -2) + n * np.eye(n)


def test_cholesky_matches_numpy_and_reads_the_lower_triangle_only():
    rng = np.random.default_rng(0)
    a = _spd(rng, 4, 28)
    ref = np.linalg.cholesky(a)
    poisoned = a + np.triu(np.full((28, 28), 1e3), 1)  # the upper triangle must not be read
    got = np.asarray(jax.jit(small_linalg.cholesky)(poisoned.astype(np.float32)), np.float64)
    assert np.abs(got - ref).max() < 1e-5 * np.abs(ref).max()
    assert np.all(np.triu(got, 1) == 0)


def test_cholesky_of_a_matrix_that_is_not_positive_definite_is_nan():
    a = np.array([[1.0, 2.0], [2.0, 1.0]], np.float32)  # eigenvalues 3 and -1
    assert np.isnan(np.asarray(small_linalg.cholesky(a))).any()


@pytest.mark.parametrize(
    "lower,transpose_a,left_side,unit_diagonal", list(itertools.product((True, False), repeat=4))
)
def test_triangular_solve_matches_numpy(lower, transpose_a, left_side, unit_diagonal):
    rng = np.random.default_rng(1)
    n, k = 9, 3
    tri = np.tril if lower else np.triu
    a = tri(rng.normal(size=(2, n, n))) + 4 * np.eye(n)
    # with unit_diagonal the stored diagonal is ignored and taken as ones
    a_used = tri(a, -1 if lower else 1) + np.eye(n) if unit_diagonal else a
    garbage = (np.triu(np.ones((n, n)), 1) if lower else np.tril(np.ones((n, n)), -1)) * 1e3
    op = np.swapaxes(a_used, -1, -2) if transpose_a else a_used
    b = rng.normal(size=(2, n, k) if left_side else (2, k, n))
    want = np.linalg.solve(op, b) if left_side else np.swapaxes(
        np.linalg.solve(np.swapaxes(op, -1, -2), np.swapaxes(b, -1, -2)), -1, -2)
    got = small_linalg.triangular_solve(
        (a + garbage).astype(np.float32), b.astype(np.float32), left_side=left_side, lower=lower,
        transpose_a=transpose_a, unit_diagonal=unit_diagonal)
    np.testing.assert_allclose(np.asarray(got), want, rtol=2e-4, atol=2e-5)


def _run(code: str, **env) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "JAX_PLATFORMS": "cpu", **env}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, env=full_env,
                          capture_output=True, text=True, timeout=240)


def test_unrolled_lowering_removes_the_library_calls_and_keeps_the_results():
    code = """
        import numpy as np, jax, jax.scipy.linalg as jsl
        rng = np.random.default_rng(2)
        m = rng.normal(size=(3, 12, 12)); a = (m @ m.transpose(0, 2, 1) + 12 * np.eye(12)).astype(np.float32)
        b = rng.normal(size=(3, 12, 2)).astype(np.float32)
        solve = lambda a, b: jsl.cho_solve(jsl.cho_factor(a, lower=True), b)
        before = np.asarray(jax.jit(solve)(a, b))
        import envs
        from envs import small_linalg
        assert small_linalg.installed() == ("cpu", "cuda", "rocm"), small_linalg.installed()
        f = jax.jit(lambda a, b: solve(a, b))  # a new function: traced and lowered again
        text = f.lower(a, b).as_text()
        assert "custom_call" not in text and "triangular_solve" not in text and "stablehlo.cholesky" not in text
        after = np.asarray(f(a, b))
        ref = np.linalg.solve(a.astype(np.float64), b)
        assert np.abs(after - ref).max() < 1e-5 and np.abs(before - ref).max() < 1e-5
        # larger than max_n: the lowering registered before (here envs/cpu_linalg.py's HLO one)
        big = np.eye(70, dtype=np.float32)[None]
        text = jax.jit(lambda x: jax.lax.linalg.cholesky(x)).lower(big).as_text()
        assert "stablehlo.cholesky" in text
        print("ok")
    """
    proc = _run(code, WAVELET_JAX_LINALG="unrolled")
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-3000:]


@pytest.mark.parametrize("choice,platforms", [("", "()"), ("library", "()"), ("unrolled", "('cpu', 'cuda', 'rocm')")])
def test_unrolling_is_opt_in(choice, platforms):
    proc = _run("import envs; from envs import small_linalg; print(small_linalg.installed())",
                WAVELET_JAX_LINALG=choice)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == platforms


def test_unknown_linalg_choice_is_a_clear_error():
    proc = _run("import envs", WAVELET_JAX_LINALG="fast")
    assert proc.returncode != 0
    assert "WAVELET_JAX_LINALG='fast' is not one of ('library', 'unrolled')" in proc.stderr


def test_max_n_must_be_positive():
    with pytest.raises(ValueError, match="max_n must be >= 1, got 0"):
        small_linalg.install(platforms=("cpu",), max_n=0)


def test_benchmark_script_measures_each_lowering(tmp_path):
    out = tmp_path / "small_linalg.json"
    proc = subprocess.run(
        [sys.executable, "bench/small_linalg.py", "--batch", "2", "--n", "4", "--repeats", "2",
         "--lowerings", "library,unrolled", "--out", str(out)],
        cwd=ROOT, env={**os.environ, "JAX_PLATFORMS": "cpu"}, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads(out.read_text())["results"]
    assert [r["lowering"] for r in rows] == ["library", "unrolled"]
    assert all(r["max_abs_error_vs_float64"] < 1e-5 and r["us_per_call"] > 0 for r in rows)
