"""`bench run --executor slurm`: the units as one Slurm job array through submitit (partition,
time limit, CPUs and GPUs per task, array parallelism), each array task requeued on preemption
or timeout and resuming from its unit's checkpoint.

``--slurm-cluster local`` runs the same array through submitit's local executor (one process per
task on this machine, with the same timeout signal and requeue): a dry run of a Slurm set-up, and
what the tests run where no Slurm is installed.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmark.errors import BenchError
from benchmark.executors.options import ExecutorOptions, missing_engine
from benchmark.executors.remote import (
    UnitOutcome,
    end_failed_units,
    run_one_unit,
    split_job,
    unit_gpus,
)
from benchmark.executors.tasks import Ended
from benchmark.runner import SuiteJob
from benchmark.tracking import UnitSink
from benchmark.unit import UnitJob

_POLL_SECONDS = 2.0
# Seconds before the time limit that submitit's timeout signal (USR2) comes: the unit's run ends
# KILLED, the array task is requeued and resumes from the checkpoint its training last wrote.
SIGNAL_DELAY_S = 90


class RequeuedTask:
    """The callable of one Slurm task: ``function(argument)``. submitit calls ``checkpoint`` on
    the timeout or preemption signal and requeues what it returns: the same call, which for a
    unit resumes from its checkpoint (training writes one every checkpoint_every steps) and for
    a study's trial trains it again."""

    def __init__(self, function: Callable[[Any], Any]) -> None:
        self.function = function

    def __call__(self, argument: Any) -> Any:
        return self.function(argument)

    def checkpoint(self, argument: Any) -> Any:
        from submitit.helpers import DelayedSubmission

        return DelayedSubmission(self, argument)


@dataclass
class SlurmExecutor:
    name = "slurm"
    cluster: str
    partition: str | None
    time_min: float
    parallelism: int
    max_requeues: int
    signal_delay_s: int = SIGNAL_DELAY_S

    @classmethod
    def prepare(cls, options: ExecutorOptions) -> SlurmExecutor:
        """Checked before anything is submitted: submitit installed, Slurm's commands present
        (for a real Slurm) and the partition one of its partitions."""
        try:
            import submitit  # noqa: F401
        except ImportError:
            raise missing_engine("slurm", "submitit", "slurm") from None
        if options.slurm_cluster == "slurm":
            check_partition(options.slurm_partition)
        elif options.slurm_partition:
            raise BenchError("--slurm-partition is for a real Slurm; --slurm-cluster local runs "
                             "the array on this machine")
        return cls(options.slurm_cluster, options.slurm_partition, options.slurm_time_min,
                   options.slurm_parallelism, options.max_retries)

    def run(self, job: SuiteJob, sink: UnitSink) -> None:
        unit_jobs = split_job(job)
        folder = unit_jobs[0].work_dir / "submitit" / job.parent_id
        executor = self._executor(folder, job.threads, unit_gpus(job.device))
        submitted = executor.map_array(RequeuedTask(run_one_unit), unit_jobs)
        print(f"bench run: {len(submitted)} units submitted as a job array to "
              f"{self.cluster if self.cluster == 'local' else 'Slurm'} "
              f"(job {submitted[0].job_id.split('_')[0]}; logs in {folder})",
              file=sys.stderr, flush=True)
        failures = _follow(submitted, unit_jobs)
        end_failed_units(failures, len(submitted), "array tasks", sink, job.experiment_id)

    def pool(self, threads: int, gpus: int, work_dir: Path, parent_id: str) -> SlurmPool:
        """Slurm jobs of ``threads`` CPUs and ``gpus`` GPUs, submitted one at a time (a
        TaskPool, at most --slurm-parallelism at once); their logs in
        ``work_dir``/submitit/``parent_id``, as a `bench run`'s array's."""
        folder = Path(work_dir) / "submitit" / parent_id
        return SlurmPool(self._executor(folder, threads, gpus), self.parallelism)

    def _executor(self, folder: Path, threads: int, gpus: int) -> Any:
        import submitit

        if self.cluster == "local":
            executor = submitit.LocalExecutor(folder, max_num_timeout=self.max_requeues)
            # its time limit may be a fraction of a minute (the requeue tests use that)
            executor.update_parameters(timeout_min=self.time_min, gpus_per_node=gpus,
                                       signal_delay_s=self.signal_delay_s)
            return executor
        executor = submitit.SlurmExecutor(folder, max_num_timeout=self.max_requeues)
        executor.update_parameters(job_name="skill-bench", time=math.ceil(self.time_min),
                                   nodes=1, ntasks_per_node=1, cpus_per_task=threads,
                                   gpus_per_node=gpus or None,
                                   array_parallelism=self.parallelism,
                                   signal_delay_s=self.signal_delay_s,
                                   **({"partition": self.partition} if self.partition else {}))
        return executor


def check_partition(partition: str | None) -> None:
    """Slurm's sinfo answers, and names ``partition`` among its partitions."""
    if shutil.which("sbatch") is None or shutil.which("sinfo") is None:
        raise BenchError("--executor slurm needs Slurm's sbatch and sinfo on PATH (none here); "
                         "--slurm-cluster local runs the job array on this machine")
    try:
        listed = subprocess.run(["sinfo", "--noheader", "--format=%P"], capture_output=True,
                                text=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as error:
        raise BenchError(f"--executor slurm: sinfo failed ({error})") from None
    if listed.returncode != 0:
        first = (listed.stderr.strip().splitlines() or ["no message"])[0][:200]
        raise BenchError(f"--executor slurm: sinfo failed ({first}); is slurmctld running?")
    partitions = [name.rstrip("*") for name in listed.stdout.split()]
    if partition is not None and partition not in partitions:
        raise BenchError(f"--slurm-partition {partition!r}: no such partition; allowed: "
                         f"{', '.join(partitions) or 'none (sinfo lists none)'}")


class SlurmPool:
    """One Slurm job per submission (requeued on timeout or preemption), polled until each
    ends (benchmark.executors.tasks.TaskPool)."""

    def __init__(self, executor: Any, capacity: int) -> None:
        self._executor = executor
        self._pending: dict[Any, Any] = {}
        self.capacity = capacity

    def submit(self, function: Callable[[Any], Any], argument: Any, tag: Any,
               name: str) -> None:
        # submitit names the job's logs by its job id (under the pool's folder): ``name`` unused
        self._pending[self._executor.submit(RequeuedTask(function), argument)] = tag

    def wait(self) -> list[Ended]:
        while True:
            done = [job for job in self._pending if job.done()]
            if done:
                return [self._ended(job) for job in done]
            time.sleep(_POLL_SECONDS)

    def _ended(self, job: Any) -> Ended:
        tag = self._pending.pop(job)
        try:
            return Ended(tag, job.result(), where=f"job {job.job_id}")
        except Exception as error:  # submitit's FailedJobError, UncompletedJobError
            return Ended(tag, error=_task_failure(job, error), where=f"job {job.job_id}")

    def close(self, cancel: bool = False) -> None:
        if cancel:
            for job in self._pending:
                job.cancel(check=False)


def _task_failure(task: Any, error: Exception) -> str:
    """A failed job's error: its last line, and where its log is."""
    last = (str(error).strip().splitlines() or [""])[-1][:300]
    return f"task {task.job_id}: {last}; log {task.paths.stderr}"


def _follow(submitted: list, unit_jobs: list[UnitJob]) -> list[str]:
    """Wait for the array tasks as they end, a line on stderr for each; returns one text per
    failed task (its error's last line and its log)."""
    pending, failures, started = dict(zip(submitted, unit_jobs, strict=True)), [], time.monotonic()
    while pending:
        for task in [task for task in pending if task.done()]:
            unit = pending.pop(task).unit
            try:
                outcome: UnitOutcome = task.result()
            except Exception as error:  # submitit's FailedJobError, UncompletedJobError
                failures.append(f"{unit.agent} seed {unit.seed} ({_task_failure(task, error)})")
                continue
            done = len(submitted) - len(pending)
            outcome.announce(done, len(submitted), f"task {task.job_id}", started)
        if pending:
            time.sleep(_POLL_SECONDS)
    return failures
