"""The CPU cores a run may use, and how `bench run` splits them into workers and threads.

Cores are the CPUs this process may run on (its affinity mask), capped by a cgroup CPU quota
when one is set (a container given 2 CPUs of a 64-core host has 2 cores to use, not 64).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from benchmark import schema

CGROUP_ROOT = Path("/sys/fs/cgroup")


def _cgroup_quota(root: Path = CGROUP_ROOT) -> float | None:
    """CPUs' worth of the cgroup quota (v2 ``cpu.max``, else v1 ``cfs_quota_us``); None if
    unlimited or unreadable."""
    try:
        quota, period = (root / "cpu.max").read_text().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        pass
    try:
        quota_us = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        period_us = int((root / "cpu" / "cpu.cfs_period_us").read_text())
    except (OSError, ValueError):
        return None
    return quota_us / period_us if quota_us > 0 and period_us > 0 else None


def usable_cores(root: Path = CGROUP_ROOT) -> int:
    """The cores this process may use: its affinity, capped by the cgroup quota (rounded up:
    a 1.5-CPU quota runs two threads at 75 % each rather than one at 100 %)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    quota = _cgroup_quota(root)
    if quota is not None:
        cores = min(cores, max(1, math.ceil(quota)))
    return max(1, cores)


def env_threads(cores: int) -> int | None:
    """OMP_NUM_THREADS when it is set to a positive integer (capped at the cores): the user's
    own thread count, which an automatic choice keeps; None otherwise."""
    try:
        value = int(os.environ.get("OMP_NUM_THREADS", ""))
    except ValueError:
        return None
    return min(value, cores) if value >= 1 else None


@dataclass(frozen=True)
class Parallelism:
    workers: int
    threads: int
    cores: int
    chosen: bool
    """True when either number was picked here rather than given"""

    def describe(self) -> str:
        how = "chosen for" if self.chosen else "given, on"
        return (f"{self.workers} worker{'s' * (self.workers > 1)} x {self.threads} "
                f"thread{'s' * (self.threads > 1)} ({how} {self.cores} CPU "
                f"core{'s' * (self.cores > 1)})")


def check_counts(cores: int | None = None, **counts: int | None) -> int:
    """Each given count (``workers=``, ``threads=``; None: not given), named as its flag
    (--workers, --threads), at least 1 and at most the usable cores (more never runs faster:
    the extra processes or OpenMP threads only take turns on the same cores); returns the
    cores."""
    cores = usable_cores() if cores is None else cores
    for name, value in counts.items():
        if value is not None:
            schema.flag(f"--{name}", value, schema.cores_count(cores))
    return cores


def choose_parallelism(units: int, workers: int | None, threads: int | None,
                       cores: int | None = None) -> Parallelism:
    """Workers and threads for ``units`` units on ``cores`` cores; None means pick it: one
    process per unit as far as units and cores go (units are independent, and a process per
    core scales better than threads in one small-batch process), each on one thread.

    The thread count never follows the number of units left. A unit's metrics depend on its
    thread count (oneDNN splits its reductions by thread), so a unit resumed after a crash,
    rerun with --force or run alone with --agents must get the thread count it had among the
    others, or it would not repeat its numbers. Pass --threads to use more cores for fewer
    units."""
    cores = check_counts(cores, workers=workers, threads=threads)
    chosen = workers is None or threads is None
    if workers is None:
        workers = max(1, min(units, cores // (threads or 1)))
    if threads is None:
        threads = 1
    return Parallelism(workers, threads, cores, chosen)
