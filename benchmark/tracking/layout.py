"""The tracking layout, spelled once: experiment names, tags, metric, param and artifact keys.

One experiment per suite (``skill-bench/<suite>``), a parent run per ``bench run`` (kind
``suite``), a child run per (agent, seed) unit tagged with its unit key; its evaluation
metrics are ``eval/<protocol slug>/<name>``, its artifacts the config, the per-episode table
and the checkpoint. Studies share one experiment (``skill-bench/studies``), reports one per
suite (``skill-bench/<suite>/reports``). Everything that writes or reads these names imports
them from here.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

from benchmark.errors import BenchError

EXPERIMENT_PREFIX = "skill-bench/"
UNIT_KEY_TAG = "skill_bench.unit_key"
KIND_TAG = "skill_bench.kind"
"""what a run is: suite (a `bench run`), trial, study, eval, report; a unit run has none"""
SUITE_KIND = "suite"
PARENT_TAG = "mlflow.parentRunId"

EVAL_PREFIX = "eval/"
IMITATION_ACCURACY = "eval/imitation_accuracy"
TRAIN_SECONDS, EVAL_SECONDS = "time/train_seconds", "time/eval_seconds"
AGGREGATE_PREFIX = "mean"
"""suite-run metrics: mean/<agent>/<protocol slug>/success_rate and mean/<agent>/
imitation_accuracy, means over seeds (the child runs' eval/... metrics, averaged)"""

CONFIG_ARTIFACT, EPISODES_ARTIFACT, CHECKPOINT_ARTIFACT = (
    "config.json", "episodes.csv", "checkpoint.pt")
"""a unit run's artifacts: its params as JSON, one row per evaluation episode, its weights"""
SUMMARY_ARTIFACT = "summary.csv"
"""the suite run's artifact: one row per (unit, protocol)"""


def experiment_name(suite: str) -> str:
    """The MLflow experiment of suite ``suite`` (one per suite, every preset in it)."""
    return f"{EXPERIMENT_PREFIX}{suite}"


STUDY_EXPERIMENT = experiment_name("studies")
"""the one experiment of every `bench study`"""


def report_experiment_name(suite: str) -> str:
    """The experiment `bench report` logs its report runs of suite ``suite`` into."""
    return f"{experiment_name(suite)}/reports"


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


def protocol_slugs(metrics: Mapping[str, float]) -> set[str]:
    """The protocols a run's metrics hold evaluation results of (their slugs)."""
    return {parsed[0] for key in metrics if (parsed := parse_eval_metric_key(key))}


def mean_success_key(agent: str, protocol_slug: str) -> str:
    return f"{AGGREGATE_PREFIX}/{agent}/{protocol_slug}/success_rate"


def mean_imitation_key(agent: str) -> str:
    return f"{AGGREGATE_PREFIX}/{agent}/imitation_accuracy"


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
