"""`bench run`: train and evaluate every (agent, seed) unit of a suite, tracked in MLflow.

A unit is a pure function of its config (agent config, preset, protocols, seed, dataset), so a
rerun skips units already FINISHED, and an interrupted unit resumes from its checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from multiprocessing.sharedctypes import Synchronized
from pathlib import Path
from typing import Literal, Protocol

import pandas as pd
import torch

import benchmark
from benchmark import schema
from benchmark.claims import Heartbeat, logged, process_token, run_to_the_end, worker_failures
from benchmark.errors import BenchError, WorkerFailed
from benchmark.machine import (
    Parallelism,
    check_counts,
    choose_parallelism,
    env_threads,
)
from benchmark.planning import Unit, environment, plan_units
from benchmark.signals import forkserver_context
from benchmark.storage import remove_abandoned, scratch_directory
from benchmark.suites import Preset, Suite
from benchmark.tracking import Tracker, UnitSink
from benchmark.tracking.layout import KIND_TAG, SUITE_KIND, experiment_name
from benchmark.tracking.records import (
    describe_experiment,
    log_dataset_input,
    log_suite_results,
    source_tags,
)
from benchmark.training import TrainSettings, resolve_precision
from benchmark.unit import (
    UnitJob,
    check_checkpoint,
    keep_checkpoint_once,
    run_unit,
    torch_threads,
)
from benchmark.unit_evaluation import check_rollout_protocol

__all__ = ["AUTO", "Unit", "environment", "plan_units", "run_suite", "torch_threads"]

DEFAULT_WORK_DIR = Path(".bench")
AUTO = "auto"
"""``workers`` / ``threads`` of run_suite: chosen for the machine's cores (machine.py)."""


def resolve_device(requested: str) -> torch.device:
    """cpu, cuda or cuda:N; a GPU asked for where none is present is refused (the paper
    preset names cuda: `--device cpu` runs it on the CPU, at its GPU-sized budget)."""
    schema.flag("--device", requested, schema.Device)  # what a preset's device may be
    if requested.startswith("cuda") and not torch.cuda.is_available():
        raise BenchError(f"device {requested!r} asked for but no CUDA GPU is available here "
                         "(--device cpu runs on the CPU)")
    if requested.startswith("cuda:") and int(requested[5:]) >= torch.cuda.device_count():
        raise BenchError(f"device {requested}: only {torch.cuda.device_count()} GPU(s) here")
    return torch.device(requested)


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_suite(suite: Suite, preset: Preset, tracking_uri: str | None = None,
              agents: list[str] | None = None, seeds: list[int] | None = None,
              work_dir: Path = DEFAULT_WORK_DIR, force: bool = False,
              device: str | None = None, progress: bool = True,
              workers: int | Literal["auto"] = 1,
              threads: int | Literal["auto"] | None = None,
              executor: Executor | None = None) -> pd.DataFrame:
    """Run a suite; returns the summary table (one row per unit and protocol).

    ``workers`` > 1 runs units in that many processes on the one store; the store and the
    dataset are made here first, so that workers never race to create either. ``threads``:
    torch threads per process (None: as torch is set now). AUTO picks either for the cores
    this process may use and the units left to run (threads: OMP_NUM_THREADS when set), and
    prints what it chose. ``executor`` runs the planned units (default: LocalExecutor, this
    process or ``workers`` worker processes)."""
    cores = _check_parallelism(workers, threads)
    env = environment(suite.environment)
    units = plan_units(suite, agents, seeds)
    for protocol in suite.protocols:
        env.get_protocol(protocol)
    torch_device = resolve_device(device or preset.device)
    eval_settings = env.eval_settings(preset.eval)
    precision = resolve_precision(TrainSettings(**preset.train).precision, torch_device)
    data_config = env.data_config(preset.dataset)
    if data_config.validation_fraction <= 0:  # every environment's imitation accuracy needs it
        raise BenchError("the preset's dataset needs a validation split "
                         "(validation_fraction > 0) for imitation accuracy")
    env.check(suite.protocols, preset.observation, eval_settings, data_config)
    check_rollout_protocol(env, TrainSettings(**preset.train))
    tracker = Tracker(tracking_uri, create=False)  # a fresh store is made once input is good
    experiment = experiment_name(suite.name)
    dataset, folder, reused = env.load_dataset(data_config, Path(work_dir) / "data", progress)
    # Bad input (a dataset or checkpoint) is refused before this invocation writes to the store.
    found = tracker.find_experiment(experiment)
    done = {} if force or found is None else tracker.finished_units(found)
    # The summary covers the whole suite at this preset (not only a --agents/--seeds subset),
    # and nothing of other presets or configs that share the experiment.
    digest = data_config.digest()
    keys = {u.key(suite, preset, digest) for u in units + plan_units(suite, None, None)}
    unit_keys = [(unit, unit.key(suite, preset, digest)) for unit in units]
    todo = [(unit, key) for unit, key in unit_keys if key not in done]
    remove_abandoned(Path(work_dir) / "checkpoints")  # scratch of writers SIGKILLed
    for key in {key for _, key in unit_keys} & done.keys():
        # a kill between the run's FINISHED and the pointer left the full copy: swap it now
        keep_checkpoint_once(Path(work_dir) / "checkpoints" / f"{key}.pt", done[key])
    if not force:
        shape = env.observation_shape(preset.observation, dataset)
        for unit, key in todo:
            check_checkpoint(unit, Path(work_dir) / "checkpoints" / f"{key}.pt", preset, shape)
    experiment_id = found or tracker.experiment(experiment)
    tracker.fail_stale_runs(experiment_id)  # runs of a killed invocation: FAILED, not RUNNING
    commit = git_commit()
    tags = {"suite": suite.name, "preset": preset.name, "git_commit": commit,
            "environment": env.name, "env_version": env.version,
            "package_version": benchmark.__version__, **source_tags(commit)}
    describe_experiment(tracker, experiment_id, suite.name, suite.description, env.name,
                        preset.name, list(suite.agents),
                        [env.get_protocol(name).slug for name in suite.protocols])
    if len(todo) < len(units):
        print(f"bench run: {len(units) - len(todo)} of {len(units)} units already finished, "
              "skipped (--force runs them again)", file=sys.stderr, flush=True)
    if not todo:
        return tracker.unit_summary(experiment_id, keys, lambda p: env.get_protocol(p).name)
    parallelism = _parallelism(len(todo), workers, threads, cores)
    with (torch_threads(parallelism.threads),
          Heartbeat(tracker.set_tag) as heartbeat,
          tracker.run(experiment_id, f"{suite.name}-{preset.name}",
                      {**tags, KIND_TAG: SUITE_KIND}, heartbeat=heartbeat) as parent_id):
        tracker.log_params(parent_id, {"agents": list(dict.fromkeys(u.agent for u in units)),
                                       "seeds": sorted({u.seed for u in units}),
                                       "protocols": list(suite.protocols),
                                       "dataset.folder": str(folder),
                                       "dataset.reused": reused,
                                       "workers": parallelism.workers,
                                       "threads": parallelism.threads,
                                       "precision": precision})
        _log_reference_results(tracker, parent_id, suite)
        log_dataset_input(tracker, parent_id, folder, digest, data_config.to_dict())
        job = SuiteJob(suite, preset, tracker.uri, Path(work_dir), str(torch_device),
                       experiment_id, parent_id, tuple(todo), tags, force, progress,
                       parallelism.threads)
        (executor or LocalExecutor(parallelism.workers)).run(job, UnitSink(tracker, heartbeat))
        summary = tracker.unit_summary(experiment_id, keys,
                                       lambda p: env.get_protocol(p).name)
        log_suite_results(tracker, parent_id, summary, lambda p: env.get_protocol(p).slug)
    return summary


def _check_parallelism(workers: int | str, threads: int | str | None) -> int:
    """Given --workers / --threads within 1 .. the usable cores (before anything is written);
    returns those cores."""
    return check_counts(workers=None if workers == AUTO else workers,
                        threads=None if threads == AUTO else threads)


def _parallelism(units: int, workers: int | str, threads: int | str | None,
                 cores: int) -> Parallelism:
    """The workers and threads of this invocation (printed when any was chosen here)."""
    from_env = env_threads(cores) if threads == AUTO else None
    given_threads = (torch.get_num_threads() if threads is None
                     else from_env if threads == AUTO else int(threads))
    chosen = choose_parallelism(units, None if workers == AUTO else int(workers),
                                given_threads, cores)
    if AUTO in (workers, threads):
        chosen = dataclasses.replace(chosen, chosen=True)
        note = "; threads as OMP_NUM_THREADS says" if from_env else ""
        print(f"bench run: {chosen.describe()}{note}", flush=True)
    return chosen


def _clock(seconds: float) -> str:
    minutes, rest = divmod(int(seconds), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{rest:02d}"


def _eta(done: int, total: int, elapsed: float) -> str:
    """The time the units left take if they take as long on average as those done."""
    return _clock(elapsed / done * (total - done)) if done else "unknown"


def progress_line(done: int, total: int, unit: Unit, elapsed: float) -> str:
    """'unit 3/6: skill seed 0; elapsed 0:01:10, ETA 0:01:10' as a unit starts (none done yet:
    ETA unknown)."""
    eta = _eta(done, total, elapsed)
    return (f"unit {done + 1}/{total}: {unit.agent} seed {unit.seed}; elapsed "
            f"{_clock(elapsed)}, ETA {eta}")


def finished_line(done: int, total: int, unit: Unit, seconds: float, elapsed: float) -> str:
    """'unit 3/6: skill seed 0 finished in 0:12:01; elapsed 0:20:00, ETA 0:20:00': a worker's
    line as one of a run's units ends, counted over all the run's workers."""
    eta = _eta(done, total, elapsed)
    return (f"unit {done}/{total}: {unit.agent} seed {unit.seed} finished in {_clock(seconds)}; "
            f"elapsed {_clock(elapsed)}, ETA {eta}")


@dataclass(frozen=True)
class SharedProgress:
    """The units a run's worker processes have finished, so that each worker's line as a unit
    ends counts them all (workers announce no start: they skip units another one holds)."""

    count: Synchronized[int]  # a multiprocessing Value("i"), handed to each worker as it starts
    total: int
    started: float  # time.time() when the run's workers started: one clock for them all

    def unit_finished(self, unit: Unit, seconds: float) -> None:
        with self.count.get_lock():
            self.count.value += 1
            done = self.count.value
        print(finished_line(done, self.total, unit, seconds, time.time() - self.started),
              file=sys.stderr, flush=True)


@dataclass(frozen=True)
class SuiteJob:
    """The units one invocation runs and what they share (picklable: sent to workers)."""

    suite: Suite
    preset: Preset
    tracking_uri: str
    work_dir: Path
    device: str
    experiment_id: str
    parent_id: str
    todo: tuple[tuple[Unit, str], ...]
    tags: dict[str, str]
    force: bool
    progress: bool
    threads: int

    def unit_jobs(self) -> tuple[UnitJob, ...]:
        """One ``unit.UnitJob`` per unit to run, in order."""
        return tuple(UnitJob(unit, key, self.suite, self.preset, self.tracking_uri,
                             self.experiment_id, self.parent_id, self.work_dir, self.device,
                             self.threads, self.tags, self.force, self.progress)
                     for unit, key in self.todo)


class Executor(Protocol):
    """Runs every unit of an invocation (``job.unit_jobs()``, each through ``unit.run_unit``)
    and returns once each has run, or raises (WorkerFailed: a unit or its process failed).
    ``sink`` is the invocation's own tracking side (its store and heartbeat)."""

    def run(self, job: SuiteJob, sink: UnitSink) -> None: ...


@dataclass(frozen=True)
class LocalExecutor:
    """This process (one worker), or that many worker processes on this machine."""

    workers: int = 1

    def run(self, job: SuiteJob, sink: UnitSink) -> None:
        workers = min(self.workers, len(job.todo))
        if workers > 1:
            _run_in_processes(job, workers, sink.tracker)
        else:
            _run_units(job.unit_jobs(), sink)


def _run_units(jobs: tuple[UnitJob, ...], sink: UnitSink, first: int = 0,
               shared: SharedProgress | None = None) -> None:
    """Run ``jobs`` starting at index ``first`` and wrapping round; a unit that another
    process has finished or holds meanwhile is skipped. Alone (no ``shared``), a line on
    stderr as each unit starts: unit k/n, elapsed time, ETA; in a worker, one as each unit it
    ran ends, counted over all workers (``shared``)."""
    started = time.monotonic()
    for index, job in enumerate(jobs[first:] + jobs[:first]):
        if shared is None:
            print(progress_line(index, len(jobs), job.unit, time.monotonic() - started),
                  file=sys.stderr, flush=True)
        unit_started = time.monotonic()
        ran = run_unit(job, sink).ran
        if ran and shared is not None:
            shared.unit_finished(job.unit, time.monotonic() - unit_started)
        elif not ran and shared is None:  # (a worker skips what its sibling workers hold)
            print(f"unit {index + 1}/{len(jobs)}: {job.unit.agent} seed {job.unit.seed} is "
                  "finished or being run by another bench process meanwhile; left to it",
                  file=sys.stderr, flush=True)


def _run_in_processes(job: SuiteJob, workers: int, tracker: Tracker) -> None:
    # A fork server, not fork: forking a process whose torch threads hold a lock can hang.
    context = forkserver_context(["torch", "mlflow", "benchmark.unit"])
    me = (os.getpid(), process_token(os.getpid()))
    logs = {f"bench-worker-{index}": job.work_dir / "logs" / f"{job.parent_id}-worker-{index}.log"
            for index in range(workers)}
    jobs = tuple(dataclasses.replace(unit_job, progress=False) for unit_job in job.unit_jobs())
    shared = SharedProgress(context.Value("i", 0), len(jobs), time.time())
    processes = [context.Process(target=logged, name=name,
                                 args=(str(log), _worker, jobs, index * len(jobs) // workers,
                                       me, shared))
                 for index, (name, log) in enumerate(logs.items())]
    failed = run_to_the_end(processes)
    if failed:
        # A worker killed by a signal could not end its unit's run: it is stale now, FAILED.
        tracker.fail_stale_runs(job.experiment_id)

        def opened(pid: int) -> list[str]:
            return tracker.unfinished_runs_of(job.experiment_id, job.parent_id, pid)

        raise WorkerFailed(f"{worker_failures(failed, workers, logs, opened)}; the next "
                           "`bench run` runs every unit not FINISHED")


def _worker(jobs: tuple[UnitJob, ...], first: int, parent: tuple[int, str | None],
            shared: SharedProgress) -> None:
    """One worker process: run units (their dataset reused from the parent's cache)."""
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    torch.set_num_threads(jobs[0].threads)
    with UnitSink.opened(jobs[0].tracking_uri, watch=parent) as sink:
        _run_units(jobs, sink, first, shared)


def _exit_on_sigterm(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)  # unwinds like Ctrl-C: the unit's run ends KILLED


def _log_reference_results(tracker: Tracker, run_id: str, suite: Suite) -> None:
    """Figures a suite carries from the literature (cited, not reproduced) go with its run."""
    if not suite.reference_results:
        return
    with scratch_directory() as scratch:  # one a SIGKILL leaves is removed by the next run
        path = Path(scratch) / "reference_results.json"
        path.write_text(json.dumps(list(suite.reference_results), indent=2))
        tracker.log_artifact(run_id, path)
