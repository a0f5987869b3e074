"""The settings of `bench run --executor` (a module of their own: the engines' modules and the
package both read them)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from benchmark.errors import BenchError

EXECUTORS = ("local", "ray", "slurm")
SUBMITIT_CLUSTERS = ("slurm", "local")
"""submitit's executors --slurm-cluster may name: a real Slurm, or submitit's local stand-in
(one process per array task on this machine, with the same requeue on timeout)."""


@dataclass(frozen=True)
class ExecutorOptions:
    """The command line's --executor settings (picklable: they travel with nothing but the
    driver; the units get their own job)."""

    name: str = "local"
    ray_address: str | None = None
    max_retries: int = 3
    slurm_partition: str | None = None
    slurm_time_min: int = 60
    slurm_parallelism: int = 16
    slurm_cluster: str = "slurm"
    shared_dir: Path | None = None


def missing_engine(executor: str, module: str, extra: str) -> BenchError:
    """The one line for an engine that is not installed: what to install."""
    return BenchError(f"--executor {executor} needs {module}, which is not installed here: "
                      f"pip install 'skill-bench[{extra}]' (or pip install {module.lower()})")
