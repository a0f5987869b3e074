"""`bench run` and `bench study` on a real Slurm: a single-node cluster that the fixture starts
in a temporary folder (tests/slurm_cluster.py: munged, slurmctld and slurmd of Debian's
slurm-wlm) and stops at the end; submitit's SlurmExecutor submits to it with sbatch. Skipped,
saying why, where Slurm is not installed or cannot start here.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from benchmark import cli
from benchmark.tracking import UNIT_KEY_TAG
from benchmark.tracking.layout import experiment_name
from tests.cluster_helpers import (
    HAVE_SUBMITIT,
    TRIALS,
    finished,
    fresh_store,
    run_bench,
    study_args,
    trials_of,
)
from tests.slurm_cluster import PARTITION, SingleNodeSlurm, SlurmUnavailable

# Every test here starts (or shares) the daemons: slow, as the PostgreSQL tests are.
pytestmark = [pytest.mark.usefixtures("isolated_mlflow"), pytest.mark.slow]


@pytest.fixture(scope="module")
def slurm(tmp_path_factory) -> Iterator[SingleNodeSlurm]:
    if not HAVE_SUBMITIT:
        pytest.skip("submitit is not installed: pip install 'skill-bench[slurm]'")
    cluster = SingleNodeSlurm(tmp_path_factory.mktemp("slurm"))
    try:
        cluster.start()
    except SlurmUnavailable as reason:
        cluster.stop()
        pytest.skip(f"no Slurm here: {reason}")
    yield cluster
    cluster.stop()


@pytest.fixture
def slurm_env(slurm, monkeypatch) -> SingleNodeSlurm:
    """The cluster, named to this process too (for `bench` run in it: sinfo reads SLURM_CONF)."""
    for name, value in slurm.env.items():
        monkeypatch.setenv(name, value)
    return slurm


def queued(slurm: SingleNodeSlurm) -> list[str]:
    return slurm.command(["squeue", "--noheader", "--format=%i", "--states=PENDING,RUNNING"]
                         ).stdout.split()


def drained(slurm: SingleNodeSlurm, grace: float = 60.0) -> list[str]:
    """The jobs still queued once ``grace`` seconds have passed without the queue emptying.
    An array task whose result the driver has read may still be exiting (Python's teardown,
    the job step's end): it stays RUNNING for a moment after `bench` returns (seen once in
    CI), which is no job left behind; one still there after the grace is."""
    deadline = time.monotonic() + grace
    while (jobs := queued(slurm)) and time.monotonic() < deadline:
        time.sleep(0.5)
    return jobs


def test_the_fixture_cluster_is_one_idle_node(slurm):
    nodes = slurm.command(["sinfo", "--noheader", "--format=%P %D %T"]).stdout.split()
    assert nodes == [f"{PARTITION}*", "1", "idle"]
    assert Path(slurm.conf).is_file()


def test_smoke_suite_runs_as_a_slurm_job_array(slurm, tmp_path, migrated_store, smoke_dataset):
    """sota at the smoke preset, one seed (4 units, one per agent), as one job array on the
    node's CPUs: one FINISHED run per unit, each from an array task of that job."""
    _, uri, work = fresh_store(tmp_path, migrated_store, smoke_dataset)
    process = run_bench(["run", "--suite", "sota", "--preset", "smoke", "--seeds", "0",
                         "--tracking-uri", uri, "--work-dir", str(work), "--no-progress",
                         "--threads", "1", "--executor", "slurm", "--slurm-partition",
                         PARTITION, "--slurm-time", "30"], **slurm.env)
    _, err = finished(process)
    assert "submitted as a job array to Slurm" in err and err.count(" done: ") == 4, err
    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name(experiment_name("sota"))
    runs = [run for run in client.search_runs([experiment.experiment_id], max_results=100)
            if UNIT_KEY_TAG in run.data.tags]
    done = [run for run in runs if run.info.status == "FINISHED"]
    assert sorted(run.data.tags["agent"] for run in done) == sorted(
        ["cpv-naive", "cpv-full", "skill", "cpv-additive"])
    assert len({run.data.tags[UNIT_KEY_TAG] for run in done}) == len(done) == len(runs)
    logs = list((work / "submitit").rglob("*_log.out"))
    assert len(logs) == 4, logs
    assert drained(slurm) == []


def test_a_study_runs_its_trials_as_slurm_jobs(slurm, tmp_path, migrated_store, smoke_dataset):
    _, uri, work = fresh_store(tmp_path, migrated_store, smoke_dataset)
    journal = tmp_path / "study.log"
    process = run_bench(study_args(uri, work, str(journal), "--executor", "slurm",
                                   "--slurm-partition", PARTITION, "--slurm-time", "30"),
                        **slurm.env)
    _, err = finished(process)
    trials = trials_of(journal)
    assert sorted(trials) == list(range(TRIALS))
    assert {state for _, _, state in trials.values()} == {"COMPLETE"}
    assert err.count("(job ") == TRIALS, err
    assert drained(slurm) == []


@pytest.mark.parametrize("command", ["run", "study"])
def test_a_slurm_partition_that_does_not_exist_is_one_line(slurm_env, command, capsys,
                                                           monkeypatch, tmp_path):
    """Refused from sinfo's list before anything is written or submitted."""
    monkeypatch.chdir(tmp_path)
    first = (["run", "--suite", "sota", "--preset", "smoke"] if command == "run"
             else ["study", "epsilon", "--preset", "smoke", "--storage", "study.log"])
    code = cli.main([*first, "--no-progress", "--executor", "slurm", "--slurm-partition",
                     "no-such-partition"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert f"--slurm-partition 'no-such-partition': no such partition; allowed: {PARTITION}" in err
    assert list(tmp_path.iterdir()) == []
    assert queued(slurm_env) == []


def test_a_cuda_unit_asks_slurm_for_a_gpu(slurm_env, tmp_path):
    """The batch script submitit writes for sbatch: the run's threads as CPUs per task, and one
    GPU per node for a CUDA unit (none for a CPU one). The fixture's node has no GPU to run
    such a job, so the script is read here, not submitted."""
    from benchmark.executors.options import ExecutorOptions
    from benchmark.executors.remote import unit_gpus
    from benchmark.executors.slurm_engine import SlurmExecutor

    executor = SlurmExecutor.prepare(ExecutorOptions("slurm"))

    def script(device: str) -> str:
        submitit_executor = executor._executor(tmp_path / device, 2, unit_gpus(device))
        return submitit_executor._make_submission_file_text("true", "uid")

    assert "#SBATCH --cpus-per-task=2" in script("cuda")
    assert "#SBATCH --gpus-per-node=1" in script("cuda")
    assert "--gpus-per-node" not in script("cpu")
    assert queued(slurm_env) == []
