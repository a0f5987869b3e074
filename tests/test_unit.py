"""The pure unit (benchmark/unit.py): a ``UnitJob`` holds everything its unit needs, so a process
that never saw the planner (a fresh interpreter here; a Ray task or a Slurm array job on another
machine in use) runs it from the job alone, into the same MLflow layout, with the numbers
``bench run`` gets for that unit."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from benchmark.planning import environment, plan_units
from benchmark.runner import run_suite
from benchmark.suites import load_preset, load_suite
from benchmark.tracking import UNIT_KEY_TAG, Tracker, experiment_name
from benchmark.unit import UnitJob, UnitResult, run_unit

pytestmark = pytest.mark.usefixtures("torch_one_thread")

RUN_PICKLED_JOB = ("import pickle, sys; from benchmark.unit import run_unit; "
                   "result = run_unit(pickle.load(open(sys.argv[1], 'rb'))); "
                   "pickle.dump(result, open(sys.argv[2], 'wb'))")


def _job(tracker: Tracker, work_dir: Path, agent: str, seed: int) -> UnitJob:
    suite, preset = load_suite("sota"), load_preset("smoke")
    (unit,) = plan_units(suite, [agent], [seed])
    digest = environment(suite.environment).data_config(preset.dataset).digest()
    experiment_id = tracker.experiment(experiment_name(suite.name))
    parent_id = tracker.client.create_run(experiment_id, run_name="planner").info.run_id
    return UnitJob(unit, unit.key(suite, preset, digest), suite, preset, tracker.uri,
                   experiment_id, parent_id, work_dir, tags={"suite": suite.name,
                                                             "preset": preset.name})


def _eval_metrics(uri: str, run_id: str) -> dict[str, float]:
    metrics = MlflowClient(uri).get_run(run_id).data.metrics
    return {key: value for key, value in metrics.items() if key.startswith("eval/")}


@pytest.mark.slow
def test_a_pickled_job_runs_in_a_fresh_process_as_bench_run_runs_it(tracking_uri, work_dir,
                                                                    tmp_path):
    tracker = Tracker(tracking_uri)
    job = _job(tracker, work_dir, "cpv-naive", 0)
    (tmp_path / "job.pkl").write_bytes(pickle.dumps(job))
    environ = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-c", RUN_PICKLED_JOB, str(tmp_path / "job.pkl"),
                    str(tmp_path / "result.pkl")], check=True, cwd=tmp_path, env=environ,
                   timeout=900)
    result: UnitResult = pickle.loads((tmp_path / "result.pkl").read_bytes())
    run = MlflowClient(tracking_uri).get_run(result.run_id)
    assert result.ran and result.key == job.key and run.info.status == "FINISHED"
    assert run.data.tags[UNIT_KEY_TAG] == job.key
    assert run.data.tags["mlflow.parentRunId"] == job.parent_id
    assert run.data.tags["suite"] == "sota" and run.data.tags["agent"] == "cpv-naive"
    assert {"config.json", "episodes.csv", "checkpoint.pt"} <= {
        item.path for item in MlflowClient(tracking_uri).list_artifacts(result.run_id)}
    assert _eval_metrics(tracking_uri, result.run_id) == {  # NaN (no success) is not logged
        key: value for key, value in result.metrics.items()
        if key.startswith("eval/") and value == value}

    # The same unit through `bench run` (another store, the same work folder): same numbers.
    other = f"sqlite:///{tmp_path / 'other.db'}"
    run_suite(load_suite("sota"), load_preset("smoke"), other, agents=["cpv-naive"], seeds=[0],
              work_dir=work_dir, progress=False, threads=1)
    client = MlflowClient(other)
    experiment = client.get_experiment_by_name(experiment_name("sota"))
    (unit_run,) = [r for r in client.search_runs([experiment.experiment_id])
                   if r.data.tags.get(UNIT_KEY_TAG) == job.key]
    assert _eval_metrics(other, unit_run.info.run_id) == _eval_metrics(tracking_uri,
                                                                       result.run_id)

    # Run again, the unit is done: nothing is run, nothing is opened.
    again = run_unit(job)
    assert not again.ran and again.run_id is None
    runs = MlflowClient(tracking_uri).search_runs([job.experiment_id])
    assert sum(r.data.tags.get(UNIT_KEY_TAG) == job.key for r in runs) == 1
