"""Several machines, on one real PostgreSQL server started here on loopback (Debian's
`postgresql`, which .ci/run installs): an Optuna study shared by two worker processes with
heartbeats, one worker killed with SIGKILL mid-trial and its trial retried; and a suite logged
by two `bench run` workers through an `mlflow server` on that database.

Skipped, with the reason, where the PostgreSQL binaries or the psycopg driver are missing
(SQLAlchemy 2.1 reads ``postgresql://`` URLs with psycopg 3).
"""

from __future__ import annotations

import glob
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from benchmark import cli
from benchmark.tracking import UNIT_KEY_TAG

pytestmark = [pytest.mark.usefixtures("isolated_mlflow"), pytest.mark.slow]

REPO_ROOT = Path(__file__).resolve().parents[1]
USER = "bench"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def postgres_bin() -> Path | None:
    """The folder of initdb and pg_ctl: on the PATH, else Debian's versioned folder."""
    found = shutil.which("initdb")
    if found and shutil.which("pg_ctl"):
        return Path(os.path.realpath(found)).parent
    folders = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    return Path(folders[-1]).parent if folders else None


@dataclass
class Postgres:
    host: str
    port: int

    def url(self, database: str, driver: str = "+psycopg") -> str:
        """A SQLAlchemy URL naming its driver: SQLAlchemy 2.0 would pick psycopg2 for a bare
        postgresql://, 2.1 picks psycopg 3."""
        return f"postgresql{driver}://{USER}@{self.host}:{self.port}/{database}"


def _as_server_user(command: list[str]) -> list[str]:
    """PostgreSQL refuses to run as root: as root, run it as the postgres account."""
    if os.geteuid() != 0:
        return command
    return ["runuser", "-u", "postgres", "--", *command]


@pytest.fixture(scope="module")
def postgres() -> Iterator[Postgres]:
    """A PostgreSQL server of its own: a fresh cluster in a temporary folder, on 127.0.0.1 and
    a free port, with the databases mlflow and optuna; stopped and removed afterwards."""
    binaries = postgres_bin()
    if binaries is None:
        pytest.skip("PostgreSQL is not installed (no initdb or pg_ctl; .ci/run installs "
                    "Debian's postgresql)")
    pytest.importorskip("psycopg", reason="the psycopg driver (psycopg[binary]) is missing")
    if os.geteuid() == 0 and shutil.which("runuser") is None:
        pytest.skip("running as root without runuser: PostgreSQL cannot be started")
    # Not pytest's tmp_path: the postgres account cannot enter root's private folders.
    folder = Path(tempfile.mkdtemp(prefix="skill-bench-pg-"))
    if os.geteuid() == 0:
        shutil.chown(folder, "postgres")
    data, port = folder / "data", free_port()
    run = lambda *c: subprocess.run(_as_server_user([str(binaries / c[0]), *c[1:]]),  # noqa: E731
                                    check=True, capture_output=True, timeout=120)
    try:
        run("initdb", "-D", str(data), "-U", USER, "-A", "trust", "--no-sync")
        run("pg_ctl", "-D", str(data), "-l", str(folder / "server.log"), "-w", "-t", "60",
            "-o", f"-k {folder} -p {port} -c listen_addresses=127.0.0.1 -c fsync=off",
            "start")
        for database in ("mlflow", "optuna"):
            run("createdb", "-h", "127.0.0.1", "-p", str(port), "-U", USER, database)
        yield Postgres("127.0.0.1", port)
    finally:
        if (data / "postmaster.pid").exists():
            subprocess.run(_as_server_user([str(binaries / "pg_ctl"), "-D", str(data), "-m",
                                            "immediate", "-w", "stop"]),
                           capture_output=True, timeout=60)
        shutil.rmtree(folder, ignore_errors=True)


def child_env() -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "MLFLOW_DISABLE_TELEMETRY": "true",
           "OMP_NUM_THREADS": "1"}
    env.pop("MLFLOW_TRACKING_URI", None)
    return env


# Optuna on PostgreSQL: heartbeats, a killed worker, its trial retried --------------------------
WORKER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import optuna
    from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback

    url, role, folder = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    # A worker that stops beating for grace_period seconds has its trial failed by the next
    # worker that starts a trial; the callback queues the same parameters again.
    storage = RDBStorage(url, heartbeat_interval=1, grace_period=3,
                         heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(
                             max_retry=2))
    study = optuna.load_study(study_name="shared", storage=storage)

    def objective(trial):
        x = trial.suggest_float("x", -10.0, 10.0)
        if role == "victim":
            (folder / f"victim-in-trial-{trial.number}").write_text(str(x))
            time.sleep(600)  # killed here, mid-trial
        time.sleep(0.3)
        return (x - 2.0) ** 2

    def retried_and_done():
        return any(t.state == optuna.trial.TrialState.COMPLETE
                   and "failed_trial" in t.system_attrs for t in study.get_trials())

    deadline = time.monotonic() + 120
    if role == "victim":
        study.optimize(objective, n_trials=1)
    else:
        while time.monotonic() < deadline and not (
                (folder / "victim-killed").exists() and retried_and_done()):
            study.optimize(objective, n_trials=1)
    """)


def test_optuna_study_retries_the_trial_of_a_killed_worker(postgres, tmp_path):
    import optuna

    url = postgres.url("optuna")
    optuna.create_study(study_name="shared", storage=url, direction="minimize")
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    start = lambda role: subprocess.Popen(  # noqa: E731
        [sys.executable, str(script), url, role, str(tmp_path)], env=child_env(),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    victim, survivor = start("victim"), start("survivor")
    try:
        deadline = time.monotonic() + 120
        while not list(tmp_path.glob("victim-in-trial-*")):
            assert victim.poll() is None and time.monotonic() < deadline, victim.stdout.read()
            time.sleep(0.1)
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        (tmp_path / "victim-killed").touch()
        out, _ = survivor.communicate(timeout=180)
        assert survivor.returncode == 0, out
    finally:
        for process in (victim, survivor):
            if process.poll() is None:
                process.kill()
                process.wait()

    killed_number = int(next(tmp_path.glob("victim-in-trial-*")).name.rsplit("-", 1)[1])
    trials = optuna.load_study(study_name="shared", storage=url).get_trials()
    killed = trials[killed_number]
    assert killed.state == optuna.trial.TrialState.FAIL  # failed by the survivor's heartbeat
    retries = [t for t in trials if t.system_attrs.get("failed_trial") == killed_number]
    assert retries and retries[0].params == killed.params
    assert retries[0].state == optuna.trial.TrialState.COMPLETE
    assert not [t for t in trials if t.state == optuna.trial.TrialState.RUNNING]
    assert sum(t.state == optuna.trial.TrialState.COMPLETE for t in trials) >= 2


# An MLflow tracking server on PostgreSQL ----------------------------------------------------------
@pytest.fixture(scope="module")
def mlflow_server(postgres, tmp_path_factory) -> Iterator[str]:
    """`mlflow server` on the mlflow database, on 127.0.0.1, serving artifacts from a folder;
    started here and stopped by its process id (its whole process group)."""
    folder = tmp_path_factory.mktemp("mlflow-server")
    port = free_port()
    mlflow = shutil.which("mlflow", path=str(Path(sys.executable).parent)) or "mlflow"
    log = open(folder / "server.log", "w")  # noqa: SIM115 (open while the server runs)
    server = subprocess.Popen(
        [mlflow, "server", "--backend-store-uri", postgres.url("mlflow"),
         "--artifacts-destination", str(folder / "artifacts"), "--host", "127.0.0.1",
         "--port", str(port), "--workers", "1"],
        env=child_env(), stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    uri = f"http://127.0.0.1:{port}"
    try:
        _wait_for(uri, server, folder / "server.log")
        yield uri
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=2)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
        log.close()


def _wait_for(uri: str, server: subprocess.Popen, log: Path, timeout: float = 180) -> None:
    import urllib.request

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert server.poll() is None, log.read_text()[-3000:]
        try:
            with urllib.request.urlopen(f"{uri}/health", timeout=2) as answer:
                if answer.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise AssertionError(f"mlflow server not up in {timeout} s: {log.read_text()[-3000:]}")


def test_suite_logs_through_an_mlflow_server_on_postgres(mlflow_server, postgres, tmp_path,
                                                         work_dir, monkeypatch):
    import psycopg
    from mlflow.tracking import MlflowClient

    suite = tmp_path / "pair.toml"
    suite.write_text('name = "pair"\nagents = ["cpv-full"]\nprotocols = ["1,1"]\n'
                     'seeds = [0, 1]\npreset = "smoke"\n')
    command = [sys.executable, "-m", "benchmark.cli", "run", "--suite", str(suite),
               "--tracking-uri", mlflow_server, "--work-dir", str(work_dir), "--no-progress",
               "--threads", "1", "--workers", "2"]
    done = subprocess.run(command, cwd=tmp_path, env=child_env(), capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert not (tmp_path / "mlflow.db").exists()  # nothing fell back to a local store

    client = MlflowClient(tracking_uri=mlflow_server)
    experiment = client.get_experiment_by_name("skill-bench/pair")
    runs = client.search_runs([experiment.experiment_id])
    children = [run for run in runs if UNIT_KEY_TAG in run.data.tags]
    assert sorted(run.data.tags["seed"] for run in children) == ["0", "1"]
    assert {run.info.status for run in runs} == {"FINISHED"}
    for run in children:
        assert "eval/1_1/success_rate" in run.data.metrics
        names = {item.path for item in client.list_artifacts(run.info.run_id)}
        assert {"episodes.csv", "checkpoint.pt"} <= names  # served by the tracking server
    # The rows are in PostgreSQL itself.
    with (psycopg.connect(postgres.url("mlflow", driver="")) as connection,
          connection.cursor() as cursor):
        cursor.execute("SELECT status, count(*) FROM runs GROUP BY status")
        assert dict(cursor.fetchall()) == {"FINISHED": len(runs)}

    # A second invocation, as from another machine, finds every unit done.
    monkeypatch.chdir(tmp_path)
    assert cli.main(command[3:-4]) == 0  # in this process: no --threads, no --workers
    assert len(client.search_runs([experiment.experiment_id])) == len(runs)
