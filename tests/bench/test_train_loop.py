"""bench.train_throughput --loop: train.py's whole loop on a dataset, timed from the run's own records."""

from __future__ import annotations

import json
import tempfile

from tests.train.common import write_dataset


def test_the_loop_mode_reports_the_runs_first_step_and_rates(tmp_path, monkeypatch, capsys):
    # A tiny run of 20 steps on two synthetic episodes (one trains, one validates), no step rows:
    # the loop's rates come from metrics.jsonl, its times from summary.json, and its temporary
    # workdir is gone afterwards while the given dataset stays.
    from bench import train_throughput

    data = write_dataset(tmp_path / "data", lengths=(24, 28))
    out, tmp = tmp_path / "tt.json", tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    assert train_throughput.main(["--tiny", "--image", "64x64", "--batch", "4", "--dtypes=", "--seeds=",
                                  "--seed-dtype", "float32", "--loop", "--loop-steps", "20", "--loop-episodes", "2",
                                  "--loop-data", str(data), "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["dtypes"] == {} and result["seeds"] == {}
    loop = result["loop"]
    assert loop["steps"] == 20 and loop["seeds"] == 1 and loop["task"] == "insertion"
    assert loop["steps_per_s"] > 0 and loop["samples_per_s"] == 4 * loop["steps_per_s"]
    assert loop["loop_steps_per_s"] > 0 and loop["loop_samples_per_s"] == 4 * loop["loop_steps_per_s"]
    # Nothing recorded; the times nest: the benchmark's start > the call > the first step (compile included).
    assert loop["record_s"] < 5
    assert loop["start_to_first_step_s"] >= loop["call_to_first_step_s"] >= loop["first_step_s"] > 0
    assert loop["call_to_first_step_s"] < loop["first_step_s"] + loop["timing_s"]["setup_s"] + 5
    # The smoke config validates and checkpoints every 100 steps: once each, at the last step.
    assert loop["validations"] == 1 and loop["checkpoints"] == 1
    assert loop["validation_s"] > 0 and loop["checkpoint_and_other_s"] is not None
    assert loop["timing_s"]["loop_s"] > loop["first_step_s"] + loop["validation_s"]
    assert "loop insertion 20 steps" in capsys.readouterr().out
    assert sorted(p.name for p in data.glob("*.hdf5")) == ["episode_0.hdf5", "episode_1.hdf5"]
    assert not [p for p in tmp.iterdir() if p.name.startswith("train_loop_")]
