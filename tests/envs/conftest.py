"""Env test plumbing: helper imports (tests run with --import-mode=importlib) and one compiled
harness per task, shared by all env test modules.

Compiling MJX dominates these tests. Right after collection, the harnesses that the collected tests
need (module attribute HARNESS_TASKS) start compiling in two background threads, so the two cores
work on them while the main thread runs the tests that need no harness; XLA compiles without holding
the GIL.
"""

import os
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

sys.path.insert(0, os.path.dirname(__file__))

import env_harness  # noqa: E402

_POOL = None
_FUTURES = {}


def _submit(task):
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="env-harness")
    if task not in _FUTURES:
        _FUTURES[task] = _POOL.submit(env_harness.Harness, task)
    return _FUTURES[task]


def pytest_collection_modifyitems(session, config, items):
    needed = []
    for item in items:
        if "harness" in getattr(item, "fixturenames", ()):
            for task in getattr(item.module, "HARNESS_TASKS", ()):
                if task not in needed:
                    needed.append(task)
    for task in needed:
        _submit(task)


def pytest_sessionfinish(session, exitstatus):
    if _POOL is not None:
        _POOL.shutdown(wait=True, cancel_futures=True)


@pytest.fixture(scope="session")
def harness():
    """harness(task) -> env_harness.Harness, compiled once per task per session."""
    return lambda task: _submit(task).result()
