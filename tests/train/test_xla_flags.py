"""wavelet_jax/xla_flags.py: the XLA flags train.py adds before JAX starts, and the user's own win."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from wavelet_jax.xla_flags import COMMAND_BUFFER, TRITON_GEMM_OFF, apply_default_flags, with_default_flags

REPO = Path(__file__).resolve().parents[2]


def test_defaults_are_added_to_an_empty_or_unrelated_setting():
    env = {}
    assert apply_default_flags(env) == COMMAND_BUFFER and env["XLA_FLAGS"] == COMMAND_BUFFER
    env = {"XLA_FLAGS": " --xla_dump_to=/tmp/d "}
    assert apply_default_flags(env) == f"--xla_dump_to=/tmp/d {COMMAND_BUFFER}"
    assert apply_default_flags(env) == f"--xla_dump_to=/tmp/d {COMMAND_BUFFER}"  # twice: added once


def test_a_flag_the_user_set_is_kept_as_given():
    env = {"XLA_FLAGS": "--xla_gpu_enable_command_buffer="}  # command buffers off: stays off
    assert apply_default_flags(env) == "--xla_gpu_enable_command_buffer="
    env = {"XLA_FLAGS": "--xla_gpu_enable_triton_gemm=true", "WAVELET_JAX_POINTWISE": "dot"}
    assert apply_default_flags(env) == f"--xla_gpu_enable_triton_gemm=true {COMMAND_BUFFER}"


def test_the_dot_pointwise_mode_brings_triton_gemm_off():
    env = {"WAVELET_JAX_POINTWISE": "dot"}
    assert apply_default_flags(env).split() == [COMMAND_BUFFER, TRITON_GEMM_OFF]
    assert with_default_flags("--a=1", ["--a=2", "--b=3"]) == "--a=1 --b=3"


def test_opting_out_and_a_bad_choice():
    env = {"WAVELET_JAX_XLA_DEFAULTS": "0", "XLA_FLAGS": "--x=1"}
    assert apply_default_flags(env) == "--x=1" and env["XLA_FLAGS"] == "--x=1"
    with pytest.raises(ValueError, match=r"WAVELET_JAX_XLA_DEFAULTS='yes' is not supported"):
        apply_default_flags({"WAVELET_JAX_XLA_DEFAULTS": "yes"})


def test_the_flags_are_in_effect_in_a_process_that_applies_them_first():
    # The CPU backend accepts the GPU flags: a jitted function runs under them, and JAX sees them.
    code = ("from wavelet_jax.xla_flags import apply_default_flags; apply_default_flags()\n"
            "import os, jax, jax.numpy as jnp\n"
            "print(float(jax.jit(lambda x: x + 1)(jnp.ones(())))); print(os.environ['XLA_FLAGS'])")
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "WAVELET_JAX_XLA_DEFAULTS")}
    env["PYTHONPATH"] = str(REPO)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["2.0", COMMAND_BUFFER]
