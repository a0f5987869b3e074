"""Where `bench run` runs its units: `local` worker processes (the default), a Ray cluster, or a
Slurm job array through submitit.

The planner (runner.run_suite) makes the units and opens the suite's run; an executor then runs
each unit where its engine places it. The engines are optional installs, imported only when
asked for: `pip install 'skill-bench[ray]'` or `'skill-bench[slurm]'`. What guards what (the
engine's retries, our claim protocol, the checkpoints) is in docs/cluster.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

from benchmark import schema
from benchmark.cli_values import of_kind, output_folder
from benchmark.errors import BenchError
from benchmark.executors.options import EXECUTORS, SUBMITIT_CLUSTERS, ExecutorOptions

if TYPE_CHECKING:
    from benchmark.runner import Executor


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The --executor options of `bench run` and `bench study` (engines are imported only when
    one is used)."""
    group = parser.add_argument_group("executor (where the units or trials run; "
                                      "docs/cluster.md)")
    group.add_argument("--executor", choices=EXECUTORS, default="local",
                       help="local: worker processes here (default); ray: one Ray task per "
                            "unit or trial; slurm: Slurm jobs through submitit")
    group.add_argument("--ray-address",
                       help="a running Ray cluster (HOST:PORT, ray://HOST:PORT or auto); "
                            "default: start one on this machine for the run")
    group.add_argument("--max-retries", type=of_kind("--max-retries", schema.Retries),
                       help="times a unit or trial is retried (Ray: its task; Slurm: requeued "
                            "after a timeout or preemption), default 3")
    group.add_argument("--slurm-partition", help="Slurm partition (default: Slurm's own)")
    group.add_argument("--slurm-time", type=of_kind("--slurm-time", schema.TaskMinutes),
                       help="time limit of each Slurm task, minutes (default 60)")
    group.add_argument("--slurm-parallelism",
                       type=of_kind("--slurm-parallelism", schema.ParallelTasks),
                       help="Slurm tasks running at once (default 16)")
    group.add_argument("--slurm-cluster", choices=SUBMITIT_CLUSTERS,
                       help="slurm (default), or local: the same jobs in processes on this "
                            "machine through submitit's local executor")
    group.add_argument("--shared-dir", type=output_folder,
                       help="a folder every node sees (datasets, and the units' checkpoints, "
                            "so a unit retried on another node resumes); default --work-dir")


def options_from(args: argparse.Namespace) -> ExecutorOptions:
    """The options of a parsed `bench run` or `bench study` command line (--workers: None
    when not given)."""
    if args.executor != "local" and getattr(args, "workers", None) is not None:
        raise BenchError(f"--workers is for --executor local; with --executor {args.executor} "
                         "the engine decides how many run at once (Ray: the cluster's "
                         "CPUs; Slurm: --slurm-parallelism)")
    _check_engine_flags(args)  # first: a --shared-dir given to local is foreign, not misplaced
    work_dir(args)  # a --shared-dir that cannot be the work folder: refused before Ray starts
    defaults = ExecutorOptions()
    return ExecutorOptions(
        args.executor, args.ray_address,
        _given(args.max_retries, defaults.max_retries), args.slurm_partition,
        _given(args.slurm_time, defaults.slurm_time_min),
        _given(args.slurm_parallelism, defaults.slurm_parallelism),
        _given(args.slurm_cluster, defaults.slurm_cluster), args.shared_dir)


T = TypeVar("T")


def _given(value: T | None, default: T) -> T:
    return default if value is None else value


# The executors each engine flag is for. Every one defaults to None on the command line (its
# default is filled in by options_from), so a flag given is told from one left out.
ENGINE_FLAGS = {"--ray-address": ("ray",), "--max-retries": ("ray", "slurm"),
                "--slurm-partition": ("slurm",), "--slurm-time": ("slurm",),
                "--slurm-parallelism": ("slurm",), "--slurm-cluster": ("slurm",),
                "--shared-dir": ("ray", "slurm")}


def _check_engine_flags(args: argparse.Namespace) -> None:
    """An engine's flag given for another executor is refused, not ignored."""
    _refuse_foreign_flags(args.executor, {flag: getattr(args, flag[2:].replace("-", "_"))
                                          for flag in ENGINE_FLAGS})


def _refuse_foreign_flags(executor: str, given: dict[str, object]) -> None:
    """The ENGINE_FLAGS check on values (None: not given), for a command line and for
    ExecutorOptions made in code alike."""
    for flag, value in given.items():
        if value is not None and executor not in ENGINE_FLAGS[flag]:
            raise BenchError(f"{flag} is for --executor {' or '.join(ENGINE_FLAGS[flag])}, "
                             f"not {executor}")


def work_dir(args: argparse.Namespace) -> Path:
    """The invocation's work folder: --shared-dir, where given (a folder every node sees: the
    planner builds the dataset and checks checkpoints where the units then read and write
    them), else --work-dir."""
    shared = args.shared_dir
    if shared is None:
        return args.work_dir
    if args.work_dir != Path(".bench") and args.work_dir != shared:
        raise BenchError(f"--work-dir {args.work_dir} and --shared-dir {shared}: give one (with "
                         "an engine, --shared-dir is the work folder)")
    return shared


def make_executor(options: ExecutorOptions) -> Executor | None:
    """The executor ``options`` name (a runner.Executor), its engine imported and checked
    (installed, reachable, its settings valid) before anything is written or submitted; None
    for `local`: the runner's own LocalExecutor (worker processes of --workers)."""
    if options.name not in EXECUTORS:
        raise BenchError(f"unknown executor {options.name!r}; allowed: {', '.join(EXECUTORS)}")
    _check_counts(options)
    # The options without a default (the others cannot be told from one left out here).
    _refuse_foreign_flags(options.name, {"--ray-address": options.ray_address,
                                         "--slurm-partition": options.slurm_partition,
                                         "--shared-dir": options.shared_dir})
    if options.name == "local":
        return None
    if options.name == "ray":
        from benchmark.executors.ray_engine import RayExecutor

        return RayExecutor.connect(options)
    from benchmark.executors.slurm_engine import SlurmExecutor

    return SlurmExecutor.prepare(options)


def _check_counts(options: ExecutorOptions) -> None:
    for flag, value, kind in (("--max-retries", options.max_retries, schema.Retries),
                              ("--slurm-time", options.slurm_time_min, schema.TaskMinutes),
                              ("--slurm-parallelism", options.slurm_parallelism,
                               schema.ParallelTasks)):
        schema.flag(flag, value, kind)
    if options.slurm_cluster not in SUBMITIT_CLUSTERS:
        raise BenchError(f"--slurm-cluster {options.slurm_cluster!r}; allowed: "
                         f"{', '.join(SUBMITIT_CLUSTERS)}")

