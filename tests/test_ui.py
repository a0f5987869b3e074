"""`bench ui` in a real process: the MLflow server on 127.0.0.1 answers its REST API with the
suite's runs, and stopping `bench ui` by its PID stops the server too."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from benchmark import cli
from benchmark.runner import run_suite
from benchmark.suites import load_preset, load_suite

pytestmark = pytest.mark.usefixtures("torch_one_thread", "isolated_mlflow")
ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def post(url: str, body: dict) -> dict:
    request = urllib.request.Request(url, json.dumps(body).encode(),
                                     {"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=5) as response:
        return json.loads(response.read())


def wait_for(url: str, body: dict, process: subprocess.Popen, seconds: float = 90) -> dict:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        # A process whose output goes to a file has no stdout here: its exit code says enough.
        assert process.poll() is None, (process.stdout.read() if process.stdout
                                        else f"exit code {process.returncode}")
        try:
            return post(url, body)
        except OSError:
            time.sleep(0.5)
    raise AssertionError(f"no answer from {url} in {seconds} s")


def port_is_free(port: int) -> bool:
    with socket.socket() as probe:
        return probe.connect_ex(("127.0.0.1", port)) != 0


@pytest.mark.slow
def test_ui_serves_the_suite_runs_and_stops_by_pid(tracking_uri, work_dir):
    run_suite(load_suite("sota"), load_preset("smoke"), tracking_uri, agents=["cpv-naive"],
              seeds=[0], work_dir=work_dir, progress=False)
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MLFLOW_DISABLE_TELEMETRY": "true"}
    process = subprocess.Popen(
        [sys.executable, "-m", "benchmark.cli", "ui", "--tracking-uri", tracking_uri,
         "--suite", "sota", "--port", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
    try:
        api = f"http://127.0.0.1:{port}/api/2.0/mlflow"
        found = wait_for(f"{api}/experiments/search", {"max_results": 100}, process)
        experiment = next(e for e in found["experiments"] if e["name"] == "skill-bench/sota")
        runs = post(f"{api}/runs/search", {"experiment_ids": [experiment["experiment_id"]]})
        names = {run["info"]["run_name"] for run in runs["runs"]}
        assert {"cpv-naive-seed0", "sota-smoke"} <= names
    finally:
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=30)
    first_line = process.stdout.readline()
    assert first_line.startswith(f"MLflow UI: http://127.0.0.1:{port}/#/experiments/")
    deadline = time.monotonic() + 15
    while not port_is_free(port) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert port_is_free(port)


def test_ui_without_a_store_is_one_line(tmp_path, capsys):
    code = cli.main(["ui", "--tracking-uri", f"sqlite:///{tmp_path / 'none.db'}"])
    error = capsys.readouterr().err
    assert code == 2 and error.count("\n") == 1 and "no tracking store" in error
    assert not (tmp_path / "none.db").exists()
