"""`bench study --executor ray|slurm`: a study's trials run where an engine places them.

This process (the driver) keeps the study's loop: it asks Optuna for a trial whenever the engine
has a slot free (so the sampler has seen every trial that ended before it), samples the trial's
value, and hands the trial to the engine (a Ray task, a Slurm job). There the trial trains and
validates through the same ``Objective`` as a local worker, reporting each step to the study's
storage (the pruner decides as it does locally, from every trial in the storage), and returns
how it ended; the driver tells Optuna, and the trial's MLflow run follows the state Optuna gave
it. The storage and the tracking store must therefore be reachable from every node (an RDB or
an MLflow server; an SQLite file or a journal only where every node shares one disk).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from benchmark.errors import WorkerFailed
from benchmark.executors.remote import absolute_sqlite, dataset_lock
from benchmark.executors.tasks import Ended, PoolExecutor, TaskPool
from studies.objective import FAIL_REASON_ATTR, Objective, StudySettings
from studies.search import make_pruner, make_sampler
from studies.storage import is_journal, open_storage


@dataclass(frozen=True)
class TrialJob:
    """One trial as an engine's task carries it (picklable, every path absolute)."""

    settings: StudySettings
    parent_id: str
    trial_id: int
    number: int


@dataclass(frozen=True)
class TrialOutcome:
    """What a task reports back for its trial."""

    number: int
    state: str
    """COMPLETE, PRUNED, or FAIL (a NaN objective; its reason is the trial's fail_reason)"""
    value: float | None
    host: str
    seconds: float


def for_nodes(settings: StudySettings) -> StudySettings:
    """The settings with every path absolute (a node's working folder is not the driver's)."""
    storage = settings.storage
    if is_journal(storage):
        storage = str(Path(storage).expanduser().resolve())
    return dataclasses.replace(settings, storage=absolute_sqlite(storage),
                               tracking_uri=absolute_sqlite(settings.tracking_uri),
                               dataset_folder=Path(settings.dataset_folder).resolve(),
                               progress=False)


def run_trial(job: TrialJob) -> TrialOutcome:
    """The task: the asked trial, trained and validated in this process through the
    study's Objective (its value already sampled by the driver), under a heartbeat of this
    process that keeps the trial's run alive."""
    import optuna
    import torch

    from benchmark.claims import Heartbeat, machine
    from benchmark.tracking import Tracker

    started = time.monotonic()
    settings = job.settings
    torch.set_num_threads(settings.threads)
    _dataset_here(settings)
    study = optuna.load_study(study_name=settings.study_name,
                              storage=open_storage(settings.storage),
                              # the value is sampled already: this sampler is never asked
                              sampler=optuna.samplers.RandomSampler(),
                              pruner=make_pruner(settings.pruner))
    trial = optuna.trial.Trial(study, job.trial_id)
    state, value = "COMPLETE", None
    with Heartbeat(Tracker(settings.tracking_uri).set_tag) as heartbeat:
        try:
            value = Objective(settings, job.parent_id, heartbeat)(trial)
        except optuna.TrialPruned:
            state = "PRUNED"
    if value is not None and math.isnan(value):
        state, value = "FAIL", None
    return TrialOutcome(job.number, state, value, machine(), time.monotonic() - started)


def _dataset_here(settings: StudySettings) -> None:
    """The study's dataset on this node: the driver's copy where the folder is shared, else
    built here from the preset (the same config: the same data)."""
    from benchmark.data.dataset import DatasetConfig, make_dataset
    from benchmark.suites import load_preset

    root = settings.dataset_folder.parent
    with dataset_lock(root):
        if not settings.dataset_folder.is_dir():
            make_dataset(DatasetConfig(**load_preset(settings.preset).dataset), root,
                         progress=False)


def run_on_engine(executor: PoolExecutor, settings: StudySettings, parent_id: str,
                  trials: int, timeout: float | None, trials_before: int,
                  work_dir: Path) -> None:
    """Run ``trials`` trials on the engine, as many at once as it has slots; no trial is
    asked after ``timeout`` seconds. A task that fails stops the asking (the trials still
    running end) and is a WorkerFailed naming it."""
    import optuna

    settings = for_nodes(settings)
    pool = executor.pool(settings.threads, 0, Path(work_dir).resolve(), parent_id)
    study = optuna.load_study(
        study_name=settings.study_name, storage=open_storage(settings.storage),
        sampler=make_sampler(settings.sampler_seed, 0, trials_before, pool.capacity),
        pruner=make_pruner(settings.pruner))
    loop = _TrialLoop(study, pool, settings, parent_id, trials, timeout)
    finished = False
    try:
        loop.run()
        finished = True
    finally:
        loop.abandon()
        pool.close(cancel=not finished)
    if loop.failures:
        raise WorkerFailed(f"{len(loop.failures)} of {loop.asked} trial tasks failed: "
                           f"{'; '.join(loop.failures)}; rerun the command to resume the study")


class _TrialLoop:
    """The driver's ask / run / tell loop over one pool."""

    def __init__(self, study, pool: TaskPool, settings: StudySettings, parent_id: str,
                 trials: int, timeout: float | None) -> None:
        self.study, self.pool, self.settings, self.parent_id = study, pool, settings, parent_id
        self.trials, self.timeout = trials, timeout
        self.running: dict[int, object] = {}
        self.failures: list[str] = []
        self.asked = 0
        self.started = time.monotonic()
        # the trial runs' states, set after each tell as a local study's callback sets them
        self.recorder = Objective(settings, parent_id)

    def run(self) -> None:
        while True:
            while self._may_ask():
                self._submit()
            if not self.running:
                return
            for ended in self.pool.wait():
                self._tell(ended)

    def _may_ask(self) -> bool:
        out_of_time = self.timeout is not None and (
            time.monotonic() - self.started >= self.timeout)
        return (self.asked < self.trials and len(self.running) < self.pool.capacity
                and not self.failures and not out_of_time)

    def _submit(self) -> None:
        trial = self.study.ask()
        self.settings.space.suggest(trial)  # sampled here, by the study's one sampler
        # the storage's id of the trial (Optuna names it only privately): a task rebuilds the
        # trial from it, optuna.trial.Trial(study, trial_id), as a worker's optimize does
        job = TrialJob(self.settings, self.parent_id, trial._trial_id, trial.number)
        self.pool.submit(run_trial, job, trial.number, f"trial-{trial.number}")
        self.running[trial.number] = trial
        self.asked += 1

    def _tell(self, ended: Ended) -> None:
        import optuna

        State = optuna.trial.TrialState
        trial = self.running.pop(ended.tag)
        outcome: TrialOutcome | None = ended.result
        if outcome is None:
            trial.set_user_attr(FAIL_REASON_ATTR, ended.error)
            self.failures.append(f"trial {trial.number}: {ended.error}")
            frozen = self.study.tell(trial, state=State.FAIL)
        elif outcome.state == "COMPLETE":
            frozen = self.study.tell(trial, outcome.value)
        else:  # PRUNED, or FAIL: a NaN objective, its reason set by the task
            frozen = self.study.tell(trial, state=State[outcome.state])
        self.recorder.record_state(self.study, frozen)
        if outcome is not None:
            self._announce(outcome, ended.where)

    def _announce(self, outcome: TrialOutcome, where: str) -> None:
        value = "" if outcome.value is None else (
            f", validation success {100 * outcome.value:.1f} %")
        print(f"trial {outcome.number} done ({self.asked - len(self.running)}/{self.trials}): "
              f"{outcome.state}{value} ({where} on {outcome.host}, {outcome.seconds:.0f} s); "
              f"elapsed {time.monotonic() - self.started:.0f} s", file=sys.stderr, flush=True)

    def abandon(self) -> None:
        """Trials still running when the driver stops (Ctrl-C, an error): FAIL in Optuna,
        their tasks cancelled by the pool, their runs failed as stale by the next start."""
        import optuna

        for trial in self.running.values():
            self.study.tell(trial, state=optuna.trial.TrialState.FAIL, skip_if_finished=True)
        self.running.clear()
