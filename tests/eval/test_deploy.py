"""The step-by-step policy API (``wavelet_jax.load_policy``) against evaluate.py's batched rollout."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wavelet_jax
from wavelet_jax import checkpoint
from wavelet_jax.data.episodes import fit_image
from wavelet_jax.deploy import Execution, predict_chunk
from wavelet_jax.evaluation.harness import PolicyController, episode_keys, execution_of, make_env, make_rollout


def test_step_api_gives_the_actions_of_the_batched_rollout(smoke_workdir):
    policy = wavelet_jax.load_policy(smoke_workdir, seed=0)
    config = policy.config
    assert policy.execution.mode == "ensemble" and tuple(config.env.table_color) == ("black", "purple")

    # evaluate.py's rollout of the run (evaluate_workdir builds the same one): 3 test episodes at once.
    env = make_env(config)
    keys = episode_keys(int(config.eval.seed), 3)
    loaded = checkpoint.load_policy(smoke_workdir, "best", [0])
    rollout = make_rollout(env, PolicyController(loaded.pdef, loaded.stats, tuple(config.cameras)), execution_of(config))
    want = np.asarray(rollout(loaded.seed_variables(0), keys)["actions"])  # [T, 3, 14]
    assert want.shape == (env.episode_length, 3, 14)

    # The API drives the second episode step by step, seeing what the rollout saw: the 3 episodes
    # are stepped with the rollout's own actions (closed on the API's, a float32 rounding apart, a
    # rendered pixel can flip within a few steps and the episodes part ways).
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    e, states = 1, reset(keys)
    obs = lambda states: jax.tree.map(lambda x: np.asarray(x[e]), states.obs)  # noqa: E731
    policy.reset(obs(states)["background"])
    got, seen = [], []
    for t in range(env.episode_length):
        seen.append(obs(states))
        got.append(policy.select_action(seen[-1]["images"], seen[-1]["qpos"]))
        states = step(states, jnp.asarray(want[t]))
    got = np.stack(got)
    assert got.dtype == np.float32 and got.shape == (env.episode_length, 14)
    # The same policy and ensembling; the rollout's matrix products batch 3 episodes where the API
    # has one, so XLA may round them differently (float32): equal to rounding, not bit for bit.
    np.testing.assert_allclose(got, want[:, e], rtol=0, atol=1e-5)
    assert np.abs(np.diff(want[:, e], axis=0)).max() > 1e-3  # the actions change over the episode

    # A new episode forgets the last one's chunks; images of another size are fitted to the run's
    # as the training data are (episodes.fit_image).
    first = obs(reset(keys))
    twice = lambda views: {c: np.repeat(np.repeat(v, 2, 0), 2, 1) for c, v in views.items()}  # noqa: E731
    policy.reset(first["background"])
    np.testing.assert_array_equal(policy.select_action(first["images"], first["qpos"]), got[0])
    fitted = lambda views: {c: fit_image(v, config.image_size) for c, v in twice(views).items()}  # noqa: E731
    policy.reset(fitted(first["background"]))
    want_fitted = policy.select_action(fitted(first["images"]), first["qpos"])
    policy.reset(twice(first["background"]))
    np.testing.assert_array_equal(policy.select_action(twice(first["images"]), first["qpos"]), want_fitted)
    with pytest.raises(ValueError, match=r"images lack camera\(s\) \['top'\]"):
        policy.select_action({"angle": first["images"]["top"]}, first["qpos"])

    # Chunk execution: a query every n steps, whose first n actions are executed in turn.
    chunked = wavelet_jax.load_policy(smoke_workdir, seed=0, execution=Execution("chunk", chunk_steps=4))
    chunked.reset(seen[0]["background"])
    actions = np.stack([chunked.select_action(o["images"], o["qpos"]) for o in seen[:8]])
    for q in (0, 4):
        images = np.stack([seen[q]["images"][c] for c in config.cameras])[None]
        chunk = predict_chunk(loaded.pdef, loaded.stats, chunked.variables, chunked.memory, images, seen[q]["qpos"][None])
        np.testing.assert_allclose(actions[q : q + 4], chunk[0, :4], rtol=0, atol=1e-5)
