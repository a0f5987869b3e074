"""One markdown row per FINISHED unit run in an MLflow store: what issue 15 asks of a SKILL run
(probes from each part, the reconstruction ratio beside its hand-built ceiling, the partner
distances) and what every unit has (imitation accuracy, success per protocol, training time).
A CPV run has no analysis: its disentanglement cells are "-".

    .venv/bin/python scripts/unit_runs_table.py sqlite:///mlflow.db [--suite NAME] [--curve]

With --curve, one row per run and analysis step instead (units analysed during training,
[analysis] every): the analysis there and the partner distances and training accuracy logged
at that step.

Used for docs/skill-disentanglement.md's per-seed tables; `bench report` gives the means with
intervals.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterator
from typing import TYPE_CHECKING

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

from benchmark.evaluation import slug
from benchmark.protocols import PAPER_PROTOCOL_NAMES
from benchmark.tracking.layout import (
    IMITATION_ACCURACY,
    TRAIN_SECONDS,
    eval_metric_key,
    experiment_name,
)
from benchmark.tracking.query import RunQuery

if TYPE_CHECKING:
    from mlflow.entities import Run

ANALYSIS = "analysis/"
KNOWLEDGE_PROBE = ANALYSIS + "probe_accuracy_knowledge"
PERCENT, PLAIN = 100.0, 1.0
# (column, metric key, scale): percentages are printed to one decimal, the rest to two.
COLUMNS = [
    ("probe u_s %", ANALYSIS + "probe_accuracy_skill", PERCENT),
    ("probe u_k %", KNOWLEDGE_PROBE, PERCENT),
    ("u_k raw %", ANALYSIS + "probe_accuracy_knowledge_unstandardised", PERCENT),
    ("ratio", ANALYSIS + "reconstruction_ratio_skill_to_knowledge", PLAIN),
    ("ceiling", ANALYSIS + "ceiling_reconstruction_ratio_skill_to_knowledge", PLAIN),
    *((f"d(u_{part[0]}, {partner[0]}p)",
       f"metrics/partner_distance_{part}_part_to_{partner}_partner", PLAIN)
      for part in ("skill", "knowledge") for partner in ("skill", "knowledge")),
    ("imitation %", IMITATION_ACCURACY, PERCENT),
    *((protocol, eval_metric_key(slug(protocol), "success_rate"), PERCENT)
      for protocol in PAPER_PROTOCOL_NAMES),
    ("train s", TRAIN_SECONDS, PLAIN),
]


def cell(metrics: dict[str, float], key: str, scale: float) -> str:
    if key not in metrics:
        return "-"
    return f"{metrics[key] * scale:.1f}" if scale == PERCENT else f"{metrics[key]:.2f}"


def finished_units(query: RunQuery, suite: str | None) -> Iterator[tuple[str, str, str, Run]]:
    """(experiment name, agent, seed, run) of each FINISHED unit run (a run with a unit key:
    not a suite, study or report run), by experiment, then by run name."""
    for experiment in query.experiments():
        if suite is not None and experiment.name != experiment_name(suite):
            continue
        units = query.finished_unit_runs(experiment.experiment_id)
        for run in sorted(units, key=lambda run: run.info.run_name):
            agent, _, seed = run.info.run_name.rpartition("-seed")
            yield experiment.name, agent, seed, run


def rows(tracking_uri: str, suite: str | None) -> list[str]:
    """One row per FINISHED unit run."""
    lines = []
    for experiment, agent, seed, run in finished_units(RunQuery(tracking_uri), suite):
        weight = run.data.params.get("agent.similarity_weight", "-")
        cells = " | ".join(cell(run.data.metrics, key, scale) for _, key, scale in COLUMNS)
        lines.append(f"| {experiment} | {agent} | {weight} | {seed} | {cells} |")
    return lines


CURVE_COLUMNS = [*COLUMNS[:9], ("train accuracy %", "metrics/accuracy", PERCENT)]
"""the columns that have a value at each analysis step"""


def curve_rows(tracking_uri: str, suite: str | None) -> list[str]:
    """One row per FINISHED unit run and step of its analyses, by run, then by step."""
    query = RunQuery(tracking_uri)
    lines = []
    for experiment, agent, seed, run in finished_units(query, suite):
        at = {key: {point.step: point.value
                    for point in query.metric_history(run.info.run_id, key)}
              for _, key, _ in CURVE_COLUMNS}
        for step in sorted(at[KNOWLEDGE_PROBE]):  # the steps the analysis ran at
            cells = " | ".join(cell({key: at[key][step]} if step in at[key] else {}, key, scale)
                               for _, key, scale in CURVE_COLUMNS)
            lines.append(f"| {experiment} | {agent} | {seed} | {step} | {cells} |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tracking_uri", help="an MLflow store, e.g. sqlite:///mlflow.db")
    parser.add_argument("--suite", help="only this suite's experiment (skill-bench/NAME)")
    parser.add_argument("--curve", action="store_true",
                        help="one row per analysis step (units analysed during training)")
    args = parser.parse_args()
    if args.curve:
        header = ["experiment", "agent", "seed", "step",
                  *(name for name, _, _ in CURVE_COLUMNS)]
        lines = curve_rows(args.tracking_uri, args.suite)
    else:
        header = ["experiment", "agent", "similarity", "seed",
                  *(name for name, _, _ in COLUMNS)]
        lines = rows(args.tracking_uri, args.suite)
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
