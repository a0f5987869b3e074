"""`bench study --executor ray|slurm` on real engines: the study's trials run as tasks of a
2-node local Ray cluster, and as jobs of submitit's local executor (a real Slurm:
tests/test_slurm.py). Either study ends with every trial COMPLETE in Optuna and FINISHED in
MLflow under the study's parent run, with the values and parameters of the same study run by
`--executor local` (that a unit's metrics are the same on every engine: tests/test_executors.py).
Bad input is one line, exit 2, nothing written or submitted.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import sys
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from benchmark import cli
from benchmark.claims import OWNER_TAG
from benchmark.tracking.layout import KIND_TAG
from studies.study import EXPERIMENT
from tests.cluster_helpers import (
    STUDY_NAME,
    TRIALS,
    finished,
    fresh_store,
    needs_ray,
    needs_submitit,
    parent_pid,
    run_bench,
    socket_bound,
    study_args,
    trials_of,
)

pytestmark = pytest.mark.usefixtures("isolated_mlflow")


@pytest.fixture(scope="module")
def local_trials(tmp_path_factory, migrated_store, smoke_dataset, torch_one_thread) -> dict:
    """The study under `--executor local` (one process, this one)."""
    root = tmp_path_factory.mktemp("study-local")
    _, uri, work = fresh_store(root, migrated_store, smoke_dataset)
    journal = root / "study.log"
    assert cli.main(study_args(uri, work, str(journal))) == 0
    trials = trials_of(journal)
    assert [state for _, _, state in trials.values()] == ["COMPLETE"] * TRIALS
    return trials


def run_on_engine(tmp_path: Path, migrated_store: Path, smoke_dataset: Path,
                  *extra: str) -> tuple[str, Path, str]:
    """`bench study ... EXTRA` in a process of its own: (tracking URI, journal, stderr)."""
    _, uri, work = fresh_store(tmp_path, migrated_store, smoke_dataset)
    journal = tmp_path / "study.log"
    out, err = finished(run_bench(study_args(uri, work, str(journal), *extra)))
    assert f"study {STUDY_NAME} (preset smoke): {TRIALS} trials in the storage" in out
    return uri, journal, err


def study_runs(uri: str) -> list:
    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name(EXPERIMENT)
    return client.search_runs([experiment.experiment_id],
                              filter_string=f"tags.`optuna.study_name` = '{STUDY_NAME}'")


def trial_runs(uri: str) -> list:
    return [run for run in study_runs(uri) if run.data.tags.get(KIND_TAG) == "trial"]


def check_study(uri: str, journal: Path, err: str, local_trials: dict) -> None:
    """Every trial COMPLETE with the local study's parameter and value (at the smoke preset
    every value is 0.0: the parameters, asked of the study's one sampler, are what could
    differ); one FINISHED MLflow run per trial under the study's FINISHED parent; one driver
    line per trial."""
    assert trials_of(journal) == local_trials
    runs = study_runs(uri)
    trials = [run for run in runs if run.data.tags.get(KIND_TAG) == "trial"]
    (parent,) = [run for run in runs if run.data.tags.get(KIND_TAG) == "study"]
    assert sorted(int(run.data.tags["optuna.trial_number"]) for run in trials) == [0, 1, 2]
    assert {run.info.status for run in trials} == {"FINISHED"}
    assert {run.data.tags["optuna.trial_state"] for run in trials} == {"COMPLETE"}
    assert {run.data.tags["mlflow.parentRunId"] for run in trials} == {parent.info.run_id}
    assert parent.info.status == "FINISHED"
    for number in range(TRIALS):
        assert err.count(f"trial {number} done (") == 1, err


@pytest.mark.slow
@needs_ray
def test_study_trials_run_as_tasks_of_a_two_node_ray_cluster(tmp_path, monkeypatch,
                                                              migrated_store, smoke_dataset,
                                                              local_trials):
    """Two nodes of one CPU each: two trials at once, one on each node, the third asked when
    one of them ended."""
    from ray.cluster_utils import Cluster

    monkeypatch.setenv("RAY_worker_niceness", "0")  # as `bench`'s own cluster (ray_engine)
    cluster = Cluster(initialize_head=True,
                      head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    try:
        uri, journal, err = run_on_engine(tmp_path, migrated_store, smoke_dataset,
                                          "--executor", "ray", "--ray-address", cluster.address)
    finally:
        cluster.shutdown()
    check_study(uri, journal, err, local_trials)
    assert "2 node(s), 2 CPUs" in err and err.count("(Ray task on ") == TRIALS


def trial_running_on(db: Path, raylet: int) -> bool:
    """Whether a RUNNING trial run is owned by a worker of the node whose raylet is ``raylet``
    (read-only: the store is being written)."""
    query = ("SELECT o.value FROM runs r "
             "JOIN tags k ON k.run_uuid = r.run_uuid AND k.key = ? AND k.value = 'trial' "
             "JOIN tags o ON o.run_uuid = r.run_uuid AND o.key = ? WHERE r.status = 'RUNNING'")
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as connection:
            owners = connection.execute(query, (KIND_TAG, OWNER_TAG)).fetchall()
    except sqlite3.OperationalError:  # busy, or not made yet: look again shortly
        return False
    return any(parent_pid(int(owner.split("/")[1])) == raylet for (owner,) in owners)


@pytest.mark.slow
@needs_ray
def test_a_trial_whose_node_dies_fails_and_the_study_says_so(tmp_path, monkeypatch,
                                                              migrated_store, smoke_dataset):
    """With --max-retries 0, the trial of a node killed mid-trial is not run again: FAIL in
    Optuna, its run FAILED, no trial asked after it, and `bench study` exits 1 with one line
    that names it. (Three seeds a trial: time enough to land the kill mid-trial.)"""
    from ray.cluster_utils import Cluster

    monkeypatch.setenv("RAY_worker_niceness", "0")
    db, uri, work = fresh_store(tmp_path, migrated_store, smoke_dataset)
    journal = tmp_path / "study.log"
    cluster = Cluster(initialize_head=True,
                      head_node_args={"num_cpus": 1, "include_dashboard": False})
    node = cluster.add_node(num_cpus=1)
    raylet = node.all_processes["raylet"][0].process.pid
    process = run_bench(study_args(uri, work, str(journal), "--seeds", "0,1,2", "--executor",
                                   "ray", "--ray-address", cluster.address, "--max-retries",
                                   "0"))
    try:
        deadline = time.monotonic() + 600
        while not trial_running_on(db, raylet):
            assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
            time.sleep(0.2)
        cluster.remove_node(node, allow_graceful=False)
        _, err = process.communicate(timeout=600)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        cluster.shutdown()
    assert process.returncode == 1, err[-3000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: 1 of 2 trial tasks failed: trial "), err[-3000:]
    assert "Ray task (" in last and "rerun the command to resume the study" in last
    states = {number: state for number, (_, _, state) in trials_of(journal).items()}
    assert sorted(states.values()) == ["COMPLETE", "FAIL"]  # no third trial asked
    failed = next(number for number, state in states.items() if state == "FAIL")
    runs = {int(run.data.tags["optuna.trial_number"]): run for run in trial_runs(uri)}
    assert runs[failed].info.status == "FAILED"
    assert runs[failed].data.tags["optuna.trial_state"] == "FAIL"


@pytest.mark.slow
@needs_submitit
def test_study_trials_run_as_submitit_jobs(tmp_path, migrated_store, smoke_dataset,
                                           local_trials):
    """Each trial one job of submitit's local executor, two at once."""
    uri, journal, err = run_on_engine(tmp_path, migrated_store, smoke_dataset,
                                      "--executor", "slurm", "--slurm-cluster", "local",
                                      "--slurm-parallelism", "2", "--slurm-time", "30")
    check_study(uri, journal, err, local_trials)
    assert err.count("(job ") == TRIALS


# --- bad input: one line, exit 2, nothing written or submitted -----------------------------
def refused(capsys, monkeypatch, tmp_path: Path, *extra: str) -> str:
    """`bench study` in an empty folder (the default tracking store, a journal storage): it
    must stay empty."""
    monkeypatch.chdir(tmp_path)
    code = cli.main(["study", "epsilon", "--preset", "smoke", "--no-progress", "--storage",
                     "study.log", *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == []
    return err


@pytest.mark.parametrize(("executor", "module", "extra"),
                         [("ray", "ray", "ray"), ("slurm", "submitit", "slurm")])
def test_a_study_on_an_engine_not_installed_names_its_extra(capsys, monkeypatch, tmp_path,
                                                            executor, module, extra):
    monkeypatch.setitem(sys.modules, module, None)  # import fails, as without the package
    err = refused(capsys, monkeypatch, tmp_path, "--executor", executor)
    assert f"pip install 'skill-bench[{extra}]'" in err


@needs_ray
def test_a_study_on_an_unreachable_ray_address_is_one_line(capsys, monkeypatch, tmp_path):
    with socket_bound() as port:  # a port of this machine that no Ray cluster listens on
        err = refused(capsys, monkeypatch, tmp_path, "--executor", "ray", "--ray-address",
                      f"127.0.0.1:{port}")
    assert f"--ray-address 127.0.0.1:{port}: no Ray cluster answers there" in err


@pytest.mark.parametrize(("extra", "names"), [
    (["--executor", "ray", "--workers", "2"], "--workers is for --executor local"),
    (["--executor", "local", "--ray-address", "127.0.0.1:6379"], "--ray-address"),
    (["--executor", "slurm", "--slurm-parallelism", "0"],
     "--slurm-parallelism = '0'; allowed: an integer in 1..100000 (limit MAX_PARALLEL_TASKS)"),
    (["--executor", "ray", "--shared-dir", __file__], "it is a file; give a folder"),
    (["--executor", "ray", "--slurm-time", "30"], "--slurm-time is for --executor slurm, not ray"),
    (["--slurm-cluster", "local"], "--slurm-cluster is for --executor slurm, not local"),
    (["--executor", "ray", "--slurm-partition", "gpu"],
     "--slurm-partition is for --executor slurm, not ray"),
])
def test_study_executor_options_that_do_not_fit_are_one_line(capsys, monkeypatch, tmp_path,
                                                             extra, names):
    assert names in refused(capsys, monkeypatch, tmp_path, *extra)
