"""`bench run --executor ray|slurm` on real engines: a 2-node local Ray cluster with one node
killed mid-unit, and a submitit job array (submitit's local executor) with one task preempted
mid-unit; each ends with one FINISHED run per unit, the interrupted unit resumed from its
checkpoint, and metrics equal to `--executor local`. Bad input is one line, exit 2, nothing
written or submitted.

The engines are optional installs: their tests skip, saying what to install, where they are
absent. A real Slurm: tests/test_slurm.py.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from benchmark import cli
from benchmark.claims import OWNER_TAG, STALE_TAG
from benchmark.tracking import UNIT_KEY_TAG
from benchmark.unit import checkpoint_step
from tests.cluster_helpers import (
    fresh_store,
    needs_ray,
    needs_submitit,
    parent_pid,
    run_bench,
    socket_bound,
)

pytestmark = pytest.mark.usefixtures("isolated_mlflow")

STEPS = 160
EXPERIMENT = "skill-bench/cluster-smoke"
# Two units (one agent, two seeds) of the smoke preset's dataset, trained long enough, with
# checkpoints often enough, that an interruption lands between two checkpoints.
SUITE = f"""
name = "cluster-smoke"
agents = ["cpv-full"]
protocols = ["1,1"]
seeds = [0, 1]
preset = "cluster"

[presets.cluster]
observation = "symbolic"
device = "cpu"
imitation_samples = 256
[presets.cluster.dataset]
num_samples = 256
test_references_per_skill = 2
[presets.cluster.train]
steps = {STEPS}
batch_size = 32
checkpoint_every = 20
log_every = 20
[presets.cluster.eval]
episodes_scale = 0.05
"""


@pytest.fixture(scope="module")
def suite_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cluster-suite") / "cluster-smoke.toml"
    path.write_text(SUITE)
    return path


def bench_args(suite: Path, uri: str, work: Path, *extra: str) -> list[str]:
    return ["run", "--suite", str(suite), "--tracking-uri", uri, "--work-dir", str(work),
            "--no-progress", "--threads", "1", *extra]


@pytest.fixture(scope="module")
def local_metrics(tmp_path_factory, migrated_store, smoke_dataset, suite_file,
                  torch_one_thread) -> dict[str, dict[str, float]]:
    """The suite under `--executor local` (one thread, in this process): seed -> eval metrics."""
    root = tmp_path_factory.mktemp("local")
    _, uri, work = fresh_store(root, migrated_store, smoke_dataset)
    assert cli.main(bench_args(suite_file, uri, work, "--executor", "local")) == 0
    return {seed: eval_metrics(run) for seed, run in finished_by_seed(uri).items()}


def unit_runs(uri: str) -> list:
    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name(EXPERIMENT)
    runs = client.search_runs([experiment.experiment_id], max_results=1000)
    return [run for run in runs if UNIT_KEY_TAG in run.data.tags]


def finished_by_seed(uri: str) -> dict[str, object]:
    finished = [run for run in unit_runs(uri) if run.info.status == "FINISHED"]
    keys = [run.data.tags[UNIT_KEY_TAG] for run in finished]
    assert len(keys) == len(set(keys)), "a unit has two FINISHED runs"
    return {run.data.tags["seed"]: run for run in finished}


def eval_metrics(run) -> dict[str, float]:
    return {key: value for key, value in run.data.metrics.items() if key.startswith("eval/")}


class Watch:
    """Read-only looks into the store and checkpoints while `bench run` writes them."""

    def __init__(self, db: Path, work: Path) -> None:
        self.db, self.work = db, work

    def running_units(self) -> list[tuple[str, int]]:
        """(unit key, owner pid) of each RUNNING unit run."""
        query = ("SELECT k.value, o.value FROM runs r "
                 "JOIN tags k ON k.run_uuid = r.run_uuid AND k.key = ? "
                 "JOIN tags o ON o.run_uuid = r.run_uuid AND o.key = ? "
                 "WHERE r.status = 'RUNNING'")
        try:
            with sqlite3.connect(f"file:{self.db}?mode=ro", uri=True, timeout=5) as connection:
                rows = connection.execute(query, (UNIT_KEY_TAG, OWNER_TAG)).fetchall()
        except sqlite3.OperationalError:  # busy: look again shortly
            return []
        return [(key, int(owner.split("/")[1])) for key, owner in rows]

    def step(self, key: str) -> int:
        return checkpoint_step(self.work / "checkpoints" / f"{key}.pt")


def wait_for(process: subprocess.Popen, found: Callable[[], tuple[str, int] | None],
             timeout: float = 900) -> tuple[str, int]:
    """Poll ``found`` until it returns a unit (key, pid) or `bench run` exits (a failure)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert process.poll() is None, (
            f"bench run ended ({process.returncode}) before the interruption: "
            f"{process.stderr.read()[-2000:]}")
        unit = found()
        if unit is not None:
            return unit
        time.sleep(0.2)
    raise AssertionError(f"no unit mid-training within {timeout} s")


def mid_training(watch: Watch, pid_matches: Callable[[int], bool]) -> tuple[str, int] | None:
    """A RUNNING unit whose owner ``pid_matches`` and whose checkpoint is past step 0 and short
    of the end (an interruption now lands between two checkpoints)."""
    for key, pid in watch.running_units():
        if pid_matches(pid) and 0 < watch.step(key) <= STEPS // 2:
            return key, pid
    return None


def resumed(uri: str, run) -> bool:
    """The run holds training points logged before it started: copied from the interrupted
    run, up to the checkpoint it resumed from (a unit trained afresh would log them anew)."""
    client = MlflowClient(tracking_uri=uri)
    history = client.get_metric_history(run.info.run_id, "losses/total")
    return any(point.timestamp < run.info.start_time for point in history)


def check_ending(uri: str, local_metrics: dict, interrupted_key: str, statuses: set[str]) -> None:
    """One FINISHED run per unit, the interrupted unit's earlier run ended ``statuses``, its
    finished run resumed, and every unit's metrics those of the local run."""
    finished = finished_by_seed(uri)
    assert sorted(finished) == ["0", "1"]
    earlier = [run for run in unit_runs(uri) if run.data.tags[UNIT_KEY_TAG] == interrupted_key
               and run.info.status != "FINISHED"]
    assert [run.info.status for run in earlier] and {r.info.status for r in earlier} <= statuses
    again = next(run for run in finished.values()
                 if run.data.tags[UNIT_KEY_TAG] == interrupted_key)
    assert resumed(uri, again)
    for seed, run in finished.items():
        assert eval_metrics(run) == local_metrics[seed], seed


@pytest.mark.slow
@needs_ray
def test_ray_two_nodes_one_killed_mid_unit(tmp_path, monkeypatch, migrated_store,
                                           smoke_dataset, suite_file, local_metrics):
    """Two nodes of one CPU each: a unit on each. The second node is killed (its raylet and
    workers, SIGKILL) while its unit trains; Ray retries the task on the head node, where the
    claim protocol fails the dead run and the unit resumes from its checkpoint."""
    from ray.cluster_utils import Cluster

    db, uri, work = fresh_store(tmp_path, migrated_store, smoke_dataset)
    monkeypatch.setenv("RAY_worker_niceness", "0")  # as `bench run`'s own cluster (ray_engine)
    cluster = Cluster(initialize_head=True,
                      head_node_args={"num_cpus": 1, "include_dashboard": False})
    node = cluster.add_node(num_cpus=1)
    raylet = node.all_processes["raylet"][0].process.pid
    process = run_bench(bench_args(suite_file, uri, work, "--executor", "ray",
                                   "--ray-address", cluster.address, "--max-retries", "2"))
    try:
        key, _ = wait_for(process, lambda: mid_training(
            Watch(db, work), lambda pid: parent_pid(pid) == raylet))
        cluster.remove_node(node, allow_graceful=False)
        _, err = process.communicate(timeout=1200)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        cluster.shutdown()
    assert process.returncode == 0, err[-3000:]
    check_ending(uri, local_metrics, key, {"FAILED"})
    dead = [run for run in unit_runs(uri) if run.info.status == "FAILED"]
    assert all(STALE_TAG in run.data.tags for run in dead)  # failed by the claim protocol
    assert err.count(" done: ") == 2, err


@pytest.mark.slow
@needs_ray
def test_ray_places_gpu_tasks_only_on_a_node_with_a_gpu(tmp_path, monkeypatch):
    """Ray's accounting of GPUs, on a node that declares one (Ray takes a node's word for its
    GPUs; this machine has none to compute on, so the tasks only report where they ran). On a
    cluster of CPUs only, tasks of one GPU are refused before anything is submitted; once a
    node with one GPU joins, the pool holds one such task at a time, and each runs on that
    node with the GPU Ray gave it in CUDA_VISIBLE_DEVICES."""
    import ray
    from ray.cluster_utils import Cluster

    from benchmark.errors import BenchError
    from benchmark.executors.options import ExecutorOptions
    from benchmark.executors.ray_engine import RayExecutor
    from benchmark.executors.remote import unit_gpus

    def where_it_ran(_: int) -> tuple[str, str | None]:
        import os

        import ray
        return ray.get_runtime_context().get_node_id(), os.environ.get("CUDA_VISIBLE_DEVICES")

    assert (unit_gpus("cuda:1"), unit_gpus("cuda"), unit_gpus("cpu")) == (1, 1, 0)
    monkeypatch.setenv("RAY_worker_niceness", "0")
    cluster = Cluster(initialize_head=True,
                      head_node_args={"num_cpus": 2, "include_dashboard": False})
    try:
        executor = RayExecutor.connect(ExecutorOptions("ray", ray_address=cluster.address))
        with pytest.raises(BenchError, match="no node of the Ray cluster has a GPU"):
            executor.pool(1, 1, tmp_path, "parent")
        gpu_node = cluster.add_node(num_cpus=2, num_gpus=1)
        cluster.wait_for_nodes()
        assert executor.pool(1, 0, tmp_path, "parent").capacity == 4  # CPUs only: both nodes
        pool = executor.pool(1, 1, tmp_path, "parent")
        assert pool.capacity == 1
        for tag in range(3):
            pool.submit(where_it_ran, tag, tag, f"task-{tag}")
        ended = []
        while len(ended) < 3:
            ended += pool.wait()
    finally:
        ray.shutdown()
        cluster.shutdown()
    assert sorted(end.tag for end in ended) == [0, 1, 2]
    assert {end.result for end in ended} == {(gpu_node.node_id, "0")}, ended


@pytest.mark.slow
@needs_submitit
def test_submitit_array_task_preempted_mid_unit(tmp_path, migrated_store, smoke_dataset,
                                                suite_file, local_metrics):
    """The units as a job array through submitit's local executor; one array task gets the
    preemption signal (USR2, as Slurm sends before a preemption or the time limit) while its
    unit trains: submitit requeues it, and the unit resumes from its checkpoint."""
    db, uri, work = fresh_store(tmp_path, migrated_store, smoke_dataset)
    process = run_bench(bench_args(suite_file, uri, work, "--executor", "slurm",
                                   "--slurm-cluster", "local", "--slurm-time", "30"))
    try:
        key, pid = wait_for(process, lambda: mid_training(Watch(db, work), lambda pid: True))
        os.kill(pid, signal.SIGUSR2)
        _, err = process.communicate(timeout=1200)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 0, err[-3000:]
    check_ending(uri, local_metrics, key, {"KILLED"})
    assert err.count(" done: ") == 2, err
    logs = "".join(path.read_text() for path in (work / "submitit").rglob("*.out"))
    assert "Requeued job" in logs or "preempted" in logs, logs[-2000:]


# --- bad input: one line, exit 2, nothing written or submitted -----------------------------
def refused(capsys, suite_file: Path, tmp_path: Path, *extra: str) -> str:
    db = tmp_path / "mlflow.db"
    code = cli.main(bench_args(suite_file, f"sqlite:///{db}", tmp_path / "work", *extra))
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    assert not db.exists()  # nothing written, so nothing submitted either
    return err


@pytest.mark.parametrize(("executor", "module", "extra"),
                         [("ray", "ray", "ray"), ("slurm", "submitit", "slurm")])
def test_an_engine_not_installed_names_its_extra(capsys, monkeypatch, suite_file, tmp_path,
                                                 executor, module, extra):
    monkeypatch.setitem(sys.modules, module, None)  # import fails, as without the package
    err = refused(capsys, suite_file, tmp_path, "--executor", executor)
    assert f"pip install 'skill-bench[{extra}]'" in err


@needs_ray
def test_an_unreachable_ray_address_is_one_line(capsys, suite_file, tmp_path):
    with socket_bound() as port:  # a port of this machine that no Ray cluster listens on
        err = refused(capsys, suite_file, tmp_path, "--executor", "ray", "--ray-address",
                      f"127.0.0.1:{port}")
    assert f"--ray-address 127.0.0.1:{port}: no Ray cluster answers there" in err


@needs_ray
def test_a_ray_address_that_is_no_address_is_one_line(capsys, suite_file, tmp_path):
    err = refused(capsys, suite_file, tmp_path, "--executor", "ray", "--ray-address", "head")
    assert "expected HOST:PORT" in err


@needs_submitit
def test_slurm_without_slurm_is_one_line(capsys, monkeypatch, suite_file, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path / "no-programs"))  # no sbatch, no sinfo
    err = refused(capsys, suite_file, tmp_path, "--executor", "slurm")
    assert "needs Slurm's sbatch and sinfo" in err and "--slurm-cluster local" in err


# A Slurm partition that does not exist, on a real Slurm: tests/test_slurm.py.


@pytest.mark.parametrize(("extra", "names"), [
    (["--executor", "local", "--ray-address", "127.0.0.1:6379"],
     "--ray-address is for --executor ray, not local"),
    # refused as foreign, not as a second work folder beside refused()'s --work-dir
    (["--executor", "local", "--shared-dir", "/tmp"],
     "--shared-dir is for --executor ray or slurm, not local"),
    (["--executor", "ray", "--max-retries", "-1"],
     "--max-retries = '-1'; allowed: an integer in 0..100 (limit MAX_RETRIES)"),
    (["--executor", "slurm", "--slurm-time", "0"],
     "--slurm-time = '0'; allowed: an integer in 1..43200 (limit MAX_TASK_MINUTES)"),
    (["--executor", "kubernetes"], "invalid choice: 'kubernetes'"),
    (["--executor", "ray", "--workers", "2"], "--workers is for --executor local"),
    (["--executor", "ray", "--shared-dir", __file__], "it is a file; give a folder"),
    (["--slurm-time", "5"], "--slurm-time is for --executor slurm, not local"),
    (["--executor", "ray", "--slurm-parallelism", "4"],
     "--slurm-parallelism is for --executor slurm, not ray"),
    (["--max-retries", "1"], "--max-retries is for --executor ray or slurm, not local"),
    # --slurm-cluster has a default, so it was ignored here (and the suite ran locally)
    (["--slurm-cluster", "local"], "--slurm-cluster is for --executor slurm, not local"),
    (["--executor", "ray", "--slurm-cluster", "local"],
     "--slurm-cluster is for --executor slurm, not ray"),
    (["--executor", "ray", "--shared-dir", "/tmp/elsewhere"], "give one"),
])
def test_executor_options_that_do_not_fit_are_one_line(capsys, suite_file, tmp_path, extra,
                                                       names):
    assert names in refused(capsys, suite_file, tmp_path, *extra)

