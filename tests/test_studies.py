"""`bench study`: real Optuna storages (SQLite, a journal file with two worker processes) and a
real MLflow store; real smoke training and validation rollouts in every trial."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import optuna
import pytest
from mlflow.tracking import MlflowClient

from benchmark import cli
from benchmark.claims import HEARTBEAT_TAG, OWNER_TAG, machine, owner_tags
from benchmark.data.dataset import CraftDataset
from benchmark.errors import BenchError, WorkerFailed
from benchmark.tracking import Tracker
from studies.objective import Objective, StudySettings, trial_run
from studies.space import search_space
from studies.storage import check_storage
from studies.study import EXPERIMENT, _run_workers, run_study
from studies.validation import validation_dataset
from tests.readme import readme_command

pytestmark = pytest.mark.usefixtures("torch_one_thread", "isolated_mlflow")

# cpv-full trains fastest; 1,1 and 2,2 run one and two validation episodes at the smoke preset.
PROTOCOLS = ["1_1", "2_2"]


def study(tracking_uri, work_dir, storage, name, trials, **extra):
    space = search_space("cpv-full", "learning_rate", 1e-4, 1e-2, log=True)
    return run_study(space, "smoke", PROTOCOLS, [0], storage, name, tracking_uri, trials,
                     work_dir=work_dir, progress=False, **extra)


def trial_runs(tracking_uri: str, name: str) -> list:
    client = MlflowClient(tracking_uri)
    experiment = client.get_experiment_by_name(EXPERIMENT)
    runs = client.search_runs([experiment.experiment_id],
                              filter_string=f"tags.`optuna.study_name` = '{name}'")
    return [run for run in runs if run.data.tags.get("skill_bench.kind") == "trial"]


@pytest.mark.slow
def test_sqlite_study_tracks_every_trial_and_resumes(tracking_uri, work_dir, tmp_path):
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    first = study(tracking_uri, work_dir, storage, "lr", 2)
    assert first.trials == 2 and first.best_value is not None
    assert set(first.best_params) == {"learning_rate"}
    assert {"history.png", "objective-vs-params.png"} <= set(first.plots)
    runs = trial_runs(tracking_uri, "lr")
    assert sorted(int(r.data.tags["optuna.trial_number"]) for r in runs) == [0, 1]
    assert all(r.data.tags["mlflow.parentRunId"] == first.parent_run_id for r in runs)
    assert all(r.data.tags["optuna.trial_state"] == "COMPLETE" for r in runs)
    assert all("learning_rate" in r.data.params and "value" in r.data.metrics for r in runs)
    parent = MlflowClient(tracking_uri).get_run(first.parent_run_id)
    assert "best.learning_rate" in parent.data.tags
    assert {"history.png", "importances.png"} <= {  # the study's figures on its parent run
        f.path.removeprefix("plots/") for f in MlflowClient(tracking_uri).list_artifacts(
            first.parent_run_id, "plots")}
    loaded = optuna.load_study(study_name="lr", storage=storage)
    assert loaded.metric_names == ["mean validation success"]
    by_number = {int(r.data.tags["optuna.trial_number"]): r.info.run_id for r in runs}
    assert {t.number: t.user_attrs["mlflow_run_id"] for t in loaded.trials} == by_number
    assert first.preset == "smoke"

    assert all(OWNER_TAG in r.data.tags and HEARTBEAT_TAG in r.data.tags for r in runs)
    assert parent.info.status == "FINISHED" and OWNER_TAG in parent.data.tags

    # A study killed with SIGKILL: its parent and a trial run stay RUNNING, owned by a process
    # that is gone. The next start fails them as stale, and the resumed study reopens its parent.
    client = MlflowClient(tracking_uri)
    gone = {OWNER_TAG: f"{machine()}/999999999/1"}
    client.update_run(first.parent_run_id, "RUNNING")
    client.set_tag(first.parent_run_id, OWNER_TAG, gone[OWNER_TAG])
    stale = client.create_run(parent.info.experiment_id, tags={
        **gone, "optuna.study_name": "lr", "mlflow.parentRunId": first.parent_run_id})
    resumed = study(tracking_uri, work_dir, storage, "lr", 1)
    loaded = optuna.load_study(study_name="lr", storage=storage)
    assert [t.number for t in loaded.trials] == [0, 1, 2]
    assert resumed.parent_run_id == first.parent_run_id
    assert client.get_run(stale.info.run_id).info.status == "FAILED"
    reopened = client.get_run(first.parent_run_id)
    assert reopened.info.status == "FINISHED"
    assert reopened.data.tags[OWNER_TAG] != gone[OWNER_TAG]
    assert len(trial_runs(tracking_uri, "lr")) == 3


@pytest.mark.slow
def test_journal_study_with_two_workers(tracking_uri, work_dir, tmp_path):
    journal = tmp_path / "study.log"
    result = study(tracking_uri, work_dir, str(journal), "lr-parallel", 2, workers=2)
    stored = optuna.load_study(study_name="lr-parallel", storage=optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(journal))))
    assert len(stored.trials) == result.trials == 2
    assert all(t.state == optuna.trial.TrialState.COMPLETE for t in stored.trials)
    runs = trial_runs(tracking_uri, "lr-parallel")
    assert sorted(int(r.data.tags["optuna.trial_number"]) for r in runs) == [0, 1]


@pytest.mark.slow
def test_pruned_trial_is_pruned_in_optuna_and_mlflow(tracking_uri, work_dir, tmp_path, capsys):
    # Through the command line. Smoke agents succeed on no validation episode: a threshold of
    # 0.5 prunes at the first report.
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    code = cli.main(["study", "field", "--agent", "cpv-full", "--field", "learning_rate",
                     "--low", "1e-4", "--high", "1e-2", "--log", "--preset", "smoke",
                     "--protocols", ",".join(PROTOCOLS), "--storage", storage,
                     "--study-name", "pruned", "--n-trials", "1", "--pruner", "threshold:0.5",
                     "--tracking-uri", tracking_uri, "--work-dir", str(work_dir),
                     "--no-progress"])
    assert code == 0
    assert "study pruned (preset smoke): 1 trials in the storage" in capsys.readouterr().out
    trial = optuna.load_study(study_name="pruned", storage=storage).trials[0]
    assert trial.state == optuna.trial.TrialState.PRUNED
    (run,) = trial_runs(tracking_uri, "pruned")
    assert run.data.tags["optuna.trial_state"] == "PRUNED" and run.info.status == "KILLED"


@pytest.mark.parametrize("error, status, state", [
    (KeyboardInterrupt, "KILLED", "FAIL"), (optuna.TrialPruned, "KILLED", "PRUNED"),
    (RuntimeError, "FAILED", "FAIL"), (None, "FINISHED", "COMPLETE")])
def test_trial_run_ends_as_the_harness_ends_runs(error, status, state, tracking_uri):
    """Ctrl-C in a trial ends its run KILLED (as `bench run` does), not FAILED; a pruned trial
    ends KILLED tagged PRUNED; the run has an owner and a parent."""
    tracker = Tracker(tracking_uri)
    experiment = tracker.experiment(EXPERIMENT)
    with tracker.run(experiment, "study", {}) as parent_id:
        settings = StudySettings(search_space("cpv-full", "learning_rate", 1e-4, 1e-2, log=True),
                                 "smoke", ("1,1",), (0,), "study.log", "s", tracker.uri,
                                 experiment, Path("data"))
        with pytest.raises(error or ZeroDivisionError) as raised:
            with trial_run(tracker, settings, parent_id, SimpleNamespace(number=3)) as run_id:
                if error is not None:
                    raise error()
            raise ZeroDivisionError
        assert raised.type is (error or ZeroDivisionError)
    run = MlflowClient(tracking_uri).get_run(run_id)
    assert run.info.status == status and run.data.tags["optuna.trial_state"] == state
    assert run.data.tags["mlflow.parentRunId"] == parent_id and OWNER_TAG in run.data.tags


@pytest.mark.slow
def test_failed_study_workers_are_a_one_line_error(tracking_uri, tmp_path):
    """Worker processes that fail (here: no such study in the storage) are a WorkerFailed, which
    the command line prints as one line."""
    settings = StudySettings(search_space("cpv-full", "learning_rate", 1e-4, 1e-2, log=True),
                             "smoke", ("1,1",), (0,), str(tmp_path / "study.log"), "absent",
                             tracking_uri, "0", tmp_path)
    logs = tmp_path / "logs"
    with pytest.raises(WorkerFailed, match=r"^2 of 2 workers failed: study-worker-0 \(exit "
                                           r"code 1\) before it opened a run: KeyError") as raised:
        _run_workers(settings, "no-parent", 2, 2, None, 0, logs)
    message = str(raised.value)
    assert "\n" not in message and "study-worker-1 (exit code 1)" in message
    written = sorted(logs.glob("no-parent-worker-*.log"))
    assert len(written) == 2 and all(f"traceback in {log}" in message for log in written)
    assert all("Traceback (most recent call last)" in log.read_text() for log in written)


def test_validation_references_are_not_the_test_references(smoke_dataset):
    dataset = CraftDataset.load(smoke_dataset)
    validation = validation_dataset(dataset, [1, 2])
    for n in (1, 2):
        test, held = dataset.test_references[n], validation.test_references[n]
        assert len(held.initial) == len(test.initial)
        shared = {row.tobytes() for row in test.initial} & {row.tobytes() for row in held.initial}
        assert not shared
    assert set(validation.test_references) == {1, 2}


@pytest.mark.parametrize("case, extra", [
    ("missing field", ["field", "--agent", "cpv-full", "--field", "skill_ratio", "--low", "0.1",
                       "--high", "0.9"]),
    ("empty range", ["partition-ratio", "--low", "0.6", "--high", "0.4"]),
    ("bad storage", ["epsilon", "--storage", "redis://localhost/0"]),
    ("unreachable storage", ["epsilon", "--storage", "postgresql://x:hunter2@127.0.0.1:9/n"]),
    ("invalid end", ["partition-ratio", "--low", "0", "--high", "0.5"]),
    ("text field", ["field", "--agent", "skill", "--field", "composition_form", "--low", "0",
                    "--high", "1"]),
    ("bad name", ["epsilon", "--study-name", "it's"]),
    ("unknown protocol", ["epsilon", "--protocols", "3-skills"]),
    ("bad seeds", ["epsilon", "--seeds", "0,x"]),
])
def test_bad_study_input_is_one_line_and_writes_nothing(case, extra, tmp_path, monkeypatch,
                                                        capsys):
    monkeypatch.chdir(tmp_path)
    code = cli.main(["study", *extra, "--preset", "smoke", "--no-progress"])
    error = capsys.readouterr().err
    assert code == 2 and error.startswith("error: ") and error.count("\n") == 1, error
    assert "hunter2" not in error
    assert list(tmp_path.iterdir()) == []


def test_storage_checks():
    assert check_storage("sqlite:///optuna.db") == "sqlite:///optuna.db"
    with pytest.raises(BenchError, match="unknown storage scheme"):
        check_storage("ftp://host/x")


def test_all_tied_trials_are_told_apart_from_a_best():
    from studies.study import all_tied

    def study_of(values: list[float]):
        made = optuna.create_study(direction="maximize")
        space = {"x": optuna.distributions.FloatDistribution(0, 10)}
        for x, value in enumerate(values):
            made.add_trial(optuna.trial.create_trial(params={"x": float(x)},
                                                     distributions=space, value=value))
        return made

    assert all_tied(study_of([0.0, 0.0, 0.0])) == 3
    assert all_tied(study_of([0.1, 0.2])) == 0
    assert all_tied(study_of([0.3])) == 0  # one trial ties with nothing


def _study_args(tracking_uri, work_dir, storage, name, trials):
    return ["study", "field", "--agent", "cpv-full", "--field", "learning_rate", "--low", "1e-4",
            "--high", "1e-2", "--log", "--preset", "smoke", "--protocols", ",".join(PROTOCOLS),
            "--storage", storage, "--study-name", name, "--n-trials", str(trials),
            "--pruner", "none", "--tracking-uri", tracking_uri, "--work-dir", str(work_dir),
            "--no-progress"]


@pytest.mark.slow
def test_a_nan_objective_fails_its_trial_in_optuna_and_mlflow(tracking_uri, work_dir, tmp_path,
                                                             monkeypatch, capsys):
    """A NaN objective (a fault injected into the second trial's validation) is a FAIL in
    Optuna and a FAILED run tagged FAIL in MLflow; the study goes on and exits 0 as long as a
    trial completed."""
    import studies.objective as objective

    real = objective._validation_success
    calls = []

    def nan_in_trial_1(agent, *args):
        calls.append(1)
        return float("nan") if len(calls) > len(PROTOCOLS) else real(agent, *args)

    monkeypatch.setattr(objective, "_validation_success", nan_in_trial_1)
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    assert cli.main(_study_args(tracking_uri, work_dir, storage, "half-nan", 2)) == 0
    trials = optuna.load_study(study_name="half-nan", storage=storage).trials
    assert [t.state.name for t in trials] == ["COMPLETE", "FAIL"]
    assert "NaN" in trials[1].user_attrs["fail_reason"]
    runs = {int(r.data.tags["optuna.trial_number"]): r for r in trial_runs(tracking_uri,
                                                                           "half-nan")}
    assert runs[0].info.status == "FINISHED"
    assert runs[0].data.tags["optuna.trial_state"] == "COMPLETE"
    assert runs[1].info.status == "FAILED" and runs[1].data.tags["optuna.trial_state"] == "FAIL"
    assert "NaN" in runs[1].data.tags["optuna.fail_reason"]
    assert "value" not in runs[1].data.metrics
    capsys.readouterr()


@pytest.mark.slow
def test_a_study_whose_every_trial_failed_exits_non_zero(tracking_uri, work_dir, tmp_path,
                                                         monkeypatch, capsys):
    import studies.objective as objective

    monkeypatch.setattr(objective, "_validation_success", lambda *args: float("nan"))
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    assert cli.main(_study_args(tracking_uri, work_dir, storage, "all-nan", 2)) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: all 2 trials of this run failed "
                                               "(trial 0: the objective is NaN")
    trials = optuna.load_study(study_name="all-nan", storage=storage).trials
    assert [t.state.name for t in trials] == ["FAIL", "FAIL"]
    runs = trial_runs(tracking_uri, "all-nan")
    assert [r.info.status for r in runs] == ["FAILED", "FAILED"]
    parent = MlflowClient(tracking_uri).get_run(runs[0].data.tags["mlflow.parentRunId"])
    assert parent.info.status == "FAILED"


def test_a_trial_optuna_failed_ends_its_run_failed(tracking_uri, tmp_path):
    """Whatever the objective returned, the trial's run follows the state Optuna gave the
    trial (the study's callback): a value Optuna failed turns a FINISHED run FAILED."""
    tracker = Tracker(tracking_uri)
    experiment = tracker.experiment(EXPERIMENT)
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    study = optuna.create_study(study_name="s", storage=storage)
    settings = StudySettings(search_space("cpv-full", "learning_rate", 1e-4, 1e-2, log=True),
                             "smoke", ("1,1",), (0,), storage, "s", tracker.uri, experiment,
                             tmp_path)
    with tracker.run(experiment, "study", {}) as parent_id:
        trial = study.ask()
        with trial_run(tracker, settings, parent_id, trial) as run_id:
            trial.set_user_attr("mlflow_run_id", run_id)
        assert tracker.run_status(run_id) == "FINISHED"
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        Objective(settings, parent_id).record_state(study, study.trials[0])
    run = MlflowClient(tracking_uri).get_run(run_id)
    assert run.info.status == "FAILED" and run.data.tags["optuna.trial_state"] == "FAIL"


@pytest.mark.slow
def test_readme_study_example_runs_as_written(tracking_uri, tmp_path, monkeypatch, capsys):
    """The README's `bench study` line, read from the README and run word for word in a fresh
    folder: it names its preset, stores its trials where the line says, and, with stderr not a
    terminal (as under capsys), draws no progress bar (no carriage return)."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", tracking_uri)
    monkeypatch.chdir(tmp_path)
    assert cli.main(readme_command("bench study ")) == 0
    out, err = capsys.readouterr()
    assert "(preset smoke)" in out
    assert "\r" not in err, err[:300]
    summaries = optuna.get_all_study_summaries("sqlite:///optuna.db")
    assert [summary.n_trials for summary in summaries] == [2]



# --- a study resumed from a storage: its objective and its trials checked --------------------
LR_SPACE = {"agent": "cpv-full", "field": "learning_rate", "low": 1e-4, "high": 1e-2,
            "log": True, "integer": False}


def stored_study(journal: Path, attrs: dict | None = None, lr: float = 1e-3,
                 param: str = "learning_rate", direction: str = "maximize",
                 distribution: str = "float") -> None:
    """A journal holding a study as `bench study` records one (or with ``attrs`` changed),
    with one completed trial, made by Optuna itself."""
    from studies.resume import study_record
    from studies.space import SearchSpace

    made = optuna.create_study(storage=optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(journal))), study_name="resumed",
        direction=direction)
    record = study_record(SearchSpace(**LR_SPACE), "smoke", ("1,1", "2,2"), (0,))
    for key, value in {**record, **(attrs or {})}.items():
        if value is not None:  # None: an attribute the study lacks (made by an older version)
            made.set_user_attr(key, value)
    drawn = optuna.distributions.FloatDistribution(1e-4, 1e-2, log=True)  # the space's
    if distribution == "wide":
        drawn = optuna.distributions.FloatDistribution(1e-4, 1.0, log=True)
    if distribution == "int":
        drawn, lr = optuna.distributions.IntDistribution(0, 1), 0
    made.add_trial(optuna.trial.create_trial(params={param: lr}, value=0.5,
                                             distributions={param: drawn}))


@pytest.mark.parametrize(("change", "fragment"), [
    ({"attrs": {"protocols": ["1,1"]}}, "study 'resumed' was searched with protocols ['1,1']; "
                                        "this run asks for ['1,1', '2,2']"),
    ({"attrs": {"protocols": ["2,2", "1,1"]}}, "searched with protocols ['2,2', '1,1']"),
    ({"attrs": {"preset": "cpu"}}, "was searched with preset 'cpu'; this run asks for 'smoke'"),
    ({"attrs": {"seeds": [0, 1]}}, "was searched with seeds [0, 1]; this run asks for [0]"),
    ({"attrs": {"space": {**LR_SPACE, "high": 0.1}}},
     "was searched with space cpv-full.learning_rate: numbers in 0.0001..0.1, log scale; this "
     "run asks for cpv-full.learning_rate: numbers in 0.0001..0.01, log scale"),
    ({"direction": "minimize"}, "study 'resumed' minimizes its objective; bench study "
                                "maximises one"),
    ({"distribution": "int"}, "trial 0: learning_rate was drawn from IntDistribution"),
    ({"edit": ('"learning_rate":0.001}', '"learning_rate":0.5}')},
     "trial 0: learning_rate = 0.5 lies outside the study's space 0.0001..0.01"),
    ({"distribution": "wide", "lr": 0.5}, "learning_rate was drawn from FloatDistribution(high="
                                          "1.0, log=True, low=0.0001, step=None); the study's "
                                          "space is FloatDistribution(high=0.01"),
    ({"param": "hidden_dim"}, "trial 0 has parameter 'hidden_dim'; the study searches only "
                              "'learning_rate'"),
    ({"edit": ('"value":0.5', '"value":NaN')},
     "trial 0: its value nan is not a validation success rate (a number in 0..1)"),
    ({"edit": ('"value":0.5', '"value":7.0')}, "its value 7.0 is not a validation"),
    ({"edit": ('"state":1,', '"state":9,')},
     "a record cannot be read (ValueError: 9 is not a valid TrialState); name a new storage"),
    ({"edit": ('"study_id":0,"datetime_start"', '"study":0,"datetime_start"')},
     "a record cannot be read (KeyError: 'study_id')"),
])
def test_a_resume_that_would_mix_objectives_or_read_bad_trials_is_refused(
        change, fragment, tmp_path, capsys):
    """Before, a study resumed with other protocols (or preset, or seeds) ranked trials
    measured differently, a hand-edited trial's parameter outside the space was reported as
    the best, and an unknown trial state was a traceback. Each is one line now, before
    anything is written."""
    journal = tmp_path / "study.log"
    change = dict(change)
    edit = change.pop("edit", None)
    stored_study(journal, **change)
    if edit is not None:
        text = journal.read_text()  # the trial's record is the last line
        head, found, tail = text.rpartition(edit[0])
        assert found, text
        journal.write_text(head + edit[1] + tail)
    before = journal.read_bytes()
    store, work = tmp_path / "mlflow.db", tmp_path / "work"
    code = cli.main(_study_args(f"sqlite:///{store}", work, str(journal), "resumed", 1))
    error = capsys.readouterr().err
    assert code == 2 and error.startswith("error: ") and error.count("\n") == 1, error
    assert fragment in error, error
    assert journal.read_bytes() == before and not store.exists() and not work.exists()


def test_a_study_recorded_as_this_run_asks_or_before_its_objective_was_recorded_resumes(
        tmp_path):
    from studies.resume import check_resumable, study_record
    from studies.space import SearchSpace

    record = study_record(SearchSpace(**LR_SPACE), "smoke", ("1,1", "2,2"), (0,))
    journal = tmp_path / "study.log"
    stored_study(journal)
    check_resumable(str(journal), "resumed", record)
    older = tmp_path / "older.log"  # a study from before preset and seeds were recorded
    stored_study(older, {"preset": None, "seeds": None})
    check_resumable(str(older), "resumed", record)
    check_resumable(str(tmp_path / "new.log"), "resumed", record)  # no study yet


def test_a_refused_study_leaves_no_storage_file(tmp_path, monkeypatch, capsys):
    """The resume check reads a storage only where one exists: a journal or SQLite file is
    first made when the study is, after every refusal."""
    monkeypatch.chdir(tmp_path)
    for storage in ("study.log", f"sqlite:///{tmp_path / 'optuna.db'}"):
        code = cli.main(["study", "epsilon", "--preset", "nosuch", "--storage", storage,
                         "--no-progress"])
        error = capsys.readouterr().err
        assert code == 2 and "nosuch" in error and error.count("\n") == 1, error
        assert list(tmp_path.iterdir()) == []


def test_a_trial_whose_run_a_kill_left_behind_is_failed_at_the_next_start(tracking_uri,
                                                                           tmp_path):
    """A SIGKILL leaves the trial RUNNING in a journal (no Optuna heartbeat there) and its
    run RUNNING in MLflow; the next start fails the run as stale, then the trial. Killed
    before its run was opened (the first trial loads the dataset first), the trial is failed
    by its recorded owner, a process of this machine that has ended. A trial whose run or
    owner is live stays RUNNING, and so does one with another machine's owner and no run yet
    or with no owner recorded (killed before it wrote one)."""
    from studies.objective import MLFLOW_RUN_ATTR, OWNER_ATTR
    from studies.study import _fail_orphaned_trials

    tracker = Tracker(tracking_uri)
    experiment = tracker.experiment(EXPERIMENT)
    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                           capture_output=True, text=True, check=True)
    gone = f"{machine()}/{int(ended.stdout)}/1"
    dead = tracker.client.create_run(experiment, tags={OWNER_TAG: gone})
    live = tracker.client.create_run(experiment, tags=owner_tags())  # this process: alive
    made = optuna.create_study(storage=optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(tmp_path / "study.log"))))
    trials = [made.ask() for _ in range(7)]
    trials[0].set_user_attr(MLFLOW_RUN_ATTR, dead.info.run_id)
    trials[1].set_user_attr(MLFLOW_RUN_ATTR, live.info.run_id)
    trials[2].set_user_attr(OWNER_ATTR, gone)
    trials[3].set_user_attr(OWNER_ATTR, owner_tags()[OWNER_TAG])
    trials[4].set_user_attr(OWNER_ATTR, "elsewhere@0/1/1")
    # retried by Optuna (an RDB storage's stale-trial callback copies the attributes): the
    # first try's run is over, its new owner lives and has not opened its own run yet
    trials[6].set_user_attr(MLFLOW_RUN_ATTR, dead.info.run_id)
    trials[6].set_user_attr(OWNER_ATTR, owner_tags()[OWNER_TAG])
    tracker.fail_stale_runs(experiment)
    assert _fail_orphaned_trials(made, tracker) == 2
    assert [trial.state.name for trial in made.trials] == [
        "FAIL", "RUNNING", "FAIL", "RUNNING", "RUNNING", "RUNNING", "RUNNING"]


def test_a_trial_records_its_owner_before_it_loads_anything(tmp_path, monkeypatch):
    """The owner is the first thing a trial writes: a kill while the first trial loads its
    dataset (before its MLflow run opens) leaves a trial the next start can judge."""
    from studies.objective import OWNER_ATTR

    study = optuna.create_study(storage=f"sqlite:///{tmp_path / 'optuna.db'}")
    settings = StudySettings(search_space("cpv-full", "learning_rate", 1e-4, 1e-2, log=True),
                             "smoke", ("1,1",), (0,), "unused", "unused", "unused", "0",
                             tmp_path)

    def killed_while_loading(_objective):
        raise KeyboardInterrupt

    monkeypatch.setattr(Objective, "_load", killed_while_loading)
    trial = study.ask()
    with pytest.raises(KeyboardInterrupt):
        Objective(settings, "no-parent")(trial)
    assert study.trials[0].user_attrs[OWNER_ATTR] == owner_tags()[OWNER_TAG]


@pytest.mark.slow
def test_ctrl_c_while_optuna_records_a_result_is_one_line(tracking_uri, work_dir, tmp_path,
                                                         monkeypatch, capsys):
    """A Ctrl-C inside Optuna's tell of a finished trial: Optuna 5 then raises an
    UnboundLocalError from its own bookkeeping (a traceback and exit 1 before). It is the
    interrupt: one line, exit 130, the trial FAIL rather than RUNNING."""
    import optuna.study._optimize as optimize

    real_tell = optimize._tell_with_warning

    def interrupted_tell(*args, **kwargs):
        if kwargs.get("state") is None:  # the tell of a value, not of a failure
            raise KeyboardInterrupt
        return real_tell(*args, **kwargs)

    monkeypatch.setattr(optimize, "_tell_with_warning", interrupted_tell)
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    code = cli.main(_study_args(tracking_uri, work_dir, storage, "told", 1))
    err = capsys.readouterr().err
    assert code == 130 and err.strip().splitlines()[-1] == "interrupted", err
    assert "Traceback" not in err and "UnboundLocalError" not in err, err
    states = [t.state.name for t in optuna.load_study(study_name="told", storage=storage).trials]
    assert states == ["FAIL"], states
