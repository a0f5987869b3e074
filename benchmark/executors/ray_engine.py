"""`bench run --executor ray`: each unit one Ray task, its resources declared (CPUs: the run's
threads; one GPU when the device is CUDA), retried by Ray when its worker or node dies.

With --ray-address the driver joins that cluster (checked before anything is submitted); without
it, Ray starts a cluster of this machine's usable cores for the run and stops it afterwards.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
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
from benchmark.machine import usable_cores
from benchmark.runner import SuiteJob
from benchmark.tracking import UnitSink
from benchmark.unit import UnitJob

_PROBE_SECONDS = 5.0


@dataclass
class RayExecutor:
    name = "ray"
    address: str
    max_retries: int
    started_here: bool
    startup_seconds: float

    @classmethod
    def connect(cls, options: ExecutorOptions) -> RayExecutor:
        """Join the cluster at --ray-address (or start one here): a one-line error when Ray is
        not installed or nothing answers there."""
        try:
            import ray
        except ImportError:
            raise missing_engine("ray", "Ray", "ray") from None
        if options.ray_address not in (None, "auto", "local"):
            probe(options.ray_address)
        started = time.monotonic()
        local = options.ray_address in (None, "local")
        if local:
            # Ray renices its workers by +15 (they yield to its own services); a unit here
            # then gets a fraction of the CPU a `--executor local` worker gets beside any other
            # process. The cluster started for this run keeps the driver's priority instead.
            os.environ.setdefault("RAY_worker_niceness", "0")
        try:
            with _stderr_kept_unless_it_fails():
                context = ray.init(address=options.ray_address,
                                   num_cpus=usable_cores() if local else None,
                                   include_dashboard=False, log_to_driver=False,
                                   logging_level="ERROR", ignore_reinit_error=True)
        except (ConnectionError, RuntimeError, ValueError) as error:
            first = (str(error).strip().splitlines() or [""])[0][:200]
            raise BenchError(f"--ray-address {options.ray_address}: cannot join a Ray cluster "
                             f"there ({first}); is it the address `ray start --head` printed?"
                             ) from None
        executor = cls(context.address_info.get("address", "local"), options.max_retries,
                       local, time.monotonic() - started)
        resources = ray.cluster_resources()
        print(f"bench: Ray cluster {executor.address} ({'started here' if local else 'joined'}"
              f" in {executor.startup_seconds:.1f} s): {len(_alive_nodes())} node(s), "
              f"{resources.get('CPU', 0):g} CPUs, {resources.get('GPU', 0):g} GPUs",
              file=sys.stderr, flush=True)
        return executor

    def run(self, job: SuiteJob, sink: UnitSink) -> None:
        import ray

        gpus = unit_gpus(job.device)
        _check_placeable(job.threads, gpus)
        task = ray.remote(run_one_unit).options(
            **task_options(job.threads, gpus, self.max_retries))
        jobs = {task.remote(unit_job): unit_job for unit_job in split_job(job)}
        failures = self._follow(jobs, job)
        if self.started_here:
            ray.shutdown()
        end_failed_units(failures, len(jobs), "Ray tasks", sink, job.experiment_id)

    def pool(self, threads: int, gpus: int, work_dir: Path, parent_id: str) -> RayPool:
        """Ray tasks of ``threads`` CPUs and ``gpus`` GPUs, submitted one at a time (a
        TaskPool); a failed task's traceback goes to ``work_dir``/logs/PARENT-NAME.log."""
        _check_placeable(threads, gpus)
        return RayPool(self, threads, gpus, Path(work_dir) / "logs", parent_id)

    def _follow(self, jobs: dict[Any, UnitJob], job: SuiteJob) -> list[str]:
        """Wait for the tasks as they end, a line on stderr for each (the driver's progress);
        returns one text per failed task."""
        import ray

        pending, failures, started = list(jobs), [], time.monotonic()
        while pending:
            (ref,), pending = ray.wait(pending, num_returns=1)
            unit = jobs[ref].unit
            try:
                outcome: UnitOutcome = ray.get(ref)
            except ray.exceptions.RayError as error:
                failures.append(_failure(error, unit, job))
                continue
            done = len(jobs) - len(pending)
            outcome.announce(done, len(jobs), f"on {outcome.host}", started)
        return failures


class RayPool:
    """One Ray task per submission, retried by Ray when its worker or node dies, collected as
    each ends (benchmark.executors.tasks.TaskPool)."""

    def __init__(self, executor: RayExecutor, threads: int, gpus: int, logs: Path,
                 parent_id: str) -> None:
        self._options = task_options(threads, gpus, executor.max_retries)
        self._stop_cluster = executor.started_here
        self._logs, self._parent_id = logs, parent_id
        self._remote: dict[Callable, Any] = {}
        self._pending: dict[Any, tuple[Any, str]] = {}
        self.capacity = _slots(threads, gpus)

    def submit(self, function: Callable[[Any], Any], argument: Any, tag: Any,
               name: str) -> None:
        import ray

        if function not in self._remote:
            self._remote[function] = ray.remote(function).options(**self._options)
        self._pending[self._remote[function].remote(argument)] = (tag, name)

    def wait(self) -> list[Ended]:
        import ray

        ready, _ = ray.wait(list(self._pending), num_returns=1)
        ended = []
        for ref in ready:
            tag, name = self._pending.pop(ref)
            try:
                ended.append(Ended(tag, ray.get(ref), where="Ray task"))
            except ray.exceptions.RayError as error:
                log = self._logs / f"{self._parent_id}-{name}.log"
                ended.append(Ended(tag, error=failure_line(error, "Ray task", log),
                                   where="Ray task"))
        return ended

    def close(self, cancel: bool = False) -> None:
        import ray

        if cancel:
            for ref in self._pending:
                ray.cancel(ref, force=True)
        if self._stop_cluster:
            ray.shutdown()


def task_options(threads: int, gpus: int, max_retries: int) -> dict[str, int]:
    """The resources (and retries) every Ray task of a run or a study declares: Ray places a
    task only on a node with that many free CPUs and GPUs, and sets its CUDA_VISIBLE_DEVICES."""
    return {"num_cpus": threads, "num_gpus": gpus, "max_retries": max_retries}


def _slots(threads: int, gpus: int) -> int:
    """Tasks of that size the cluster's live nodes hold at once (at least one)."""
    slots = 0
    for node in _alive_nodes():
        resources = node["Resources"]
        fits = int(resources.get("CPU", 0) // threads)
        if gpus:
            fits = min(fits, int(resources.get("GPU", 0) // gpus))
        slots += fits
    return max(slots, 1)


def probe(address: str) -> None:
    """A TCP connection to host:port (or ray://host:port) within a few seconds, so that an
    unreachable address is one line at once rather than Ray's long retries."""
    target = address.removeprefix("ray://")
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        raise BenchError(f"--ray-address {address!r}: expected HOST:PORT, ray://HOST:PORT, "
                         "auto or local")
    try:
        socket.create_connection((host, int(port)), timeout=_PROBE_SECONDS).close()
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise BenchError(f"--ray-address {address}: no Ray cluster answers there ({reason}); "
                         "start one with `ray start --head`, or leave --ray-address out to run "
                         "on a cluster of this machine") from None


@contextlib.contextmanager
def _stderr_kept_unless_it_fails() -> Iterator[None]:
    """Ray's C++ core writes its connection retries to file descriptor 2, a line a second:
    they are held back while the driver connects, written out if it connects, and dropped if
    it fails (the failure is then the one line of BenchError)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        held.seek(0)
        sys.stderr.write(held.read().decode(errors="replace"))


def _alive_nodes() -> list[dict]:
    import ray

    return [node for node in ray.nodes() if node.get("Alive")]


def _check_placeable(threads: int, gpus: int) -> None:
    """A task no node can hold would wait for ever: refused before anything is submitted."""
    nodes = _alive_nodes()
    cpus = max((node["Resources"].get("CPU", 0) for node in nodes), default=0)
    if cpus < threads:
        raise BenchError(f"--threads {threads}: no node of the Ray cluster has that many CPUs "
                         f"(the most is {cpus:g})")
    if gpus and not any(node["Resources"].get("GPU", 0) >= gpus for node in nodes):
        raise BenchError("the device is CUDA but no node of the Ray cluster has a GPU "
                         "(--device cpu runs on the CPUs)")


def _failure(error: Exception, unit, job: SuiteJob) -> str:
    """One text for a failed unit task."""
    log = job.work_dir / "logs" / f"{job.parent_id}-{unit.agent}-seed{unit.seed}.log"
    return failure_line(error, f"{unit.agent} seed {unit.seed}", log)


def failure_line(error: Exception, label: str, log: Path) -> str:
    """One text for a failed task; an exception of the task's own goes to ``log``, its
    traceback with it, as a local worker's does."""
    import ray

    cause = error.cause if isinstance(error, ray.exceptions.RayTaskError) else error
    first = (str(cause).strip().splitlines() or [""])[0][:300]
    text = f"{label} ({type(cause).__name__}: {first})"
    try:
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text(f"{text}\n\n{''.join(traceback.format_exception(error))}")
    except OSError:
        return text
    return f"{text}; traceback in {log}"
