"""One unit, run where an engine placed it (a Ray worker, a Slurm array task).

Everything the unit needs travels in its job (the suite, preset, store, folders, device and
threads); nothing is read from the driver's process. The claim protocol still decides who runs
a unit: an engine that retries a task whose first attempt is still alive (a network split, a
slow node) waits here for that attempt to finish or to be declared stale, instead of running
the unit a second time or returning with the unit undone.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from benchmark.claims import HEARTBEAT_SECONDS, OWNER_TAG, is_live, machine, owner
from benchmark.errors import WorkerFailed
from benchmark.runner import SuiteJob
from benchmark.tracking import UnitSink
from benchmark.unit import UnitJob, prepared_inputs, run_unit

DONE_HERE, DONE_ELSEWHERE = "ran in this task", "finished by another attempt"


@dataclass(frozen=True)
class UnitOutcome:
    """What a node reports back to the driver for its unit."""

    agent: str
    seed: int
    key: str
    run_id: str
    how: str
    """DONE_HERE or DONE_ELSEWHERE"""
    host: str
    seconds: float

    def announce(self, done: int, total: int, where: str, started: float) -> None:
        """The driver's line when a unit comes back (``where``: the node or task it ran on)."""
        print(f"unit {done}/{total} done: {self.agent} seed {self.seed} ({self.how}, run "
              f"{self.run_id}, {where}, {self.seconds:.0f} s); elapsed "
              f"{time.monotonic() - started:.0f} s", file=sys.stderr, flush=True)


def split_job(job: SuiteJob) -> list[UnitJob]:
    """One job per unit, with every path absolute (a node's working folder is not the
    driver's)."""
    work_dir = Path(job.work_dir).expanduser().resolve()
    uri = absolute_sqlite(job.tracking_uri)
    return [dataclasses.replace(unit_job, work_dir=work_dir, tracking_uri=uri, progress=False,
                                device=node_device(job.device))
            for unit_job in job.unit_jobs()]


def end_failed_units(failures: list[str], submitted: int, what: str, sink: UnitSink,
                     experiment_id: str) -> None:
    """Nothing when no unit failed; otherwise the runs the failed tasks left RUNNING are marked
    FAILED (no orphan RUNNING run) and the suite ends in one line naming each failure
    (``what``: the engine's word for its tasks)."""
    if not failures:
        return
    sink.tracker.fail_stale_runs(experiment_id)
    raise WorkerFailed(f"{len(failures)} of {submitted} {what} failed: {'; '.join(failures)}; "
                       "the next `bench run` runs every unit not FINISHED")


def absolute_sqlite(uri: str) -> str:
    """A relative sqlite:/// URI made absolute (it is resolved on another process's folder)."""
    if uri.startswith("sqlite:///"):
        return f"sqlite:///{Path(uri[len('sqlite:///'):]).expanduser().resolve()}"
    return uri


def unit_gpus(device: str) -> int:
    """GPUs a unit on ``device`` asks its engine for: one on CUDA, none on the CPU."""
    return 1 if device.startswith("cuda") else 0


def node_device(device: str) -> str:
    """cuda:N on the driver is 'the GPU the engine gave this task' on a node (the engines set
    CUDA_VISIBLE_DEVICES to it): cuda. The CPU stays the CPU."""
    return "cuda" if device.startswith("cuda") else device


def run_one_unit(job: UnitJob, poll_seconds: float = HEARTBEAT_SECONDS) -> UnitOutcome:
    """Run the job's unit in this process, under the claim protocol; returns once the unit has
    a FINISHED run (this task's or another attempt's). Raises what the unit raised."""
    started = time.monotonic()
    with dataset_lock(Path(job.work_dir) / "data"):  # one build per node, not one per task
        prepared_inputs(job)
    with UnitSink.opened(job.tracking_uri) as sink:
        while True:
            run_unit(job, sink)
            finished, held = _unit_state(sink, job)
            if finished is not None:
                how = DONE_HERE if finished.data.tags.get(OWNER_TAG) == owner() else (
                    DONE_ELSEWHERE)
                return UnitOutcome(job.unit.agent, job.unit.seed, job.key,
                                   finished.info.run_id, how, machine(),
                                   time.monotonic() - started)
            if held:
                time.sleep(poll_seconds)  # the live holder finishes it or goes stale


def _unit_state(sink: UnitSink, job: UnitJob):
    """(the unit's FINISHED run or None, whether a live run holds it)."""
    runs = sink.tracker.unit_runs(job.experiment_id, job.key)
    finished = [run for run in runs if run.info.status == "FINISHED" and (
        not job.force or run.data.tags.get("mlflow.parentRunId") == job.parent_id)]
    if finished:
        return max(finished, key=lambda run: run.info.start_time), False
    return None, any(run.info.status == "RUNNING" and is_live(run.data.tags) for run in runs)


@contextlib.contextmanager
def dataset_lock(folder: Path) -> Iterator[None]:
    """Held while a task builds or loads the dataset cache in ``folder``: tasks of one node
    that start together build it once instead of each building it (datasets are written
    atomically, so two nodes that build one at once still leave it whole)."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".build.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
