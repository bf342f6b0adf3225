"""MJX's Warp physics (envs.make(..., impl="warp")) against the JAX physics, and the contact rule.

The Warp kernels run on the CPU here (warp-lang compiles them with its LLVM backend); on an NVIDIA
GPU the same code runs as CUDA kernels. world_any's batching rule needs no Warp.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import warp_impl


def _reference(keys, values, worldid, n_worlds, size):
    out = np.zeros((n_worlds, size), bool)
    for k, v, w in zip(keys, values, worldid):
        if v and 0 <= w < n_worlds:
            out[w, k] = True
    return out


def test_world_any_scatters_each_contact_into_its_own_environment():
    rng = np.random.default_rng(0)
    n, size, worlds = 40, 5, 3
    keys = rng.integers(0, size, n).astype(np.int32)
    values = rng.random(n) < 0.4
    worldid = rng.integers(0, worlds, n).astype(np.int32)
    worldid[:4] = 7  # contacts of environments beyond the batch are ignored
    marker = jnp.zeros((worlds, 2))

    got = jax.jit(jax.vmap(lambda m: warp_impl.world_any(m, keys, values, worldid, size)))(marker)
    np.testing.assert_array_equal(np.asarray(got), _reference(keys, values, worldid, worlds, size))
    # Outside vmap the buffer is one environment's (world 0).
    one = warp_impl.world_any(marker[0], keys, values, worldid, size)
    np.testing.assert_array_equal(np.asarray(one), _reference(keys, values, worldid, 1, size)[0])
    # The flags do not depend on the order of the buffer.
    perm = rng.permutation(n)
    again = jax.vmap(lambda m: warp_impl.world_any(m, keys[perm], values[perm], worldid[perm], size))(marker)
    np.testing.assert_array_equal(np.asarray(again), np.asarray(got))


def test_world_any_refuses_a_batched_contact_buffer():
    keys = jnp.zeros((2, 6), jnp.int32)
    values = jnp.ones((2, 6), bool)
    worldid = jnp.zeros((2, 6), jnp.int32)
    with pytest.raises(NotImplementedError, match="one jax.vmap over environments"):
        jax.vmap(lambda m, k, v, w: warp_impl.world_any(m, k, v, w, 3))(jnp.zeros((2, 1)), keys, values, worldid)


def test_bad_impl_and_max_worlds_are_clear():
    with pytest.raises(ValueError, match="impl='mjwarp'.*expected one of"):
        envs.make("transfer_cube", impl="mjwarp", render=False)
    with pytest.raises(ValueError, match="max_worlds must be a positive int, got 0"):
        envs.make("transfer_cube", render=False, max_worlds=0)


@pytest.fixture(scope="module")
def pair():
    pytest.importorskip("warp", reason="impl='warp' needs warp-lang (pip install -e '.[warp]')")
    kw = dict(image_size=(24, 32), cameras=("top",))
    out = {}
    for name, impl in (("jax", {}), ("warp", {"impl": "warp", "max_worlds": 4})):
        env = envs.make("transfer_cube", **impl, **kw)
        # Compiled once per implementation and batch shape, shared by the tests below.
        out[name] = (env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step)))
    return out


def test_warp_physics_follows_the_jax_physics(pair):
    """Same resets and actions: both implementations hold the arms, see the same contacts and images."""
    keys = jax.random.split(jax.random.key(5), 3)
    actions = jnp.tile(pair["jax"][0].start_action(), (3, 1)).at[:, 1].add(0.1)  # both shoulders move a little
    out = {}
    for name, (env, reset, step) in pair.items():
        s = reset(keys)
        for _ in range(6):
            s = step(s, actions)
        out[name] = (s, jax.vmap(env.touch_matrix)(s.data))
    (sj, tj), (sw, tw) = out["jax"], out["warp"]
    assert np.isfinite(np.asarray(sw.data.qpos)).all()
    np.testing.assert_allclose(np.asarray(sw.obs["qpos"]), np.asarray(sj.obs["qpos"]), atol=2e-3)
    np.testing.assert_allclose(np.asarray(sw.data.qpos), np.asarray(sj.data.qpos), atol=2e-3)
    # Every env's cube rests on the table in both (and nothing else touches).
    np.testing.assert_array_equal(np.asarray(tw), np.asarray(tj))
    assert np.asarray(tw).sum(axis=(1, 2)).tolist() == [2, 2, 2]
    np.testing.assert_array_equal(np.asarray(sw.info["disturbed"]), np.asarray(sj.info["disturbed"]))
    np.testing.assert_array_equal(np.asarray(sw.metrics["stages"]), np.asarray(sj.metrics["stages"]))
    for key in ("images", "background"):
        diff = np.abs(np.asarray(sw.obs[key]["top"], np.int16) - np.asarray(sj.obs[key]["top"], np.int16))
        assert (diff > 8).mean() < 0.01, key


def test_a_brief_touch_disturbs_only_its_own_environment(pair):
    """Environment 0 starts with the left pads on the cube's faces and opens the gripper, leaving
    the cube within the control step; environments 1 and 2 hold their start pose. In both
    implementations only environment 0's cube counts as disturbed, read from the contacts of every
    substep."""
    import ik_helpers

    for name, (env, reset, step) in pair.items():
        brush, arms = ik_helpers.brush_start(env)
        s = reset(jax.random.split(jax.random.key(1), 3))
        qpos = np.asarray(s.data.qpos).copy()
        qpos[0] = brush
        actions = np.stack([arms, env.start_action(), env.start_action()])
        s = jax.jit(jax.vmap(env.set_state))(s, jnp.asarray(qpos), None, jnp.asarray(actions))
        s = step(s, jnp.asarray(actions))
        g = env.contact_groups
        touch = np.asarray(jax.vmap(env.touch_matrix)(s.data))
        pads = touch[:, g.index("left/left_pad"), g.index("cube")] | touch[:, g.index("left/right_pad"), g.index("cube")]
        assert not pads.any(), name  # no touch left at the end of the step
        assert np.asarray(s.info["disturbed"])[:, 0].tolist() == [True, False, False], name
