"""Masked L1 and the world-prior adaptation loss."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wavelet_jax import losses


def test_masked_l1_ignores_padded_steps():
    rng = np.random.default_rng(0)
    pred = rng.normal(size=(2, 6, 3)).astype(np.float32)
    target = rng.normal(size=(2, 6, 3)).astype(np.float32)
    is_pad = np.zeros((2, 6), bool)
    is_pad[0, 4:] = True
    is_pad[1, 1:] = True
    valid = ~is_pad
    expected = np.abs(pred - target)[valid].mean()
    np.testing.assert_allclose(losses.masked_l1(pred, target, is_pad), expected, rtol=1e-6)
    # Garbage in the padded steps changes nothing.
    pred2 = pred.copy()
    pred2[is_pad] = 1e6
    np.testing.assert_allclose(losses.masked_l1(pred2, target, is_pad), expected, rtol=1e-6)
    np.testing.assert_allclose(losses.masked_l1(pred, target, None), np.abs(pred - target).mean(), rtol=1e-6)
    assert float(losses.masked_l1(pred, target, np.ones((2, 6), bool))) == 0.0
    with pytest.raises(ValueError, match="is_pad shape"):
        losses.masked_l1(pred, target, is_pad[:, :5])


def _tree(seed):
    rng = np.random.default_rng(seed)
    return {"a": {"w": jnp.asarray(rng.normal(size=(3, 4)), jnp.float32)}, "b": jnp.asarray(rng.normal(size=(5,)), jnp.float32)}


def _flat(t):
    return np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in jax.tree.leaves(t)])


def _scaled_drift(init, r):
    """init + r * ||init|| * (unit direction): relative drift exactly r."""
    direction = _tree(7)
    nd = np.linalg.norm(_flat(direction))
    n0 = np.linalg.norm(_flat(init))
    return jax.tree.map(lambda p, d: p + d * (r * n0 / nd), init, direction)


@pytest.mark.parametrize("r", [0.0, 0.01, 0.05, 0.1, 0.2, 0.35, 1.5])
def test_wpa_equals_formula(r):
    init = _tree(1)
    theta = _scaled_drift(init, r)
    r_np = np.linalg.norm(_flat(theta) - _flat(init)) / (np.linalg.norm(_flat(init)) + 1e-8)
    expected = max(0.0, 0.05 - r_np) ** 2 + max(0.0, r_np - 0.20) ** 2
    got = float(losses.wpa_loss(theta, init))
    np.testing.assert_allclose(float(losses.relative_drift(theta, init)), r_np, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-9)
    if 0.05 <= r <= 0.20:
        assert got == 0.0
    else:
        assert got > 0.0
    # The reference as the train state keeps it (its leaves as one vector) gives the same drift.
    assert float(losses.relative_drift(theta, losses.flatten_leaves(init))) == float(losses.relative_drift(theta, init))


def test_wpa_gradient_finite_at_init_and_nonzero_outside():
    init = _tree(1)
    g0 = jax.grad(losses.wpa_loss)(init, init)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(g0))
    g_low = jax.grad(losses.wpa_loss)(_scaled_drift(init, 0.01), init)
    g_high = jax.grad(losses.wpa_loss)(_scaled_drift(init, 0.5), init)
    g_in = jax.grad(losses.wpa_loss)(_scaled_drift(init, 0.1), init)
    assert np.abs(_flat(g_low)).sum() > 0 and np.abs(_flat(g_high)).sum() > 0
    assert np.abs(_flat(g_in)).sum() == 0
    # Below rho_l the loss pushes theta away from theta0, above rho_u back towards it.
    d_low = _flat(_scaled_drift(init, 0.01)) - _flat(init)
    d_high = _flat(_scaled_drift(init, 0.5)) - _flat(init)
    assert np.dot(_flat(g_low), d_low) < 0 < np.dot(_flat(g_high), d_high)


def test_policy_loss_only_background_encoder_enters_wpa():
    init_bg = _tree(1)
    params = {
        "world_memory": {"background_encoder": _scaled_drift(init_bg, 0.5), "W_f": {"kernel": jnp.ones((2, 2))}},
        "encoder": {"kernel": jnp.full((3,), 100.0)},
    }
    pred = jnp.zeros((1, 4, 2))
    target = jnp.ones((1, 4, 2))

    def f(p):
        return losses.policy_loss(pred, target, None, p, init_bg)[0]

    loss, metrics = losses.policy_loss(pred, target, None, params, init_bg)
    np.testing.assert_allclose(metrics["l1"], 1.0)
    np.testing.assert_allclose(loss, 1.0 + 0.01 * float(losses.wpa_loss(params["world_memory"]["background_encoder"], init_bg)), rtol=1e-6)
    g = jax.grad(f)(params)
    assert np.abs(_flat(g["world_memory"]["background_encoder"])).sum() > 0
    assert np.abs(_flat(g["world_memory"]["W_f"])).sum() == 0
    assert np.abs(_flat(g["encoder"])).sum() == 0
    # No WPM: no WPA term, no error.
    loss_nowpm, m = losses.policy_loss(pred, target, None, {"encoder": params["encoder"]}, None)
    assert float(m["wpa"]) == 0.0 and float(loss_nowpm) == 1.0


def test_drift_reference_vector_must_fit():
    init = _tree(1)
    flat = losses.flatten_leaves(init)
    with pytest.raises(ValueError, match="params_init holds"):
        losses.relative_drift(init, flat[:-1])
