"""Crash safety: `bench run` killed with SIGKILL during data generation, training, evaluation
and logging, then started again, ends as an uninterrupted run does.

Everything is real: a `python -m benchmark.cli run` subprocess on an SQLite store in a tmp
folder, watched from here (the data folder, the checkpoint folder and the store, read-only) and
killed with SIGKILL when it reaches each point; the uninterrupted run to compare with is the same
suite run once without a kill.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from benchmark import cli
from benchmark.claims import OWNER_TAG, STALE_TAG
from benchmark.tracking import UNIT_KEY_TAG

pytestmark = pytest.mark.usefixtures("isolated_mlflow")

REPO_ROOT = Path(__file__).resolve().parents[1]
STEPS = 120
# The smoke preset's dataset (so the session's smoke dataset serves the uninterrupted run), more
# training steps so that a kill can land between checkpoints, and two protocols to evaluate.
SUITE = f"""
name = "crash"
agents = ["cpv-full"]
protocols = ["1,1", "2,2"]
seeds = [0]
preset = "crash"

[presets.crash]
observation = "symbolic"
device = "cpu"
imitation_samples = 256
[presets.crash.dataset]
num_samples = 256
test_references_per_skill = 2
[presets.crash.train]
steps = {STEPS}
batch_size = 32
checkpoint_every = 20
log_every = 20
[presets.crash.eval]
episodes_scale = 0.1
"""


def bench_command(suite: Path, uri: str, work: Path) -> list[str]:
    return [sys.executable, "-m", "benchmark.cli", "run", "--suite", str(suite),
            "--tracking-uri", uri, "--work-dir", str(work), "--no-progress", "--threads", "1"]


def bench_env() -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "MLFLOW_DISABLE_TELEMETRY": "true",
           "OMP_NUM_THREADS": "1"}
    env.pop("MLFLOW_TRACKING_URI", None)
    return env


class Store:
    """Read-only looks into the SQLite file of the MLflow store while `bench run` writes it."""

    def __init__(self, db: Path) -> None:
        self.db = db

    def rows(self, query: str, *args: object) -> list[tuple]:
        if not self.db.exists():
            return []
        try:
            with sqlite3.connect(f"file:{self.db}?mode=ro", uri=True, timeout=5) as connection:
                return connection.execute(query, args).fetchall()
        except sqlite3.OperationalError:  # not migrated yet, or busy: look again shortly
            return []

    def running_metric(self, seed: int, key: str, step: int | None = None) -> float | None:
        """When (epoch seconds) a RUNNING run of ``seed`` logged ``key`` (at ``step``)."""
        found = self.rows(
            "SELECT m.timestamp FROM metrics m JOIN runs r ON m.run_uuid = r.run_uuid "
            "JOIN tags t ON t.run_uuid = r.run_uuid AND t.key = 'seed' AND t.value = ? "
            "WHERE r.status = 'RUNNING' AND m.key = ? AND (? IS NULL OR m.step = ?)",
            str(seed), key, step, step)
        return found[0][0] / 1000 if found else None


def evaluating(store: Store, checkpoints: Path, seed: int) -> bool:
    """Training of ``seed`` logged its last step and then wrote its last checkpoint."""
    logged = store.running_metric(seed, "losses/total", STEPS)
    return logged is not None and any(path.stat().st_mtime >= logged - 0.01
                                      for path in checkpoints.glob("*.pt"))


@dataclass
class KillPoint:
    name: str
    reached: Callable[[], bool]


@dataclass
class Chain:
    """What the killed-and-restarted invocations left, and what each kill found."""

    uri: str
    db: Path
    work: Path
    outcomes: list[str] = field(default_factory=list)
    """per kill point: 'killed' or 'finished first' (the run ended before the point came)"""
    checkpoint_steps: list[int] = field(default_factory=list)


def run_until(command: list[str], point: KillPoint, timeout: float = 240) -> str:
    """Start `bench run`, SIGKILL it once ``point`` is reached; 'killed' or 'finished first'."""
    process = subprocess.Popen(command, cwd=REPO_ROOT, env=bench_env(), start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + timeout
    try:
        while process.poll() is None and time.monotonic() < deadline:
            if point.reached():
                process.send_signal(signal.SIGKILL)  # the main process only, as the OOM killer
                process.wait()
                return "killed"
            time.sleep(0.02)
        assert process.poll() is not None, f"no exit and no {point.name} in {timeout} s"
        assert process.returncode == 0, process.stderr.read().decode()[-2000:]
        return "finished first"
    finally:
        _end_session(process)


def _end_session(process: subprocess.Popen) -> None:
    """Dataset pool workers of a killed run may outlive it by a moment; end them too."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    if process.stderr:
        process.stderr.close()


def checkpoint_steps(work: Path) -> list[int]:
    import torch

    steps = []
    for path in sorted((work / "checkpoints").glob("*.pt")):
        steps.append(torch.load(path, weights_only=True)["extra"]["step"])
    return steps


def scratch_folders(work: Path) -> list[Path]:
    return list((work / "data").glob(".craftworld-*.tmp*")) if (work / "data").is_dir() else []


@pytest.fixture(scope="module")
def suite_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("suite") / "crash.toml"
    path.write_text(SUITE)
    return path


@pytest.fixture(scope="module")
def killed_chain(tmp_path_factory, migrated_store, suite_file) -> Chain:
    """From an empty work folder: killed in data generation, training, evaluation and
    logging, then run to the end."""
    root = tmp_path_factory.mktemp("killed")
    db, work = root / "mlflow.db", root / "work"
    shutil.copyfile(migrated_store, db)
    chain = Chain(f"sqlite:///{db}", db, work)
    store = Store(db)
    checkpoints = work / "checkpoints"
    points = [
        KillPoint("data generation", lambda: bool(scratch_folders(work))),
        KillPoint("training", lambda: any(checkpoints.glob("*.pt"))),
        KillPoint("evaluation", lambda: evaluating(store, checkpoints, 0)),
        KillPoint("logging",
                  lambda: store.running_metric(0, "eval/imitation_accuracy") is not None),
    ]
    command = bench_command(suite_file, chain.uri, work)
    for point in points:
        chain.outcomes.append(run_until(command, point))
        chain.checkpoint_steps.append(max(checkpoint_steps(work) or [0]))
    final = subprocess.run(command, cwd=REPO_ROOT, env=bench_env(), capture_output=True,
                           text=True, timeout=240)
    assert final.returncode == 0, final.stderr[-2000:]
    return chain


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, migrated_store, smoke_dataset, suite_file,
                  torch_one_thread) -> str:
    """The same suite, never killed, run in this process (one torch thread, as the killed
    ones; its dataset: the session's smoke dataset, of the same config)."""
    root = tmp_path_factory.mktemp("uninterrupted")
    db, work = root / "mlflow.db", root / "work"
    shutil.copyfile(migrated_store, db)
    shutil.copytree(smoke_dataset, work / "data" / smoke_dataset.name)
    command = bench_command(suite_file, f"sqlite:///{db}", work)
    assert cli.main(command[3:]) == 0
    return f"sqlite:///{db}"


def all_runs(uri: str) -> list:
    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name("skill-bench/crash")
    return list(client.search_runs([experiment.experiment_id], max_results=1000))


def finished_children(uri: str) -> dict[str, object]:
    children = [run for run in all_runs(uri) if UNIT_KEY_TAG in run.data.tags]
    finished = [run for run in children if run.info.status == "FINISHED"]
    keys = [run.data.tags[UNIT_KEY_TAG] for run in finished]
    assert len(keys) == len(set(keys)), "a unit has two FINISHED runs"
    return {run.data.tags["seed"]: run for run in finished}


@pytest.mark.slow
def test_kills_land_in_each_phase(killed_chain):
    """The kills hit what they aimed at (a kill point the run outran would test nothing)."""
    outcomes = dict(zip(["data", "training", "evaluation", "logging"], killed_chain.outcomes,
                        strict=True))
    # Logging is the shortest phase (a few artifact copies): a kill may come too late for it.
    assert outcomes["data"] == outcomes["training"] == outcomes["evaluation"] == "killed", (
        outcomes)
    print(f"kill points: {outcomes}; checkpoint steps after each: "
          f"{killed_chain.checkpoint_steps}")
    # Training was interrupted part way (the restart resumed from a checkpoint), evaluation
    # after training had ended.
    assert 0 < killed_chain.checkpoint_steps[1] < STEPS
    assert killed_chain.checkpoint_steps[2] == STEPS


@pytest.mark.slow
def test_one_finished_run_per_unit_and_none_running(killed_chain):
    runs = all_runs(killed_chain.uri)
    assert "RUNNING" not in {run.info.status for run in runs}
    assert set(finished_children(killed_chain.uri)) == {"0"}
    # Every run a kill left behind was recognised as stale on restart and failed.
    failed = [run for run in runs if run.info.status == "FAILED"]
    assert failed, "the kills left no run behind"
    assert all(STALE_TAG in run.data.tags for run in failed)
    assert all(OWNER_TAG in run.data.tags for run in runs)
    parents = [run for run in runs if run.data.tags.get("skill_bench.kind") == "suite"]
    assert sum(run.info.status == "FINISHED" for run in parents) >= 1


@pytest.mark.slow
def test_the_dataset_is_built_once_and_reused(killed_chain):
    folders = [p for p in (killed_chain.work / "data").iterdir() if not p.name.startswith(".")]
    assert len(folders) == 1
    assert scratch_folders(killed_chain.work) == []  # the killed build's scratch was removed
    parents = [run for run in all_runs(killed_chain.uri)
               if run.data.tags.get("skill_bench.kind") == "suite"]
    reused = {run.data.params.get("dataset.reused") for run in parents
              if run.info.start_time > min(r.info.start_time for r in parents)}
    assert reused == {"true"}  # every invocation after the one that built it reused it


@pytest.mark.slow
def test_killed_runs_end_with_the_uninterrupted_metrics(killed_chain, uninterrupted):
    resumed, straight = finished_children(killed_chain.uri), finished_children(uninterrupted)
    assert set(resumed) == set(straight) == {"0"}
    client = MlflowClient(tracking_uri=killed_chain.uri)
    straight_client = MlflowClient(tracking_uri=uninterrupted)
    for seed, run in resumed.items():
        other = straight[seed]
        assert run.data.tags[UNIT_KEY_TAG] == other.data.tags[UNIT_KEY_TAG]
        measured = {k: v for k, v in other.data.metrics.items()
                    if not k.startswith(("time/", "throughput/"))}
        assert {k: run.data.metrics.get(k) for k in measured} == pytest.approx(measured)
        # The whole training record, not only its last point, as if never interrupted.
        history = [(p.step, p.value) for p in client.get_metric_history(run.info.run_id,
                                                                       "losses/total")]
        expected = [(p.step, p.value) for p in straight_client.get_metric_history(
            other.info.run_id, "losses/total")]
        assert sorted(set(history)) == sorted(expected)


def test_only_abandoned_builds_of_this_machine_are_removed(tmp_path):
    from benchmark.claims import machine
    from benchmark.storage import remove_abandoned

    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    folder = tmp_path / "craftworld-abc"
    names = {"killed": f".{folder.name}.tmp~{machine()}~{ended.pid}~x1",
             "running": f".{folder.name}.tmp~{machine()}~{os.getpid()}~x2",
             "elsewhere": f".{folder.name}.tmp~other@1234~{ended.pid}~x3",
             "another dataset": f".craftworld-def.tmp~{machine()}~{ended.pid}~x4"}
    for name in names.values():
        (tmp_path / name).mkdir()
    assert remove_abandoned(tmp_path, folder.name) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        name for key, name in names.items() if key != "killed")


# --- a store that survives its birth ----------------------------------------------------------
# The crash suite at a few steps and one protocol: what matters is that it runs.
TINY_SUITE = (SUITE.replace('"crash"', '"birth"').replace(f"steps = {STEPS}", "steps = 4")
              .replace('["1,1", "2,2"]', '["1,1"]').replace("presets.crash", "presets.birth"))
OPEN_STORE = "import sys; from benchmark.tracking import Tracker; Tracker(sys.argv[1])"


def store_tables(db: Path) -> set[str]:
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as connection:
        return {row[0] for row in connection.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table'")}


def store_scratch(folder: Path) -> list[Path]:
    return [path for path in folder.iterdir() if ".tmp~" in path.name]


def open_store_until(db: Path, reached: Callable[[], bool], timeout: float = 120) -> str:
    """Start a process that creates the store ``db``; SIGKILL it once ``reached``."""
    process = subprocess.Popen([sys.executable, "-c", OPEN_STORE, f"sqlite:///{db}"],
                               cwd=db.parent, env=bench_env(), stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + timeout
    try:
        while process.poll() is None and time.monotonic() < deadline:
            if reached():
                process.kill()
                process.wait()
                return "killed"
            time.sleep(0.005)
        assert process.returncode == 0, "the store's creation failed without a kill"
        return "finished first"
    finally:
        _end_session(process)


@pytest.mark.slow
def test_a_store_killed_at_its_birth_is_whole_or_absent(tmp_path, migrated_store, work_dir):
    """SIGKILL while MLflow creates a fresh store's tables (as soon as it starts writing, part
    way, and late), each on the store the last kill left: never half a store; then the next
    `bench run` opens it and runs."""
    whole = store_tables(migrated_store)
    db = tmp_path / "mlflow.db"

    def size_of(path: Path) -> int:
        try:
            return path.stat().st_size
        except FileNotFoundError:  # the store's journal comes and goes as it commits
            return 0

    def scratch_at_least(size: int) -> Callable[[], bool]:
        return lambda: any(size_of(path) >= size for path in store_scratch(tmp_path))

    outcomes = []
    for point in (scratch_at_least(1), scratch_at_least(100_000), scratch_at_least(600_000)):
        outcomes.append(open_store_until(db, point))
        assert not db.exists() or store_tables(db) == whole, "a kill left half a store"
    assert outcomes.count("killed") >= 2, outcomes
    suite = tmp_path / "birth.toml"
    suite.write_text(TINY_SUITE)
    done = subprocess.run(bench_command(suite, f"sqlite:///{db}", work_dir), cwd=tmp_path,
                          env=bench_env(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert store_tables(db) == whole
    assert store_scratch(tmp_path) == []  # the killed creators' scratch files were removed
    client = MlflowClient(tracking_uri=f"sqlite:///{db}")
    experiment = client.get_experiment_by_name("skill-bench/birth")
    runs = client.search_runs([experiment.experiment_id])
    assert {run.info.status for run in runs} == {"FINISHED"}


@pytest.mark.slow
def test_two_processes_creating_one_store_agree(tmp_path, migrated_store):
    """Two processes that open a fresh store at once both succeed, on one whole store."""
    db = tmp_path / "mlflow.db"
    command = [sys.executable, "-c", OPEN_STORE + "; print(Tracker(sys.argv[1]).experiment('x'))",
               f"sqlite:///{db}"]
    processes = [subprocess.Popen(command, cwd=tmp_path, env=bench_env(), text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE)
                 for _ in range(2)]
    results = [process.communicate(timeout=300) for process in processes]
    assert [process.returncode for process in processes] == [0, 0], results
    assert {out.strip() for out, _ in results} == {"1"}  # both found the one experiment
    assert store_tables(db) == store_tables(migrated_store)
    assert store_scratch(tmp_path) == []


# --- Ctrl-C and SIGTERM at every phase -------------------------------------------------------
def scratch_anywhere(work: Path) -> list[Path]:
    return [path for path in work.rglob("*") if ".tmp~" in path.name] if work.is_dir() else []


def signal_at(command: list[str], point: KillPoint, signum: int, timeout: float = 240
              ) -> tuple[str, int, str]:
    """Start `bench run`, send ``signum`` once ``point`` is reached (Ctrl-C to the whole
    process group, as a terminal does; SIGTERM to the main process, as `kill` does); returns
    (outcome, exit code, stderr)."""
    process = subprocess.Popen(command, cwd=REPO_ROOT, env=bench_env(), start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + timeout
    outcome = "finished first"
    try:
        while process.poll() is None and time.monotonic() < deadline:
            if point.reached():
                if signum == signal.SIGINT:
                    os.killpg(process.pid, signum)
                else:
                    process.send_signal(signum)
                outcome = "signalled"
                break
            time.sleep(0.001)
        _, err = process.communicate(timeout=120)  # it must end by itself, and soon
        return outcome, process.returncode, err
    finally:
        _end_session(process)


PHASES = {
    "dataset build, Ctrl-C": (signal.SIGINT, "data"),
    "training, SIGTERM": (signal.SIGTERM, "training"),
    "checkpoint write, SIGTERM": (signal.SIGTERM, "checkpoint"),
    "evaluation, Ctrl-C": (signal.SIGINT, "evaluation"),
    "logging, SIGTERM": (signal.SIGTERM, "logging"),
}


@pytest.mark.slow
@pytest.mark.parametrize("phase", list(PHASES))
def test_a_signal_at_any_phase_ends_the_run_killed_in_one_line(phase, tmp_path, migrated_store,
                                                               smoke_dataset):
    signum, where = PHASES[phase]
    db, work = tmp_path / "mlflow.db", tmp_path / "work"
    shutil.copyfile(migrated_store, db)
    if where != "data":
        shutil.copytree(smoke_dataset, work / "data" / smoke_dataset.name)
    suite = tmp_path / "crash.toml"
    # Checkpoints every 2 steps: a signal sent when a scratch checkpoint appears lands in a write.
    suite.write_text(SUITE.replace("checkpoint_every = 20", "checkpoint_every = 2")
                     if where == "checkpoint" else SUITE)
    store, checkpoints = Store(db), work / "checkpoints"
    reached = {
        "data": lambda: bool(scratch_folders(work)),
        "training": lambda: any(checkpoints.glob("*.pt")),
        "checkpoint": lambda: checkpoints.is_dir() and bool(scratch_anywhere(checkpoints)),
        "evaluation": lambda: evaluating(store, checkpoints, 0),
        "logging": lambda: store.running_metric(0, "eval/imitation_accuracy") is not None,
    }[where]
    uri = f"sqlite:///{db}"
    outcome, code, err = signal_at(bench_command(suite, uri, work), KillPoint(where, reached),
                                   signum)
    assert outcome == "signalled", (phase, code, err[-2000:])
    assert code == 128 + signum, (code, err[-2000:])
    # The ending is one line, the last; before it only the run's own "unit k/n: ..." lines.
    lines = err.strip().splitlines()
    assert "Traceback" not in err, err[-2000:]
    assert lines[-1] == ("interrupted" if signum == signal.SIGINT else "terminated (SIGTERM)"), (
        err[-2000:])
    assert all(re.match(r"unit \d+/\d+: ", line) for line in lines[:-1]), err[-2000:]
    statuses = {run.info.status for run in all_runs(uri)} if where != "data" else set()
    assert "RUNNING" not in statuses and "FAILED" not in statuses, statuses
    if where != "data":
        assert "KILLED" in statuses
    assert scratch_anywhere(work) == [], "a signal left scratch behind"
    checkpoint_steps(work)  # every checkpoint left loads: none was cut short by the signal


@pytest.mark.slow
def test_a_checkpoint_scratch_of_a_killed_writer_is_removed_at_the_next_start(
        tmp_path, tracking_uri, work_dir, torch_one_thread):
    """A SIGKILL inside a checkpoint write leaves its scratch file; the next run removes it."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    from benchmark.claims import machine

    checkpoints = work_dir / "checkpoints"
    checkpoints.mkdir(parents=True)
    left = checkpoints / f".abc.pt.tmp~{machine()}~{dead.pid}~x1.tmp"
    live = checkpoints / f".abc.pt.tmp~{machine()}~{os.getpid()}~x2.tmp"
    left.write_bytes(b"half a checkpoint")
    live.write_bytes(b"a write in progress")
    suite = tmp_path / "birth.toml"
    suite.write_text(TINY_SUITE)
    assert cli.main(bench_command(suite, tracking_uri, work_dir)[3:]) == 0
    assert not left.exists() and live.exists()


FINALISER_GETS_SIGNAL = """
import os, signal, sys, time
from benchmark.cli import install_signal_handlers
from benchmark.errors import Terminated

install_signal_handlers()


class Finalised:
    def __del__(self):
        os.kill(os.getpid(), int(sys.argv[1]))
        for _ in range(1000):  # the handler runs here, inside the finaliser
            pass


try:
    Finalised()
    time.sleep(2)
    sys.exit(0)
except Terminated as ended:
    sys.exit(int(ended.code))
except KeyboardInterrupt:
    sys.exit(130)
"""


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "Ctrl-C"])
def test_a_signal_that_lands_in_a_finaliser_still_stops_the_process(signum):
    """Python drops an exception raised in a __del__ or weakref callback: a SIGTERM landing in
    one (seen in CI, in SQLAlchemy's) let the run finish with exit 0, and so did a Ctrl-C in a
    study (multiprocessing's Finalize). It is raised again outside the finaliser, so the
    process ends 143 or 130 as for any other SIGTERM or Ctrl-C."""
    ended = subprocess.run([sys.executable, "-c", FINALISER_GETS_SIGNAL, str(int(signum))],
                           cwd=REPO_ROOT, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
                           capture_output=True, text=True, timeout=120)
    assert ended.returncode == 128 + signum, ended.stderr


SIGNAL_AFTER_THE_ANSWER = """
import os, sys, time
from benchmark import cli


class Finalised:  # a finaliser that runs during the exit, as SQLAlchemy's and Pool's do
    def __del__(self):
        os.kill(os.getpid(), SIGNUM)
        time.sleep(0.05)


sys.argv = ["bench", "suites"]
code = cli.run()
os.kill(os.getpid(), SIGNUM)
leftover = Finalised()
time.sleep(0.05)
sys.exit(code)
"""


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "Ctrl-C"])
def test_a_signal_after_the_answer_changes_nothing(signum):
    """A signal that lands once `bench` has answered (its work done, its output printed) has
    nothing left to stop: the exit code stays the answer's and nothing more is written. Before,
    one landing during the exit ended the process by the signal with no line, or, dropped in a
    finaliser and redelivered by a timer that outlived its handler, by SIGALRM."""
    script = SIGNAL_AFTER_THE_ANSWER.replace("SIGNUM", str(int(signum)))
    ended = subprocess.run([sys.executable, "-c", script],
                           cwd=REPO_ROOT, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
                           capture_output=True, text=True, timeout=120)
    assert ended.returncode == 0, (ended.returncode, ended.stderr[-2000:])
    assert ended.stderr == "" and "sota" in ended.stdout


@pytest.mark.parametrize("raised", [KeyboardInterrupt, RuntimeError])
def test_a_second_ctrl_c_waits_for_the_runs_end_to_be_written(raised, tracking_uri,
                                                              monkeypatch):
    """The first Ctrl-C (or an error) ends the run; a second one that lands while its status
    is written comes once it is written (cut there, the run stayed RUNNING and the store
    locked)."""
    from benchmark.tracking import Tracker

    tracker = Tracker(tracking_uri)
    run_id = tracker.client.create_run(tracker.experiment("crash")).info.run_id
    real = tracker.client.set_terminated

    def second_ctrl_c_meanwhile(*args, **kwargs):
        signal.raise_signal(signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(tracker.client, "set_terminated", second_ctrl_c_meanwhile)
    with pytest.raises(KeyboardInterrupt), tracker.ending(run_id, None):
        raise raised
    assert tracker.client.get_run(run_id).info.status == (
        "KILLED" if raised is KeyboardInterrupt else "FAILED")


def test_a_store_error_is_not_logged_beside_the_one_raised(caplog):
    """MLflow logs a store error with its traceback before it raises it; bench handles the
    raised one (retried, said in one line), so the logged copy, from the heartbeat thread or
    any other, does not reach the terminal. Other records of that logger still do."""
    import logging
    import threading

    import benchmark.tracking.store  # noqa: F401 - its import installs the filter
    from benchmark.claims import HEARTBEAT_THREAD

    logger = logging.getLogger("mlflow.store.db.utils")
    caplog.set_level(logging.INFO, logger=logger.name)

    def log_an_error() -> None:
        logger.error("SQLAlchemy database error. The following exception is caught.\n%s",
                     "(sqlite3.OperationalError) database or disk is full")

    for name in (HEARTBEAT_THREAD, "other"):
        thread = threading.Thread(target=log_an_error, name=name)
        thread.start()
        thread.join()
    logger.info("Creating initial MLflow database tables...")
    assert [record.getMessage() for record in caplog.records] == [
        "Creating initial MLflow database tables..."]


INTERRUPT_IN_CODE_RUN_FROM_A_STRING = """
import sys
from benchmark import cli


def interrupted_in_a_dataclass_being_made(_args):
    exec("raise KeyboardInterrupt")  # as a Ctrl-C landing while dataclasses builds a function


cli.COMMANDS["suites"] = interrupted_in_a_dataclass_being_made
sys.argv = ["bench", "suites"]
sys.exit(cli.run())
"""


def test_a_ctrl_c_caught_inside_code_run_from_a_string_still_exits_130(tmp_path):
    """Run as ``python -m`` (as the tests and job scripts run `bench`), Python marks a
    KeyboardInterrupt that passed through code it ran from a string as unhandled, caught or
    not, and ends the process by SIGINT after its exit (CI saw exit -2 after "interrupted" from
    `bench study`). `bench` answers 130, its one line, and exits with that code."""
    (tmp_path / "interrupted_bench.py").write_text(INTERRUPT_IN_CODE_RUN_FROM_A_STRING)
    ended = subprocess.run([sys.executable, "-m", "interrupted_bench"], cwd=REPO_ROOT,
                           env={**os.environ, "PYTHONPATH": f"{REPO_ROOT}:{tmp_path}"},
                           capture_output=True, text=True, timeout=120)
    assert ended.returncode == 130, (ended.returncode, ended.stderr[-2000:])
    assert ended.stderr == "interrupted\n"


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "Ctrl-C"])
def test_a_signal_while_bench_imports_is_one_line(signum):
    """The `bench` command takes signals before it imports its package (0.3-0.5 s): a signal
    then ends it with one line and 128+N, as later. Before, Ctrl-C there printed a
    KeyboardInterrupt traceback and SIGTERM killed it silently. Sent at several moments of the
    import; one that lands after the answer leaves exit 0 and the answer."""
    bench = Path(sys.executable).with_name("bench")
    assert bench.exists(), "the console script is installed by `make setup`"
    line = "interrupted" if signum == signal.SIGINT else "terminated (SIGTERM)"
    for delay in (0.25, 0.35):  # after Python's own start (tens of ms), inside the import
        process = subprocess.Popen([str(bench), "suites"], cwd=REPO_ROOT, text=True,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   env={**os.environ, "MLFLOW_DISABLE_TELEMETRY": "true"})
        time.sleep(delay)
        process.send_signal(signum)
        out, err = process.communicate(timeout=120)
        if process.returncode == 0:
            assert "sota" in out and err == "", err[-2000:]
        else:
            assert (process.returncode, err) == (128 + signum, line + "\n"), err[-2000:]
