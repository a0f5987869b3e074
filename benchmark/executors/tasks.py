"""Tasks handed to an engine one at a time and collected as they end: how `bench study
--executor` runs its trials (a trial is asked of Optuna only when the engine has a slot free, so
the sampler has seen every trial that ended before it). `bench run` hands its units over all
at once instead (the executors' ``run``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol


@dataclass(frozen=True)
class Ended:
    """A task that ended: what it returned, or the one line of why it failed."""

    tag: Any
    """what the submitter named the task by (``TaskPool.submit``)"""
    result: Any = None
    error: str | None = None
    where: str = ""
    """the engine's name for the task (a Slurm job id), for the driver's line"""


class TaskPool(Protocol):
    """An engine's slots for tasks of one kind (their CPUs and GPUs), open until ``close``."""

    capacity: int
    """tasks the engine runs at once (more wait in its queue)"""

    def submit(self, function: Callable[[Any], Any], argument: Any, tag: Any,
               name: str) -> None:
        """Run ``function(argument)`` where the engine places it (``name``: its log's name)."""

    def wait(self) -> list[Ended]:
        """Block until at least one submitted task has ended; those that have."""

    def close(self, cancel: bool = False) -> None:
        """Done with the pool (``cancel``: end the tasks still running, as a driver that is
        interrupted does)."""


class PoolExecutor(Protocol):
    """An engine's executor that also hands out task pools (Ray's, Slurm's)."""

    name: str

    def pool(self, threads: int, gpus: int, work_dir: Path, parent_id: str) -> TaskPool:
        """A pool of tasks of ``threads`` CPUs and ``gpus`` GPUs each, checked placeable;
        their logs go where the engine puts a `bench run`'s: under ``work_dir`` (a folder
        every node sees), named for the parent run ``parent_id``."""
