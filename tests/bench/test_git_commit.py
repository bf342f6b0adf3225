"""bench.common.git_commit: this checkout's commit, and None for a tree copied into another repository."""

from __future__ import annotations

import runpy
import shutil
import subprocess
from pathlib import Path

from bench.common import git_commit

ROOT = Path(__file__).resolve().parents[2]


def test_the_commit_of_this_checkout():
    want = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    assert git_commit() == want.stdout.strip()


def test_a_copied_tree_inside_another_repository_names_no_commit(tmp_path):
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q",
                    "--allow-empty", "-m", "outer"], check=True)
    copy = tmp_path / "copy" / "bench"
    copy.mkdir(parents=True)
    shutil.copy(ROOT / "bench" / "common.py", copy / "common.py")
    assert runpy.run_path(str(copy / "common.py"))["git_commit"]() is None
