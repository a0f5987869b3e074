"""Several workers on one store: `bench run --workers 2` on one SQLite file, and the pieces that
make it safe across processes and machines (owners, heartbeats, stale runs, claims), each on a
real SQLite MLflow store.

(Two `bench study` workers on one Optuna journal file are tested in test_studies.py.)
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
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from benchmark import cli
from benchmark.claims import (
    GRACE_SECONDS,
    HEARTBEAT_TAG,
    OWNER_TAG,
    STALE_TAG,
    Heartbeat,
    is_live,
    owner,
    process_token,
)
from benchmark.errors import WorkerFailed
from benchmark.executors.remote import end_failed_units
from benchmark.machine import usable_cores
from benchmark.tracking import UNIT_KEY_TAG, Tracker, UnitSink

pytestmark = pytest.mark.usefixtures("isolated_mlflow")

REPO_ROOT = Path(__file__).resolve().parents[1]
SUITE = ('name = "pair"\nagents = ["cpv-full"]\nprotocols = ["1,1"]\nseeds = [0, 1]\n'
         'preset = "smoke"\n')


def bench_process(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "MLFLOW_DISABLE_TELEMETRY": "true",
           "OMP_NUM_THREADS": "1"}
    env.pop("MLFLOW_TRACKING_URI", None)
    return subprocess.run([sys.executable, "-m", "benchmark.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def suite_runs(uri: str, experiment: str = "skill-bench/pair") -> list:
    client = MlflowClient(tracking_uri=uri)
    found = client.get_experiment_by_name(experiment)
    return list(client.search_runs([found.experiment_id], max_results=1000)) if found else []


def check_one_finished_run_per_unit(runs: list, units: int) -> list:
    """The children: one FINISHED run per unit key, nothing left RUNNING, nothing else."""
    assert "RUNNING" not in {run.info.status for run in runs}
    children = [run for run in runs if UNIT_KEY_TAG in run.data.tags]
    assert [run.info.status for run in children] == ["FINISHED"] * units
    assert len({run.data.tags[UNIT_KEY_TAG] for run in children}) == units
    return children


@pytest.mark.slow
def test_two_workers_share_one_sqlite_store(tmp_path, tracking_uri, work_dir, migrated_store,
                                            torch_one_thread):
    suite = tmp_path / "pair.toml"
    suite.write_text(SUITE)
    args = ["run", "--suite", str(suite), "--tracking-uri", tracking_uri, "--work-dir",
            str(work_dir), "--no-progress", "--threads", "1"]
    done = bench_process(tmp_path, *args, "--workers", "2")
    assert done.returncode == 0, done.stderr[-3000:]
    assert "locked" not in done.stderr and "Traceback" not in done.stderr
    # The terminal hears of each unit as it ends, counted over both workers.
    finished = re.findall(r"^unit (\d)/2: cpv-full seed (\d) finished in ", done.stderr, re.M)
    assert sorted(count for count, _ in finished) == ["1", "2"]
    assert sorted(seed for _, seed in finished) == ["0", "1"]
    runs = suite_runs(tracking_uri)
    children = check_one_finished_run_per_unit(runs, 2)
    parents = [run for run in runs if run.data.tags.get("skill_bench.kind") == "suite"]
    assert [run.info.status for run in parents] == ["FINISHED"]
    assert parents[0].data.params["workers"] == "2"
    # Two worker processes, neither of them the parent, ran one unit each.
    owners = {run.data.tags[OWNER_TAG] for run in children}
    assert len(owners) == 2 and parents[0].data.tags[OWNER_TAG] not in owners
    assert {run.data.tags["mlflow.parentRunId"] for run in children} == {parents[0].info.run_id}

    # The same suite in one process, on a second store: the same numbers.
    shutil.copyfile(migrated_store, tmp_path / "sequential.db")
    sequential = f"sqlite:///{tmp_path / 'sequential.db'}"
    assert cli.main([*args[:3], "--tracking-uri", sequential, *args[5:]]) == 0
    alone = check_one_finished_run_per_unit(suite_runs(sequential), 2)
    by_seed = {run.data.tags["seed"]: run.data.metrics for run in alone}
    for run in children:
        expected = {k: v for k, v in by_seed[run.data.tags["seed"]].items()
                    if k.startswith("eval/")}
        assert expected and {k: run.data.metrics[k] for k in expected} == expected


def session_alive(session: int) -> list[int]:
    """The processes of a session that have not exited (zombies count as exited)."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == session and fields[0] not in ("Z", "X"):
            alive.append(int(stat.parent.name))
    return alive


def running_children(db: Path) -> int:
    query = ("SELECT count(*) FROM runs r JOIN tags t ON t.run_uuid = r.run_uuid "
             f"AND t.key = '{UNIT_KEY_TAG}' WHERE r.status = 'RUNNING'")
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as connection:
            return connection.execute(query).fetchone()[0]
    except sqlite3.OperationalError:
        return 0


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
@pytest.mark.slow
def test_workers_of_a_killed_run_leave_and_a_rerun_finishes(tmp_path, tracking_uri, work_dir,
                                                            torch_one_thread, monkeypatch):
    """SIGKILL to `bench run --workers 2` alone (not its workers): the workers see their
    parent gone and leave within seconds; the next run fails their runs as stale and finishes
    every unit once."""
    suite = tmp_path / "pair.toml"
    suite.write_text(SUITE.replace('preset = "smoke"', 'preset = "long"') + (
        '[presets.long]\nobservation = "symbolic"\nimitation_samples = 64\n'
        "[presets.long.dataset]\nnum_samples = 256\ntest_references_per_skill = 2\n"
        "[presets.long.train]\nsteps = 200\nbatch_size = 32\ncheckpoint_every = 50\n"
        "[presets.long.eval]\nepisodes_scale = 0.05\n"))
    args = ["run", "--suite", str(suite), "--tracking-uri", tracking_uri, "--work-dir",
            str(work_dir), "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "MLFLOW_DISABLE_TELEMETRY": "true",
           "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen([sys.executable, "-m", "benchmark.cli", *args, "--threads", "1",
                                "--workers", "2"], cwd=tmp_path, env=env,
                               start_new_session=True, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    db = Path(tracking_uri[len("sqlite:///"):])
    try:
        deadline = time.monotonic() + 240
        while running_children(db) < 2:
            assert process.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        process.send_signal(signal.SIGKILL)
        process.wait()
        deadline = time.monotonic() + 30
        while session_alive(process.pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = session_alive(process.pid)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
    assert left == [], "workers outlived their killed parent"
    assert running_children(db) == 2  # SIGKILL: nobody could end these runs

    monkeypatch.chdir(tmp_path)
    assert cli.main(args) == 0
    runs = suite_runs(tracking_uri)
    assert "RUNNING" not in {run.info.status for run in runs}
    children = [run for run in runs if UNIT_KEY_TAG in run.data.tags]
    finished = [run for run in children if run.info.status == "FINISHED"]
    assert sorted(run.data.tags["seed"] for run in finished) == ["0", "1"]
    stale = [run for run in runs if STALE_TAG in run.data.tags]
    assert len(stale) == 3 and {run.info.status for run in stale} == {"FAILED"}  # 2 + parent


def test_workers_must_be_positive(tmp_path, tracking_uri, work_dir, capsys):
    code = cli.main(["run", "--suite", "sota", "--preset", "smoke", "--tracking-uri",
                     tracking_uri, "--work-dir", str(work_dir), "--workers", "-3"])
    assert code == 2
    assert capsys.readouterr().err.strip() == ("error: --workers = -3; allowed: an integer in 1.."
                                                 f"{usable_cores()}, the CPU cores this "
                                                 "process may use")


def check_failed_workers_line(done: subprocess.CompletedProcess, uri: str, failed: int) -> str:
    """`bench run` after ``failed`` of its 2 workers failed: exit 1 and one `error:` line on
    stderr, no traceback, and no run of the store left RUNNING (the suite run FAILED)."""
    assert done.returncode == 1, done.stderr[-3000:]
    assert "Traceback" not in done.stderr
    # Python's multiprocessing resource tracker (a process of its own, not bench) may add its
    # "leaked semaphore" notice after a SIGKILL; workers now give tqdm a thread lock so that it
    # has nothing to report, but the notice is the interpreter's, so it is not held against bench.
    lines = [line for line in done.stderr.strip().splitlines()
             if "resource_tracker" not in line and "warnings.warn(" not in line]
    assert len(lines) == 1 and lines[0].startswith(f"error: {failed} of 2 workers failed: "), lines
    runs = suite_runs(uri)
    assert "RUNNING" not in {run.info.status for run in runs}
    parents = [run for run in runs if run.data.tags.get("skill_bench.kind") == "suite"]
    assert [run.info.status for run in parents] == ["FAILED"]
    return lines[0]


@pytest.mark.slow
def test_a_unit_that_raises_in_a_worker_is_one_line_naming_it_and_its_log(tmp_path,
                                                                           tracking_uri,
                                                                           work_dir):
    """A unit fails inside its worker only: the checkpoints folder is a file, which the parent's
    checks (a checkpoint to resume from?) pass over and the first checkpoint write meets."""
    suite = tmp_path / "pair.toml"
    suite.write_text(SUITE)
    (work_dir / "checkpoints").write_text("not a folder")
    done = bench_process(tmp_path, "run", "--suite", str(suite), "--tracking-uri", tracking_uri,
                         "--work-dir", str(work_dir), "--no-progress", "--threads", "1",
                         "--workers", "2")
    line = check_failed_workers_line(done, tracking_uri, 2)
    for index, seed in ((0, 0), (1, 1)):
        assert f"bench-worker-{index} (exit code 1) in cpv-full-seed{seed} (run " in line
    assert "a file of that name is in the way" in line  # the first checkpoint's folder
    logs = sorted((work_dir / "logs").glob("*-worker-*.log"))
    assert len(logs) == 2 and all(f"traceback in {log}" in line for log in logs)
    assert all("Traceback (most recent call last)" in log.read_text() for log in logs)
    children = [run for run in suite_runs(tracking_uri) if UNIT_KEY_TAG in run.data.tags]
    assert sorted(run.info.status for run in children) == ["FAILED", "FAILED"]


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
@pytest.mark.slow
def test_a_worker_killed_by_a_signal_is_one_line_and_leaves_no_run_running(tmp_path,
                                                                           tracking_uri,
                                                                           work_dir):
    """SIGKILL (the out-of-memory killer's signal) to each worker while it holds a unit: the
    parent names the signal and the units, and fails the runs the workers could not end."""
    suite = tmp_path / "pair.toml"
    suite.write_text(SUITE)
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "MLFLOW_DISABLE_TELEMETRY": "true",
           "OMP_NUM_THREADS": "1"}
    env.pop("MLFLOW_TRACKING_URI", None)
    process = subprocess.Popen(
        [sys.executable, "-m", "benchmark.cli", "run", "--suite", str(suite), "--tracking-uri",
         tracking_uri, "--work-dir", str(work_dir), "--no-progress", "--threads", "1",
         "--workers", "2"], cwd=tmp_path, env=env, start_new_session=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    db = Path(tracking_uri[len("sqlite:///"):])
    query = ("SELECT t.value FROM runs r JOIN tags t ON t.run_uuid = r.run_uuid AND t.key = "
             f"'{OWNER_TAG}' JOIN tags k ON k.run_uuid = r.run_uuid AND k.key = "
             f"'{UNIT_KEY_TAG}' WHERE r.status = 'RUNNING'")
    killed = set()
    try:
        deadline = time.monotonic() + 240
        while process.poll() is None and time.monotonic() < deadline:
            with contextlib.suppress(sqlite3.OperationalError), sqlite3.connect(
                    f"file:{db}?mode=ro", uri=True, timeout=5) as connection:
                for (holder,) in connection.execute(query).fetchall():
                    pid = int(holder.split("/")[1])
                    if pid not in killed:
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(pid, signal.SIGKILL)
                        killed.add(pid)
            time.sleep(0.05)
        out, err = process.communicate(timeout=60)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
    assert killed and process.pid not in killed
    done = subprocess.CompletedProcess(process.args, process.returncode, out, err)
    line = check_failed_workers_line(done, tracking_uri, len(killed))
    assert line.count("(killed by signal SIGKILL) in cpv-full-seed") == len(killed)
    assert "traceback in" not in line  # a killed process wrote none
    stale = [run for run in suite_runs(tracking_uri) if STALE_TAG in run.data.tags]
    assert len(stale) >= len(killed) and {run.info.status for run in stale} == {"FAILED"}


# Owners, heartbeats and stale runs --------------------------------------------------------------
def dead_pid() -> int:
    """The pid of a process that has just ended."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_liveness_of_owners():
    now = time.time()
    assert process_token(os.getpid())
    assert is_live({OWNER_TAG: owner(), HEARTBEAT_TAG: "0"})  # this host: the pid decides
    host = owner().split("/")[0]
    assert not is_live({OWNER_TAG: f"{host}/{dead_pid()}/1", HEARTBEAT_TAG: f"{now}"})
    # A reused pid (another start time) is another process.
    assert not is_live({OWNER_TAG: f"{host}/{os.getpid()}/1", HEARTBEAT_TAG: f"{now}"})
    # Another host: the heartbeat decides.
    assert is_live({OWNER_TAG: "elsewhere/1/1", HEARTBEAT_TAG: f"{now - 5}"}, now)
    assert not is_live({OWNER_TAG: "elsewhere/1/1",
                        HEARTBEAT_TAG: f"{now - GRACE_SECONDS - 1}"}, now)
    assert not is_live({})  # no owner: opened by a harness that had none
    for edited in ("inf", "nan", "-inf"):  # a tag edited by hand keeps no run live for good
        assert not is_live({OWNER_TAG: "elsewhere/1/1", HEARTBEAT_TAG: edited}, now)


def test_stale_runs_are_failed_and_live_ones_kept(tracking_uri):
    tracker = Tracker(tracking_uri)
    experiment = tracker.experiment("skill-bench/stale")
    host = owner().split("/")[0]
    owners = {"dead": f"{host}/{dead_pid()}/1", "alive": owner(),
              "far-and-silent": "elsewhere/1/1", "far-and-beating": "elsewhere/2/1"}
    beats = {"far-and-silent": time.time() - GRACE_SECONDS - 60}
    ids = {}
    for name, who in owners.items():
        run = tracker.client.create_run(experiment, run_name=name, tags={
            OWNER_TAG: who, HEARTBEAT_TAG: f"{beats.get(name, time.time()):.0f}"})
        ids[name] = run.info.run_id
    assert tracker.fail_stale_runs(experiment) == 2
    status = {name: tracker.client.get_run(run_id) for name, run_id in ids.items()}
    assert {n: r.info.status for n, r in status.items()} == {
        "dead": "FAILED", "alive": "RUNNING", "far-and-silent": "FAILED",
        "far-and-beating": "RUNNING"}
    assert owners["dead"] in status["dead"].data.tags[STALE_TAG]


def test_an_engine_whose_units_failed_ends_in_one_line_with_no_run_left_running(tracking_uri):
    """Ray's and Slurm's executors end a suite with failed tasks through end_failed_units: the
    runs the dead tasks left RUNNING are FAILED and the error names each failure; without
    failures nothing happens."""
    tracker = Tracker(tracking_uri)
    experiment = tracker.experiment("skill-bench/engine")
    host = owner().split("/")[0]
    left = tracker.client.create_run(experiment, run_name="cpv-full-seed0", tags={
        OWNER_TAG: f"{host}/{dead_pid()}/1", HEARTBEAT_TAG: f"{time.time():.0f}"})
    sink = UnitSink(tracker)
    end_failed_units([], 2, "Ray tasks", sink, experiment)
    assert tracker.client.get_run(left.info.run_id).info.status == "RUNNING"
    with pytest.raises(WorkerFailed) as error:
        end_failed_units(["cpv-full seed 0: node died"], 2, "Ray tasks", sink, experiment)
    assert str(error.value) == ("1 of 2 Ray tasks failed: cpv-full seed 0: node died; the next "
                                "`bench run` runs every unit not FINISHED")
    assert tracker.client.get_run(left.info.run_id).info.status == "FAILED"


def test_the_oldest_live_claim_wins(tracking_uri):
    """Two processes that open the same unit at once: each looks after creating its run, and
    both agree that the older run holds the unit; a finished run settles it for everyone."""
    tracker = Tracker(tracking_uri)
    experiment = tracker.experiment("skill-bench/claims")
    tags = {UNIT_KEY_TAG: "unit-a"}
    first = tracker._create(experiment, "first", tags, None)
    time.sleep(0.01)
    second = tracker._create(experiment, "second", tags, None)
    assert not tracker.unit_taken(experiment, "unit-a", first)
    assert tracker.unit_taken(experiment, "unit-a", second)
    assert tracker.unit_taken(experiment, "unit-a")  # a newcomer sees it held
    with tracker.unit_run(experiment, "third", tags, "unit-a", "") as third:
        assert third is None  # held by a live run: not even a claim is made
    tracker.client.set_terminated(first, "FINISHED")
    assert tracker.unit_taken(experiment, "unit-a", second)
    assert not tracker.unit_taken(experiment, "unit-b")


def test_a_resumed_unit_gets_the_training_record_of_its_earlier_runs(tracking_uri):
    tracker = Tracker(tracking_uri)
    experiment = tracker.experiment("skill-bench/history")
    tags = {UNIT_KEY_TAG: "unit-h"}
    killed = tracker._create(experiment, "killed", tags, None)
    for step in (10, 20, 30):
        tracker.log_metrics(killed, {"losses/total": 1.0 / step}, step)
    tracker.log_metrics(killed, {"eval/x/success_rate": 0.5}, 30)
    tracker.client.set_terminated(killed, "FAILED")
    resumed = tracker._create(experiment, "resumed", tags, None)
    assert tracker.copy_training_history(experiment, "unit-h", resumed, up_to_step=20) == 2
    history = tracker.client.get_metric_history(resumed, "losses/total")
    assert [(p.step, p.value) for p in history] == [(10, 0.1), (20, 0.05)]
    assert tracker.client.get_metric_history(resumed, "eval/x/success_rate") == []


def test_heartbeat_refreshes_its_runs(tracking_uri):
    tracker = Tracker(tracking_uri)
    experiment = tracker.experiment("skill-bench/beat")
    run_id = tracker._create(experiment, "beating", {}, None)
    tracker.set_tag(run_id, HEARTBEAT_TAG, "0")
    with Heartbeat(tracker.set_tag, interval=0.2) as heartbeat:
        heartbeat.add(run_id)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            beat = float(tracker.client.get_run(run_id).data.tags[HEARTBEAT_TAG])
            if beat > 0:
                break
            time.sleep(0.1)
    assert time.time() - beat < 30


def test_a_unit_another_process_holds_is_said_to_be_left_to_it(tracking_uri, tmp_path,
                                                                smoke_dataset, monkeypatch,
                                                                capsys):
    """Two identical `bench run`s at once: the one that finds the unit held says so (it
    printed only "no finished runs" before, as if nothing had been asked of it)."""
    from benchmark import runner
    from benchmark.suites import load_preset, load_suite
    from benchmark.unit import UnitResult

    work = tmp_path / "work"
    shutil.copytree(smoke_dataset, work / "data" / smoke_dataset.name)
    # The other process's claim, as Tracker.unit_run answers a unit held by a live run.
    monkeypatch.setattr(runner, "run_unit", lambda job, sink: UnitResult(job.key, None))
    runner.run_suite(load_suite("sota"), load_preset("smoke"), tracking_uri,
                     agents=["cpv-full"], seeds=[0], work_dir=work, progress=False)
    assert ("unit 1/1: cpv-full seed 0 is finished or being run by another bench process "
            "meanwhile; left to it") in capsys.readouterr().err
