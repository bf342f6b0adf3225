"""Lets the env tests import their helpers (tests run with --import-mode=importlib); shares one
compiled harness per task across the env test modules."""

import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))

import env_harness  # noqa: E402


@pytest.fixture(scope="session")
def harness():
    """harness(task) -> env_harness.Harness, built (and compiled) once per task per session."""
    cache = {}

    def get(task: str) -> env_harness.Harness:
        if task not in cache:
            cache[task] = env_harness.Harness(task)
        return cache[task]

    return get
