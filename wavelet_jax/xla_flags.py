"""XLA flags that the training entry points add to ``XLA_FLAGS`` before JAX starts its backends.

``train.py`` (its in-training evaluation included) and ``bench/train_throughput.py`` call
``apply_default_flags()`` first thing (XLA reads
``XLA_FLAGS`` once, when a backend starts, so later changes are ignored). Each default is added only
where ``XLA_FLAGS`` does not already name that flag, so a flag given by the user always wins;
``WAVELET_JAX_XLA_DEFAULTS=0`` adds none. All of them are GPU flags that the CPU backend accepts and
ignores.

* ``--xla_gpu_enable_command_buffer=+CONVOLUTION``: XLA's CUDA graphs also hold the cuDNN
  convolutions. Without it every convolution is launched by the host on its own between the graphs
  (309 in the Wavelet Policy's one-seed training step), each launch splitting the step into another
  graph. With it the step is one graph launch. On one H200 (``docs/benchmarks.md``, Training step,
  run 11) the host's share of a step fell from 16.2 to 11.5 ms, and the step (480x640, batch 32,
  bfloat16, pipelined as in ``train.py``) from 17.97 to 17.74 ms. The kernels are the same, so the
  results are too.
* ``--xla_gpu_enable_triton_gemm=false``, only with ``WAVELET_JAX_POINTWISE=dot``: with Triton's GEMM
  fusion on, jax 0.11.2's XLA aborts compiling that mode's step (``wavelet_jax.models.seed_conv``).
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

# Importing JAX starts no backend, so the flags still take effect after this import.
from wavelet_jax.models.seed_conv import POINTWISE_ENV_VAR, TRITON_GEMM_OFF

__all__ = ["OPT_OUT_ENV_VAR", "apply_default_flags", "default_flags", "with_default_flags"]

OPT_OUT_ENV_VAR = "WAVELET_JAX_XLA_DEFAULTS"
COMMAND_BUFFER = "--xla_gpu_enable_command_buffer=+CONVOLUTION"


def default_flags(environ: MutableMapping[str, str] | None = None) -> list[str]:
    """The flags ``apply_default_flags`` would add, given the environment's other settings."""
    env = os.environ if environ is None else environ
    flags = [COMMAND_BUFFER]
    if env.get(POINTWISE_ENV_VAR) == "dot":
        flags.append(TRITON_GEMM_OFF)
    return flags


def _names(xla_flags: str) -> set[str]:
    return {item.split("=", 1)[0] for item in xla_flags.split() if item.startswith("--")}


def with_default_flags(xla_flags: str, flags: list[str]) -> str:
    """``xla_flags`` with each of ``flags`` appended whose name it does not already set."""
    have = _names(xla_flags)
    extra = [f for f in flags if f.split("=", 1)[0] not in have]
    return " ".join(part for part in (xla_flags.strip(), *extra) if part)


def apply_default_flags(environ: MutableMapping[str, str] | None = None) -> str:
    """Add the defaults to ``environ["XLA_FLAGS"]`` (``os.environ`` by default) and return its value;
    nothing where ``WAVELET_JAX_XLA_DEFAULTS=0``. Call it before JAX starts a backend."""
    env = os.environ if environ is None else environ
    choice = env.get(OPT_OUT_ENV_VAR, "1")
    if choice not in ("0", "1"):
        raise ValueError(f"{OPT_OUT_ENV_VAR}={choice!r} is not supported; expected 1 (add the defaults) or 0 (add none)")
    current = env.get("XLA_FLAGS", "")
    if choice == "0":
        return current
    value = with_default_flags(current, default_flags(env))
    env["XLA_FLAGS"] = value
    return value
