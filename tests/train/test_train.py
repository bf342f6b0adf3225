"""Training run: seeds, resume, NaN guard, config errors, sharding (kills: test_kill_points.py)."""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from tests.train.common import final_params, run_train_subprocess, tiny_config, write_dataset
from wavelet_jax import checkpoint as ckpt
from wavelet_jax.checkpoint import CheckpointError, load_policy
from wavelet_jax.train import ConfigError, NonFiniteLossError, loop, train_and_evaluate


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("train_data"))


def _metrics(workdir):
    return [json.loads(l) for l in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]


def _train_losses(workdir):
    return {r["step"]: r["loss"] for r in _metrics(workdir) if r["split"] == "train"}


def _val_losses(workdir):
    return {r["step"]: r["l1"] for r in _metrics(workdir) if r["split"] == "val"}


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


@pytest.fixture(scope="module")
def run_s2(data_dir, tmp_path_factory):
    wd = tmp_path_factory.mktemp("s2") / "run"
    summary = train_and_evaluate(tiny_config(data_dir, num_seeds=2), wd)
    return wd, summary


def test_run_outputs_and_resume(run_s2, data_dir):
    wd, summary = run_s2
    assert summary["steps"] == 12
    assert (wd / "config.json").exists() and (wd / "summary.json").exists()
    assert sorted(int(p.name) for p in (wd / "checkpoints").iterdir() if p.name.isdigit())[-1] == 12
    assert any((wd / "best").iterdir())
    rows = _metrics(wd)
    train_rows = [r for r in rows if r["split"] == "train"]
    assert [r["step"] for r in train_rows] == [3, 4, 6, 8, 9, 12]
    assert len(train_rows[0]["loss"]) == 2  # one value per seed
    assert any(r["split"] == "val" for r in rows)
    assert list((wd / "tensorboard").glob("events.out.tfevents.*"))
    # Where the time went: the parts lie inside the wall time, the first step and validation inside the loop.
    t = summary["timing_s"]
    assert set(t) == {"data_s", "setup_s", "setup_input_s", "setup_state_s", "wait_s", "first_step_s",
                      "first_validation_s", "validation_s", "loop_s", "finish_s"}
    assert t["setup_input_s"] + t["setup_state_s"] <= t["setup_s"]
    assert all(v >= 0 for v in t.values()) and t["wait_s"] < 0.1  # no before_first_step: no wait
    assert t["data_s"] + t["setup_s"] + t["wait_s"] + t["loop_s"] + t["finish_s"] <= summary["wall_time_s"] + 1e-6
    assert t["first_step_s"] + t["validation_s"] <= t["loop_s"] and t["first_validation_s"] <= t["validation_s"]
    # Running again resumes instead of starting over: nothing left to do, parameters unchanged.
    before = _leaves(final_params(wd))
    # summary.json's parameter count is one seed's (the stored parameters carry a seed axis of 2).
    assert summary["params"] == sum(x.size for x in before) // 2
    assert json.loads((wd / "summary.json").read_text())["params"] == summary["params"]
    again = train_and_evaluate(tiny_config(data_dir, num_seeds=2), wd)
    assert again["steps"] == 12
    for a, b in zip(before, _leaves(final_params(wd))):
        np.testing.assert_array_equal(a, b)


def test_two_seeds_in_one_run_equal_two_single_runs(data_dir, tmp_path):
    # Each seed's data stream, init and dropout keys depend on its own seed alone. Vmapped seeds
    # run their convolutions one plain one per seed (models.seed_conv) but batch the matmuls, whose
    # float32 rounding differs. AdamW turns a gradient that is itself rounding noise into a step of
    # up to lr in a direction the noise picks, so with a small eps the seeds drift apart; eps = 1e-3
    # keeps the comparison about the arithmetic of the seed axis. Validation follows the seed axis
    # too (at steps 2 and 4).
    cfg = dict(num_steps=4, val_every=2, checkpoint_every=4, log_every=1, **{"optim.eps": 1e-3})
    train_and_evaluate(tiny_config(data_dir, num_seeds=2, **cfg), tmp_path / "both")
    both = final_params(tmp_path / "both")
    both_losses = _train_losses(tmp_path / "both")
    both_val = _val_losses(tmp_path / "both")
    assert sorted(both_losses) == [1, 2, 3, 4] and sorted(both_val) == [2, 4]
    for i, seed in enumerate((0, 1)):
        wd = tmp_path / f"seed{seed}"
        train_and_evaluate(tiny_config(data_dir, seed=seed, num_seeds=1, **cfg), wd)
        single = final_params(wd)
        single_losses = _train_losses(wd)
        assert sorted(single_losses) == sorted(both_losses)
        got = [both_losses[s][i] for s in sorted(both_losses)]
        want = [single_losses[s][0] for s in sorted(both_losses)]
        for a, b in zip(_leaves(jax.tree.map(lambda x: x[i], both)), _leaves(jax.tree.map(lambda x: x[0], single))):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
        single_val = _val_losses(wd)
        got_val = [both_val[s][i] for s in (2, 4)]
        want_val = [single_val[s][0] for s in (2, 4)]
        np.testing.assert_allclose(got, want, rtol=2e-6, atol=0)  # batched matmuls
        np.testing.assert_allclose(got_val, want_val, rtol=2e-6, atol=0)


def test_latest_checkpoint_of_the_tree_layout_is_refused_by_name(tmp_path):
    # A latest checkpoint whose state holds the parameter tree (the layout before the flat vector):
    # resuming it is a CheckpointError naming the workdir, not a fall-back to an older step.
    wd = tmp_path / "old_layout"
    tree = {"dense": {"kernel": np.ones((2, 3), np.float32)}}
    old_state = {"step": np.int32(4), "params": tree, "opt_state": {}, "consts": {}, "best_params": tree}
    mngr = ckpt.latest_manager(wd)
    mngr.save(4, args=ocp.args.Composite(state=ocp.args.StandardSave(old_state), meta=ocp.args.JsonSave({"step": 4})))
    mngr.wait_until_finished()
    with pytest.raises(CheckpointError, match=rf"workdir {wd}: its latest checkpoint \(step 4\) holds the parameters as a tree"):
        ckpt.restore_latest(ckpt.latest_manager(wd), old_state)


def test_time_limit_stops_and_the_next_command_resumes(run_s2, data_dir, tmp_path):
    # max_train_seconds ends a command at a checkpoint; the same command again finishes the run and
    # lands on the parameters of an uninterrupted one (run_s2: the same config, 12 steps).
    wd = tmp_path / "limited"
    calls = []
    first = train_and_evaluate(tiny_config(data_dir, num_seeds=2, max_train_seconds=1e-6), wd, on_first_step=calls.append)
    assert first["steps"] == 1 and first["complete"] is False
    assert calls == [first["timing_s"]["first_step_s"]]  # called once, with the first step's time
    assert [p.name for p in (wd / "checkpoints").iterdir() if p.name.isdigit()] == ["1"]
    # before_first_step runs once, after the set-up, and its time is the summary's wait_s.
    hooks = []
    late = train_and_evaluate(tiny_config(data_dir, num_seeds=2, max_train_seconds=1e-6), wd,
                              before_first_step=lambda: (time.sleep(0.3), hooks.append(1)))
    assert late["steps"] == 2 and late["complete"] is False
    assert hooks == [1] and late["timing_s"]["wait_s"] >= 0.3
    second = train_and_evaluate(tiny_config(data_dir, num_seeds=2), wd, on_first_step=calls.append)
    assert second["steps"] == 12 and second["complete"] is True
    assert len(calls) == 2  # once per command: the resumed one's first step too
    for a, b in zip(_leaves(final_params(run_s2[0])), _leaves(final_params(wd))):
        np.testing.assert_array_equal(a, b)


def test_eval_rows_run_the_best_validation_parameters(data_dir, tmp_path):
    # config.eval.every: the rollouts run the parameters the run would pick at that step (the best
    # validation so far, as the best/ checkpoint holds them), and the row names their step per seed;
    # bench/reproduce.py's learning curve reads those rows.
    from bench.reproduce import learning_curve

    seen = []

    def make_evaluator(config, pdef, stats):
        def evaluate(variables):
            seen.append(jax.tree.map(np.asarray, variables["params"]))
            return {"success_Lift": np.array([10.0, 20.0]), "success_Transfer": np.array([0.0, 5.0])}
        return evaluate

    wd = tmp_path / "run"
    summary = train_and_evaluate(tiny_config(data_dir, num_seeds=2, **{"eval.every": 6}), wd,
                                 make_evaluator=make_evaluator)
    assert len(seen) == 2  # steps 6 and 12
    best = load_policy(wd, "best").variables["params"]
    for a, b in zip(_leaves(seen[-1]), _leaves(best)):
        np.testing.assert_array_equal(a, b)
    rows = [r for r in _metrics(wd) if r["split"] == "eval"]
    assert [r["step"] for r in rows] == [6, 12] and rows[-1]["params_step"] == summary["best_step"]
    curve = learning_curve(wd / "metrics.jsonl")
    assert [p["step"] for p in curve] == [6, 12]
    assert curve[-1]["stages"] == {"Lift": [10.0, 20.0], "Transfer": [0.0, 5.0]}


def test_seeds_differ(run_s2):
    p = final_params(run_s2[0])
    a, b = _leaves(jax.tree.map(lambda x: x[0], p)), _leaves(jax.tree.map(lambda x: x[1], p))
    assert any(not np.array_equal(x, y) for x, y in zip(a, b))


def test_load_policy_best_and_errors(run_s2, tmp_path):
    wd, summary = run_s2
    pol = load_policy(wd, "best", seeds=[1])
    assert pol.seeds == [1] and pol.stats.action_mean.shape == (14,)
    # The best checkpoint holds the tree, the latest one the flat vector: both read as the tree.
    assert jax.tree.structure(pol.variables["params"]) == jax.tree.structure(final_params(wd))
    with pytest.raises(CheckpointError, match="seed index 5"):
        load_policy(wd, "best", seeds=[5])
    with pytest.raises(CheckpointError, match="no checkpoint at step 7"):
        load_policy(wd, 7)
    with pytest.raises(CheckpointError, match="not a training workdir"):
        load_policy(tmp_path)


def test_nan_stops_run_and_keeps_last_checkpoint(data_dir, tmp_path, monkeypatch):
    real = loop.make_train_step

    def poisoned(pdef, tx, stats):  # the loss of step 7 (state.step 6) becomes NaN
        step = real(pdef, tx, stats)

        def run(state, batch):
            new, m = step(state, batch)
            return new, dict(m, loss=jnp.where(state.step == 6, jnp.nan, m["loss"]))

        return run

    monkeypatch.setattr(loop, "make_train_step", poisoned)
    wd = tmp_path / "nan"
    cfg = tiny_config(data_dir, num_steps=12, checkpoint_every=4, log_every=2)
    with pytest.raises(NonFiniteLossError, match="non-finite loss .* at step 7.*step 4"):
        train_and_evaluate(cfg, wd)
    pol = load_policy(wd, "latest")
    assert pol.step == 4
    assert all(np.isfinite(x).all() for x in _leaves(pol.variables["params"]))


def test_loading_a_policy_prints_no_orbax_read_noise(run_s2, caplog):
    """Reading a workdir's checkpoints gives none of orbax's warnings that say nothing wrong: a
    missing step metadata file in an item folder, read-only options overridden, a read-only folder."""
    noise = ("Metadata file does not exist", "CheckpointManagerOptions.read_only=True", "Given directory is read only")
    with caplog.at_level(logging.WARNING):
        for which in ("best", "latest"):
            assert load_policy(run_s2[0], which).step > 0
    heard = [r.getMessage() for r in caplog.records if r.getMessage().startswith(noise)]
    assert heard == [], heard


def test_unreadable_checkpoint_falls_back(run_s2, tmp_path, capsys):
    wd = tmp_path / "damaged"
    shutil.copytree(run_s2[0], wd)
    newest = wd / "checkpoints" / "12"
    for f in newest.rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "state" in str(f):
            f.write_bytes(b"garbage")
    pol = load_policy(wd, "latest")
    assert pol.step == 8
    assert "step 12" in capsys.readouterr().out


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("task", "juggling", "config.task"),
        ("batch_size", -4, "config.batch_size"),
        ("image_size", (16, 16), "config.image_size"),
        ("horizon", 12, "config.horizon"),
        ("cameras", ("top", "top"), "names a camera twice"),
        ("max_train_seconds", -1.0, "config.max_train_seconds"),
        ("model.dtype", "float8", "dtype 'float8' is not one of"),
        ("data.episodes", 50, "lacks 45 of config.data.episodes = 50"),
        ("pretrained.resnet18", "/nonexistent.safetensors", "needs config.model.norm = 'frozen_bn'"),
        ("eval.every", 2, r"config.eval.every > 0 needs an evaluator: pass make_evaluator"),
    ],
)
def test_config_errors_before_any_work(data_dir, tmp_path, field, value, match):
    cfg = tiny_config(data_dir, **{field: value})
    wd = tmp_path / "never"
    with pytest.raises(ConfigError, match=match):
        train_and_evaluate(cfg, wd)
    assert not wd.exists()


def test_camera_names_are_checked_where_the_simulator_renders_them(data_dir):
    from wavelet_jax.train.config import check_config

    cfg = tiny_config(data_dir, cameras=("cam_high",))  # a recorded dataset's own camera
    check_config(cfg)
    for field, value in (("data.dir", ""), ("eval.every", 2)):  # recorded, or evaluated, in envs
        with pytest.raises(ConfigError, match="unknown camera 'cam_high'"):
            check_config(tiny_config(data_dir, cameras=("cam_high",), **{field: value}))


def test_data_parallel_on_four_fake_devices_equals_one(data_dir, tmp_path):
    # Splitting the batch over devices reorders the gradient sums (float rounding ~1e-7). Adam
    # divides each gradient by its own magnitude (+ eps), so a parameter whose gradient is a sum of
    # nearly cancelling terms gets a step of a sizeable fraction of lr in a direction the rounding
    # picks: with eps = 1e-6, two of 9,216 conv weights were 1.7e-5 apart after the first steps on
    # an AVX-512 CPU (1e-8, the default, is worse). eps = 1e-4 keeps this comparison about the
    # arithmetic of sharding.
    cfg = tiny_config(data_dir, num_steps=3, val_every=0, checkpoint_every=3, batch_size=4, **{"optim.eps": 1e-4})
    one, four = tmp_path / "one", tmp_path / "four"
    r1 = run_train_subprocess(cfg, one)
    r4 = run_train_subprocess(cfg, four, env_extra={"XLA_FLAGS": "--xla_force_host_platform_device_count=4"})
    assert r1.returncode == 0, r1.stderr[-3000:]
    assert r4.returncode == 0, r4.stderr[-3000:]
    for a, b in zip(_leaves(final_params(one)), _leaves(final_params(four))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_device_loader_passes_a_shared_background_once(tmp_path, monkeypatch, caplog):
    # The device loader on a dataset with one background for every episode: batches carry it once,
    # with a per-sample index. Training matches a run whose batches repeat it per sample.
    from wavelet_jax.data import memory

    data = write_dataset(tmp_path / "data", shared_background=True)
    arrays = memory.load_arrays(data, ["top"], "train", progress=False)
    assert arrays["background_unique"].shape[0] == 1
    batch = memory.gather_samples(arrays, np.array([0, 1, 2, 3]), np.zeros(4, np.int32), 2)
    assert batch["background"].shape[0] == 1 and batch["background_index"].tolist() == [0, 0, 0, 0]
    cfg = tiny_config(data, num_steps=3, val_every=3, checkpoint_every=3, log_every=1, batch_size=4,
                      compile_ahead="off", **{"optim.eps": 1e-6, "data.loader": "device"})
    train_and_evaluate(cfg, tmp_path / "once")
    # The train and validation steps compiled ahead (a thread, during the initial state's compile)
    # are the same programs: bit-identical parameters and validation loss.
    cfg_ahead = cfg.copy_and_resolve_references()
    cfg_ahead.compile_ahead = "on"
    with caplog.at_level(logging.WARNING, logger="wavelet_jax.train.loop"):
        timing = train_and_evaluate(cfg_ahead, tmp_path / "ahead")["timing_s"]
    assert "ahead failed" not in caplog.text  # both programs took the actual arguments
    assert timing["ahead_train_compile_s"] > 0 and timing["ahead_val_compile_s"] > 0
    assert "ahead_train_wait_s" in timing and "ahead_val_wait_s" in timing
    for a, b in zip(_leaves(final_params(tmp_path / "once")), _leaves(final_params(tmp_path / "ahead"))):
        np.testing.assert_array_equal(a, b)
    val = [[r["l1"] for r in map(json.loads, (tmp_path / w / "metrics.jsonl").read_text().splitlines())
            if r["split"] == "val"] for w in ("once", "ahead")]
    assert len(val[0]) == 1 and val[0] == val[1]
    # Every episode its own copy: U = 4 episodes, not fewer than the batch, so no index.
    monkeypatch.setattr(memory, "distinct_backgrounds",
                        lambda bg: (bg, np.arange(len(bg), dtype=np.int32)))
    train_and_evaluate(cfg, tmp_path / "repeated")
    once, repeated = _train_losses(tmp_path / "once"), _train_losses(tmp_path / "repeated")
    assert sorted(once) == [1, 2, 3]
    np.testing.assert_allclose([once[s] for s in once], [repeated[s] for s in once], rtol=1e-6)
    for a, b in zip(_leaves(final_params(tmp_path / "once")), _leaves(final_params(tmp_path / "repeated"))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_seed_sharding_on_two_fake_devices(data_dir, tmp_path):
    # One seed per device, in the train step and in validation (shard_map over the seed axis).
    cfg = tiny_config(data_dir, num_steps=4, val_every=2, checkpoint_every=4, num_seeds=2, sharding="seeds")
    wd = tmp_path / "seeds"
    r = run_train_subprocess(cfg, wd, env_extra={"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    assert r.returncode == 0, r.stderr[-3000:]
    assert len(jax.tree.leaves(final_params(wd))[0]) == 2
    val = _val_losses(wd)
    assert sorted(val) == [2, 4] and all(len(v) == 2 and np.all(np.isfinite(v)) for v in val.values())
