"""The paper's ablations and the wavelet-basis study as config variants: each trains a few steps.

Ablations (``no_wavelet``, ``no_se2md``, ``no_wpm``) change the model's structure, so each runs
the full tiny model through the library's jitted train step on one batch of a shared synthetic
dataset. The bases (``model.wavelet=...``) only change the transform inside the scale decoders,
so they train that part of the real module (horizon queries -> subbands -> SE2MD -> inverse ->
action head, reading a fixed encoder output): the same code path at a fraction of the compile time.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs import common
from tests.train.common import LENGTHS, write_dataset
from wavelet_jax import losses, wavelets
from wavelet_jax.data import pipeline
from wavelet_jax.data.stats import load_or_compute_stats
from wavelet_jax.policies import build_policy
from wavelet_jax.train.state import create_train_state, make_optimizer, make_train_step

# Many small programs compile here; XLA's backend optimisations cost more than they save.
jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
BATCH = 4
STEPS = 4


def _init_key(seed: int) -> jax.Array:
    # rbg keys for parameter init, as the training loop uses: XLA compiles them far faster.
    return jax.random.key(seed, impl="rbg")


def _config(arg: str):
    c = common.get_config("insertion", arg)
    c.batch_size = BATCH
    c.optim.lr = 1e-3
    return c


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """One batch (raw values) and the normalisation statistics of one shared synthetic dataset."""
    d = write_dataset(tmp_path_factory.mktemp("variants_data"))
    kw = dict(val_fraction=0.2, split_seed=0, image_size=(64, 64))
    c = _config("smoke")
    infos = pipeline.select_episodes(d, ("top",), "train", val_fraction=0.2, split_seed=0)
    stats = load_or_compute_stats(d, [i.path for i in infos])
    ds = pipeline.make_dataset(d, ("top",), int(c.horizon), BATCH, split="train", **kw)
    batch = jax.tree.map(jnp.asarray, next(iter(ds)))
    assert len(LENGTHS) >= 4
    return batch, stats


def test_variant_switches():
    assert _config("smoke,no_wavelet").model.use_wavelet is False
    assert _config("no_se2md,smoke").model.use_se2md is False  # order does not matter
    assert _config("smoke,no_wpm").model.use_wpm is False
    full = _config("smoke").model
    assert full.use_wavelet and full.use_se2md and full.use_wpm and full.wavelet == "haar"
    assert _config("smoke,model.wavelet=sym5").model.wavelet == "sym5"
    act = _config("smoke,act")
    assert act.policy == "act" and act.model.d_model == 32 and act.eval.execution == "ensemble"
    big = common.get_config("insertion", "act")
    assert (big.optim.lr, big.optim.weight_decay, big.loss.kl_weight, big.eval.ensemble_k) == (1e-5, 1e-4, 10.0, 0.01)
    assert (big.model.d_model, big.model.num_heads, big.model.ff_dim, big.model.enc_layers) == (512, 8, 3200, 4)
    assert (big.horizon, big.model.latent_dim, big.model.dec_layers) == (40, 32, 1)
    with pytest.raises(ValueError, match="ablates the Wavelet Policy"):
        common.get_config("insertion", "act,no_wpm")
    with pytest.raises(ValueError, match="unknown config variant 'no_haar'"):
        common.get_config("insertion", "no_haar")


@pytest.mark.slow  # about a minute each on the shared 2-core CPU (compiling the full tiny model)
@pytest.mark.parametrize(
    "arg",
    [
        # no_wavelet and no_se2md run without the world memory as well: the switch under test
        # only touches the decoders, and the EfficientNet would double the compile time.
        "smoke,no_wavelet,no_wpm",
        "smoke,no_se2md,no_wpm",
        "smoke,no_wpm",
    ],
)
def test_ablation_trains(arg, data):
    batch, stats = data
    c = _config(arg)
    pdef = build_policy(c)
    variables = jit(pdef.init)(_init_key(0), batch)
    if "no_wavelet" in arg:
        assert "decoder" in variables["params"] and not any(k.startswith("se2md") for k in variables["params"])
    if "no_se2md" in arg:
        assert "shared_decoder" in variables["params"]
    assert "world_memory" not in variables["params"]
    tx = make_optimizer(c, pdef.trainable(variables), variables["params"])
    state = create_train_state(pdef, tx, 1, batch, variables=variables)
    step = jit(make_train_step(pdef, tx, stats))
    loss = []
    for _ in range(STEPS):
        state, m = step(state, batch)
        loss.append(float(m["loss"]))
    assert np.isfinite(loss).all()
    assert loss[-1] < loss[0], loss


# --------------------------------------------------------------------------------------------------
# Wavelet bases
# --------------------------------------------------------------------------------------------------


def _scale_decoder(module, h_t):
    """The part of ``WaveletPolicy.act`` after the encoder: ``H_t [B, N, d]`` -> actions ``[B, H, D]``."""
    cfg = module.cfg
    q = jnp.broadcast_to(module.horizon_queries, (h_t.shape[0], cfg.horizon, cfg.d_model))
    z = module.query_attn(q, h_t, deterministic=True)
    return module.action_head(module.decode(z, h_t, True))


def _per_band_grad(tree, n_bands: int) -> list[float]:
    """Largest |gradient| of each subband decoder (parameters stacked on a leading band axis, or
    one subtree per band)."""
    leaves = jax.tree.leaves(tree)
    if isinstance(tree, dict) and len(tree) == n_bands and all(str(k).endswith(str(i)) for i, k in enumerate(sorted(tree))):
        return [max(float(jnp.abs(x).max()) for x in jax.tree.leaves(tree[k])) for k in sorted(tree)]
    assert all(x.shape[0] == n_bands for x in leaves)
    return [max(float(jnp.abs(x[b]).max()) for x in leaves) for b in range(n_bands)]


def _basis_policy(basis: str):
    return build_policy(_config(f"smoke,no_wpm,model.wavelet={basis}"))


@pytest.fixture(scope="module")
def decoder_init():
    """Encoder output ``H_t`` and scale-decoder parameters, initialised once: the bases share the
    parameter tree (periodised transforms keep the band lengths), so every basis starts equal."""
    pdef = _basis_policy("haar")
    cfg = pdef.cfg
    h_t = jax.random.normal(jax.random.key(3), (BATCH, cfg.num_tokens, cfg.d_model))
    params = jit(lambda k: pdef.module.init(k, h_t, method=_scale_decoder))(_init_key(0))["params"]
    return h_t, params


@pytest.mark.parametrize("basis", wavelets.WAVELET_BASES)
def test_basis_trains(basis, data, decoder_init):
    batch, stats = data
    h_t, params = decoder_init
    pdef = _basis_policy(basis)
    cfg = pdef.cfg
    assert cfg.wavelet == basis
    shapes = jax.eval_shape(lambda k: pdef.module.init(k, h_t, method=_scale_decoder), jax.random.key(0))["params"]
    assert jax.tree.structure(shapes) == jax.tree.structure(params)
    assert [x.shape for x in jax.tree.leaves(shapes)] == [x.shape for x in jax.tree.leaves(params)]
    target = stats.normalize_actions(batch["actions"])
    n_bands = cfg.levels + 1
    tx = optax.adamw(1e-3, weight_decay=1e-4)

    def loss_fn(p):
        pred = pdef.module.apply({"params": p}, h_t, method=_scale_decoder)
        return losses.masked_l1(pred, target, batch["is_pad"])

    @jit
    def step(p, o):
        loss, g = jax.value_and_grad(loss_fn)(p)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o, loss, g

    opt = tx.init(params)
    loss = []
    for i in range(STEPS):
        params, opt, l, g = step(params, opt)
        loss.append(float(l))
        if i == 0:
            # Every subband's decoder is reached through the inverse transform.
            for band, reach in enumerate(_per_band_grad(g["se2md_decoders"], n_bands)):
                assert reach > 0, (basis, band)
    assert np.isfinite(loss).all(), (basis, loss)
    assert loss[-1] < loss[0], (basis, loss)
