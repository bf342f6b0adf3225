"""evaluate.py acceptance: end-to-end evaluation of a smoke-trained workdir, the World Prior Memory
computed once per episode (jaxpr), clear errors for bad input, and the scripted policy through
the harness reproducing the recorder's per-attempt success."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from tests.eval.conftest import EPISODE_LENGTH
from wavelet_jax.evaluation import harness
from wavelet_jax.evaluation.evaluate import EvaluationError, evaluate_workdir, parse_occlusion

REPO = Path(__file__).resolve().parents[2]


# --------------------------------------------------------------------------------------------------
# a. End to end.


def test_evaluate_workdir_end_to_end(smoke_workdir, tmp_path):
    out = tmp_path / "eval"
    t0 = time.perf_counter()
    # 8 episodes in chunks of 3 (the last chunk padded), videos of the first 2.
    # The run was configured with black and purple tables; its test episodes have a white one.
    r = evaluate_workdir(smoke_workdir, episodes=8, checkpoint="latest", video=2, out=out, batch_size=3,
                         progress=False, table_color="white")
    elapsed = time.perf_counter() - t0
    print(f"evaluate_workdir: 8 episodes x {EPISODE_LENGTH} steps in {elapsed:.1f} s (compile included)")

    saved = json.loads((out / "eval.json").read_text())
    assert saved["task"] == "transfer_cube" and saved["method"] == "wavelet"
    assert saved["episodes"] == 8 and saved["seeds"] == [0] and saved["step"] == 4
    assert saved["checkpoint"] == "latest" and saved["table_color"] == "white"
    assert len(saved["seed_wall_time_s"]) == 1 and 0 < saved["seed_wall_time_s"][0] <= saved["wall_time_s"]
    assert saved["execution"]["mode"] == "ensemble" and saved["execution"]["k"] == pytest.approx(0.01)
    table = saved["table"]
    assert table["num_seeds"] == 1 and table["episodes_per_seed"] == [8]
    assert list(table["stages"]) == ["Touch", "Lift", "Transfer"]
    for name, st in table["stages"].items():
        assert set(st) >= {"mean", "std", "per_seed", "ci95", "successes", "episodes"}, name
        assert st["episodes"] == 8 and 0 <= st["successes"] <= 8
        assert st["mean"] == pytest.approx(100.0 * st["successes"] / 8)
        assert st["std"] == 0.0 and st["per_seed"] == [st["mean"]]
        lo, hi = st["ci95"]
        assert 0.0 <= lo <= st["mean"] <= hi <= 100.0 and hi - lo > 20.0  # 8 episodes: a wide interval
    # Stages are latched in order: a later stage never succeeds more often than an earlier one.
    s = [table["stages"][n]["successes"] for n in ("Touch", "Lift", "Transfer")]
    assert s[0] >= s[1] >= s[2]
    assert r["table"] == table

    md = (out / "eval.md").read_text()
    assert "Touch" in md and "95% CI" in md
    png = out / "success.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    import imageio.v3 as iio

    from wavelet_jax.evaluation.report import ffmpeg_fork_allowed

    assert len(saved["videos"]) == 2
    for v in saved["videos"]:
        with ffmpeg_fork_allowed():  # the decoder is an ffmpeg child too
            frames = iio.imread(v["path"], index=None)  # decodes the whole MP4
        assert frames.shape == (EPISODE_LENGTH, 64, 64, 3), frames.shape
        assert v["frames"] == EPISODE_LENGTH
        assert frames.std() > 1.0  # a scene, not a blank picture

    # bench/learned_results.py gathers this run and evaluation into the JSON a results table cites.
    from bench import learned_results
    from wavelet_jax.models.common import count_params
    from wavelet_jax.checkpoint import load_policy

    g = learned_results.gather({"wp": str(smoke_workdir)}, evals={"wp": str(out)}, notes={"wp": "smoke"})
    run = g["runs"]["wp"]
    assert g["task"] == "transfer_cube" and g["dataset"]["image"] == [64, 64]
    assert run["params"] == count_params(load_policy(smoke_workdir, "latest").variables["params"])
    assert run["train_steps"] == 4 and list(run["val_l1"]) == ["4"] and len(run["val_l1"]["4"]) == 1
    assert run["eval"]["table"] == table and run["note"] == "smoke" and run["train_wall_s"] > 0
    with pytest.raises(learned_results.GatherError, match="match no --run"):
        learned_results.gather({"wp": str(smoke_workdir)}, notes={"act": "x"})
    with pytest.raises(learned_results.GatherError, match=f"{tmp_path / 'nowhere' / 'config.json'}: missing"):
        learned_results.gather({"wp": str(tmp_path / "nowhere")})


# --------------------------------------------------------------------------------------------------
# b. The background encoder runs once per episode.


def _sub_jaxprs(eqn):
    for v in eqn.params.values():
        for x in v if isinstance(v, (tuple, list)) else (v,):
            if hasattr(x, "eqns"):
                yield x
            elif hasattr(getattr(x, "jaxpr", None), "eqns"):
                yield x.jaxpr


def grouped_convs(jaxpr, time_scan_lengths) -> dict:
    """Counts grouped convolutions (feature_group_count > 1: EfficientNet's depthwise layers; the
    ResNet18 trunk has none) inside and outside the rollout's time loop, i.e. the scans at the top
    of the rollout (not nested in another scan) whose length is in ``time_scan_lengths``."""
    counts = {"inside": 0, "outside": 0, "time_scans": 0}

    def walk(jx, inside, in_scan):
        for eqn in jx.eqns:
            name = eqn.primitive.name
            if name == "conv_general_dilated" and eqn.params["feature_group_count"] > 1:
                counts["inside" if inside else "outside"] += 1
            is_scan = name == "scan"
            is_time = is_scan and not in_scan and eqn.params["length"] in time_scan_lengths
            counts["time_scans"] += int(is_time)
            for sub in _sub_jaxprs(eqn):
                walk(sub, inside or is_time, in_scan or is_scan)

    walk(jaxpr.jaxpr, False, False)
    return counts


class _MemoryEveryStep(harness.PolicyController):
    """A controller that recomputes the World Prior Memory at every query (what the harness must not do)."""

    def start(self, variables, states):
        return None

    def query(self, variables, memory, states, t):
        return super().query(variables, super().start(variables, states), states, t)


@pytest.mark.parametrize("mode", ["ensemble", "chunk"])
def test_background_encoder_runs_once_per_episode(smoke_workdir, mode):
    import envs
    from wavelet_jax.checkpoint import load_policy

    pol = load_policy(smoke_workdir, "latest")
    cfg = pol.config
    env = envs.make(cfg.task, image_size=tuple(cfg.image_size), cameras=tuple(cfg.cameras))
    T, n_exec = 7, 2
    execution = harness.Execution(mode, chunk_steps=n_exec)
    lengths = {T} if mode == "ensemble" else {-(-T // n_exec)}
    keys = harness.episode_keys(0, 2)
    variables = pol.seed_variables(0)

    def counts(controller_cls):
        ctrl = controller_cls(pol.pdef, pol.stats, tuple(cfg.cameras))
        rollout = harness.make_rollout(env, ctrl, execution, num_steps=T)
        return grouped_convs(jax.make_jaxpr(rollout)(variables, keys), lengths)

    good = counts(harness.PolicyController)
    assert good["time_scans"] == 1, good
    assert good["outside"] > 0, good  # the EfficientNet runs, at reset
    assert good["inside"] == 0, good  # and never inside the per-step body
    if mode == "ensemble":  # the same check catches an encoder inside the loop
        bad = counts(_MemoryEveryStep)
        assert bad["time_scans"] == 1 and bad["inside"] > 0, bad


# --------------------------------------------------------------------------------------------------
# c. Bad input: a clear error before any work.


def _copy_workdir(src: Path, dst: Path, edit=None) -> Path:
    shutil.copytree(src, dst)
    if edit is not None:
        path = dst / "config.json"
        meta = json.loads(path.read_text())
        edit(meta["config"])
        path.write_text(json.dumps(meta))
    return dst


@pytest.fixture
def no_rollout(monkeypatch):
    """Fails the test if evaluation gets as far as building a rollout."""

    def boom(*a, **k):
        raise AssertionError("evaluation started work despite bad input")

    monkeypatch.setattr("wavelet_jax.evaluation.evaluate.make_rollout", boom)


def test_bad_input_errors(smoke_workdir, tmp_path, no_rollout):
    wd = smoke_workdir

    def err(**kw):
        kw = dict(dict(episodes=2, progress=False, out=tmp_path / "never"), **kw)
        with pytest.raises(EvaluationError) as e:
            evaluate_workdir(kw.pop("workdir", wd), **kw)
        assert not (tmp_path / "never").exists()
        return str(e.value)

    # A workdir without checkpoints (config.json only), and a directory that is no workdir.
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(wd / "config.json", bare / "config.json")
    assert "no checkpoints" in err(workdir=bare, checkpoint="latest") and str(bare) in err(workdir=bare, checkpoint="latest")
    assert "no best checkpoint" in err(workdir=bare)
    assert "no config.json" in err(workdir=tmp_path / "missing")
    assert "step 99" in err(checkpoint=99) and "[4]" in err(checkpoint=99)

    # A checkpoint of another task or camera set than its workdir's config.json says.
    other_task = _copy_workdir(wd, tmp_path / "other_task", lambda c: c.update(task="insertion"))
    msg = err(workdir=other_task, checkpoint="latest")
    assert "transfer_cube" in msg and "insertion" in msg and str(other_task / "checkpoints" / "4") in msg
    msg = err(workdir=other_task, checkpoint="best")
    assert "transfer_cube" in msg and str(other_task / "best") in msg
    other_cams = _copy_workdir(wd, tmp_path / "other_cams", lambda c: c.update(cameras=["top", "left_wrist"]))
    msg = err(workdir=other_cams, checkpoint="latest")
    assert "cameras" in msg and "left_wrist" in msg and "checkpoints" in msg
    # Asking for another task or camera set than the workdir's.
    msg = err(task="insertion")
    assert "transfer_cube" in msg and "insertion" in msg and str(wd) in msg
    msg = err(cameras=["left_wrist"])
    assert "left_wrist" in msg and "top" in msg
    bogus = _copy_workdir(wd, tmp_path / "bogus_task", lambda c: c.update(task="juggling"))
    assert "juggling" in err(workdir=bogus)

    # Table colour, occlusion ranges, seeds, episode counts.
    assert "'pink'" in err(table_color="pink") and "white" in err(table_color="pink")
    for bad in ("0.5:1.5", "-0.1:0.2", "0.2:0.1", "2", "0.1:abc", "0.1:0.2:0.3", "nan:0.1", (0.5, 2.0), (0.1,)):
        msg = err(wpm_occlusion=bad)
        assert "--wpm_occlusion" in msg and str(bad if isinstance(bad, str) else tuple(bad)) in msg, msg
    assert "seed index 3" in err(seeds="0,3")
    assert "'a,b'" in err(seeds="a,b")
    assert "--episodes" in err(episodes=0)
    assert "--video" in err(video=-1)
    for bad in ("chunk:0", "chunk:x", "ensemble:-1", "nearest"):
        assert f"--execution {bad!r}" in err(execution=bad)
    msg = err(physics_impl="mjwarp")
    assert "--physics_impl" in msg and "'mjwarp'" in msg and "'warp'" in msg


def test_execution_override_reaches_the_rollout(smoke_workdir, monkeypatch):
    """``execution="chunk:1"`` replaces the run config's ensembling in the rollout, is recorded in
    eval.json and writes next to, not over, the default evaluation."""
    import numpy as np

    from wavelet_jax.evaluation import evaluate as ev

    seen = []

    def fake_rollout(env, ctrl, execution, video_episodes=0):
        seen.append(execution)
        return "rollout"

    def fake_episodes(rollout, variables, episodes, bs, eval_seed, progress=None):
        assert rollout == "rollout"
        return {"stages": np.array([[True, True, False]] * episodes)}

    monkeypatch.setattr(ev, "make_rollout", fake_rollout)
    monkeypatch.setattr(ev, "run_episodes", fake_episodes)
    r = evaluate_workdir(smoke_workdir, episodes=2, checkpoint="latest", progress=False, execution="chunk:1")
    assert seen == [harness.Execution(mode="chunk", chunk_steps=1)]
    out = smoke_workdir / "eval" / "latest_chunk1"
    saved = json.loads((out / "eval.json").read_text())
    assert saved["execution"] == {"mode": "chunk", "k": 0.01, "chunk_steps": 1}
    assert r["table"]["stages"]["Lift"]["mean"] == 100.0 and r["table"]["stages"]["Transfer"]["mean"] == 0.0
    evaluate_workdir(smoke_workdir, episodes=2, checkpoint="latest", progress=False)  # the config's own
    assert seen[-1] == harness.Execution(mode="ensemble", k=0.01)


def test_in_training_rollouts_compiled_ahead_serve_the_final_evaluation(tmp_path):
    # With compile_ahead on, the eval.every rollouts run the program compiled in the ahead thread (the
    # jitted rollout never compiles), and evaluate_workdir handed that evaluator (bench.reproduce's final
    # evaluation) plays the same test episodes with it: the rates of the run's last eval row, and the
    # table of an evaluation that builds and compiles its own rollout.
    from tests.eval.conftest import smoke_config
    from tests.train.common import write_dataset
    from wavelet_jax.train import train_and_evaluate

    cfg = smoke_config(write_dataset(tmp_path / "data"))
    cfg.compile_ahead = "on"
    cfg.eval.every, cfg.eval.episodes, cfg.eval.batch_size = 4, 4, 2
    evaluators = []

    def make_evaluator(config, pdef, stats):
        evaluators.append(harness.TrainingEvaluator(config, pdef, stats))
        return evaluators[-1]

    wd = tmp_path / "run"
    timing = train_and_evaluate(cfg, wd, make_evaluator=make_evaluator)["timing_s"]
    assert len(evaluators) == 1 and timing["ahead_eval_compile_s"] > 0 and "ahead_eval_wait_s" in timing
    ev = evaluators[0]
    assert ev.program is not None and ev.rollout._cache_size() == 0
    row = [json.loads(line) for line in (wd / "metrics.jsonl").read_text().splitlines()][-1]
    assert row["split"] == "eval" and row["step"] == 4
    reused = evaluate_workdir(wd, episodes=4, batch_size=2, evaluator=ev, progress=False, out=tmp_path / "e1")
    assert ev.program is not None and ev.rollout._cache_size() == 0  # the loaded checkpoint fits the program
    for name, st in reused["table"]["stages"].items():
        assert st["per_seed"] == row[f"success_{name}"], name
    own = evaluate_workdir(wd, episodes=4, batch_size=2, progress=False, out=tmp_path / "e2")
    assert own["table"] == reused["table"]
    # Without compiling ahead (the CPU's default) an evaluator compiles its program at its first call,
    # for the arguments' shapes: a checkpoint's host arrays, then slices of device arrays, share it.
    from wavelet_jax.checkpoint import load_policy

    pol = load_policy(wd, "best")
    fresh = harness.TrainingEvaluator(cfg, pol.pdef, pol.stats)
    assert evaluate_workdir(wd, episodes=4, batch_size=2, evaluator=fresh, progress=False,
                            out=tmp_path / "e3")["table"] == reused["table"]
    program = fresh.program
    rates = fresh(jax.device_put(pol.variables))
    assert fresh.program is program and fresh.rollout._cache_size() == 0
    for name in reused["table"]["stages"]:
        np.testing.assert_array_equal(rates[f"success_{name}"], row[f"success_{name}"])
    # A command resuming the complete run compiles the rollout ahead once more and runs no step: the
    # final evaluation takes that program (its wait lands in the run's timing) and compiles nothing else.
    timing = train_and_evaluate(cfg, wd, make_evaluator=make_evaluator)["timing_s"]
    assert len(evaluators) == 2 and "ahead_eval_wait_s" not in timing
    again = evaluate_workdir(wd, episodes=4, batch_size=2, evaluator=evaluators[1], progress=False, out=tmp_path / "e4")
    assert "ahead_eval_wait_s" in timing and evaluators[1].rollout._cache_size() == 0
    assert again["table"] == reused["table"]
    with pytest.raises(EvaluationError, match="differ from the evaluator.s \\(4, 2, 10000\\)"):
        evaluate_workdir(wd, episodes=3, batch_size=2, evaluator=ev, progress=False)
    with pytest.raises(EvaluationError, match="records no videos"):
        evaluate_workdir(wd, episodes=4, batch_size=2, evaluator=ev, video=1, progress=False)


def test_parse_occlusion_accepts_good_ranges():
    assert parse_occlusion("0.06:0.10") == (0.06, 0.10)
    assert parse_occlusion("0.05") == (0.05, 0.05)
    assert parse_occlusion((0.0, 1.0)) == (0.0, 1.0)
    assert parse_occlusion(None) is None and parse_occlusion("") is None


def test_cli_reports_bad_input(smoke_workdir):
    cmd = [sys.executable, str(REPO / "evaluate.py"), "--workdir", str(smoke_workdir), "--table_color", "pink"]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=300,
                       env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert p.returncode == 2, p.stderr
    assert p.stderr.startswith("error: --table_color 'pink'") and len(p.stderr.strip().splitlines()) == 1


# --------------------------------------------------------------------------------------------------
# d. The scripted policy through the harness.


def test_scripted_through_harness_matches_recorder():
    """The harness runs the recorder's attempts 24..31 of stack_two_blocks (seed 0) with the
    scripted policy; the stages reached must be the recorder's, attempt by attempt, as measured by
    bench/scripted_success.py (attempt 27 reaches Stack only; the others all three stages)."""
    import envs
    from envs import scripted

    measured = json.loads((REPO / "bench" / "results" / "scripted_success_cpu.json").read_text())
    assert measured["settings"]["seed"] == 0
    rec = measured["tasks"]["stack_two_blocks"]
    first, n = 24, 8
    expected = np.ones((n, 3), bool)
    for f in rec["failures"]:
        if first <= f["attempt"] < first + n:
            expected[f["attempt"] - first] = np.asarray(f["stages"], bool)
    assert not expected.all()  # the window holds a recorded failure

    env = envs.make("stack_two_blocks", render=False)
    rollout = harness.make_rollout(env, scripted.ScriptedController(env), harness.Execution("chunk", chunk_steps=1))
    keys = envs.attempt_keys(0, first, n)
    res = harness.run_episodes(rollout, None, n, n, seed=0, keys=keys)
    np.testing.assert_array_equal(res["stages"], expected)


def test_reproduce_settings_and_bad_overrides(tmp_path, capsys):
    # bench/reproduce.py: its flags land in every run's config; a bad --set stops it before any work.
    import argparse

    from bench import reproduce

    args = argparse.Namespace(smoke=True, image=(48, 64), seeds=3, seed=5, dtype="bfloat16",
                              steps=100, episodes=4, out=str(tmp_path), record_batch=4, loader="device",
                              max_train_seconds=60.0, train_deadline=0.0, eval_episodes=7, eval_batch=100, eval_every=50,
                              set=["optim.lr=3e-4", "data.loader=grain"])
    for method, policy in (("wavelet", "wavelet"), ("act", "act")):
        c = reproduce.run_config("insertion", method, args)
        assert (c.policy, tuple(c.image_size), c.num_seeds, c.seed) == (policy, (48, 64), 3, 5)
        assert (c.model.dtype, c.num_steps, c.optim.lr, c.eval.batch_size) == ("bfloat16", 100, 3e-4, 7)
        assert c.data.loader == "grain"  # --set wins over the flags
        assert c.max_train_seconds == 60.0 and c.eval.every == 50
        assert c.data.dir == str(tmp_path / "data" / "insertion") and c.val_every <= 20
    # --train-until: each run's budget is what is left of the deadline when it starts
    args.train_deadline = 1000.0
    assert reproduce.train_budget(args, now=990.0) == 10.0 and reproduce.train_budget(args, now=900.0) == 60.0
    assert 0 < reproduce.train_budget(args, now=2000.0) < 0.01  # past it: stop at once (0 would be no limit)
    args.max_train_seconds = 0.0
    assert reproduce.train_budget(args, now=900.0) == 100.0
    with pytest.raises(SystemExit):
        reproduce.main(["--smoke", "--set", "dtype=bfloat16", "--out", str(tmp_path / "never")])
    assert "no field 'dtype'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        reproduce.main(["--smoke", "--train-until", "-5", "--out", str(tmp_path / "never")])
    assert "--train-until must be" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_reproduce_markdown_timing_table():
    # reproduce.md's timing table: the loop's parts (first step, validation, the rest), the setup's two
    # parts where the run recorded them, and the first evaluation seed apart from the others.
    from bench import reproduce

    timing = dict(data_s=0.0, setup_s=92.0, wait_s=272.0, first_step_s=150.0, first_validation_s=20.0,
                  validation_s=33.0, loop_s=710.0, finish_s=3.0)
    run = dict(seeds=3, steps=3712, stages={"Insert": dict(mean=31.7, std=11.9, per_seed=[48.0, 20.0, 27.0])},
               train_timing_s=timing, eval_seed_wall_time_s=[94.0, 7.0, 4.0])
    results = dict(machine={}, settings={}, tasks={"insertion": {"wavelet": run}}, wall_time_s={}, commands=[])
    assert "| insertion | wavelet | 92 | 272 | 150 | 33 | 527 | 3 | 94 | 11 |" in reproduce.markdown(results)
    timing.update(setup_state_s=60.4, setup_input_s=12.2)
    assert "| insertion | wavelet | 92 (60 / 12) | 272 | 150 | 33 | 527 | 3 | 94 | 11 |" in reproduce.markdown(results)
    timing.update(ahead_train_compile_s=141.6, ahead_train_wait_s=80.0)
    row = "| insertion | wavelet | 92 (60 / 12) | 272 | 150 (compiled ahead in 142) | 33 | 527 | 3 | 94 | 11 |"
    assert row in reproduce.markdown(results)


def test_reproduce_jobs_merge_results_and_report_failures(tmp_path, capsys):
    # bench/reproduce.py --jobs: each phase runs in its own process; a run of a policy whose first
    # run has not finished its first step waits before its own (the compile gate): started early
    # into a free slot, it is told which file to wait for; a first run that ends without its first
    # step opens the gate too; finished parts are merged as they arrive; a failing child is named
    # with the end of its log, and the others still finish.
    from bench import reproduce

    child = (
        "import json, os, sys, time\n"
        "spec = json.load(open(sys.argv[1]))\n"
        "early = spec['wait_for'] is not None\n"
        "while early and not os.path.exists(spec['wait_for']): time.sleep(0.05)\n"
        "if spec['name'] == 'insertion_act':\n"
        "    print('boom: no demonstrations'); sys.exit(3)\n"
        "saw = os.path.exists(spec['ready'].replace('insertion_', 'transfer_cube_'))\n"
        "if spec['name'] == 'transfer_cube_wavelet':  # transfer_cube_act never writes its own\n"
        "    time.sleep(0.5); open(spec['ready'], 'w').write('1.0')\n"
        "if spec['task'] == 'transfer_cube': time.sleep(1.0)\n"
        "part = {'task': spec['task'], 'method': spec['method'], 'train_s': 2.0, 'eval_s': 1.0,\n"
        "        'entry': {'stages': {'A': {'mean': 50.0, 'std': 0.0}}, 'saw_first_ready': saw, 'early': early}}\n"
        "json.dump(part, open(spec['part'], 'w'))\n"
    )

    def launch(spec_file, log):
        return subprocess.Popen([sys.executable, "-c", child, str(spec_file)], stdout=log, stderr=subprocess.STDOUT)

    specs = [dict(name=f"{t}_{m}", phase="run", task=t, method=m, group=m, args={})
             for t in ("transfer_cube", "insertion") for m in ("wavelet", "act")]
    results = {"tasks": {}, "wall_time_s": {}, "scripted_success_rate": {}}
    done = []
    failed = reproduce.run_jobs(specs, 3, tmp_path, lambda part: (done.append(part), reproduce.merge_part(results, part)),
                                launch=launch)
    assert failed == ["insertion_act"]
    assert sorted(f"{d['task']}_{d['method']}" for d in done) == ["insertion_wavelet", "transfer_cube_act",
                                                                   "transfer_cube_wavelet"]
    assert results["tasks"]["transfer_cube"]["act"]["stages"]["A"]["mean"] == 50.0
    assert results["tasks"]["insertion"]["wavelet"]["saw_first_ready"] is True  # went on after the gate opened
    assert results["tasks"]["insertion"]["wavelet"]["early"] is True  # the third slot was free: set up early
    assert results["tasks"]["transfer_cube"]["wavelet"]["saw_first_ready"] is False
    assert results["tasks"]["transfer_cube"]["wavelet"]["early"] is False
    assert (tmp_path / "parts" / "transfer_cube_act.ready").read_text() == "ended\n"  # written for it
    assert results["wall_time_s"]["insertion"] == {"train_wavelet": 2.0, "eval_wavelet": 1.0}
    out = capsys.readouterr().out
    assert "insertion_act FAILED (exit code 3)" in out and "boom: no demonstrations" in out
    assert ("started insertion_wavelet" in out
            and "it sets up, then waits for transfer_cube_wavelet's first train step" in out)
    assert "boom" in (tmp_path / "logs" / "insertion_act.log").read_text()
    # recordings merge into the per-task times; a second recording adds to the first
    for s in (3.0, 4.0):
        reproduce.merge_part(results, {"task": "insertion", "record_s": s, "success_rate": 1.0})
    assert results["wall_time_s"]["insertion"]["record"] == 7.0 and results["scripted_success_rate"]["insertion"] == 1.0
    # each child gets its share of the accelerator's memory, unless the caller chose
    env = reproduce.child_env({"PATH": "/bin"}, 4)
    assert env["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.225" and env["PATH"] == "/bin"
    assert reproduce.child_env({"XLA_PYTHON_CLIENT_MEM_FRACTION": "0.1"}, 4)["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.1"
    assert "XLA_PYTHON_CLIENT_MEM_FRACTION" not in reproduce.child_env({"XLA_PYTHON_CLIENT_PREALLOCATE": "false"}, 4)
    with pytest.raises(SystemExit):
        reproduce.main(["--jobs", "0", "--out", str(tmp_path / "never")])
    assert "--jobs must be >= 1, got 0" in capsys.readouterr().err


def test_missing_video_encoder_keeps_the_table(tmp_path, monkeypatch):
    # A machine without an H.264 encoder: eval.json and eval.md are written, the videos are skipped
    # with a warning and the reason, and no half-written MP4 is left behind.
    from wavelet_jax.evaluation import evaluate as ev
    from wavelet_jax.evaluation import report

    def no_encoder(path, *a, **k):
        Path(path).write_bytes(b"partial")
        raise ImportError("imageio-ffmpeg is not installed")

    monkeypatch.setattr(report, "write_video", no_encoder)
    table = report.stage_table([np.array([[True, False, False], [True, True, True]])], ["A", "B", "C"])
    frames = np.zeros((3, 2, 1, 8, 8, 3), np.uint8)
    curves = np.zeros((3, 2, 3), bool)
    with pytest.warns(UserWarning, match="videos not written"):
        res = ev.write_outputs(tmp_path / "out", "t", table, {}, frames, curves, ["A", "B", "C"])
    assert res["videos"] == [] and "imageio-ffmpeg" in res["video_error"]
    saved = json.loads((tmp_path / "out" / "eval.json").read_text())
    assert saved["table"] == json.loads(json.dumps(table)) and "video_error" in saved
    assert not list((tmp_path / "out" / "videos").glob("*.mp4"))


def test_scripted_eval_json_names_its_table_colour(tmp_path):
    """``evaluate.py --policy scripted --table_color C`` records C in eval.json (physics only, 2 steps)."""
    from wavelet_jax.evaluation.evaluate import evaluate_scripted

    evaluate_scripted("transfer_cube", episodes=1, cameras=(), table_color="black", episode_length=2,
                      out=tmp_path / "eval", progress=False)
    assert json.loads((tmp_path / "eval" / "eval.json").read_text())["table_color"] == "black"


def test_seed_interval_is_students_t_over_the_seeds():
    from wavelet_jax.evaluation.report import seed_interval, stage_table

    # Three seeds: t(2) = 4.303; mean 51.33, sample std 16.50.
    lo, hi = seed_interval([65.0, 56.0, 33.0])
    assert (round(lo, 1), round(hi, 1)) == (10.3, 92.3)
    assert seed_interval([80.0, 16.0, 84.0]) == (0.0, 100.0)  # clipped to the possible rates
    assert seed_interval([50.0]) is None
    # 31 seeds: past the table, t(30) = 2.042 (the expansion within 0.3%).
    rates = [float(x) for x in np.random.default_rng(0).uniform(0, 100, 31)]
    half = (seed_interval(rates)[1] - seed_interval(rates)[0]) / 2
    assert half == pytest.approx(2.042 * np.std(rates, ddof=1) / np.sqrt(31), rel=3e-3)
    table = stage_table([np.array([[1, 1, 0]] * 2), np.array([[1, 0, 0]] * 2)], ["a", "b", "c"])
    assert table["stages"]["a"]["ci95_seeds"] == [100.0, 100.0] and table["stages"]["b"]["ci95_seeds"][0] == 0.0
