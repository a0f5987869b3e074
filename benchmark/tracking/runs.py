"""The write side of the tracking store: experiments made, runs opened and always ended (with
their owner, kept alive by a heartbeat), params, metrics, tags, figures, artifacts and dataset
inputs logged in batches."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from benchmark.claims import Heartbeat, owner_tags
from benchmark.signals import signals_deferred
from benchmark.storage import confined_name, inside, name_if_unnamed
from benchmark.tracking.layout import PARENT_TAG
from benchmark.tracking.query import RunQuery
from benchmark.tracking.store import _artifact_root

_PARAMS_PER_CALL, _METRICS_PER_CALL = 100, 1000


class RunWriter(RunQuery):
    """Writes runs of one store (and reads them, as writing needs)."""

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

    def set_experiment_tags(self, experiment_id: str, tags: Mapping[str, str]) -> None:
        for key, value in tags.items():
            self.client.set_experiment_tag(experiment_id, key, value)

    @contextmanager
    def run(self, experiment_id: str, name: str, tags: Mapping[str, str],
            parent_id: str | None = None, heartbeat: Heartbeat | None = None) -> Iterator[str]:
        """A run that always ends: FINISHED, FAILED on an error, KILLED on Ctrl-C or SIGTERM.
        It carries its owner, and ``heartbeat`` keeps it visibly alive while it is open."""
        run_id = self._create(experiment_id, name, tags, parent_id)
        with self.ending(run_id, heartbeat):
            yield run_id

    def _create(self, experiment_id: str, name: str, tags: Mapping[str, str],
                parent_id: str | None) -> str:
        all_tags = {**tags, **owner_tags()}
        if parent_id:
            all_tags[PARENT_TAG] = parent_id
        return self.client.create_run(experiment_id, run_name=name, tags=all_tags).info.run_id

    @contextmanager
    def ending(self, run_id: str, heartbeat: Heartbeat | None) -> Iterator[None]:
        """Ends ``run_id`` as the block ends: FINISHED, KILLED on Ctrl-C or SIGTERM, FAILED on
        any other exception; the heartbeat (if any) beats for it meanwhile."""
        if heartbeat is not None:
            heartbeat.add(run_id)
        status = "FAILED"  # any exception but the two below
        try:
            yield
            status = "FINISHED"
        except (KeyboardInterrupt, SystemExit):
            status = "KILLED"
            raise
        finally:
            if heartbeat is not None:
                heartbeat.discard(run_id)
            # A second Ctrl-C waits for the status to be written: cut, the run stayed RUNNING.
            with signals_deferred():
                self.client.set_terminated(run_id, status)

    def reopen(self, run_id: str) -> None:
        """An ended run RUNNING again under this process (its owner and heartbeat tags, as a
        new run gets them); end it with ``ending``."""
        self.set_tags(run_id, owner_tags())
        self.client.update_run(run_id, status="RUNNING")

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
        try:
            self.client.log_artifact(run_id, str(path), artifact_path=folder)
        except OSError as error:  # MLflow's copy names no file: name the run's artifacts
            where = self.client.get_run(run_id).info.artifact_uri.removeprefix("file://")
            name_if_unnamed(error, where if folder is None else f"{where}/{folder}")
            raise


    def log_inputs(self, run_id: str, datasets: list) -> None:
        """MLflow dataset inputs (mlflow.entities.DatasetInput) of the run."""
        self.client.log_inputs(run_id, datasets=datasets)


def _param_text(value: Any) -> str:
    text = value if isinstance(value, str) else json.dumps(value, sort_keys=True)
    return text[:6000]
