"""`bench study` stopped while a trial trains (SIGTERM as `kill` sends it, Ctrl-C as a terminal
sends it to the whole process group): one line, the signal's exit code, and no Optuna trial left
RUNNING in the storage, where every resume would count it as a trial of the study for good."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
STUDY = "interrupted"


def study_command(tmp_path: Path, uri: str) -> list[str]:
    return [sys.executable, "-m", "benchmark.cli", "study", "partition-ratio", "--preset",
            "smoke", "--protocols", "1_1", "--storage", str(tmp_path / "study.log"),
            "--study-name", STUDY, "--n-trials", "3", "--tracking-uri", uri, "--work-dir",
            str(tmp_path / "work"), "--no-progress", "--pruner", "none"]


def trials(journal: Path) -> list:
    if not journal.exists():
        return []
    storage = optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(journal)))
    try:
        return optuna.load_study(study_name=STUDY, storage=storage).trials
    except KeyError:  # the study is not in the journal yet
        return []


def signal_while_a_trial_runs(command: list[str], journal: Path, signum: int,
                              timeout: float = 240) -> tuple[int, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "MLFLOW_DISABLE_TELEMETRY": "true",
           "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(command, cwd=REPO_ROOT, env=env, start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + timeout
        running = optuna.trial.TrialState.RUNNING
        while not any(trial.state == running for trial in trials(journal)):
            assert process.poll() is None, process.stderr.read()[-2000:]
            assert time.monotonic() < deadline, "no trial started"
            time.sleep(0.2)
        time.sleep(1.0)  # into the trial's training
        if signum == signal.SIGINT:
            os.killpg(process.pid, signum)
        else:
            process.send_signal(signum)
        _, err = process.communicate(timeout=120)
        return process.returncode, err
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "Ctrl-C"])
def test_a_stopped_study_fails_its_trial_in_one_line(signum, tmp_path, migrated_store):
    db = tmp_path / "mlflow.db"
    db.write_bytes(migrated_store.read_bytes())
    journal = tmp_path / "study.log"
    code, err = signal_while_a_trial_runs(study_command(tmp_path, f"sqlite:///{db}"), journal,
                                          signum)
    assert code == 128 + signum, (code, err[-2000:])
    assert "Traceback" not in err, err[-2000:]
    lines = err.strip().splitlines()
    assert lines[-1] == ("interrupted" if signum == signal.SIGINT else "terminated (SIGTERM)"), err
    # before it only Optuna's information lines ("[I ...] A new study created ..."): no
    # warning that a trial failed, which Optuna writes with the interrupt's whole traceback
    assert all(line.startswith("[I ") for line in lines[:-1]), err[-2000:]
    states = [trial.state for trial in trials(journal)]
    assert states and optuna.trial.TrialState.RUNNING not in states, states
    assert states[-1] == optuna.trial.TrialState.FAIL, states


def _raised_while_handling(interrupt: BaseException, how: str) -> Exception:
    """The error a library raises on its way out of a Ctrl-C: plainly, from None, or from
    another error."""
    try:
        try:
            raise interrupt
        except BaseException:
            if how == "plain":
                raise UnboundLocalError("state")  # noqa: B904 (as Optuna 5 raises it)
            if how == "from None":
                raise RuntimeError("cleaned up") from None
            raise RuntimeError("wrapped") from ValueError("another")
    except Exception as error:
        return error
    raise AssertionError("nothing was raised")


@pytest.mark.parametrize("how", ["plain", "from None", "from another error"])
@pytest.mark.parametrize("interrupt", [KeyboardInterrupt(), SystemExit(143)])
def test_a_stop_is_found_behind_what_was_raised_while_handling_it(how, interrupt):
    """A study stopped by Ctrl-C or SIGTERM is reported as stopped even when the error that
    reached it hides the interrupt from its traceback (a cause, or `from None`); a failed
    write's OSError is looked for only where the traceback shows it."""
    from benchmark.errors import raised_while
    from studies.study import _stopping_signal

    error = _raised_while_handling(interrupt, how)
    assert _stopping_signal(error) is interrupt
    shown = raised_while(error, (KeyboardInterrupt, SystemExit))
    assert shown is (interrupt if how == "plain" else None)
    assert _stopping_signal(RuntimeError("no signal")) is None
