"""envs.cpu_linalg: batched Cholesky / triangular solves on the CPU go through HLO (no LAPACK call
left in a batched env step), agree with LAPACK, and two large concurrent batched factorisations
finish. (With LAPACK's batching that program hangs on a 2-core machine when both pool threads enter
a factorisation at once; a race, so the lowering checks are the deterministic part.) With
WAVELET_JAX_LINALG=unrolled, envs/small_linalg.py unrolls matrices of up to 64 rows on top of it;
the checks here pin WAVELET_JAX_LINALG=library or use larger matrices."""

import os
import subprocess
import sys

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Two independent batched factorisations and solves in one program: the shape of MJX's mass-matrix
# and Newton-Hessian factorisations under vmap. With LAPACK's batching on a 2-core CPU this hangs.
_PROGRAM = """
import sys, jax, jax.numpy as jnp
import envs  # installs the HLO lowerings unless WAVELET_JAX_CPU_LAPACK=1
B, n = 1024, 26
def f(a, b, v):
    a = a @ jnp.swapaxes(a, -1, -2) + n * jnp.eye(n)
    b = b @ jnp.swapaxes(b, -1, -2) + n * jnp.eye(n)
    x = jax.scipy.linalg.cho_factor(a)
    y = jax.scipy.linalg.cho_factor(b)
    return jax.scipy.linalg.cho_solve(x, v).sum() + jax.scipy.linalg.cho_solve(y, v).sum()
k = jax.random.split(jax.random.key(0), 3)
a, b = jax.random.normal(k[0], (B, n, n)), jax.random.normal(k[1], (B, n, n))
v = jax.random.normal(k[2], (B, n, 1))
g = jax.jit(f)
for i in range(5):
    r = g(a + i, b, v).block_until_ready()
print("finished", float(r))
"""


def test_concurrent_batched_factorisations_finish():
    env = dict(os.environ, JAX_PLATFORMS="cpu", WAVELET_JAX_LINALG="library")
    env.pop("WAVELET_JAX_CPU_LAPACK", None)
    p = subprocess.run([sys.executable, "-c", _PROGRAM], capture_output=True, text=True, cwd=REPO,
                       env=env, timeout=240)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "finished" in p.stdout


def test_hlo_lowerings_match_numpy():
    import jax
    import jax.numpy as jnp

    import envs  # noqa: F401
    from envs import cpu_linalg

    assert cpu_linalg.installed()
    rng = np.random.default_rng(0)
    n = 72  # above small_linalg's 64 rows, so the HLO lowering applies
    a = rng.normal(size=(8, n, n)).astype(np.float32)
    a = a @ a.transpose(0, 2, 1) + n * np.eye(n, dtype=np.float32)
    v = rng.normal(size=(8, n, 3)).astype(np.float32)
    lower = jax.jit(jnp.linalg.cholesky)(a)
    ref = np.linalg.cholesky(a.astype(np.float64))
    np.testing.assert_allclose(np.asarray(lower), ref, rtol=0, atol=1e-5)
    x = jax.jit(lambda a, v: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), v))(a, v)
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a.astype(np.float64), v), rtol=0, atol=1e-5)
    # The lowered program holds no LAPACK call.
    text = jax.jit(lambda a, v: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), v)).lower(a, v).as_text()
    assert "potrf" not in text and "trsm" not in text
    assert "cholesky" in text and "triangular_solve" in text


def test_opt_out_keeps_lapack():
    code = ("import jax, jax.numpy as jnp, envs; from envs import cpu_linalg; "
            "t = jax.jit(jnp.linalg.cholesky).lower(jnp.eye(3)[None]).as_text(); "
            "print(cpu_linalg.installed(), 'potrf' in t)")
    env = dict(os.environ, JAX_PLATFORMS="cpu", WAVELET_JAX_CPU_LAPACK="1", WAVELET_JAX_LINALG="library")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, env=env, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split()[-2:] == ["False", "True"]


def test_batched_env_step_has_no_lapack_call():
    import jax
    import jax.numpy as jnp

    import envs

    env = envs.make("transfer_cube", render=False)
    keys = jax.random.split(jax.random.key(0), 64)
    states = jax.eval_shape(jax.vmap(env.reset), keys)  # shapes suffice to lower the step
    actions = jax.ShapeDtypeStruct((64, envs.ACTION_SIZE), jnp.float32)
    text = jax.jit(jax.vmap(env.step)).lower(states, actions).as_text()
    assert "lapack" not in text.lower()
    from envs import small_linalg

    if "cpu" in small_linalg.installed():  # WAVELET_JAX_LINALG=unrolled: no factorisation op at all
        assert "stablehlo.cholesky" not in text and "stablehlo.triangular_solve" not in text
    else:  # MJX factorises on every step: through HLO
        assert "stablehlo.cholesky" in text
