"""The read side of the tracking store: experiments, runs, metrics and artifacts, found by the
names the layout gives them. Reports, studies and the runner read through this, never through
MLflow's client."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from benchmark.errors import BenchError
from benchmark.tracking.layout import (
    IMITATION_ACCURACY,
    UNIT_KEY_TAG,
    eval_metric_key,
    protocol_slugs,
)
from benchmark.tracking.store import StoreConnection

if TYPE_CHECKING:
    import pandas as pd
    from mlflow.entities import Experiment, Metric, Run


def tag_equals(key: str, value: str) -> str:
    """The filter clause "tag ``key`` is ``value``" for MLflow's search. Every value goes in
    through here: MLflow's filter strings have no escape, so a value with a single quote is
    quoted with double quotes, and one with both is refused in one line (an eval checkpoint
    named x'y.pt was a traceback from MLflow's parser)."""
    value = str(value)
    if "'" not in value:
        return f"tags.`{key}` = '{value}'"
    if '"' not in value:
        return f'tags.`{key}` = "{value}"'
    raise BenchError(f"cannot search the store for {key} {value!r}: MLflow's filters cannot "
                     "hold both a single and a double quote; rename it")


class RunQuery(StoreConnection):
    """Reads runs of one store."""

    def find_experiment(self, name: str) -> str | None:
        """The id of experiment ``name``, None when there is none (or no store yet)."""
        found = self.experiment_by_name(name)
        return None if found is None else found.experiment_id

    def experiment_by_name(self, name: str) -> Experiment | None:
        """Experiment ``name`` (its id and tags), None when there is none."""
        if not self._store_made():
            return None  # a store not made yet holds no experiment
        return self.client.get_experiment_by_name(name)

    def find_run(self, run_id: str) -> Run | None:
        """Run ``run_id``, None when the store holds none by that id."""
        from mlflow.exceptions import MlflowException

        try:
            return self.client.get_run(run_id)
        except MlflowException:
            return None

    def get_run(self, run_id: str) -> Run:
        """Run ``run_id``; a one-line error naming the store when there is none."""
        run = self.find_run(run_id)
        if run is None:
            raise BenchError(f"no run {run_id!r} in {self.uri}")
        return run

    def run_status(self, run_id: str) -> str:
        """RUNNING, FINISHED, FAILED or KILLED."""
        return self.get_run(run_id).info.status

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

    def finished_unit_runs(self, experiment_id: str) -> list:
        """Every FINISHED run of the experiment that has a unit key (newest first)."""
        return [run for run in self.finished_runs(experiment_id) if UNIT_KEY_TAG in run.data.tags]

    def finished_units(self, experiment_id: str) -> dict[str, str]:
        """unit key -> run id of every FINISHED child run of the experiment."""
        return {run.data.tags[UNIT_KEY_TAG]: run.info.run_id
                for run in self.finished_unit_runs(experiment_id)}

    def runs_tagged(self, experiment_ids: list[str] | str, tags: Mapping[str, str],
                    max_results: int | None = None) -> list:
        """Runs of the experiment(s) that carry every tag of ``tags`` (newest first)."""
        ids = [experiment_ids] if isinstance(experiment_ids, str) else list(experiment_ids)
        filter_string = " and ".join(tag_equals(key, value) for key, value in tags.items())
        if max_results is not None:
            return list(self.client.search_runs(ids, filter_string=filter_string,
                                                order_by=["attributes.start_time DESC"],
                                                max_results=max_results))
        return [run for experiment_id in ids for run in self._search_all(
            experiment_id, filter_string, ["attributes.start_time DESC"])]

    def experiments(self) -> list[Experiment]:
        """Every experiment of the store."""
        return list(self.client.search_experiments())

    def experiment_ids(self) -> list[str]:
        """The id of every experiment of the store."""
        return [found.experiment_id for found in self.experiments()]

    def unit_runs(self, experiment_id: str, key: str) -> list:
        """Every run of the experiment tagged with unit ``key`` (any status, all pages)."""
        return self._search_all(experiment_id, tag_equals(UNIT_KEY_TAG, key))

    def metric_history(self, run_id: str, key: str) -> list[Metric]:
        """Every logged value of metric ``key`` of the run (step, value, timestamp)."""
        return list(self.client.get_metric_history(run_id, key))

    def artifact_names(self, run_id: str, folder: str | None = None) -> set[str]:
        """The paths of the run's artifacts (in ``folder``)."""
        return {item.path for item in self.client.list_artifacts(run_id, folder)}

    def download_artifact(self, run_id: str, path: str, folder: Path | str) -> Path:
        """Artifact ``path`` of the run, downloaded into ``folder``; MLflow's error when the
        run has no such artifact (callers say which file they missed)."""
        return Path(self.client.download_artifacts(run_id, path, str(folder)))

    def unit_summary(self, experiment_id: str, keys: set[str],
                     protocol_name: Callable[[str], str]) -> pd.DataFrame:
        """One row per (unit, protocol) of the units ``keys``, from the latest FINISHED run of
        each (a --force rerun replaces its unit, it does not add a seed; runs of other presets
        or configs in the same experiment stay out). ``protocol_name``: slug -> name."""
        import pandas as pd

        rows, seen = [], set()
        for run in self.finished_runs(experiment_id):
            key = run.data.tags.get(UNIT_KEY_TAG)
            if key is None or key in seen or key not in keys:
                continue
            seen.add(key)
            rows.extend(_summary_rows(run.data.tags, run.data.metrics, protocol_name))
        return pd.DataFrame(rows)


def _summary_rows(tags: Mapping[str, str], metrics: Mapping[str, float],
                  protocol_name: Callable[[str], str]) -> list[dict[str, Any]]:
    return [{"agent": tags.get("agent"), "seed": tags.get("seed"),
             "protocol": protocol_name(slug),
             "success_rate": metrics.get(eval_metric_key(slug, "success_rate")),
             "episode_length": metrics.get(eval_metric_key(slug, "episode_length")),
             "imitation_accuracy": metrics.get(IMITATION_ACCURACY),
             "episodes": metrics.get(eval_metric_key(slug, "episodes"))}
            for slug in protocol_slugs(metrics)]

