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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmark.errors import BenchError, WorkerFailed
from benchmark.executors.options import ExecutorOptions, missing_engine
from benchmark.executors.remote import UnitOutcome, run_one_unit, split_job
from benchmark.runner import SuiteJob
from benchmark.tracking import UnitSink
from benchmark.unit import UnitJob

_POLL_SECONDS = 2.0
# Seconds before the time limit that submitit's timeout signal (USR2) comes: the unit's run ends
# KILLED, the array task is requeued and resumes from the checkpoint its training last wrote.
SIGNAL_DELAY_S = 90


class UnitTask:
    """The callable of one array task. submitit calls ``checkpoint`` on the timeout or
    preemption signal and requeues what it returns: the same unit, which resumes from its
    checkpoint (training writes one every checkpoint_every steps)."""

    def __call__(self, job: UnitJob) -> UnitOutcome:
        return run_one_unit(job)

    def checkpoint(self, job: UnitJob) -> Any:
        from submitit.helpers import DelayedSubmission

        return DelayedSubmission(self, job)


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
        executor = self._executor(folder, job)
        submitted = executor.map_array(UnitTask(), unit_jobs)
        print(f"bench run: {len(submitted)} units submitted as a job array to "
              f"{self.cluster if self.cluster == 'local' else 'Slurm'} "
              f"(job {submitted[0].job_id.split('_')[0]}; logs in {folder})",
              file=sys.stderr, flush=True)
        failures = _follow(submitted, unit_jobs)
        if failures:
            sink.tracker.fail_stale_runs(job.experiment_id)
            raise WorkerFailed(f"{len(failures)} of {len(submitted)} array tasks failed: "
                               f"{'; '.join(failures)}; the next `bench run` runs every unit "
                               "not FINISHED")

    def _executor(self, folder: Path, job: SuiteJob) -> Any:
        import submitit

        gpus = 1 if job.device.startswith("cuda") else 0
        if self.cluster == "local":
            executor = submitit.LocalExecutor(folder, max_num_timeout=self.max_requeues)
            # its time limit may be a fraction of a minute (the requeue tests use that)
            executor.update_parameters(timeout_min=self.time_min, gpus_per_node=gpus,
                                       signal_delay_s=self.signal_delay_s)
            return executor
        executor = submitit.SlurmExecutor(folder, max_num_timeout=self.max_requeues)
        executor.update_parameters(job_name="skill-bench", time=math.ceil(self.time_min),
                                   nodes=1, ntasks_per_node=1, cpus_per_task=job.threads,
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
                last = (str(error).strip().splitlines() or [""])[-1][:300]
                failures.append(f"{unit.agent} seed {unit.seed} (task {task.job_id}: {last}; "
                                f"log {task.paths.stderr})")
                continue
            done = len(submitted) - len(pending)
            outcome.announce(done, len(submitted), f"task {task.job_id}", started)
        if pending:
            time.sleep(_POLL_SECONDS)
    return failures
