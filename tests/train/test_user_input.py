"""Bad input to train.py and evaluate.py is one line ``error: ...`` on stderr and exit code 2, with the
workdir and the dataset left as they were; a failed checkpoint write stops the run at its step; a
directory of episodes in ACT's own layout trains and is left byte-identical."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.train.common import REPO, tiny_config, write_dataset
from wavelet_jax.checkpoint import CheckpointError, load_policy
from wavelet_jax.data import episodes
from wavelet_jax.train import train_and_evaluate

# The run fields of tiny_config on the command line (config.json compares these).
TRAIN = ["configs/transfer_cube.py:smoke,batch_size=4,model.dropout=0.1", "--config.data.val_fraction=0.2",
         "--config.num_steps=4", "--config.val_every=2", "--config.checkpoint_every=2", "--config.progress=False"]


def _tree_hash(*dirs) -> str:
    h = hashlib.sha256()
    for d in dirs:
        for p in sorted(Path(d).rglob("*")) if Path(d).exists() else []:
            h.update(str(p.relative_to(d)).encode())
            h.update(p.read_bytes() if p.is_file() else b"dir")
    return h.hexdigest()


def _run(script, *args):
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, script, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(dataset, workdir) of a finished 4-step run (checkpoints 2 and 4)."""
    base = tmp_path_factory.mktemp("user_input")
    data = write_dataset(base / "data")
    wd = base / "run"
    train_and_evaluate(tiny_config(data, num_steps=4, val_every=2, checkpoint_every=2), wd)
    return data, wd


def _bad_episode(data: Path, where: Path, how: str) -> Path:
    shutil.copytree(data, where)
    path = where / "episode_2.hdf5"
    if how == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    else:
        with h5py.File(path, "r+") as f:
            action = f["action"][()]
            del f["action"]
            f["action"] = np.concatenate([action, action[:, :1]], 1)[:, :13] if how == "13-dim" else np.where(
                np.arange(len(action))[:, None] == 3, np.nan, action)
    return where


def test_bad_inputs_are_one_line_and_change_nothing(run, tmp_path):
    data, wd = run
    cases = {}  # name -> (script, args, workdir, dataset)

    def train(name, *extra, workdir=None, dataset=data):
        workdir = workdir or tmp_path / f"wd_{name}"
        cases[name] = ("train.py", ["--config", *TRAIN, f"--config.data.dir={dataset}", f"--workdir={workdir}", *extra],
                       workdir, dataset)

    train("unknown key", "--config.nonexistent=1")
    cases["unknown variant"] = ("train.py", ["--config", TRAIN[0] + ",nosuch", *TRAIN[1:], f"--config.data.dir={data}",
                                             f"--workdir={tmp_path / 'wd_variant'}"], tmp_path / "wd_variant", data)
    train("bad type", "--config.batch_size=abc")
    train("float for an int", "--config.num_steps=1.5")
    train("bad value", "--config.batch_size=-4")
    train("unknown task", "--config.task=juggling")
    train("more episodes than a foreign dataset holds", "--config.data.episodes=50")
    for how in ("truncated", "nan", "13-dim"):
        train(f"{how} episode", dataset=_bad_episode(data, tmp_path / f"data_{how}", how))
    other = shutil.copytree(wd, tmp_path / "other_run")
    train("another run's workdir", "--config.model.d_model=48", workdir=other)
    foreign = shutil.copytree(wd, tmp_path / "foreign")  # a checkpoint of another run (its batch size)
    meta_file = foreign / "checkpoints" / "4" / "meta" / "metadata"
    meta = json.loads(meta_file.read_text())
    meta["config"]["batch_size"] = 8
    meta_file.write_text(json.dumps(meta))
    shutil.rmtree(foreign / "checkpoints" / "2")
    train("foreign checkpoint", workdir=foreign)
    corrupt = shutil.copytree(wd, tmp_path / "corrupt")
    for f in (corrupt / "checkpoints").rglob("*"):
        if f.is_file() and "state" in str(f) and f.stat().st_size > 0:
            f.write_bytes(b"garbage")
    train("corrupt checkpoint", workdir=corrupt)
    no_config = shutil.copytree(wd, tmp_path / "no_config")
    (no_config / "config.json").unlink()
    train("missing config.json", workdir=no_config)
    (tmp_path / "empty").mkdir()
    cases["evaluate.py on an empty workdir"] = ("evaluate.py", ["--workdir", str(tmp_path / "empty")],
                                                tmp_path / "empty", data)
    assert len(cases) == 15

    before = {name: _tree_hash(c[2], c[3]) for name, c in cases.items()}
    with ThreadPoolExecutor(2) as pool:
        results = dict(zip(cases, pool.map(lambda c: _run(c[0], *c[1]), cases.values())))
    for name, r in results.items():
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), (name, r.returncode, r.stderr[-3000:])
        assert "; " in lines[0], (name, lines[0])  # what is wrong; what to do
        assert _tree_hash(cases[name][2], cases[name][3]) == before[name], f"{name}: workdir or dataset changed"
    assert "nonexistent" in results["unknown key"].stderr and "episode_2.hdf5" in results["nan episode"].stderr
    assert "batch_size" in results["foreign checkpoint"].stderr and "config.json" in results["missing config.json"].stderr
    # --debug shows the traceback.
    r = _run("train.py", *cases["unknown task"][1], "--debug")
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_a_failed_checkpoint_write_stops_the_run_at_its_step(run, tmp_path, monkeypatch):
    data, _ = run

    def full_disk(point, where):
        if point == "checkpoint_rename" and str(where).endswith("checkpoints/4"):
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(episodes, "at_boundary", full_disk)
    wd = tmp_path / "full"
    with pytest.raises(CheckpointError, match=r"latest checkpoint of step 4 failed .*No space left.*last good checkpoint at step 2"):
        train_and_evaluate(tiny_config(data, num_steps=6, val_every=2, checkpoint_every=2), wd)
    assert load_policy(wd, "latest").step == 2
    assert not [l for l in (wd / "metrics.jsonl").read_text().splitlines() if json.loads(l)["step"] > 4]


def test_a_dataset_in_acts_layout_trains_and_stays_byte_identical(run, tmp_path):
    act = tmp_path / "act"
    act.mkdir()
    # ACT's layout (sim=True, qpos, qvel, images, action; no background, no spawn), with the run's
    # episodes (its statistics, so its compiled programs).
    for path in episodes.list_episodes(run[0]):
        e = episodes.read_episode(path)
        with h5py.File(act / path.name, "w") as f:
            f.attrs["sim"] = True
            f["observations/qpos"], f["observations/qvel"], f["action"] = e.qpos, e.qvel, e.action
            f.create_dataset("observations/images/top", data=e.images["top"], chunks=(1, 64, 64, 3))
    before = _tree_hash(act)
    r = _run("train.py", "--config", *TRAIN, f"--config.data.dir={act}", f"--workdir={tmp_path / 'wd'}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert _tree_hash(act) == before and len(list(act.iterdir())) == 5  # nothing recorded or cached there
    assert json.loads((tmp_path / "wd" / "config.json").read_text())["config"]["data"]["episodes"] == 5
