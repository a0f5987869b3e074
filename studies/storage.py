"""Optuna storages named on the command line: an RDB URL, or a journal file path.

A journal file (``JournalStorage(JournalFileBackend(path))``) is the safe choice for several
processes on one host; SQLite works for one process or a few; PostgreSQL or MySQL for several
machines.
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

from benchmark import limits
from benchmark.errors import BenchError
from benchmark.schema import refuse_special
from benchmark.storage import sqlite_tables

DEFAULT_STORAGE = "sqlite:///optuna.db"
RDB_SCHEMES = ("sqlite", "postgresql", "mysql", "mssql", "oracle")
HEARTBEAT_SECONDS = 60
CONNECT_SECONDS = 10


def _scheme(spec: str) -> str | None:
    match = re.match(r"^([A-Za-z][A-Za-z0-9+.-]*)://", spec)
    return match.group(1).split("+", 1)[0].lower() if match else None


def check_storage(spec: str) -> str:
    """The storage spec, checked up front (before any study or run is created)."""
    scheme = _scheme(spec)
    if scheme is None:
        parent = Path(spec).expanduser().resolve().parent
        if not spec or Path(spec).is_dir():
            raise BenchError(f"journal storage {spec!r} must be a file path")
        if not parent.is_dir():
            raise BenchError(f"journal storage {spec!r}: folder {parent} does not exist")
        _check_journal(Path(spec).expanduser())
        return spec
    if scheme not in RDB_SCHEMES:
        raise BenchError(f"unknown storage scheme {scheme!r} in {redact(spec)!r}; allowed: "
                         f"{', '.join(RDB_SCHEMES)} URLs, or a journal file path")
    if scheme == "sqlite":
        path = storage_file(spec)
        if path is None or not path.resolve().parent.is_dir():
            raise BenchError(f"bad SQLite storage {spec!r}; expected sqlite:///PATH in an "
                             "existing folder")
        _check_optuna_database(path)
    else:
        _check_reachable(spec, scheme)
    return spec


def _check_journal(path: Path) -> None:
    """An existing journal holds Optuna's records, one JSON object a line (a last line cut
    short by a killed writer or a full disk excepted: Optuna skips it and the next append cuts
    it off, see ``studies.journal``): anything else is refused before Optuna appends to it or
    fails on it with a traceback; a FIFO or device is refused (Optuna's reader would wait on a
    FIFO for good)."""
    refuse_special(path, "journal storage")
    if not path.is_file():
        return
    with path.open("rb") as journal:
        # Bounded lines: a journal of one 1 GB line was read whole (2.4 GB) before its refusal.
        for number, line in enumerate(iter(lambda: journal.readline(limits.MAX_JOURNAL_LINE + 1),
                                           b""), 1):
            if len(line) > limits.MAX_JOURNAL_LINE:
                raise BenchError(f"journal storage {path}: line {number} is longer than "
                                 f"{limits.MAX_JOURNAL_LINE} bytes (limit MAX_JOURNAL_LINE); "
                                 "name a new file or an Optuna journal")
            if not line.endswith(b"\n") and line.startswith(b"{"):
                return  # a record cut short: Optuna skips it
            try:
                record = json.loads(line)
            except (ValueError, RecursionError):
                record = None
            if not isinstance(record, dict):
                raise BenchError(f"journal storage {path}: line {number} is not an Optuna "
                                 "journal record; name a new file or an Optuna journal")


def _check_optuna_database(path: Path) -> None:
    """An existing SQLite storage is Optuna's (or empty): another application's database or a
    file that is not a database is refused untouched."""
    tables = sqlite_tables(path)
    if tables and not {"studies", "trials"} <= tables:
        raise BenchError(f"study storage {path} is another application's SQLite database; "
                         "refusing to write Optuna's tables into it")


def _check_reachable(spec: str, scheme: str) -> None:
    """One short connection to a database server: one that is down or refuses us is a one-line
    error before any study or run is created, not a traceback from optuna.create_study after."""
    try:
        import sqlalchemy

        # A host that drops packets would otherwise hold us for the TCP timeout (minutes).
        timeout = {"connect_timeout": CONNECT_SECONDS} if scheme in ("postgresql", "mysql") else {}
        engine = sqlalchemy.create_engine(spec, connect_args=timeout)
        try:
            engine.connect().close()
        finally:
            engine.dispose()
    except Exception as error:  # a driver missing, a refused connection, a host unknown
        reason = str(getattr(error, "orig", None) or error).strip().splitlines()
        raise BenchError(f"cannot open study storage {redact(spec)!r}: "
                         f"{(reason or [type(error).__name__])[0][:200]}") from None


def storage_file(spec: str) -> Path | None:
    """The local file a journal or SQLite storage lives in; None for a database server (or
    an SQLite URL without a path)."""
    if is_journal(spec):
        return Path(spec).expanduser()
    path = spec.removeprefix("sqlite:///") if spec.startswith("sqlite:///") else ""
    return Path(path).expanduser() if path else None


def is_journal(spec: str) -> bool:
    return _scheme(spec) is None


def open_storage(spec: str):
    """The Optuna storage object of a checked spec."""
    import optuna
    from optuna.storages import JournalStorage

    from studies.journal import WholeRecordsJournal

    if is_journal(spec):
        return JournalStorage(WholeRecordsJournal(str(Path(spec).expanduser())))
    # A worker that dies mid-trial stops its heartbeat: after the grace period the trial is
    # marked FAIL and queued again once, instead of staying RUNNING for ever.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.storages.RDBStorage(
            spec, heartbeat_interval=HEARTBEAT_SECONDS, grace_period=3 * HEARTBEAT_SECONDS,
            heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
                max_retry=1))


def redact(spec: str) -> str:
    """A URL fit to record: any password replaced (as the tracking store's URIs are)."""
    from benchmark.tracking import _redact

    return _redact(spec)
