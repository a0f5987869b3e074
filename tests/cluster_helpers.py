"""What the engine tests share (tests/test_executors.py, test_study_executors.py,
test_slurm.py): which engines are installed, a fresh store and work folder per run, and `bench`
started in a process of its own, as a user starts it."""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import optuna
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
HAVE_RAY = importlib.util.find_spec("ray") is not None
HAVE_SUBMITIT = importlib.util.find_spec("submitit") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="Ray is not installed: "
                               "pip install 'skill-bench[ray]'")
needs_submitit = pytest.mark.skipif(not HAVE_SUBMITIT, reason="submitit is not installed: "
                                    "pip install 'skill-bench[slurm]'")


def bench_env(**extra: str) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "MLFLOW_DISABLE_TELEMETRY": "true",
           "OMP_NUM_THREADS": "1", **extra}
    env.pop("MLFLOW_TRACKING_URI", None)
    return env


def fresh_store(root: Path, migrated_store: Path, smoke_dataset: Path) -> tuple[Path, str, Path]:
    """(database, its URI, a work folder already holding the smoke dataset)."""
    db, work = root / "mlflow.db", root / "work"
    shutil.copyfile(migrated_store, db)
    shutil.copytree(smoke_dataset, work / "data" / smoke_dataset.name)
    return db, f"sqlite:///{db}", work


def run_bench(args: list[str], **env: str) -> subprocess.Popen:
    """`bench ARGS` in a session of its own (killed as a group if the test gives up)."""
    return subprocess.Popen([sys.executable, "-m", "benchmark.cli", *args], cwd=REPO_ROOT,
                            env=bench_env(**env), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def parent_pid(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return None


def finished(process: subprocess.Popen, timeout: float = 1500) -> tuple[str, str]:
    """(stdout, stderr) of a `bench` that must exit 0 within ``timeout`` seconds; killed, with
    its children, if it does not."""
    try:
        out, err = process.communicate(timeout=timeout)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 0, err[-3000:]
    return out, err


# --- a small study: `bench study` on the engines (test_study_executors.py, test_slurm.py) ---
TRIALS = 3
STUDY_NAME = "lr-engines"


def study_args(uri: str, work: Path, storage: str, *extra: str) -> list[str]:
    """A 3-trial search of cpv-full's learning rate on the smoke preset; no pruner, so that a
    trial's value does not depend on which trials ended before it."""
    return ["study", "field", "--agent", "cpv-full", "--field", "learning_rate", "--low", "1e-4",
            "--high", "1e-2", "--log", "--preset", "smoke", "--protocols", "1_1,2_2",
            "--storage", storage, "--study-name", STUDY_NAME, "--n-trials", str(TRIALS),
            "--pruner", "none", "--tracking-uri", uri, "--work-dir", str(work), "--no-progress",
            *extra]


def trials_of(journal: Path) -> dict[int, tuple[dict, float | None, str]]:
    """number -> (params, value, state) of the study's trials."""
    storage = optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(journal)))
    study = optuna.load_study(study_name=STUDY_NAME, storage=storage)
    return {t.number: (t.params, t.value, t.state.name) for t in study.trials}


class socket_bound:
    """A TCP port bound but not listening: a connection to it is refused."""

    def __enter__(self) -> int:
        import socket

        self.socket = socket.socket()
        self.socket.bind(("127.0.0.1", 0))
        return self.socket.getsockname()[1]

    def __exit__(self, *_: object) -> None:
        self.socket.close()
