"""bench/solver_iterations.py: the solver's trips counted per env and per batch, on a tiny batch."""

import json

import pytest

from bench import solver_iterations


def test_counts_every_substep_of_every_env(tmp_path):
    out = tmp_path / "si.json"
    solver_iterations.main(["--tasks", "transfer_cube", "--batch", "3", "--calls", "2",
                            "--steps-per-call", "2", "--out", str(out)])
    (row,) = json.loads(out.read_text())["results"]
    substeps = row["control_steps"] * row["substeps_per_control_step"]
    assert row["control_steps"] == 4 and row["substeps_per_control_step"] == 10  # 20 Hz over 5 ms steps
    assert row["substeps_counted"] == substeps
    assert row["iterations"] == 6 and len(row["per_env_trips_histogram"]) == 7
    assert sum(row["per_env_trips_histogram"]) == 3 * substeps
    assert sum(row["per_batch_trips_histogram"]) == substeps
    # A batch makes as many trips as its slowest env, and the solver does iterate.
    assert row["per_batch_mean_trips"] >= row["per_env_mean_trips"] > 0
    assert row["fixed_over_while_iterations"] == pytest.approx(6 / row["per_batch_mean_trips"])


def test_bad_arguments_are_refused_by_name(tmp_path, capsys, monkeypatch):
    with pytest.raises(SystemExit):
        solver_iterations.main(["--tasks", "transfer_cub", "--out", str(tmp_path / "x.json")])
    assert "unknown task(s) ['transfer_cub']" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        solver_iterations.main(["--batch", "0", "--out", str(tmp_path / "x.json")])
    assert "--batch 0" in capsys.readouterr().err
    monkeypatch.setenv("WAVELET_JAX_SOLVER_LOOP", "fixed")
    with pytest.raises(SystemExit):
        solver_iterations.main(["--out", str(tmp_path / "x.json")])
    assert "WAVELET_JAX_SOLVER_LOOP=fixed would replace the counted loop" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()
