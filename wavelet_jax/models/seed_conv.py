"""A convolution that stays a plain convolution when vmapped over its kernel (seed-parallel training).

JAX batches a convolution whose kernel is vmapped (the seed axis) into one grouped convolution, and
its gradients too, far slower on a GPU. ``conv_general_dilated`` here has
``jax.lax.conv_general_dilated``'s signature (Flax's ``nn.Conv`` field) and computes the same:

* A 1x1 convolution without padding or dilation is a matrix product over the channels of the
  strided pixels (``_pointwise_dot``), one batched product under a vmap.
* Any other ungrouped convolution is ``lax.conv_general_dilated``; with a vmapped kernel axis it runs
  one plain convolution per index, forward and both gradients (a ``custom_vjp`` whose functions have
  ``custom_vmap`` rules).
* With only the input batched, and for grouped convolutions, JAX's own rule applies.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["conv_general_dilated"]


def _static(value: Any) -> Any:
    """A hashable form of a convolution argument (lists of pairs become tuples of tuples).

    Named tuples (``lax.ConvDimensionNumbers``) are hashable already and stay as they are.
    """
    if isinstance(value, list) or type(value) is tuple:
        return tuple(_static(v) for v in value)
    return value


def conv_general_dilated(lhs: jax.Array, rhs: jax.Array, window_strides: Sequence[int],
                         padding: str | Sequence[tuple[int, int]], lhs_dilation: Sequence[int] | None = None,
                         rhs_dilation: Sequence[int] | None = None, dimension_numbers: Any = None,
                         feature_group_count: int = 1, batch_group_count: int = 1, precision: Any = None,
                         preferred_element_type: Any = None) -> jax.Array:
    """``jax.lax.conv_general_dilated`` with a per-kernel batching rule (see the module docstring)."""
    kwargs = dict(window_strides=_static(window_strides), padding=_static(padding), lhs_dilation=_static(lhs_dilation),
                  rhs_dilation=_static(rhs_dilation), dimension_numbers=_static(dimension_numbers),
                  feature_group_count=int(feature_group_count), batch_group_count=int(batch_group_count),
                  precision=precision, preferred_element_type=preferred_element_type)
    if feature_group_count != 1 or batch_group_count != 1:
        return lax.conv_general_dilated(lhs, rhs, **kwargs)
    dn = lax.conv_dimension_numbers(lhs.shape, rhs.shape, kwargs["dimension_numbers"])
    if _is_pointwise(rhs, dn, kwargs):
        return _pointwise_dot(lhs, rhs, dn, kwargs)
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
    """A 1x1 convolution as ``lax.dot_general`` over the channels of the strided input pixels."""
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
