"""The env API with rendering: shapes and dtypes under jit and vmap, determinism by key, table
colours, backgrounds without the task objects, background occlusion."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import scene

H, W = 48, 64
CAMERAS = ("top", "angle")


@pytest.fixture(scope="module")
def rendered():
    env = envs.make(
        "transfer_cube", image_size=(H, W), cameras=CAMERAS, table_color=("black", "white"), bg_occlusion=(0.2, 0.3)
    )
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    keys = jnp.concatenate([keys[:1], keys])  # key 0 twice: determinism
    states = jax.jit(jax.vmap(env.reset))(keys)
    return env, jax.tree.map(np.asarray, states)


def test_reset_shapes_and_dtypes_under_vmap(rendered):
    env, s = rendered
    assert set(s.obs["images"]) == set(CAMERAS) and set(s.obs["background"]) == set(CAMERAS)
    for cam in CAMERAS:
        assert s.obs["images"][cam].shape == (9, H, W, 3) and s.obs["images"][cam].dtype == np.uint8
        assert s.obs["background"][cam].shape == (9, H, W, 3) and s.obs["background"][cam].dtype == np.uint8
    assert s.obs["qpos"].shape == (9, 14) and s.obs["qpos"].dtype == np.float32
    assert s.metrics["stages"].shape == (9, 3) and not s.metrics["stages"].any()
    assert s.info["step"].tolist() == [0] * 9
    np.testing.assert_allclose(s.obs["qpos"][0], np.asarray(env.start_action()), atol=1e-6)


def test_step_shapes_under_vmap_and_jit(rendered):
    env, s = rendered
    actions = jnp.zeros((9, 14), jnp.float32)
    out = jax.eval_shape(jax.jit(jax.vmap(env.step)), s, actions)
    assert out.obs["images"]["top"].shape == (9, H, W, 3) and out.obs["images"]["top"].dtype == jnp.uint8
    assert out.obs["background"]["angle"].shape == (9, H, W, 3)
    assert out.reward.shape == (9,) and out.reward.dtype == jnp.float32
    assert out.done.dtype == jnp.bool_ and out.metrics["stages"].shape == (9, 3)
    with pytest.raises(ValueError, match="action has shape"):
        jax.eval_shape(env.step, jax.tree.map(lambda x: x[0], s), jnp.zeros(7))


def test_reset_is_a_function_of_the_key(rendered):
    env, s = rendered
    first = jax.tree.map(lambda x: x[0], s)
    again = jax.tree.map(lambda x: x[1], s)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again)):
        np.testing.assert_array_equal(a, b)
    spawn = s.info["spawn"][1:, 0]  # 8 distinct keys
    assert len({tuple(np.round(p, 6)) for p in spawn}) == 8


def test_table_colour_is_sampled_per_episode_and_rendered(rendered):
    env, s = rendered
    black, white = scene.table_rgba("black"), scene.table_rgba("white")
    rgba = s.info["table_rgba"]
    is_black = np.all(np.isclose(rgba, black), axis=1)
    is_white = np.all(np.isclose(rgba, white), axis=1)
    assert (is_black | is_white).all() and is_black.any() and is_white.any()
    # The top camera looks at the table: its centre is bright on a white table, dark on a black one.
    centre = s.obs["images"]["top"][:, H // 3 : 2 * H // 3, W // 3 : 2 * W // 3].mean(axis=(1, 2, 3))
    assert centre[is_white].min() > 150 and centre[is_black].max() < 60


def test_background_hides_the_objects_and_carries_the_occlusion(rendered):
    env, s = rendered
    for cam in CAMERAS:
        img, bg = s.obs["images"][cam].astype(int), s.obs["background"][cam].astype(int)
        red = lambda x: (x[..., 0] > 120) & (x[..., 1] < 60) & (x[..., 2] < 60)  # the red cube
        assert red(img).any(axis=(1, 2)).all(), cam  # every image shows the cube
        assert not red(bg).any(), cam  # no background does
        # Occlusion: an all-black square of 20-30% of the area, only in the backgrounds.
        black = (bg == 0).all(-1)
        frac = black.mean(axis=(1, 2))
        assert ((frac >= 0.19) & (frac <= 0.31)).all(), (cam, frac)
        assert not (img == 0).all(-1).any()
        # Elsewhere the background is the image without the cube.
        same = (np.abs(img - bg).max(-1) == 0) | black | red(img)
        assert same.mean() > 0.97, cam


def test_bench_physics_overrides_reach_the_scene():
    """The sim benches' --physics K=V,... becomes envs.make overrides; bad items fail clearly."""
    import argparse

    from bench.common import parse_physics

    over = parse_physics("timestep=0.01,ls_iterations=3,solver=CG")
    assert over == {"timestep": 0.01, "ls_iterations": 3, "solver": "CG"}
    env = envs.make("transfer_cube", render=False, **over)
    assert env.n_substeps == 5 and env.mj_model.opt.ls_iterations == 3
    with pytest.raises(argparse.ArgumentTypeError, match="'timestep'"):
        parse_physics("timestep")
    with pytest.raises(TypeError, match="unknown override"):
        envs.make("transfer_cube", render=False, **parse_physics("substeps=2"))
