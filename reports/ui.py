"""`bench ui`: the MLflow UI on a suite's store, on 127.0.0.1, and optionally the Optuna dashboard
on a study storage (when the optional ``optuna-dashboard`` package is installed).

The servers are child processes in their own process groups, so that stopping `bench ui`
(Ctrl-C or SIGTERM) stops every worker the servers started, and nothing else.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from benchmark.errors import BenchError

HOST = "127.0.0.1"


def _check_port(port: int) -> None:
    if not 0 < port < 65536:
        raise BenchError(f"port {port} out of range 1..65535")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((HOST, port))
        except OSError:
            raise BenchError(f"port {port} on {HOST} is already in use; pick another "
                             "with --port") from None


def _store_uri(tracking_uri: str | None) -> str:
    from benchmark.tracking import existing_store_uri

    uri = existing_store_uri(tracking_uri)
    if uri.startswith(("http://", "https://")):
        raise BenchError(f"{uri} is already a tracking server: open it in a browser")
    return uri


def mlflow_command(store: str, port: int) -> list[str]:
    mlflow = shutil.which("mlflow", path=str(Path(sys.executable).parent)) or "mlflow"
    return [mlflow, "server", "--backend-store-uri", store, "--host", HOST, "--port",
            str(port), "--workers", "1"]


def dashboard_command(storage: str, port: int) -> list[str] | None:
    """The optuna-dashboard command line, or None when the package is not installed."""
    found = shutil.which("optuna-dashboard", path=str(Path(sys.executable).parent))
    found = found or shutil.which("optuna-dashboard")
    if found is None:
        return None
    return [found, storage, "--host", HOST, "--port", str(port)]


def _experiment_address(store: str, suite: str | None, port: int) -> str:
    address = f"http://{HOST}:{port}"
    if suite is None:
        return address
    from benchmark.suites import suite_name
    from benchmark.tracking import experiment_name
    from reports.store import open_store

    experiment = open_store(store).experiment_by_name(experiment_name(suite_name(suite)))
    if experiment is None:
        raise BenchError(f"suite {suite!r} has no experiment in {store}")
    # The runs table itself (MLflow 3.18's route), not the experiment's overview page, in the
    # results view `bench run` stored in the experiment (when it did).
    from benchmark.tracking.records import SHARED_VIEW_PREFIX, VIEW_KEY

    view = f"?viewStateShareKey={VIEW_KEY}" if SHARED_VIEW_PREFIX + VIEW_KEY in experiment.tags \
        else ""
    return f"{address}/#/experiments/{experiment.experiment_id}/runs{view}"


def _stop(process: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGTERM)
    try:
        process.wait(timeout=10)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()


def serve(tracking_uri: str | None = None, suite: str | None = None, port: int = 5000,
          study_storage: str | None = None, dashboard_port: int = 8080) -> None:
    """Start the servers, print their addresses, and wait until interrupted."""
    store = _store_uri(tracking_uri)
    _check_port(port)
    address = _experiment_address(store, suite, port)
    dashboard = None
    if study_storage is not None:
        from studies.storage import check_storage

        check_storage(study_storage)
        if dashboard_port == port:  # both probes bind and release it: the second server fails
            raise BenchError(f"--dashboard-port {dashboard_port} is --port's too; give another")
        _check_port(dashboard_port)
        dashboard = dashboard_command(study_storage, dashboard_port)
        if dashboard is None:
            print("optuna-dashboard is not installed (pip install optuna-dashboard): serving "
                  "MLflow only", file=sys.stderr)
    # The address first: the servers' own logs follow on the same terminal.
    print(f"MLflow UI: {address}  (store {store})", flush=True)
    processes = [subprocess.Popen(mlflow_command(store, port), start_new_session=True)]
    try:
        if dashboard is not None:
            processes.append(subprocess.Popen(dashboard, start_new_session=True))
            print(f"Optuna dashboard: http://{HOST}:{dashboard_port}", flush=True)
        while all(process.poll() is None for process in processes):
            time.sleep(0.5)
        raise BenchError(f"a server stopped (exit code "
                         f"{next(p.returncode for p in processes if p.poll() is not None)})")
    finally:
        for process in processes:
            _stop(process)
