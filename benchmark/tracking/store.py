"""Opening an MLflow tracking store: the URI checked (a one-line error for a bad one), a store
that is down found at once, a fresh SQLite store made whole or not at all, and every client call
retried while the store is briefly unavailable."""

from __future__ import annotations

import contextlib
import errno
import functools
import logging
import os
import re
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from benchmark.errors import BenchError
from benchmark.storage import create_once, name_if_unnamed, sqlite_tables

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
KNOWN_SCHEMES = ("sqlite", "postgresql", "mysql", "mssql", "http", "https", "databricks")
# A write that meets a busy store ("database is locked" after SQLite's own 20 s wait, a
# PostgreSQL connection dropped) is tried again this many times, with growing pauses.
_RETRIES, _FIRST_PAUSE = 6, 0.5
_CONNECT_SECONDS = 10


def resolve_tracking_uri(uri: str | None) -> str:
    """--tracking-uri, else MLFLOW_TRACKING_URI, else sqlite:///mlflow.db; checked up front so a
    bad URI is a one-line error before any run starts."""
    uri = uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    scheme = uri.split(":", 1)[0].split("+", 1)[0].lower() if ":" in uri else ""
    if scheme not in KNOWN_SCHEMES:
        raise BenchError(f"unsupported tracking URI {uri!r}; allowed schemes: "
                         f"{', '.join(KNOWN_SCHEMES)} (the ./mlruns file store is not supported)")
    if scheme == "sqlite":
        path = uri[len("sqlite:///"):] if uri.startswith("sqlite:///") else ""
        if not path:
            raise BenchError(f"bad SQLite tracking URI {uri!r}; expected sqlite:///PATH")
        if path == ":memory:":
            raise BenchError(f"tracking URI {uri!r}: an in-memory store keeps nothing (and "
                             "MLflow would make a file of that name); give sqlite:///FILE")
        if path.startswith("~"):  # one place for the database and its artifacts, not ./~/
            path = str(Path(path).expanduser())
            uri = f"sqlite:///{path}"
        parent = Path(path).resolve().parent
        if not parent.is_dir():
            raise BenchError(f"tracking URI {uri!r}: folder {parent} does not exist")
        if Path(path).is_dir():
            raise BenchError(f"tracking URI {uri!r} names a folder, not a database file")
    return uri


def _check_reachable(uri: str) -> None:
    """One quick connection to a database or tracking server. MLflow itself retries an
    unreachable store for minutes, logging a warning each time; a store that is down is a
    one-line error instead."""
    scheme = uri.split(":", 1)[0].split("+", 1)[0].lower()
    try:
        if scheme in ("postgresql", "mysql", "mssql"):
            import sqlalchemy

            # A host that drops packets would otherwise hold us for the TCP timeout (minutes).
            timeout = {"connect_timeout": _CONNECT_SECONDS} if scheme != "mssql" else {}
            engine = sqlalchemy.create_engine(uri, connect_args=timeout)
            try:
                engine.connect().close()
            finally:
                engine.dispose()
        elif scheme in ("http", "https"):
            import urllib.error
            import urllib.request

            # An HTTP error is an answer: whatever it said, MLflow will say it better.
            with contextlib.suppress(urllib.error.HTTPError):
                urllib.request.urlopen(uri, timeout=_CONNECT_SECONDS).close()
    except Exception as error:  # a driver missing, a refused connection, a host unknown
        reason = str(getattr(error, "reason", None) or error).strip().splitlines()
        raise BenchError(f"cannot open tracking store {_redact(uri)!r}: "
                         f"{(reason or [type(error).__name__])[0][:200]}") from None


def prepare_sqlite_store(path: Path) -> None:
    """Make sure ``path`` is a whole MLflow store before MLflow opens it: a fresh one is
    migrated under a scratch name and renamed into place (see storage.create_once), so that a
    kill while MLflow creates its tables leaves no store or a whole one, never half of one; a
    file that is not an SQLite database, or is another application's, is refused untouched."""
    if _sqlite_tables(path):
        _check_writable(path)
        return
    _check_writable(path.parent)
    create_once(path, _migrate, exists=lambda found: bool(_sqlite_tables(found)))


def _sqlite_tables(path: Path) -> set[str]:
    """The tables of SQLite file ``path`` (none when absent or empty), refused unless MLflow's."""
    tables = sqlite_tables(path)
    if tables and not {"alembic_version", "experiments", "runs"} <= tables:
        shown = ", ".join(sorted(tables)[:3]) + (", ..." if len(tables) > 3 else "")
        raise BenchError(f"tracking store {path} is another application's SQLite database "
                         f"(tables {shown}); refusing to write MLflow's tables into it: name a "
                         "new file or an MLflow store")
    return tables


def _check_writable(path: Path) -> None:
    """A store MLflow cannot write retries for half a minute before it says so: say it now."""
    import stat

    mode = path.stat().st_mode
    writable = os.access(path, os.W_OK) and (os.geteuid() != 0 or mode & (
        stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    if not writable:
        what = "folder" if path.is_dir() else "file"
        raise BenchError(f"tracking store {what} {path} is read-only; bench writes its runs "
                         "there (make it writable or name another --tracking-uri)")


def _migrate(scratch: Path) -> None:
    """Create MLflow's tables in the SQLite file ``scratch`` (as MlflowClient would), then let
    go of it, so that it can be renamed into place."""
    from mlflow.store.tracking import DEFAULT_LOCAL_FILE_AND_ARTIFACT_PATH
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

    uri = f"sqlite:///{scratch}"
    try:
        with _full_store_said(None):  # named as the store by create_once, not its scratch
            SqlAlchemyStore(uri, DEFAULT_LOCAL_FILE_AND_ARTIFACT_PATH)
    finally:
        engine = SqlAlchemyStore._engine_map.pop(uri, None)
        if engine is not None:
            engine.dispose()


@contextlib.contextmanager
def _full_store_said(where: Path | str | None) -> Iterator[None]:
    """SQLite's "database or disk is full" (raised through SQLAlchemy, or MLflow's exception
    around it) as the OSError of a full disk naming the store: one line, exit 1. MLflow reads
    it as a lock (TEMPORARILY_UNAVAILABLE), and it was retried for 40 s, then a traceback."""
    try:
        yield
    except Exception as error:
        if _SQLITE_FULL not in str(error):
            raise
        full = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if where is not None:
            name_if_unnamed(full, where)
        raise full from error


_SQLITE_FULL = "database or disk is full"


class _RaisedErrorsUnlogged(logging.Filter):
    """MLflow logs each store error with its traceback, then raises it to its caller, and the
    raised error is what bench handles: retried (a locked store, a heartbeat's missed beat),
    said in one line (a full disk) or shown. The logged copies were dozens of tracebacks
    under that one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("SQLAlchemy database error")


logging.getLogger("mlflow.store.db.utils").addFilter(_RaisedErrorsUnlogged())


def _redact(uri: str) -> str:
    """A URI fit to print: any password replaced."""
    return re.sub(r"(://[^:/@]+):[^@]*@", r"\1:***@", uri)


def _artifact_root(uri: str) -> str | None:
    """Artifacts of a local SQLite store go next to the database, whatever the working folder."""
    if uri.startswith("sqlite:///"):
        return (Path(uri[len("sqlite:///"):]).resolve().parent / "mlartifacts").as_uri()
    return None


class StoreConnection:
    """One store's MlflowClient (retrying), opened on first use: the base of every role."""

    def __init__(self, uri: str | None = None, create: bool = True) -> None:
        """Open the store at ``uri``. With ``create`` False a SQLite store that does not exist
        yet is checked (its folder, its name) but made only when first written to, so that
        an invocation refused for bad input leaves no store behind."""
        self.uri = resolve_tracking_uri(uri)
        _check_reachable(self.uri)
        self._sqlite = (Path(self.uri[len("sqlite:///"):]).expanduser()
                        if self.uri.startswith("sqlite:///") else None)
        self._client: _Retrying | None = None
        if self._sqlite is not None and not _sqlite_tables(self._sqlite):
            _check_writable(self._sqlite.parent)
            if not create:
                return
        self._open()

    @property
    def client(self) -> Any:
        """The MlflowClient (retrying), the store made first if it is not yet."""
        if self._client is None:
            self._open()
        return self._client

    def _open(self) -> None:
        import mlflow
        from mlflow.tracking import MlflowClient

        if self._sqlite is not None:
            prepare_sqlite_store(self._sqlite)
        mlflow.set_tracking_uri(self.uri)
        try:
            client = _Retrying(MlflowClient(tracking_uri=self.uri),
                               self._sqlite or _redact(self.uri))
            client.search_experiments(max_results=1)
        except OSError:
            raise  # a full disk (see _full_store_said) is the system's, not the URI's
        except Exception as error:  # any backend failure is the URI's fault at this point
            raise BenchError(f"cannot open tracking store {_redact(self.uri)!r}: "
                             f"{str(error).splitlines()[0][:200]}") from None
        self._client = client

    def _store_made(self) -> bool:
        """Whether the store exists yet (a SQLite store is made when first written to)."""
        return self._client is not None or self._sqlite is None or bool(
            _sqlite_tables(self._sqlite))


class _Retrying:
    """An MlflowClient whose calls are retried while the store is temporarily unavailable
    (MLflow's TEMPORARILY_UNAVAILABLE: a locked SQLite file, a dropped database connection).
    Such a failure rolled its transaction back, so trying again writes nothing twice."""

    def __init__(self, client: Any, where: Path | str) -> None:
        self._client = client
        self._where = where  # the store, as a full disk's error names it

    def __getattr__(self, name: str) -> Any:
        attribute = getattr(self._client, name)
        return _retried(attribute, self._where) if callable(attribute) else attribute


def _retried(call: Callable, where: Path | str) -> Callable:
    from mlflow.exceptions import MlflowException

    @functools.wraps(call)
    def retrying(*args: Any, **kwargs: Any) -> Any:
        pause = _FIRST_PAUSE
        for attempt in range(_RETRIES + 1):
            try:
                with _full_store_said(where):  # a full disk stays full: not retried
                    return call(*args, **kwargs)
            except MlflowException as error:
                if (error.error_code != "TEMPORARILY_UNAVAILABLE" or attempt == _RETRIES
                        or "readonly" in str(error)):  # read-only stays read-only
                    raise
            time.sleep(pause)
            pause *= 2
        raise AssertionError("unreachable")

    return retrying


@contextlib.contextmanager
def quiet_downloads() -> Iterator[None]:
    """No MLflow progress bar per artifact download while the block runs: the caller shows its
    own progress (one bar over all runs, or the results)."""
    name = "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"
    before = os.environ.get(name)
    os.environ[name] = "false"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = before
