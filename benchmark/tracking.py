"""MLflow as the source of truth, behind one small interface (the training maths never calls it).

One experiment per suite, a parent run per ``bench run`` invocation, a child run per
(agent, seed) unit. A unit is identified by a key hashed from everything that decides its
result; a FINISHED child run with that key means the unit is done.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import re
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmark.claims import OWNER_TAG, STALE_TAG, Heartbeat, is_live, machine, owner_tags
from benchmark.errors import BenchError
from benchmark.storage import confined_name, create_once, inside, sqlite_tables

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
EXPERIMENT_PREFIX = "skill-bench/"
EVAL_PREFIX = "eval/"
KNOWN_SCHEMES = ("sqlite", "postgresql", "mysql", "mssql", "http", "https", "databricks")
UNIT_KEY_TAG = "skill_bench.unit_key"
_PARAMS_PER_CALL, _METRICS_PER_CALL = 100, 1000
# A write that meets a busy store ("database is locked" after SQLite's own 20 s wait, a
# PostgreSQL connection dropped) is tried again this many times, with growing pauses.
_RETRIES, _FIRST_PAUSE = 6, 0.5
_CONNECT_SECONDS = 10


def experiment_name(suite: str) -> str:
    """The MLflow experiment of suite ``suite`` (one per suite, every preset in it)."""
    return f"{EXPERIMENT_PREFIX}{suite}"


def eval_metric_key(protocol_slug: str, name: str) -> str:
    """A unit's evaluation metric of one protocol: eval/<protocol slug>/<name>."""
    return f"{EVAL_PREFIX}{protocol_slug}/{name}"


def parse_eval_metric_key(key: str) -> tuple[str, str] | None:
    """(protocol slug, name) of an eval/<slug>/<name> key; None for any other key (imitation
    accuracy, training and time metrics)."""
    if not key.startswith(EVAL_PREFIX) or key.count("/") != 2:
        return None
    _, slug, name = key.split("/")
    return slug, name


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
        parent = Path(path).expanduser().resolve().parent
        if not parent.is_dir():
            raise BenchError(f"tracking URI {uri!r}: folder {parent} does not exist")
        if Path(path).expanduser().is_dir():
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
        SqlAlchemyStore(uri, DEFAULT_LOCAL_FILE_AND_ARTIFACT_PATH)
    finally:
        engine = SqlAlchemyStore._engine_map.pop(uri, None)
        if engine is not None:
            engine.dispose()


def _redact(uri: str) -> str:
    """A URI fit to print: any password replaced."""
    return re.sub(r"(://[^:/@]+):[^@]*@", r"\1:***@", uri)


def _artifact_root(uri: str) -> str | None:
    """Artifacts of a local SQLite store go next to the database, whatever the working folder."""
    if uri.startswith("sqlite:///"):
        return (Path(uri[len("sqlite:///"):]).resolve().parent / "mlartifacts").as_uri()
    return None


class Tracker:
    """A thin wrapper over ``MlflowClient`` with explicit run ids."""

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
            client = _Retrying(MlflowClient(tracking_uri=self.uri))
            client.search_experiments(max_results=1)
        except Exception as error:  # any backend failure is the URI's fault at this point
            raise BenchError(f"cannot open tracking store {_redact(self.uri)!r}: "
                             f"{str(error).splitlines()[0][:200]}") from None
        self._client = client

    def find_experiment(self, name: str) -> str | None:
        if self._client is None and self._sqlite is not None and not _sqlite_tables(
                self._sqlite):
            return None  # a store not made yet holds no experiment
        found = self.client.get_experiment_by_name(name)
        return None if found is None else found.experiment_id

    def experiment(self, name: str) -> str:
        found = self.find_experiment(name)
        if found is not None:
            return found
        from mlflow.exceptions import MlflowException

        root = _artifact_root(self.uri)
        location = None
        if root:  # the experiment's artifacts stay under the store's artifact folder
            folder = Path(self.uri[len("sqlite:///"):]).resolve().parent / "mlartifacts"
            inside(folder, folder / name, f"experiment {name!r}: artifact folder")
            location = f"{root}/{name}"
        try:
            return self.client.create_experiment(name, artifact_location=location)
        except MlflowException as error:
            found = self.find_experiment(name)  # another process created it meanwhile
            if found is None:
                raise error from None
            return found

    def _search_all(self, experiment_id: str, filter_string: str,
                    order_by: list[str] | None = None) -> list:
        """Every run of the experiment that matches ``filter_string``, all pages."""
        runs, token = [], None
        while True:
            page = self.client.search_runs([experiment_id], filter_string=filter_string,
                                           order_by=order_by, max_results=1000,
                                           page_token=token)
            runs.extend(page)
            token = page.token
            if not token:
                return runs

    def finished_runs(self, experiment_id: str) -> list:
        """Every FINISHED run of the experiment, newest first (all pages)."""
        return self._search_all(experiment_id, "attributes.status = 'FINISHED'",
                                ["attributes.start_time DESC"])

    def finished_units(self, experiment_id: str) -> dict[str, str]:
        """unit key -> run id of every FINISHED child run of the experiment."""
        return {run.data.tags[UNIT_KEY_TAG]: run.info.run_id
                for run in self.finished_runs(experiment_id) if UNIT_KEY_TAG in run.data.tags}

    def unit_runs(self, experiment_id: str, key: str) -> list:
        """Every run of the experiment tagged with unit ``key`` (any status, all pages)."""
        return self._search_all(experiment_id, f"tags.`{UNIT_KEY_TAG}` = '{key}'")

    def fail_stale_runs(self, experiment_id: str) -> int:
        """Mark FAILED every RUNNING run of the experiment whose owner is gone (a process
        killed with SIGKILL); returns how many."""
        running = self.client.search_runs([experiment_id],
                                          filter_string="attributes.status = 'RUNNING'",
                                          max_results=10_000)
        stale = [run for run in running if not is_live(run.data.tags)]
        for run in stale:
            self._mark_stale(run)
        return len(stale)

    def unfinished_runs_of(self, experiment_id: str, parent_id: str, pid: int) -> list[str]:
        """"NAME (run ID, STATUS)" of each child run of ``parent_id`` that process ``pid`` of this
        machine opened and did not finish: what a failed worker process was doing."""
        mine = f"{machine()}/{pid}/"
        children = self._search_all(experiment_id, f"tags.`mlflow.parentRunId` = '{parent_id}'",
                                    ["attributes.start_time ASC"])
        return [f"{run.info.run_name} (run {run.info.run_id}, {run.info.status})"
                for run in children if run.info.status != "FINISHED"
                and run.data.tags.get(OWNER_TAG, "").startswith(mine)]

    def _mark_stale(self, run) -> None:
        gone = run.data.tags.get(OWNER_TAG, "an unknown owner")
        self.client.set_tag(run.info.run_id, STALE_TAG, f"{gone} is gone")
        self.client.set_terminated(run.info.run_id, "FAILED")

    def unit_taken(self, experiment_id: str, key: str, mine: str | None = None,
                   force: bool = False, parent_id: str | None = None) -> bool:
        """Whether unit ``key`` is done (with ``force``: done under parent run ``parent_id``),
        or held by a live run older than run ``mine``.

        Claims are made by creating a run first and looking second: of the live runs of a key
        the oldest (start time, then id) wins, so processes that start one unit at once, on
        one machine or several, agree which of them runs it. Stale runs met here are failed."""
        order = None
        rivals = []
        for run in self.unit_runs(experiment_id, key):
            if run.info.run_id == mine:
                order = (run.info.start_time, run.info.run_id)
            elif run.info.status == "FINISHED" and (
                    not force or run.data.tags.get("mlflow.parentRunId") == parent_id):
                return True
            elif run.info.status == "RUNNING":
                if is_live(run.data.tags):
                    rivals.append((run.info.start_time, run.info.run_id))
                else:
                    self._mark_stale(run)
        return any(order is None or rival < order for rival in rivals)

    @contextmanager
    def run(self, experiment_id: str, name: str, tags: Mapping[str, str],
            parent_id: str | None = None, heartbeat: Heartbeat | None = None) -> Iterator[str]:
        """A run that always ends: FINISHED, FAILED on an error, KILLED on Ctrl-C or SIGTERM.
        It carries its owner, and ``heartbeat`` keeps it visibly alive while it is open."""
        run_id = self._create(experiment_id, name, tags, parent_id)
        with self.ending(run_id, heartbeat):
            yield run_id

    @contextmanager
    def unit_run(self, experiment_id: str, name: str, tags: Mapping[str, str], key: str,
                 parent_id: str, heartbeat: Heartbeat | None = None,
                 force: bool = False) -> Iterator[str | None]:
        """The child run of unit ``key``, or None when the unit is done or another live
        process holds it (see ``unit_taken``); a lost claim's run is deleted."""
        if self.unit_taken(experiment_id, key, force=force, parent_id=parent_id):
            yield None
            return
        run_id = self._create(experiment_id, name, tags, parent_id)
        if self.unit_taken(experiment_id, key, run_id, force, parent_id):
            self.client.delete_run(run_id)
            yield None
            return
        with self.ending(run_id, heartbeat):
            yield run_id

    def _create(self, experiment_id: str, name: str, tags: Mapping[str, str],
                parent_id: str | None) -> str:
        all_tags = {**tags, **owner_tags()}
        if parent_id:
            all_tags["mlflow.parentRunId"] = parent_id
        return self.client.create_run(experiment_id, run_name=name, tags=all_tags).info.run_id

    @contextmanager
    def ending(self, run_id: str, heartbeat: Heartbeat | None) -> Iterator[None]:
        """Ends ``run_id`` as the block ends: FINISHED, KILLED on Ctrl-C or SIGTERM, FAILED on
        any other exception; the heartbeat (if any) beats for it meanwhile."""
        if heartbeat is not None:
            heartbeat.add(run_id)
        try:
            yield
        except (KeyboardInterrupt, SystemExit):
            self.client.set_terminated(run_id, "KILLED")
            raise
        except BaseException:
            self.client.set_terminated(run_id, "FAILED")
            raise
        finally:
            if heartbeat is not None:
                heartbeat.discard(run_id)
        self.client.set_terminated(run_id, "FINISHED")

    def copy_training_history(self, experiment_id: str, key: str, run_id: str,
                              up_to_step: int) -> int:
        """Copy the training metrics (steps 1..up_to_step) of earlier runs of unit ``key`` into
        ``run_id``: a unit resumed from its step-``up_to_step`` checkpoint then holds the whole
        training record, as an uninterrupted run would. Training is exactly reproducible, so
        any earlier run's value at a step is the value. Returns the points copied."""
        if up_to_step < 1:
            return 0
        points = {}
        earlier = [r for r in self.unit_runs(experiment_id, key) if r.info.run_id != run_id]
        for run in sorted(earlier, key=lambda r: r.info.start_time):
            for name in run.data.metrics:
                if name.startswith(("eval/", "time/")):
                    continue  # measured after training: this run measures them itself
                for point in self.client.get_metric_history(run.info.run_id, name):
                    if 1 <= point.step <= up_to_step:
                        points[name, point.step] = point
        items = list(points.values())
        for start in range(0, len(items), _METRICS_PER_CALL):
            self.client.log_batch(run_id, metrics=items[start : start + _METRICS_PER_CALL])
        return len(items)

    def run_status(self, run_id: str) -> str:
        """RUNNING, FINISHED, FAILED or KILLED."""
        return self.client.get_run(run_id).info.status

    def end_run(self, run_id: str, status: str) -> None:
        """Give a run its final status (a run already ended gets the new one)."""
        self.client.set_terminated(run_id, status)

    def set_tag(self, run_id: str, key: str, value: str) -> None:
        self.client.set_tag(run_id, key, value)

    def log_params(self, run_id: str, params: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        items = [Param(key, _param_text(value)) for key, value in sorted(params.items())]
        for start in range(0, len(items), _PARAMS_PER_CALL):
            self.client.log_batch(run_id, params=items[start : start + _PARAMS_PER_CALL])

    def log_metrics(self, run_id: str, metrics: Mapping[str, float], step: int = 0) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [Metric(key, float(value), now, step) for key, value in metrics.items()
                 if value == value]  # NaN (no successful episode) has no value to log
        for start in range(0, len(items), _METRICS_PER_CALL):
            self.client.log_batch(run_id, metrics=items[start : start + _METRICS_PER_CALL])

    def set_tags(self, run_id: str, tags: Mapping[str, str]) -> None:
        from mlflow.entities import RunTag

        self.client.log_batch(run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_figure(self, run_id: str, figure: Any, name: str) -> None:
        self.client.log_figure(run_id, figure, name)

    def log_artifact(self, run_id: str, path: Path, folder: str | None = None) -> None:
        if folder is not None:
            for part in folder.split("/"):
                confined_name(part, "artifact folder")
        self.client.log_artifact(run_id, str(path), artifact_path=folder)


@dataclass
class UnitSink:
    """The tracking side of a unit (``benchmark.unit.run_unit``): the store its run is logged
    into and the heartbeat that keeps that run visibly alive while it is open."""

    tracker: Tracker
    heartbeat: Heartbeat | None = None

    @classmethod
    @contextmanager
    def opened(cls, uri: str, watch: tuple[int, str | None] | None = None
               ) -> Iterator[UnitSink]:
        """A sink on store ``uri`` with a heartbeat of this process's own (``watch``: a
        process whose death ends this one, see ``Heartbeat``)."""
        tracker = Tracker(uri)
        with Heartbeat(tracker.set_tag, watch=watch) as heartbeat:
            yield cls(tracker, heartbeat)


class _Retrying:
    """An MlflowClient whose calls are retried while the store is temporarily unavailable
    (MLflow's TEMPORARILY_UNAVAILABLE: a locked SQLite file, a dropped database connection).
    Such a failure rolled its transaction back, so trying again writes nothing twice."""

    def __init__(self, client: Any) -> None:
        self._client = client

    def __getattr__(self, name: str) -> Any:
        attribute = getattr(self._client, name)
        return _retried(attribute) if callable(attribute) else attribute


def _retried(call: Callable) -> Callable:
    from mlflow.exceptions import MlflowException

    @functools.wraps(call)
    def retrying(*args: Any, **kwargs: Any) -> Any:
        pause = _FIRST_PAUSE
        for attempt in range(_RETRIES + 1):
            try:
                return call(*args, **kwargs)
            except MlflowException as error:
                if (error.error_code != "TEMPORARILY_UNAVAILABLE" or attempt == _RETRIES
                        or "readonly" in str(error)):  # read-only stays read-only
                    raise
            time.sleep(pause)
            pause *= 2
        raise AssertionError("unreachable")

    return retrying


def _param_text(value: Any) -> str:
    text = value if isinstance(value, str) else json.dumps(value, sort_keys=True)
    return text[:6000]


# What MLflow accepts in a param or metric key on every platform (its validation also allows
# ':' but not on Windows); a valid setting keyed by a protocol name ("1,1") must still log.
_NOT_IN_KEYS = re.compile(r"[^/\w.\- ]")


def key_part(name: str) -> str:
    """One segment of an MLflow key: characters MLflow refuses become '_' ('1,1' -> '1_1', as
    protocol slugs in metric keys)."""
    return _NOT_IN_KEYS.sub("_", str(name))


def flatten(prefix: str, values: Mapping[str, Any]) -> dict[str, Any]:
    """{'a': {'b': 1}} -> {'prefix.a.b': 1}: nested configs as MLflow params, each segment
    made a valid key (key_part). Two settings that would share a key are refused."""
    flat: dict[str, Any] = {}
    for key, value in values.items():
        name = f"{prefix}.{key_part(key)}" if prefix else key_part(key)
        items = flatten(name, value) if isinstance(value, Mapping) else {name: value}
        for flat_key, flat_value in items.items():
            if flat_key in flat:
                raise BenchError(f"settings {prefix!r} hold two keys that MLflow would both "
                                 f"store as {flat_key!r}; rename one")
            flat[flat_key] = flat_value
    return flat
