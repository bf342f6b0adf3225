"""The four simulated tasks of the paper, by name."""

from envs.tasks.base import Task
from envs.tasks.insertion import Insertion
from envs.tasks.stack_two_blocks import StackTwoBlocks
from envs.tasks.transfer_cube import TransferCube
from envs.tasks.transfer_plus import TransferPlus

_TASKS = {t.name: t for t in (TransferCube, Insertion, TransferPlus, StackTwoBlocks)}
TASKS = tuple(_TASKS)


def get_task(name: str) -> Task:
    """A fresh task object for `name` (one of TASKS)."""
    if name not in _TASKS:
        raise ValueError(f"unknown task {name!r}; expected one of {TASKS}")
    return _TASKS[name]()
