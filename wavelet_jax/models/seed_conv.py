"""A convolution that stays a plain convolution when vmapped over its kernel (seed-parallel training).

Seed-parallel training (``seed_axis="vmap"``, ``wavelet_jax.train.sharding.over_seeds``) vmaps the
whole train step over a leading seed axis of the parameters. JAX's own batching rule turns a
convolution whose kernel is batched into ONE grouped convolution (``feature_group_count = seeds``),
and its gradients into grouped ones too; on a GPU those run far slower than the plain convolution
(4 vmapped seeds of the Wavelet Policy took 25.7x one seed's step on an H100, ``docs/benchmarks.md``).

``conv_general_dilated`` here has ``jax.lax.conv_general_dilated``'s signature (Flax's ``nn.Conv``
takes it as its ``conv_general_dilated`` field) and computes the same thing, unbatched bit for bit.
Its batching rule differs: when the kernel carries a vmapped axis, it runs one plain convolution per
index of that axis and stacks the results, for the forward pass and for both gradients (a
``custom_vjp`` whose forward and backward functions each have a ``custom_vmap`` rule). Each seed then
runs exactly the single-seed convolutions, which XLA autotunes once per shape, while every other op
of the step stays batched over the seeds. When only the input is batched (one kernel for all), and
for grouped convolutions (the EfficientNet's depthwise ones, whose batched form is simply a wider
depthwise convolution), JAX's own rule applies.

``WAVELET_JAX_SEED_CONV=grouped`` (read when a step is traced) restores JAX's rule everywhere, for
benchmarking the two (``bench/train_throughput.py``); the default is ``loop``.

``WAVELET_JAX_POINTWISE=dot`` (also read when a step is traced; default ``conv``) computes every 1x1
convolution without padding or dilation as a matrix product over the channels of the strided
input pixels (``_pointwise_dot``): the same sums in another order. On a GPU, XLA's command buffers
(CUDA graphs) take matrix products but not convolutions, so a step with many small 1x1
convolutions (the EfficientNet's, on one background image a step) makes fewer separate launches,
and vmapped over seeds the product is one batched product rather than a convolution per seed.
On a GPU this mode needs ``XLA_FLAGS=--xla_gpu_enable_triton_gemm=false``: with XLA's Triton GEMM
fusion on, jax 0.11.2's XLA aborts while compiling the Wavelet Policy's train step on an H100 (a failed
check in its tiling propagation, ``bench/results/train_throughput_h100_pointwise_dot_triton_abort.txt``);
with it off the step compiles and runs (``docs/benchmarks.md``, Training step).
"""

from __future__ import annotations

import functools
import os
import warnings
from typing import Any, Sequence

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["POINTWISE_MODES", "SEED_CONV_MODES", "conv_general_dilated", "env_mode", "pointwise_mode", "seed_conv_mode"]

SEED_CONV_MODES = ("loop", "grouped")  # the first is the default
ENV_VAR = "WAVELET_JAX_SEED_CONV"
POINTWISE_MODES = ("conv", "dot")  # the first is the default
POINTWISE_ENV_VAR = "WAVELET_JAX_POINTWISE"


def env_mode(var: str, modes: tuple[str, ...]) -> str:
    """``$var``, one of ``modes`` (the first is the default); anything else is a clear error."""
    mode = os.environ.get(var, modes[0])
    if mode not in modes:
        raise ValueError(f"{var}={mode!r} is not supported; expected one of {modes}")
    return mode


TRITON_GEMM_OFF = "--xla_gpu_enable_triton_gemm=false"


@functools.lru_cache(maxsize=None)
def _warn_if_triton_gemm_on(backend: str) -> None:
    """Warn once when the ``dot`` pointwise mode meets a GPU with XLA's Triton GEMM fusion on."""
    if backend == "gpu" and TRITON_GEMM_OFF not in os.environ.get("XLA_FLAGS", ""):
        warnings.warn(
            f"{POINTWISE_ENV_VAR}=dot on a GPU: set XLA_FLAGS={TRITON_GEMM_OFF} before JAX starts; with XLA's "
            "Triton GEMM fusion on, jax 0.11.2's XLA aborts compiling the train step (docs/benchmarks.md)",
            RuntimeWarning, stacklevel=3)


def seed_conv_mode() -> str:
    """The batching of kernel-vmapped convolutions: ``$WAVELET_JAX_SEED_CONV``, default ``loop``."""
    return env_mode(ENV_VAR, SEED_CONV_MODES)


def pointwise_mode() -> str:
    """How 1x1 convolutions run: ``$WAVELET_JAX_POINTWISE``, default ``conv`` (see ``_pointwise_dot``)."""
    return env_mode(POINTWISE_ENV_VAR, POINTWISE_MODES)


def _static(value: Any) -> Any:
    """A hashable form of a convolution argument (lists of pairs become tuples of tuples).

    Named tuples (``lax.ConvDimensionNumbers``) are hashable already and stay as they are.
    """
    if isinstance(value, list) or type(value) is tuple:
        return tuple(_static(v) for v in value)
    return value


def conv_general_dilated(
    lhs: jax.Array,
    rhs: jax.Array,
    window_strides: Sequence[int],
    padding: str | Sequence[tuple[int, int]],
    lhs_dilation: Sequence[int] | None = None,
    rhs_dilation: Sequence[int] | None = None,
    dimension_numbers: Any = None,
    feature_group_count: int = 1,
    batch_group_count: int = 1,
    precision: Any = None,
    preferred_element_type: Any = None,
) -> jax.Array:
    """``jax.lax.conv_general_dilated`` with a per-kernel batching rule (see the module docstring)."""
    kwargs = dict(
        window_strides=_static(window_strides),
        padding=_static(padding),
        lhs_dilation=_static(lhs_dilation),
        rhs_dilation=_static(rhs_dilation),
        dimension_numbers=_static(dimension_numbers),
        feature_group_count=int(feature_group_count),
        batch_group_count=int(batch_group_count),
        precision=precision,
        preferred_element_type=preferred_element_type,
    )
    if feature_group_count != 1 or batch_group_count != 1:
        return lax.conv_general_dilated(lhs, rhs, **kwargs)
    if pointwise_mode() == "dot":
        _warn_if_triton_gemm_on(jax.default_backend())
        dn = lax.conv_dimension_numbers(lhs.shape, rhs.shape, kwargs["dimension_numbers"])
        if _is_pointwise(rhs, dn, kwargs):
            return _pointwise_dot(lhs, rhs, dn, kwargs)
    if seed_conv_mode() == "grouped":
        return lax.conv_general_dilated(lhs, rhs, **kwargs)
    return _looped_conv(tuple(kwargs.items()))(lhs, rhs)  # a hashable key, always in this order


def _is_pointwise(rhs: jax.Array, dn: lax.ConvDimensionNumbers, kwargs: dict) -> bool:
    """A 1x1 (any rank) kernel, no padding, no dilation: a matrix product of strided input pixels."""
    if any(rhs.shape[d] != 1 for d in dn.rhs_spec[2:]):
        return False
    padding = kwargs["padding"]  # a string pads a 1x1 kernel by nothing ("SAME" and "VALID" alike)
    if not isinstance(padding, str) and any(lo or hi for lo, hi in padding):
        return False
    return all(d is None or all(v == 1 for v in d) for d in (kwargs["lhs_dilation"], kwargs["rhs_dilation"]))


def _pointwise_dot(lhs: jax.Array, rhs: jax.Array, dn: lax.ConvDimensionNumbers, kwargs: dict) -> jax.Array:
    """A 1x1 convolution as ``lax.dot_general`` over the channels of the strided input pixels.

    The same sum of products as the convolution. Matrix products, unlike convolutions, can run inside
    XLA's GPU command buffers (CUDA graphs), and vmapped over seeds they become one batched product
    rather than one convolution per seed.
    """
    strides = kwargs["window_strides"]
    n_spatial = len(dn.lhs_spec) - 2
    # Channels last: [N, spatial..., C] (a no-op for NHWC), every stride-th pixel.
    x = jnp.transpose(lhs, (dn.lhs_spec[0], *dn.lhs_spec[2:], dn.lhs_spec[1]))
    if any(s != 1 for s in strides):
        x = x[(slice(None), *(slice(None, None, s) for s in strides))]
    w = jnp.transpose(rhs, (dn.rhs_spec[1], dn.rhs_spec[0], *dn.rhs_spec[2:])).reshape(rhs.shape[dn.rhs_spec[1]], -1)
    y = lax.dot_general(x, w, (((n_spatial + 1,), (0,)), ((), ())), precision=kwargs["precision"],
                        preferred_element_type=kwargs["preferred_element_type"])
    # Back to the requested output layout: out_spec names where batch, feature and spatial dims go.
    order = (0, n_spatial + 1, *range(1, n_spatial + 1))  # [N, F, spatial...] in y's axes
    inverse = [0] * len(order)
    for src, dst in zip(order, dn.out_spec):
        inverse[dst] = src
    return jnp.transpose(y, inverse)


@functools.lru_cache(maxsize=None)
def _looped_conv(static: tuple):
    """The custom-vjp, custom-vmap convolution for one set of static arguments."""
    kwargs = dict(static)

    def plain(lhs, rhs):
        return lax.conv_general_dilated(lhs, rhs, **kwargs)

    def plain_grads(lhs, rhs, ct):  # the conv is linear in each operand: transpose it, no forward pass
        (d_lhs,) = jax.linear_transpose(lambda a: plain(a, rhs), lhs)(ct)
        (d_rhs,) = jax.linear_transpose(lambda b: plain(lhs, b), rhs)(ct)
        return d_lhs, d_rhs

    @jax.custom_batching.custom_vmap
    def forward(lhs, rhs):
        return plain(lhs, rhs)

    @forward.def_vmap
    def _forward_rule(axis_size, in_batched, lhs, rhs):
        lhs_b, rhs_b = in_batched
        if not rhs_b:  # one kernel for every index: JAX folds the axis into the batch
            return jax.vmap(plain, in_axes=(0, None))(lhs, rhs), True
        outs = [forward(lhs[i] if lhs_b else lhs, rhs[i]) for i in range(axis_size)]
        return jnp.stack(outs), True

    @jax.custom_batching.custom_vmap
    def backward(lhs, rhs, ct):
        return plain_grads(lhs, rhs, ct)

    @backward.def_vmap
    def _backward_rule(axis_size, in_batched, lhs, rhs, ct):
        lhs_b, rhs_b, ct_b = in_batched
        if not rhs_b:
            axes = (0 if lhs_b else None, None, 0 if ct_b else None)
            return jax.vmap(plain_grads, in_axes=axes)(lhs, rhs, ct), (True, True)
        grads = [
            backward(lhs[i] if lhs_b else lhs, rhs[i], ct[i] if ct_b else ct) for i in range(axis_size)
        ]
        return (jnp.stack([g[0] for g in grads]), jnp.stack([g[1] for g in grads])), (True, True)

    @jax.custom_vjp
    def conv(lhs, rhs):
        return forward(lhs, rhs)

    def conv_fwd(lhs, rhs):
        return forward(lhs, rhs), (lhs, rhs)

    def conv_bwd(res, ct):
        lhs, rhs = res
        return backward(lhs, rhs, ct)

    conv.defvjp(conv_fwd, conv_bwd)
    return conv
