"""Fixtures shared by the core-library tests: the tiny preset, a fixed batch, initialised variables.

On a 2-core CPU these tests are dominated by XLA compile time, not by running the tiny models, so:
- heavy functions are jitted with ``fast_jit``: XLA's backend optimisation level 0 roughly halves
  compile time (the compiled code is slower, which does not matter at these sizes);
- initialisation keys use the ``unsafe_rbg`` PRNG: flax derives one key per parameter, and every
  threefry derivation/sample adds compile time; the generator does not matter to these tests.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import common
from wavelet_jax.models.policy import PolicyConfig, WaveletPolicy


def make_inputs(cfg: PolicyConfig, batch: int = 2, seed: int = 0):
    """uint8 images / backgrounds [B, C, H, W, 3], qpos [B, D_q], smooth actions [B, H, D], is_pad [B, H]."""
    rng = np.random.default_rng(seed)
    h, w = cfg.image_size
    images = rng.integers(0, 256, (batch, cfg.num_cameras, h, w, 3), dtype=np.uint8)
    backgrounds = rng.integers(0, 256, (batch, cfg.num_cameras, h, w, 3), dtype=np.uint8)
    qpos = rng.normal(size=(batch, cfg.qpos_dim)).astype(np.float32)
    t = np.linspace(0, 1, cfg.horizon, dtype=np.float32)[None, :, None]
    phase = rng.uniform(0, 2 * np.pi, (batch, 1, cfg.action_dim)).astype(np.float32)
    actions = np.sin(2 * np.pi * t + phase) + 0.3 * (t > 0.5)  # smooth + one step (a "contact")
    is_pad = np.zeros((batch, cfg.horizon), bool)
    is_pad[-1, -3:] = True
    return {
        "images": jnp.asarray(images),
        "background": jnp.asarray(backgrounds),
        "qpos": jnp.asarray(qpos),
        "actions": jnp.asarray(actions.astype(np.float32)),
        "is_pad": jnp.asarray(is_pad),
    }


FAST_COMPILE = {"xla_backend_optimization_level": 0}
fast_jit = functools.partial(jax.jit, compiler_options=FAST_COMPILE)


def init_key(seed: int = 0):
    return jax.random.key(seed, impl="unsafe_rbg")


@pytest.fixture(scope="session")
def tiny_cfg():
    return PolicyConfig.from_dict(common.tiny_model_config())


@pytest.fixture(scope="session")
def tiny_batch(tiny_cfg):
    return make_inputs(tiny_cfg)


@pytest.fixture(scope="session")
def tiny_variables(tiny_cfg, tiny_batch):
    model = WaveletPolicy(tiny_cfg)
    b = tiny_batch
    return fast_jit(model.init)(init_key(0), b["images"], b["qpos"], b["background"])


def host_variables(model, *inputs, seed: int = 0):
    """Variables with the shapes of ``model.init`` filled on the host (no compiled RNG).

    Kernels ~ N(0, 1/fan_in), scales/variances 1, biases/means 0, other parameters ~ N(0, 0.02^2):
    enough for forward-pass checks of configurations that need not be trained.
    """
    abstract = jax.eval_shape(lambda *a: model.init(jax.random.key(0), *a), *inputs)
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = getattr(path[-1], "key", str(path[-1]))
        shape = leaf.shape
        if name in ("scale", "var"):
            return jnp.ones(shape, leaf.dtype)
        if name in ("bias", "mean"):
            return jnp.zeros(shape, leaf.dtype)
        if name == "kernel":
            fan_in = int(np.prod(shape[:-1])) if len(shape) > 1 else 1
            return jnp.asarray(rng.normal(0, 1 / np.sqrt(fan_in), shape), leaf.dtype)
        return jnp.asarray(rng.normal(0, 0.02, shape), leaf.dtype)

    return jax.tree_util.tree_map_with_path(fill, abstract)


@pytest.fixture(scope="session")
def helpers():
    """The helper functions above, for test modules (conftest is not importable by name)."""

    class _Helpers:
        pass

    h = _Helpers()
    h.make_inputs = staticmethod(make_inputs)
    h.host_variables = staticmethod(host_variables)
    h.init_key = staticmethod(init_key)
    h.fast_jit = staticmethod(fast_jit)
    return h
