"""What the MLflow UI shows of a suite: the experiment's kind, description and tags, the runs'
source and git commit, each unit's dataset as an MLflow dataset input, and the suite run's
aggregate metrics and summary table.

MLflow 3.18 opens an experiment on its GenAI page unless the experiment carries the tag
``mlflow.experimentKind``; the value its UI shows as "Model training" is
``custom_model_development`` (read from the UI bundle of mlflow 3.18.0, where
``CUSTOM_MODEL_DEVELOPMENT = "custom_model_development"``). The description is the tag
``mlflow.note.content``, which the UI renders as Markdown.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from benchmark.storage import scratch_directory
from benchmark.tracking.layout import (
    SUMMARY_ARTIFACT,
    mean_imitation_key,
    mean_success_key,
)
from benchmark.tracking.runs import RunWriter

EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
MODEL_TRAINING = "custom_model_development"
NOTE_TAG = "mlflow.note.content"
REPORT_RUN_TAG = "skill_bench.report_run"
# A runs-table view stored in the experiment (MLflow's "share view": the UI reads the JSON of
# tag mlflow.sharedViewState.<key> when the link carries ?viewStateShareKey=<key>): the link
# `bench ui` prints opens with the key columns shown, newest run first. Expanded parent rows are
# not part of a shared view in MLflow 3.18, so the suite run carries the means itself.
VIEW_KEY = "skill-bench-results"
SHARED_VIEW_PREFIX = "mlflow.sharedViewState."


def source_tags(commit: str, command: str = "bench run") -> dict[str, str]:
    """The tags the UI's Source and Version columns read."""
    return {"mlflow.source.name": command, "mlflow.source.type": "LOCAL",
            "mlflow.source.git.commit": commit}


def results_view(agents: list[str], protocol_slugs: list[str]) -> dict:
    """The runs-table state of the shared view: the suite run's means per agent and protocol
    and imitation accuracy per agent (the table shows parent rows collapsed, so the parent's
    own metrics are the ones a reader sees at once; a unit's eval/... metrics are on its
    page and in the Columns menu)."""
    columns = [f"metrics.`{mean_success_key(agent, slug)}`"
               for agent in agents for slug in protocol_slugs]
    columns += [f"metrics.`{mean_imitation_key(agent)}`" for agent in agents]
    columns += ["attributes.`Duration`", "attributes.`Source`", "attributes.`Dataset`"]
    return {"selectedColumns": columns, "orderByKey": "attributes.start_time",
            "orderByAsc": False}


def describe_experiment(tracker: RunWriter, experiment_id: str, suite: str, description: str,
                        environment: str, preset: str, agents: list[str],
                        protocol_slugs: list[str]) -> None:
    """Kind, description, tags and results view of a suite's experiment (``preset``: the
    latest run's)."""
    note = (f"**SKILL-Bench suite `{suite}`** ({environment}): {description}\n\n"
            "One parent run per `bench run` (its metrics `mean/<agent>/<protocol>/"
            "success_rate` are means over seeds), one child run per (agent, seed) with "
            "`eval/<protocol>/success_rate` and `eval/imitation_accuracy`. "
            f"Rebuild the paper table with `bench report --suite {suite}`.")
    tags = {EXPERIMENT_KIND_TAG: MODEL_TRAINING, NOTE_TAG: note, "suite": suite,
            "environment": environment, "preset": preset,
            SHARED_VIEW_PREFIX + VIEW_KEY: json.dumps(results_view(agents, protocol_slugs))}
    tracker.set_experiment_tags(experiment_id, tags)


def log_dataset_input(tracker: RunWriter, run_id: str, folder: Path, digest: str,
                      config: dict) -> None:
    """The unit's training data as an MLflow dataset input (name, digest, where it lies)."""
    from mlflow.entities import Dataset, DatasetInput, InputTag

    # The entity the UI's Dataset column reads; a "local" source is a folder URI, as
    # mlflow.data's own LocalArtifactDatasetSource writes it.
    entity = Dataset(name=Path(folder).name, digest=digest[:36], source_type="local",
                     source=json.dumps({"uri": Path(folder).resolve().as_uri()}),
                     profile=json.dumps(config, sort_keys=True, default=str)[:10_000])
    tracker.log_inputs(run_id, [DatasetInput(entity, tags=[InputTag("mlflow.data.context",
                                                                    "train")])])


def aggregate_metrics(summary: pd.DataFrame, slug_of) -> dict[str, float]:
    """Mean over seeds of success per (agent, protocol) and of imitation accuracy per agent."""
    metrics: dict[str, float] = {}
    if summary.empty:
        return metrics
    for (agent, protocol), rows in summary.groupby(["agent", "protocol"], sort=False):
        metrics[mean_success_key(agent, slug_of(protocol))] = float(
            rows["success_rate"].mean())
    for agent, rows in summary.groupby("agent", sort=False):
        metrics[mean_imitation_key(agent)] = float(
            rows.drop_duplicates("seed")["imitation_accuracy"].mean())
    return metrics


def log_suite_results(tracker: RunWriter, parent_id: str, summary: pd.DataFrame,
                      slug_of) -> None:
    """The suite run's aggregate metrics and its summary table (one row per unit, protocol)."""
    tracker.log_metrics(parent_id, aggregate_metrics(summary, slug_of))
    with scratch_directory() as scratch:
        path = Path(scratch) / SUMMARY_ARTIFACT
        summary.to_csv(path, index=False)
        tracker.log_artifact(parent_id, path)
