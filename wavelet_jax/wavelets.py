"""Discrete wavelet transforms along one axis of a JAX array: ``analysis`` and its inverse ``synthesis``.

Coefficients are ordered ``[U_S, V_S, V_{S-1}, ..., V_1]`` (as ``pywt.wavedec``). Each basis (haar,
bior1.1, bior2.4, rbio1.1, sym5, db5, coif3) is a periodised filter bank (``pywt``
``mode='periodization'``), each level one precomputed matrix contracted along the axis. Pure jnp:
jit-, vmap- and grad-safe. Lengths must be divisible by ``2**levels``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["WAVELET_BASES", "analysis", "band_lengths", "filter_bank", "synthesis"]


def _check_length(n: int, levels: int, where: str) -> None:
    if not isinstance(levels, (int, np.integer)) or isinstance(levels, bool) or levels < 1:
        raise ValueError(f"{where}: levels must be a positive integer, got {levels!r}")
    if n % (2**levels) != 0:
        raise ValueError(
            f"{where}: length {n} along the transform axis is not divisible by 2**S = {2**levels} "
            f"(S = {levels} levels); use a horizon that is a multiple of {2**levels}"
        )


def _norm_axis(axis: int, ndim: int, where: str) -> int:
    if not -ndim <= axis < ndim:
        raise ValueError(f"{where}: axis {axis} is out of range for an array with {ndim} dimensions")
    return axis % ndim


def band_lengths(length: int, levels: int) -> list[int]:
    """Lengths of ``[U_S, V_S, ..., V_1]`` for a signal of ``length`` (e.g. 40, 3 -> [5, 5, 10, 20])."""
    _check_length(length, levels, "band_lengths")
    return [length >> levels] + [length >> s for s in range(levels, 0, -1)]


# Low-pass filters (double precision, the values PyWavelets ships). Orthogonal bases list the
# decomposition low-pass only (reconstruction low-pass = its reverse); biorthogonal bases list
# both. High-pass filters follow from the quadrature-mirror relations
#   dec_hi[k] = (-1)**(k+1) * rec_lo[k],   rec_hi[k] = (-1)**k * dec_lo[k].
_ORTHOGONAL_DEC_LO: dict[str, tuple[float, ...]] = {
    "haar": (0.7071067811865476, 0.7071067811865476),
    "sym5": (
        0.027333068345077982, 0.029519490925774643, -0.039134249302383094, 0.1993975339773936,
        0.7234076904024206, 0.6339789634582119, 0.01660210576452232, -0.17532808990845047,
        -0.021101834024758855, 0.019538882735286728,
    ),
    "db5": (
        0.0033357252854737712, -0.012580751999081999, -0.006241490212798274, 0.07757149384004572,
        -0.032244869584638375, -0.24229488706638203, 0.13842814590132074, 0.7243085284377729,
        0.6038292697971896, 0.16010239797419293,
    ),
    "coif3": (
        -3.459977319727278e-05, -7.0983302506379e-05, 0.0004662169598204029, 0.0011175187708306303,
        -0.0025745176881367972, -0.009007976136730624, 0.015880544863669452, 0.03455502757329774,
        -0.08230192710629983, -0.07179982161915484, 0.42848347637737, 0.7937772226260872,
        0.40517690240911824, -0.06112339000297255, -0.06577191128146936, 0.023452696142077168,
        0.007782596425672746, -0.003793512864380802,
    ),
}
_BIOR24_DEC_LO = (
    0.0, 0.03314563036811941, -0.06629126073623882, -0.1767766952966369, 0.4198446513295126,
    0.9943689110435825, 0.4198446513295126, -0.1767766952966369, -0.06629126073623882,
    0.03314563036811941,
)
_BIOR24_REC_LO = (
    0.0, 0.0, 0.0, 0.3535533905932738, 0.7071067811865476, 0.3535533905932738, 0.0, 0.0, 0.0, 0.0,
)
_BIORTHOGONAL_LO: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    # (dec_lo, rec_lo)
    "bior1.1": (_ORTHOGONAL_DEC_LO["haar"], _ORTHOGONAL_DEC_LO["haar"]),
    "rbio1.1": (_ORTHOGONAL_DEC_LO["haar"], _ORTHOGONAL_DEC_LO["haar"]),
    "bior2.4": (_BIOR24_DEC_LO, _BIOR24_REC_LO),
}

WAVELET_BASES: tuple[str, ...] = ("haar", "bior1.1", "bior2.4", "rbio1.1", "sym5", "db5", "coif3")


def filter_bank(basis: str) -> dict[str, np.ndarray]:
    """The four filters of ``basis``: ``dec_lo``, ``dec_hi``, ``rec_lo``, ``rec_hi`` (float64)."""
    if basis in _ORTHOGONAL_DEC_LO:
        dec_lo = np.asarray(_ORTHOGONAL_DEC_LO[basis], np.float64)
        rec_lo = dec_lo[::-1].copy()
    elif basis in _BIORTHOGONAL_LO:
        dec_lo, rec_lo = (np.asarray(f, np.float64) for f in _BIORTHOGONAL_LO[basis])
    else:
        raise ValueError(f"unknown wavelet basis {basis!r}; expected one of {WAVELET_BASES}")
    sign = (-1.0) ** np.arange(len(dec_lo))
    return {"dec_lo": dec_lo, "dec_hi": -sign * rec_lo, "rec_lo": rec_lo, "rec_hi": sign * dec_lo}


def _analysis_matrix(filt: np.ndarray, n: int) -> np.ndarray:
    """[n/2, n] matrix of a periodised filter + downsample: ``c[o] = sum_j f[j] x[(F/2 + 2o - j) % n]``.

    The offset F/2 is PyWavelets' periodization convention; filters longer than the signal wrap
    around several times (entries accumulate).
    """
    f_len = len(filt)
    out = np.arange(n // 2)[:, None]
    taps = np.arange(f_len)[None, :]
    cols = (f_len // 2 + 2 * out - taps) % n
    mat = np.zeros((n // 2, n), np.float64)
    np.add.at(mat, (np.broadcast_to(out, cols.shape), cols), np.broadcast_to(filt, cols.shape))
    return mat


def _synthesis_matrix(filt: np.ndarray, n: int) -> np.ndarray:
    """[n, n/2] matrix of upsample + periodised reconstruction filter:
    ``x[(2o + j + 1 - F/2) % n] += f[j] c[o]`` (the transpose-aligned counterpart of the analysis)."""
    f_len = len(filt)
    inp = np.arange(n // 2)[None, :]
    taps = np.arange(f_len)[:, None]
    rows = (2 * inp + taps + 1 - f_len // 2) % n
    mat = np.zeros((n, n // 2), np.float64)
    np.add.at(mat, (rows, np.broadcast_to(inp, rows.shape)), np.broadcast_to(filt[:, None], rows.shape))
    return mat


@functools.lru_cache(maxsize=None)
def _level_matrices(basis: str, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A_lo [n/2, n], A_hi [n/2, n], R_lo [n, n/2], R_hi [n, n/2]) for one level at length n."""
    fb = filter_bank(basis)
    mats = (
        _analysis_matrix(fb["dec_lo"], n),
        _analysis_matrix(fb["dec_hi"], n),
        _synthesis_matrix(fb["rec_lo"], n),
        _synthesis_matrix(fb["rec_hi"], n),
    )
    for m in mats:
        m.setflags(write=False)
    return mats


def _apply_along(mat: np.ndarray, x: jax.Array, ax: int) -> jax.Array:
    """``mat @ x`` along axis ``ax`` of x (full float32 precision: the matrices are tiny)."""
    y = jnp.tensordot(jnp.asarray(mat, x.dtype), x, axes=[[1], [ax]], precision=jax.lax.Precision.HIGHEST)
    return jnp.moveaxis(y, 0, ax)


def analysis(x: jax.Array, basis: str, levels: int, axis: int = -2) -> list[jax.Array]:
    """Periodised multi-level DWT along ``axis`` -> ``[U_S, V_S, ..., V_1]`` (pywt.wavedec order).

    Equals ``pywt.wavedec(x, basis, mode='periodization', level=levels, axis=axis)`` for lengths
    divisible by ``2**levels``.
    """
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    ax = _norm_axis(axis, x.ndim, "analysis")
    _check_length(x.shape[ax], levels, "analysis")
    filter_bank(basis)  # validates the name before any work
    details = []
    u = x
    for _ in range(levels):
        a_lo, a_hi, _, _ = _level_matrices(basis, u.shape[ax])
        details.append(_apply_along(a_hi, u, ax))
        u = _apply_along(a_lo, u, ax)
    return [u] + details[::-1]


def synthesis(coeffs: list[jax.Array] | tuple[jax.Array, ...], basis: str, axis: int = -2) -> jax.Array:
    """Inverse of ``analysis`` with the reconstruction filters (pywt.waverec, periodization)."""
    if len(coeffs) < 2:
        raise ValueError(f"synthesis: need [U_S, V_S, ..., V_1] (>= 2 arrays), got {len(coeffs)}")
    filter_bank(basis)
    u = jnp.asarray(coeffs[0])
    ax = _norm_axis(axis, u.ndim, "synthesis")
    for level, v in enumerate(coeffs[1:]):
        v = jnp.asarray(v)
        if v.shape != u.shape:
            raise ValueError(f"synthesis: detail band {level + 1} has shape {v.shape}, expected {u.shape} "
                             "(the shape of the approximation at that level)")
        _, _, r_lo, r_hi = _level_matrices(basis, 2 * u.shape[ax])
        u = _apply_along(r_lo, u, ax) + _apply_along(r_hi, v, ax)
    return u
