"""`bench study`: an Optuna search over one agent config field, tracked in MLflow.

A study is one parent MLflow run (experiment ``skill-bench/studies``, found again by study name
and storage when the study is resumed) and one nested run per trial. ``--workers N`` starts N
local processes on one storage; the store and the study are created here first, so that
workers never race to migrate a fresh database.
"""

from __future__ import annotations

import contextlib
import os
import signal
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from benchmark import schema
from benchmark.errors import BenchError, raised_while
from benchmark.signals import forkserver_context
from benchmark.tracking.layout import KIND_TAG, STUDY_EXPERIMENT
from studies.objective import (
    FAIL_REASON_ATTR,
    OBJECTIVE_NAME,
    STUDY_NAME_TAG,
    Objective,
    StudySettings,
)
from studies.resume import check_recorded, check_resumable, storage_read, study_record
from studies.search import make_pruner, make_sampler
from studies.space import SearchSpace
from studies.storage import check_storage, open_storage, redact

if TYPE_CHECKING:
    from benchmark.executors.options import ExecutorOptions

EXPERIMENT = STUDY_EXPERIMENT
STORAGE_TAG = "optuna.storage"
STUDY_KIND = "study"


@dataclass(frozen=True)
class StudyResult:
    study_name: str
    parent_run_id: str
    trials: int
    best_value: float | None
    best_params: dict
    plots: list[str]
    preset: str = ""
    tied: int = 0
    """how many completed trials share one value when all of them do (0: they differ, or
    fewer than two completed): a "best" of tied trials is only the first of them"""


def _worker(settings: StudySettings, parent_id: str, worker: int, workers: int,
            trials: int, timeout: float | None, trials_before: int, heartbeat=None,
            parent: tuple[int, str | None] | None = None) -> None:
    """Run a worker's share of trials. In a worker process (``parent`` given) SIGTERM unwinds
    like Ctrl-C, so its trial run ends KILLED, and a heartbeat of its own keeps that run alive
    while the study process (``parent``) lives."""
    import optuna
    import torch

    from benchmark.claims import Heartbeat
    from benchmark.tracking import Tracker

    torch.set_num_threads(settings.threads)
    study = optuna.load_study(
        study_name=settings.study_name, storage=open_storage(settings.storage),
        sampler=make_sampler(settings.sampler_seed, worker, trials_before, workers),
        pruner=make_pruner(settings.pruner))

    def optimize(beat) -> None:
        objective = Objective(settings, parent_id, beat)
        begun: list[int] = []

        def trial_of_this_worker(trial) -> float:
            begun.append(trial.number)
            try:
                return objective(trial)
            except KeyboardInterrupt as interrupt:
                raise _Interrupted from interrupt

        try:
            try:
                study.optimize(trial_of_this_worker, n_trials=trials, timeout=timeout,
                               show_progress_bar=settings.progress and workers == 1,
                               callbacks=[objective.record_state])
            except Exception as error:
                stopped = _stopping_signal(error)
                if stopped is None:
                    raise
                raise stopped from None
        except (_Interrupted, KeyboardInterrupt, SystemExit) as stopped:
            # SystemExit: SIGTERM; a bare KeyboardInterrupt: Ctrl-C between Optuna's asking
            # for a trial and calling the objective
            _fail_if_running(study, begun[-1:])
            if isinstance(stopped, _Interrupted):
                raise KeyboardInterrupt from None
            raise

    if parent is None:
        optimize(heartbeat)
        return
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    with Heartbeat(Tracker(settings.tracking_uri).set_tag, watch=parent) as own:
        optimize(own)


def _exit_on_sigterm(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)  # unwinds like Ctrl-C: the trial's run ends KILLED


def _stopping_signal(error: Exception) -> BaseException | None:
    """The Ctrl-C or SIGTERM that ``error`` was raised while handling, if any. A Ctrl-C while
    Optuna records a trial's result ends its bookkeeping in an UnboundLocalError (Optuna 5's
    _run_trial reads a state its interrupted tell never set): that error is the interrupt."""
    return raised_while(error, (KeyboardInterrupt, SystemExit), hidden_too=True)


class _Interrupted(BaseException):
    """Ctrl-C inside a trial, carried past Optuna: Optuna would log the KeyboardInterrupt as a
    failed trial with its whole traceback. The worker fails the trial itself and raises the
    KeyboardInterrupt again, so `bench` says `interrupted` in one line."""


def _fail_if_running(study, numbers: list[int]) -> None:
    """Mark the trials ``numbers`` FAIL if they are still RUNNING: Optuna finishes a trial
    only when its objective returns or raises an Exception, so a trial stopped by SIGTERM or
    Ctrl-C would stay RUNNING in the storage for good and be counted by every resume."""
    # A storage that fails now must not turn the one-line ending into a traceback: the trial
    # then stays RUNNING, as before this mend.
    with contextlib.suppress(Exception):
        _fail_running_trials(study, lambda trial: trial.number in numbers)


def _fail_running_trials(study, chosen: Callable[[object], bool]) -> int:
    """Tell Optuna that the RUNNING trials ``chosen`` picks failed; returns how many."""
    import optuna

    picked = [trial.number for trial in study.get_trials(
        deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)) if chosen(trial)]
    for number in picked:
        study.tell(number, state=optuna.trial.TrialState.FAIL)
    return len(picked)


def _fail_orphaned_trials(study, tracker) -> int:
    """Mark FAIL each RUNNING trial whose process was killed by SIGKILL; returns how many. A
    journal storage has no heartbeat of Optuna's, so such a trial stayed RUNNING for good and
    every resume counted it. The owner the trial recorded first decides where it is of this
    machine: dead once that process has ended (even before its MLflow run was opened, while
    the first trial loads its dataset), live while it runs (a trial that Optuna retries keeps
    its first try's run id until its own run opens). Otherwise a trial is dead once its MLflow
    run is no longer RUNNING (``fail_stale_runs`` has just failed it). A trial of another
    machine with no run yet, or killed before it recorded its owner, stays."""
    from benchmark.claims import gone_from_this_machine, machine
    from studies.objective import MLFLOW_RUN_ATTR, OWNER_ATTR

    def orphaned(trial) -> bool:
        owner = str(trial.user_attrs.get(OWNER_ATTR, ""))
        if gone_from_this_machine(owner):
            return True
        if owner.startswith(f"{machine()}/"):
            return False  # its process is alive
        run = tracker.find_run(str(trial.user_attrs.get(MLFLOW_RUN_ATTR) or ""))
        return run is not None and run.info.status != "RUNNING"

    return _fail_running_trials(study, orphaned)


def _shares(trials: int, workers: int) -> list[int]:
    """Trials per worker, summing to ``trials`` exactly."""
    return [trials // workers + (index < trials % workers) for index in range(workers)]


def _run_workers(settings: StudySettings, parent_id: str, trials: int, workers: int,
                 timeout: float | None, trials_before: int, log_folder: Path,
                 heartbeat=None) -> None:
    """Run the trials in ``workers`` processes (or in this one); a failed worker's traceback
    is written under ``log_folder``."""
    if workers == 1:
        _worker(settings, parent_id, 0, 1, trials, timeout, trials_before, heartbeat)
        return
    from benchmark.claims import logged, process_token, run_to_the_end, worker_failures
    from benchmark.errors import WorkerFailed
    from benchmark.tracking import Tracker

    # A fork server, not fork: forking a process whose torch threads hold a lock can hang.
    # The server imports the heavy modules once; each worker forks from it ready to go.
    context = forkserver_context(["torch", "mlflow", "optuna", "studies.objective",
                                  "benchmark.protocols", "benchmark.training"])
    me = (os.getpid(), process_token(os.getpid()))
    shares = [(f"study-worker-{index}", index, share)
              for index, share in enumerate(_shares(trials, workers)) if share]
    logs = {name: log_folder / f"{parent_id}-worker-{index}.log" for name, index, _ in shares}
    processes = [context.Process(target=logged, name=name,
                                 args=(str(logs[name]), _worker, settings, parent_id, index,
                                       workers, share, timeout, trials_before, None, me))
                 for name, index, share in shares]
    failed = run_to_the_end(processes)
    if failed:
        tracker = Tracker(settings.tracking_uri)
        # A worker killed by a signal could not end its trial's run: it is stale now, FAILED.
        tracker.fail_stale_runs(settings.experiment_id)

        def opened(pid: int) -> list[str]:
            return tracker.unfinished_runs_of(settings.experiment_id, parent_id, pid)

        raise WorkerFailed(f"{worker_failures(failed, len(processes), logs, opened)}; rerun "
                           "the command to resume the study")


@contextmanager
def _parent_run(tracker, settings: StudySettings, space: SearchSpace,
                heartbeat=None) -> Iterator[str]:
    """The study's parent run, open while the study runs: a new one (``Tracker.run``), or the
    existing one reopened when the study is resumed. Either carries this process as its owner
    and heartbeat, and ends FINISHED, FAILED on an error or KILLED on Ctrl-C or SIGTERM."""
    found = tracker.runs_tagged(settings.experiment_id, {
        STUDY_NAME_TAG: settings.study_name, STORAGE_TAG: redact(settings.storage),
        KIND_TAG: STUDY_KIND}, max_results=1)
    if found:
        with _reopened(tracker, found[0].info.run_id, heartbeat) as run_id:
            yield run_id
        return
    tags = {STUDY_NAME_TAG: settings.study_name, STORAGE_TAG: redact(settings.storage),
            KIND_TAG: STUDY_KIND, "agent": space.agent, "preset": settings.preset}
    with tracker.run(settings.experiment_id, f"study-{settings.study_name}", tags,
                     heartbeat=heartbeat) as run_id:
        tracker.log_params(run_id, {"space": asdict(space),
                                    "protocols": list(settings.protocols),
                                    "seeds": list(settings.seeds), "pruner": settings.pruner,
                                    "sampler": "TPE", "sampler_seed": settings.sampler_seed,
                                    "objective": "mean validation success over (seed, protocol)"})
        yield run_id


@contextmanager
def _reopened(tracker, run_id: str, heartbeat=None) -> Iterator[str]:
    """An ended run RUNNING again under this process (owner and heartbeat tags, as
    ``Tracker.run`` gives a new run), ended as ``Tracker.run`` ends its runs."""
    tracker.reopen(run_id)
    with tracker.ending(run_id, heartbeat):
        yield run_id


def _create_study(settings: StudySettings, record: dict):
    """The study, made or loaded; checked again once open (another process may have made it
    since check_resumable ran), then its space and objective recorded."""
    import optuna

    with storage_read(settings.storage):
        study = optuna.create_study(storage=open_storage(settings.storage),
                                    study_name=settings.study_name, direction="maximize",
                                    load_if_exists=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # set_metric_names is marked experimental in Optuna 5
        study.set_metric_names([OBJECTIVE_NAME])
    check_recorded(study, record)
    for key, value in record.items():
        study.set_user_attr(key, value)
    return study


def _save_plots(study, tracker, run_id: str) -> list[str]:
    """History, importances and objective against each parameter, logged to the parent run.
    A plot that cannot be drawn yet (too few finished trials) is skipped with a warning."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from optuna.visualization import matplotlib as optuna_plots

    drawn = {"history.png": lambda: optuna_plots.plot_optimization_history(study),
             "importances.png": lambda: optuna_plots.plot_param_importances(
                 study, evaluator=optuna.importance.PedAnovaImportanceEvaluator()),
             "objective-vs-params.png": lambda: optuna_plots.plot_slice(study)}
    names = []
    for name, plot in drawn.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the matplotlib backend is marked experimental
            try:
                axes = plot()
            except (ValueError, RuntimeError, ZeroDivisionError) as error:
                warnings.warn(f"plot {name} skipped: {error}", RuntimeWarning, stacklevel=2)
                continue
        figure = np.ravel(axes)[0].figure
        figure.tight_layout()
        tracker.log_figure(run_id, figure, f"plots/{name}")
        plt.close(figure)
        names.append(name)
    return names


def _log_best(study, tracker, run_id: str) -> tuple[float | None, dict]:
    import optuna

    complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    counts = {state.name.lower(): len(study.get_trials(deepcopy=False, states=(state,)))
              for state in optuna.trial.TrialState}
    tracker.log_metrics(run_id, {f"trials/{k}": v for k, v in counts.items()})
    if not complete:
        return None, {}
    best = study.best_trial
    # Tags, not params: a resumed study may find a better trial, and MLflow refuses to change
    # a param once logged.
    tracker.set_tags(run_id, {f"best.{k}": str(v) for k, v in best.params.items()} | {
        "best.trial_number": str(best.number)})
    tracker.log_metrics(run_id, {"best_value": best.value})
    return float(best.value), dict(best.params)


class AllTrialsFailed(BenchError):
    """Every trial this `bench study` ran failed: the input was accepted, the search found
    nothing (the study's parent run ends FAILED)."""

    exit_code = 1


def _check_some_trial_ran(trials: list, parent_id: str) -> None:
    """AllTrialsFailed when this invocation ran trials and Optuna failed every one of them;
    its one line says why the first failed (the objective's reason, else Optuna's state)."""
    import optuna

    if not trials or any(t.state != optuna.trial.TrialState.FAIL for t in trials):
        return
    reason = trials[0].user_attrs.get(FAIL_REASON_ATTR, "Optuna failed it")
    raise AllTrialsFailed(f"all {len(trials)} trials of this run failed (trial "
                          f"{trials[0].number}: {reason}); their MLflow runs are FAILED "
                          f"children of run {parent_id}")


def all_tied(study) -> int:
    """The number of completed trials when there are at least two and all have one value;
    else 0."""
    import optuna

    values = {trial.value for trial in study.get_trials(
        deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))}
    complete = len(study.get_trials(deepcopy=False,
                                    states=(optuna.trial.TrialState.COMPLETE,)))
    return complete if complete >= 2 and len(values) == 1 else 0


def _check_inputs(protocols: list[str], seeds: list[int], storage: str, study_name: str,
                  n_trials: int, timeout: float | None, workers: int, pruner: str,
                  threads: int, tracking_uri: str | None,
                  executor: str = "local", sampler_seed: int = 0) -> tuple[str, ...]:
    """Every check that can fail on bad input, before anything is written; returns the
    protocols' names."""
    from benchmark.machine import check_counts
    from benchmark.protocols import get_protocol
    from benchmark.tracking import resolve_tracking_uri

    names = tuple(get_protocol(name).name for name in protocols)
    # The same kinds as `bench run`'s and a suite file's: a thread count beyond the cores was
    # accepted here and ran a study on 1,000 OpenMP threads.
    schema.flag("--n-trials", n_trials, schema.Trials)
    # Workers elsewhere (Ray, Slurm) are that cluster's processes, not this machine's.
    check_counts(threads=threads, workers=workers if executor == "local" else None)
    if timeout is not None:
        schema.flag("--timeout", timeout, schema.Positive)
    schema.flag("--seeds", list(seeds), schema.SeedList)
    schema.flag("--sampler-seed", sampler_seed, schema.Seed)
    schema.plain_name(study_name, "study name")
    make_pruner(pruner)
    check_storage(storage)
    if (workers > 1 or executor != "local") and storage.startswith("sqlite:"):
        warnings.warn("several workers on one SQLite file can hit 'database is locked'; a "
                      "journal file (--storage study.log) is the safer choice", RuntimeWarning,
                      stacklevel=2)
    resolve_tracking_uri(tracking_uri)
    return names


def run_study(space: SearchSpace, preset: str, protocols: list[str], seeds: list[int],
              storage: str, study_name: str, tracking_uri: str | None = None,
              n_trials: int = 10, timeout: float | None = None, workers: int = 1,
              work_dir: Path = Path(".bench"), pruner: str = "wilcoxon",
              sampler_seed: int = 0, threads: int = 1, progress: bool = True,
              executor: ExecutorOptions | None = None) -> StudyResult:
    """Run (or resume) a study; every input is checked, and the engine of ``executor``
    joined, before anything is written. Its trials run in ``workers`` processes here, or
    (``executor`` ray or slurm) one engine task each (studies/engines.py)."""
    import optuna

    from benchmark.claims import Heartbeat
    from benchmark.data.dataset import DatasetConfig, make_dataset
    from benchmark.executors import make_executor
    from benchmark.suites import load_preset
    from benchmark.tracking import Tracker

    names = _check_inputs(protocols, seeds, storage, study_name, n_trials, timeout, workers,
                          pruner, threads, tracking_uri,
                          executor.name if executor is not None else "local", sampler_seed)
    record = study_record(space, preset, names, tuple(seeds))
    check_resumable(storage, study_name, record)  # before an engine, a dataset, a store, a run
    engine = make_executor(executor) if executor is not None else None
    chosen = load_preset(preset)
    tracker = Tracker(tracking_uri)
    folder, _ = make_dataset(DatasetConfig(**chosen.dataset), Path(work_dir) / "data",
                             progress=progress)
    experiment_id = tracker.experiment(EXPERIMENT)
    tracker.fail_stale_runs(experiment_id)  # runs of a killed study: FAILED, not RUNNING
    settings = StudySettings(space, preset, names, tuple(seeds), storage, study_name,
                             tracker.uri, experiment_id, folder, pruner, sampler_seed, threads,
                             progress)
    study = _create_study(settings, record)
    _fail_orphaned_trials(study, tracker)
    trials_before = len(study.trials)
    with (Heartbeat(tracker.set_tag) as heartbeat,
          _parent_run(tracker, settings, space, heartbeat) as parent_id):
        if engine is None:
            _run_workers(settings, parent_id, n_trials, workers, timeout, trials_before,
                         Path(work_dir) / "logs", heartbeat)
        else:
            from studies.engines import run_on_engine

            run_on_engine(engine, settings, parent_id, n_trials, timeout, trials_before,
                          Path(work_dir))
            tracker.fail_stale_runs(experiment_id)  # trial runs of tasks that died
        study = optuna.load_study(study_name=study_name, storage=open_storage(storage))
        best_value, best_params = _log_best(study, tracker, parent_id)
        tied = all_tied(study)
        if tied:
            tracker.set_tag(parent_id, "warning", f"all {tied} completed trials tied")
        plots = _save_plots(study, tracker, parent_id)
        _check_some_trial_ran(study.trials[trials_before:], parent_id)
    return StudyResult(study_name, parent_id, len(study.trials), best_value, best_params, plots,
                       preset, tied)
