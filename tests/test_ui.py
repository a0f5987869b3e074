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


def start_ui(uri: str, port: int, log: Path, cwd: Path) -> subprocess.Popen:
    """`bench ui --suite sota` in a process of its own, its output in ``log``. Not a pipe: one
    nobody drains fills with the server's request log (76 KB for one page load in a browser),
    and then the server stops answering and bench ui blocks on its exit message."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MLFLOW_DISABLE_TELEMETRY": "true"}
    with log.open("w") as sink:
        return subprocess.Popen(
            [sys.executable, "-m", "benchmark.cli", "ui", "--tracking-uri", uri, "--suite",
             "sota", "--port", str(port)],
            stdout=sink, stderr=subprocess.STDOUT, text=True, env=env, cwd=cwd)


def first_line(log: Path, process: subprocess.Popen, seconds: float = 60) -> str:
    """The first line ``process`` wrote to ``log`` (also after it has ended)."""
    deadline = time.monotonic() + seconds
    while True:
        text = log.read_text()
        if "\n" in text:
            return text.split("\n", 1)[0]
        assert process.poll() is None and time.monotonic() < deadline, (
            f"bench ui wrote no line to {log}: {text!r}")
        time.sleep(0.2)


def wait_for(url: str, body: dict, process: subprocess.Popen, log: Path,
             seconds: float = 90) -> dict:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        assert process.poll() is None, log.read_text()
        try:
            return post(url, body)
        except OSError:
            time.sleep(0.5)
    raise AssertionError(f"no answer from {url} in {seconds} s")


def port_is_free(port: int) -> bool:
    with socket.socket() as probe:
        return probe.connect_ex(("127.0.0.1", port)) != 0


@pytest.mark.slow
def test_ui_serves_the_suite_runs_and_stops_by_pid(tracking_uri, work_dir, tmp_path):
    run_suite(load_suite("sota"), load_preset("smoke"), tracking_uri, agents=["cpv-naive"],
              seeds=[0], work_dir=work_dir, progress=False)
    port = free_port()
    log = tmp_path / "ui.log"
    process = start_ui(tracking_uri, port, log, ROOT)
    try:
        api = f"http://127.0.0.1:{port}/api/2.0/mlflow"
        found = wait_for(f"{api}/experiments/search", {"max_results": 100}, process, log)
        experiment = next(e for e in found["experiments"] if e["name"] == "skill-bench/sota")
        runs = post(f"{api}/runs/search", {"experiment_ids": [experiment["experiment_id"]]})
        names = {run["info"]["run_name"] for run in runs["runs"]}
        assert {"cpv-naive-seed0", "sota-smoke"} <= names
    finally:
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=30)
    link = first_line(log, process)
    assert link.startswith(f"MLflow UI: http://127.0.0.1:{port}/#/experiments/")
    deadline = time.monotonic() + 15
    while not port_is_free(port) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert port_is_free(port)


def test_ui_without_a_store_is_one_line(tmp_path, capsys):
    code = cli.main(["ui", "--tracking-uri", f"sqlite:///{tmp_path / 'none.db'}"])
    error = capsys.readouterr().err
    assert code == 2 and error.count("\n") == 1 and "no tracking store" in error
    assert not (tmp_path / "none.db").exists()


def test_ui_refuses_one_port_for_both_servers(tracking_uri, tmp_path, capsys):
    journal = tmp_path / "journal.log"
    code = cli.main(["ui", "--tracking-uri", tracking_uri, "--port", "5123", "--study-storage",
                     str(journal), "--dashboard-port", "5123"])
    error = capsys.readouterr().err
    assert code == 2 and error == "error: --dashboard-port 5123 is --port's too; give another\n"
