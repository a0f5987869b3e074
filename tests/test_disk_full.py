"""A full disk is one line naming the file or folder that could not be written, exit 1, and
nothing half-written. The disk is filled for real: a child process runs under a file-size limit
(RLIMIT_FSIZE), which fails a write part-way with EFBIG, as a full disk fails it with ENOSPC
(Python ignores the SIGXFSZ that comes with it)."""

from __future__ import annotations

import errno
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from benchmark.storage import failed_writes_named

REPO_ROOT = Path(__file__).resolve().parents[1]


def _limited_to(size: int):
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, resource.RLIM_INFINITY))
    return limit


def _bench(args: list[str], tmp_path: Path, size: int) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "MLFLOW_DISABLE_TELEMETRY": "true",
           "OMP_NUM_THREADS": "1", "TMPDIR": str(tmp_path)}
    return subprocess.run([sys.executable, "-m", "benchmark.cli", *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300,
                          preexec_fn=_limited_to(size))


def test_a_dataset_build_on_a_full_disk_names_the_dataset_and_leaves_nothing(tmp_path):
    """numpy's savez raised the error without a file name: `error: No space left on device`."""
    root = tmp_path / "data"
    ended = _bench(["data", "make", "--samples", "500", "--root", str(root), "--workers", "1",
                    "--no-progress"], tmp_path, 64 * 1024)
    lines = ended.stderr.strip().splitlines()
    assert ended.returncode == 1 and len(lines) == 1, ended.stderr[-2000:]
    assert lines[0].startswith(f"error: {root}/craftworld-") and "too large" in lines[0]
    assert not root.exists()  # no dataset, no scratch, no empty folder


def test_a_checkpoint_on_a_full_disk_is_one_line(tmp_path):
    """torch.save wraps its file's error in a RuntimeError ("unexpected pos"): it was a
    two-traceback stack. Now the OSError naming the checkpoint, no scratch, no empty folder."""
    script = f"""
import resource, sys
from benchmark.agents import get_agent, make_config, save_checkpoint
agent = get_agent("cpv-full")(make_config("cpv-full"), (3, 33, 30), device="cpu", seed=0)
resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, resource.RLIM_INFINITY))
try:
    save_checkpoint(agent, {str(tmp_path / "checkpoints" / "unit.pt")!r})
except OSError as error:
    print(error.errno, error.filename)
    sys.exit(0)
sys.exit(1)
"""
    ended = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True,
                           text=True, timeout=300,
                           env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    assert ended.returncode == 0, ended.stderr[-2000:]
    assert ended.stdout.split() == [str(errno.EFBIG), str(tmp_path / "checkpoints" / "unit.pt")]
    assert not (tmp_path / "checkpoints").exists()


def test_a_full_tracking_store_is_one_line_at_once(tmp_path, migrated_store):
    """SQLite's "database or disk is full" came back from MLflow as a lock: it was retried
    for about 40 s, with a logged traceback each time, and ended in a traceback. SQLite says it
    for real here: the store's connections may not grow the file (PRAGMA max_page_count)."""
    import time

    from sqlalchemy import event

    from benchmark.tracking import Tracker

    store = tmp_path / "mlflow.db"
    store.write_bytes(migrated_store.read_bytes())
    tracker = Tracker(f"sqlite:///{store}")
    engine = tracker.client._tracking_client.store.engine

    @event.listens_for(engine, "connect")
    def no_more_pages(connection, _record) -> None:
        connection.execute("PRAGMA max_page_count = 1")  # at most the pages it has

    engine.dispose()  # new connections, each with the limit
    started = time.monotonic()
    with pytest.raises(OSError) as full:
        for index in range(1000):  # until the free pages inside the file are used up
            tracker.experiment(f"filling-{index}")
    assert (full.value.errno, full.value.filename) == (errno.ENOSPC, str(store))
    assert time.monotonic() - started < 20  # not retried as a lock (8 pauses: about 40 s)


def test_a_full_disk_names_the_file_where_the_writer_did_not(tmp_path):
    """Only a full disk's errors are named: the block may do more than write (a timeout
    without a name is not this path's), and an error that names its file keeps it."""
    target = tmp_path / "out.json"
    with pytest.raises(OSError) as unnamed, failed_writes_named(target):
        raise OSError(errno.ENOSPC, "No space left on device")
    assert (unnamed.value.errno, unnamed.value.filename) == (errno.ENOSPC, str(target))
    with pytest.raises(TimeoutError) as other, failed_writes_named(target):
        raise TimeoutError(errno.ETIMEDOUT, "timed out")
    assert other.value.filename is None
    with pytest.raises(OSError) as named, failed_writes_named(target):
        raise OSError(errno.ENOSPC, "No space left on device", "/elsewhere")
    assert named.value.filename == "/elsewhere"
    with pytest.raises(OSError) as wrapped, failed_writes_named(target):
        try:
            raise OSError(errno.ENOSPC, "No space left on device")
        except OSError as error:
            raise RuntimeError("[enforce fail at inline_container.cc] unexpected pos") from error
    assert (wrapped.value.errno, wrapped.value.filename) == (errno.ENOSPC, str(target))
    with pytest.raises(RuntimeError), failed_writes_named(target):
        try:
            raise OSError(errno.ENOSPC, "No space left on device")
        except OSError:
            raise RuntimeError("an error of its own, its context hidden") from None


def test_a_full_disk_under_a_copy_names_the_destination(monkeypatch, capsys):
    """A copy's error names its source first (`bench report` named its scratch in TMPDIR,
    which had room, when `--out` was full): the full disk is the destination's."""
    from benchmark import cli

    def copy_onto_a_full_disk(_args) -> None:
        raise OSError(errno.ENOSPC, "No space left on device", "/tmp/staged.csv", None,
                      "/full/out/cells.csv")

    monkeypatch.setitem(cli.COMMANDS, "agents", copy_onto_a_full_disk)
    assert cli.main(["agents"]) == 1
    assert capsys.readouterr().err == "error: /full/out/cells.csv: No space left on device\n"
