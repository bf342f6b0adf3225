"""bench.common.timing_turn: benchmark processes sharing one accelerator time one at a time."""

import threading
import time

import pytest

from bench.common import TIMING_LOCK_ENV, timing_turn


def test_timing_turn_waits_for_the_holder(tmp_path, monkeypatch):
    monkeypatch.setenv(TIMING_LOCK_ENV, str(tmp_path / "turn.lock"))
    held, log = threading.Event(), []

    def holder():
        with timing_turn():
            held.set()
            time.sleep(0.5)
            log.append("holder done")

    t = threading.Thread(target=holder)
    t.start()
    held.wait(5)
    with timing_turn() as turn:  # flock is per open file, so a second open in this process waits too
        log.append("second in")
    t.join()
    assert log == ["holder done", "second in"]
    assert turn["wait_s"] > 0.3


def test_timing_turn_is_free_without_the_variable(monkeypatch):
    monkeypatch.delenv(TIMING_LOCK_ENV, raising=False)
    ran = []
    with timing_turn() as turn:
        with timing_turn() as inner:  # no lock at all: nesting cannot deadlock
            ran.append("inner")
    assert ran == ["inner"]
    assert turn["wait_s"] == 0 and inner["wait_s"] == 0


def test_timing_turn_names_a_lock_file_it_cannot_open(tmp_path, monkeypatch):
    bad = tmp_path / "no_such_dir" / "turn.lock"
    monkeypatch.setenv(TIMING_LOCK_ENV, str(bad))
    ran = []
    with pytest.raises(SystemExit, match="BENCH_TIMING_LOCK=.*no_such_dir.*cannot open"):
        with timing_turn():
            ran.append("body")
    assert ran == []  # stopped before the timed body: nothing was timed unlocked


def test_start_barrier_waits_for_the_others_once(tmp_path, monkeypatch, capsys):
    from bench import common

    ready = tmp_path / "ready"
    monkeypatch.setattr(common, "_ready_said", False)
    monkeypatch.setenv(common.READY_DIR_ENV, str(ready))
    monkeypatch.setenv(common.READY_COUNT_ENV, "2")
    monkeypatch.setenv(common.READY_TIMEOUT_ENV, "0.6")
    with timing_turn() as turn:  # the other process never comes: timed anyway after the timeout
        pass
    assert turn["ready_wait_s"] >= 0.5
    assert "1 of 2 processes ready" in capsys.readouterr().out
    with timing_turn() as again:  # once per process
        pass
    assert again["ready_wait_s"] == 0.0
    monkeypatch.setattr(common, "_ready_said", False)
    (ready / "ready.99999").touch()  # the other one is there now: no wait
    with timing_turn() as third:
        pass
    assert third["ready_wait_s"] < 0.5


def test_a_process_that_exits_before_timing_releases_the_barrier(tmp_path):
    # A row that fails while compiling exits without timing: its exit still counts as ready, so
    # the row beside it is timed at once instead of after the barrier's timeout.
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=str(repo), BENCH_READY_DIR=str(tmp_path / "ready"), BENCH_READY_COUNT="2",
               BENCH_READY_TIMEOUT="60")
    failed = subprocess.run([sys.executable, "-c", "import bench.common; raise SystemExit('compile failed')"],
                            env=env, capture_output=True, text=True)
    assert failed.returncode == 1 and "compile failed" in failed.stderr
    assert len(list((tmp_path / "ready").glob("ready.*.exited"))) == 1
    t0 = time.perf_counter()
    timed = subprocess.run([sys.executable, "-c", "from bench.common import timing_turn\n"
                            "with timing_turn() as t:\n    print(round(t['ready_wait_s'], 3))"],
                           env=env, capture_output=True, text=True)
    assert timed.returncode == 0, timed.stderr
    assert float(timed.stdout) < 5 and time.perf_counter() - t0 < 30
    after = subprocess.run([sys.executable, "-c", "from bench.common import timing_turn\n"
                            "with timing_turn():\n    pass"], env=env, capture_output=True, text=True)
    assert after.returncode == 0
    assert len(list((tmp_path / "ready").glob("ready.*.exited"))) == 1  # one that timed adds no exit marker
