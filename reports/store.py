"""Reading a suite's results back from the tracking store: the latest FINISHED run of every
(agent, seed) at one preset, its per-episode table, imitation accuracy, run times and training
curves. Nothing here knows a suite's agents or protocols: whatever the runs hold is reported.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from benchmark.errors import BenchError
from benchmark.tracking import Tracker

EPISODES_ARTIFACT = "episodes.csv"
RECONSTRUCTION_ARTIFACT = "disentanglement.png"
NEEDED_COLUMNS = ("protocol", "success", "length")
CURVE_METRIC = "losses/total"


@dataclass
class SuiteResults:
    suite: str
    preset: str
    runs: list
    """the MLflow runs reported, one per (agent, seed), in agent order then seed"""
    episodes: pd.DataFrame
    """every episode: agent, seed, protocol, success, length (and what else the table holds)"""
    runs_table: pd.DataFrame
    """one row per run: agent, seed, run_id, imitation_accuracy, train/eval seconds, samples/s"""
    parents: list
    """the suite runs (``bench run`` invocations) that the reported runs belong to"""


def existing_store_uri(tracking_uri: str | None) -> str:
    """The resolved URI of a store that exists: reading results never creates an empty SQLite
    database as a side effect."""
    from benchmark.tracking import resolve_tracking_uri

    uri = resolve_tracking_uri(tracking_uri)
    if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///"):]).expanduser().is_file():
        raise BenchError(f"no tracking store at {uri}; run `bench run` first")
    return uri


def open_store(tracking_uri: str | None) -> Tracker:
    """The tracker of an existing store."""
    return Tracker(existing_store_uri(tracking_uri))


def _agent_runs(tracker: Tracker, suite: str) -> list:
    experiment = tracker.client.get_experiment_by_name(f"skill-bench/{suite}")
    if experiment is None:
        return []
    return [run for run in tracker.finished_runs(experiment.experiment_id)
            if "agent" in run.data.tags and "seed" in run.data.tags]


def _latest_per_unit(runs: list, preset: str) -> list:
    """The newest run of each (agent, seed) at the preset: a --force rerun replaces its unit."""
    latest: dict[tuple[str, int], object] = {}
    for run in runs:  # newest first
        tags = run.data.tags
        if tags.get("preset") == preset:
            latest.setdefault((tags["agent"], int(tags["seed"])), run)
    return list(latest.values())


@contextmanager
def _quiet_downloads() -> Iterator[None]:
    """MLflow draws a progress bar per artifact download; one bar over all runs is ours."""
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


def _read_episodes(tracker: Tracker, run, scratch: Path) -> pd.DataFrame:
    run_id = run.info.run_id
    try:
        path = tracker.client.download_artifacts(run_id, EPISODES_ARTIFACT, str(scratch / run_id))
    except Exception:
        raise BenchError(f"run {run_id} ({run.data.tags['agent']}, seed "
                         f"{run.data.tags['seed']}) has no {EPISODES_ARTIFACT} artifact") from None
    table = pd.read_csv(path, dtype={"protocol": str})
    missing = [column for column in NEEDED_COLUMNS if column not in table]
    if missing:
        raise BenchError(f"run {run_id}: {EPISODES_ARTIFACT} lacks column {missing[0]!r}")
    table["success"] = table["success"].astype(str).str.lower().isin(("true", "1", "1.0"))
    return table.assign(agent=run.data.tags["agent"], seed=int(run.data.tags["seed"]))


def _run_row(run) -> dict:
    metrics = run.data.metrics
    return {"agent": run.data.tags["agent"], "seed": int(run.data.tags["seed"]),
            "run_id": run.info.run_id, "git_commit": run.data.tags.get("git_commit", ""),
            "device": run.data.tags.get("device", ""),
            "imitation_accuracy": metrics.get("eval/imitation_accuracy", float("nan")),
            "train_seconds": metrics.get("time/train_seconds", float("nan")),
            "eval_seconds": metrics.get("time/eval_seconds", float("nan")),
            "samples_per_second": metrics.get("throughput/samples_per_second", float("nan"))}


def load_results(tracker: Tracker, suite: str, preset: str | None = None,
                 agent_order: list[str] | None = None, progress: bool = True) -> SuiteResults:
    """The suite's results at ``preset`` (default: the preset of its newest finished run)."""
    runs = _agent_runs(tracker, suite)
    if not runs:
        raise BenchError(f"suite {suite!r} has no finished runs in {tracker.uri} "
                         f"(experiment skill-bench/{suite}); run `bench run --suite {suite}` "
                         "first")
    chosen = preset or runs[0].data.tags.get("preset", "")
    picked = _latest_per_unit(runs, chosen)
    if not picked:
        presets = sorted({run.data.tags.get("preset", "?") for run in runs})
        raise BenchError(f"suite {suite!r} has no finished runs at preset {chosen!r}; "
                         f"presets with runs: {', '.join(presets)}")
    order = {name: index for index, name in enumerate(agent_order or [])}
    picked.sort(key=lambda run: (order.get(run.data.tags["agent"], len(order)),
                                 run.data.tags["agent"], int(run.data.tags["seed"])))
    with tempfile.TemporaryDirectory() as scratch, _quiet_downloads():
        tables = [_read_episodes(tracker, run, Path(scratch))
                  for run in tqdm(picked, desc="episode tables", disable=not progress)]
    parent_ids = dict.fromkeys(run.data.tags.get("mlflow.parentRunId") for run in picked)
    parents = [tracker.client.get_run(run_id) for run_id in parent_ids if run_id]
    return SuiteResults(suite, chosen, picked, pd.concat(tables, ignore_index=True),
                        pd.DataFrame([_run_row(run) for run in picked]), parents)


def training_curves(tracker: Tracker, results: SuiteResults,
                    metric: str = CURVE_METRIC) -> pd.DataFrame:
    """agent, seed, step, value of ``metric`` over training for every reported run."""
    rows = []
    for run in results.runs:
        for point in tracker.client.get_metric_history(run.info.run_id, metric):
            rows.append({"agent": run.data.tags["agent"], "seed": int(run.data.tags["seed"]),
                         "step": point.step, "value": point.value})
    return pd.DataFrame(rows, columns=["agent", "seed", "step", "value"])


def reconstruction_grid(tracker: Tracker, results: SuiteResults, folder: Path) -> Path | None:
    """The reconstruction figure of the first reported run that logged one, downloaded into
    ``folder`` (SKILL runs log it from their disentanglement analysis)."""
    for run in results.runs:
        names = {item.path for item in tracker.client.list_artifacts(run.info.run_id)}
        if RECONSTRUCTION_ARTIFACT in names:
            with _quiet_downloads():
                return Path(tracker.client.download_artifacts(
                    run.info.run_id, RECONSTRUCTION_ARTIFACT, str(folder)))
    return None
