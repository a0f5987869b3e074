"""MLflow as the source of truth, behind one small interface (the training maths never calls it).

One experiment per suite, a parent run per ``bench run`` invocation, a child run per
(agent, seed) unit. A unit is identified by a key hashed from everything that decides its
result; a FINISHED child run with that key means the unit is done.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from benchmark.errors import BenchError

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
KNOWN_SCHEMES = ("sqlite", "postgresql", "mysql", "mssql", "http", "https", "databricks")
UNIT_KEY_TAG = "skill_bench.unit_key"
_PARAMS_PER_CALL, _METRICS_PER_CALL = 100, 1000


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
    return uri


def _artifact_root(uri: str) -> str | None:
    """Artifacts of a local SQLite store go next to the database, whatever the working folder."""
    if uri.startswith("sqlite:///"):
        return (Path(uri[len("sqlite:///"):]).resolve().parent / "mlartifacts").as_uri()
    return None


class Tracker:
    """A thin wrapper over ``MlflowClient`` with explicit run ids."""

    def __init__(self, uri: str | None = None) -> None:
        import mlflow
        from mlflow.tracking import MlflowClient

        self.uri = resolve_tracking_uri(uri)
        mlflow.set_tracking_uri(self.uri)
        try:
            self.client = MlflowClient(tracking_uri=self.uri)
            self.client.search_experiments(max_results=1)
        except Exception as error:  # any backend failure is the URI's fault at this point
            raise BenchError(f"cannot open tracking store {self.uri!r}: "
                             f"{str(error).splitlines()[0][:200]}") from None

    def experiment(self, name: str) -> str:
        found = self.client.get_experiment_by_name(name)
        if found is not None:
            return found.experiment_id
        root = _artifact_root(self.uri)
        location = f"{root}/{name}" if root else None
        return self.client.create_experiment(name, artifact_location=location)

    def finished_runs(self, experiment_id: str) -> list:
        """Every FINISHED run of the experiment, newest first (all pages)."""
        runs, token = [], None
        while True:
            page = self.client.search_runs(
                [experiment_id], filter_string="attributes.status = 'FINISHED'",
                order_by=["attributes.start_time DESC"], max_results=1000, page_token=token)
            runs.extend(page)
            token = page.token
            if not token:
                return runs

    def finished_units(self, experiment_id: str) -> dict[str, str]:
        """unit key -> run id of every FINISHED child run of the experiment."""
        return {run.data.tags[UNIT_KEY_TAG]: run.info.run_id
                for run in self.finished_runs(experiment_id) if UNIT_KEY_TAG in run.data.tags}

    @contextmanager
    def run(self, experiment_id: str, name: str, tags: Mapping[str, str],
            parent_id: str | None = None) -> Iterator[str]:
        """A run that always ends: FINISHED, FAILED on an error, KILLED on Ctrl-C or SIGTERM."""
        all_tags = dict(tags)
        if parent_id:
            all_tags["mlflow.parentRunId"] = parent_id
        run = self.client.create_run(experiment_id, run_name=name, tags=all_tags)
        run_id = run.info.run_id
        try:
            yield run_id
        except (KeyboardInterrupt, SystemExit):
            self.client.set_terminated(run_id, "KILLED")
            raise
        except BaseException:
            self.client.set_terminated(run_id, "FAILED")
            raise
        self.client.set_terminated(run_id, "FINISHED")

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

    def log_artifact(self, run_id: str, path: Path, folder: str | None = None) -> None:
        self.client.log_artifact(run_id, str(path), artifact_path=folder)


def _param_text(value: Any) -> str:
    text = value if isinstance(value, str) else json.dumps(value, sort_keys=True)
    return text[:6000]


def flatten(prefix: str, values: Mapping[str, Any]) -> dict[str, Any]:
    """{'a': {'b': 1}} -> {'prefix.a.b': 1}: nested configs as MLflow params."""
    flat: dict[str, Any] = {}
    for key, value in values.items():
        name = f"{prefix}.{key}" if prefix else key
        if isinstance(value, Mapping):
            flat.update(flatten(name, value))
        else:
            flat[name] = value
    return flat
