"""Test-wide settings: keep mlflow from phoning home while the suite runs."""

import os

os.environ["MLFLOW_DISABLE_TELEMETRY"] = "true"
import shutil
import signal
from pathlib import Path

import pytest

# `make check` runs the tests in 2 pytest-xdist workers (a file each at a time). OpenMP threads
# that spin-wait against another process's run many times slower: they sleep instead (as `bench`
# sets for itself), and each worker's own torch steps use 1 thread.
XDIST_WORKER = bool(os.environ.get("PYTEST_XDIST_WORKER"))
if XDIST_WORKER:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


# A shell without job control (a script, `cmd &`, CI runners) starts background jobs with SIGINT
# ignored, and an ignored signal stays ignored across exec: the Ctrl-C tests then fail, in this
# process (no KeyboardInterrupt) and in the `bench` processes they start, which inherit it.
# Tests run as a terminal's foreground job does: a handler set here is reset to the default in
# every child at exec.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_configure(config) -> None:
    if XDIST_WORKER:
        import torch

        torch.set_num_threads(1)


@pytest.fixture(scope="session")
def migrated_store(tmp_path_factory) -> Path:
    """One MLflow SQLite database migrated once per session (migrating costs seconds)."""
    from benchmark.tracking import Tracker

    path = tmp_path_factory.mktemp("migrated-store") / "mlflow.db"
    Tracker(f"sqlite:///{path}")
    _forget_tracking_uri()
    return path


@pytest.fixture
def tracking_uri(tmp_path, migrated_store) -> str:
    """A fresh, already migrated SQLite store in this test's tmp_path."""
    target = tmp_path / "mlflow.db"
    shutil.copyfile(migrated_store, target)
    return f"sqlite:///{target}"


@pytest.fixture(scope="session")
def smoke_dataset(tmp_path_factory) -> Path:
    """The smoke preset's dataset, built once per session; returns its folder."""
    from benchmark.data.dataset import DatasetConfig, make_dataset
    from benchmark.suites import load_preset

    root = tmp_path_factory.mktemp("smoke-data")
    config = DatasetConfig(**load_preset("smoke").dataset)
    folder, _ = make_dataset(config, root, progress=False)
    return folder


@pytest.fixture
def work_dir(tmp_path, smoke_dataset) -> Path:
    """A `--work-dir` whose data/ already holds the smoke dataset (the runner reuses it)."""
    folder = tmp_path / "work"
    shutil.copytree(smoke_dataset, folder / "data" / smoke_dataset.name)
    return folder


@pytest.fixture(scope="module")
def torch_one_thread():
    """One torch thread: tiny batches on 2 busy cores run many times faster without OpenMP
    workers spinning against each other. Restores the previous count afterwards."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _forget_tracking_uri() -> None:
    """mlflow.set_tracking_uri (called by Tracker) also exports MLFLOW_TRACKING_URI; undo both."""
    import mlflow

    mlflow.set_tracking_uri(None)
    os.environ.pop("MLFLOW_TRACKING_URI", None)


@pytest.fixture
def isolated_mlflow():
    """Leave no tracking URI behind for later tests (the default store is ./mlflow.db)."""
    os.environ.pop("MLFLOW_TRACKING_URI", None)
    yield
    _forget_tracking_uri()
