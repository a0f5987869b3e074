"""One agent's FINISHED unit runs gathered over stores and suites into arms, each arm's seeds
pooled: mean success per protocol and imitation accuracy over its seeds, the IQM over seeds x
protocols with its stratified-bootstrap interval, and P(arm > first arm). For an arm whose seeds
were run in two stores or suites (the scoreboard's seeds 0-2 in one, more seeds later in
another), which `bench report` cannot pool.

    .venv/bin/python scripts/pooled_arms.py --agent cpv-additive \\
        --arm "1e-3=sqlite:///a.db:sota" --arm "1e-3=sqlite:///b.db:sota" \\
        --arm "2e-3=sqlite:///b.db:constant2-cpv"

Each --arm is NAME=URI:SUITE (SUITE: the experiment's suite name); arms of one NAME are one
arm. A seed found twice in an arm is refused. Prints a Markdown table. Used for
docs/cpu-default.md's six-seed comparison of the learning rates.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

import numpy as np

from benchmark.errors import BenchError
from benchmark.evaluation import slug
from benchmark.protocols import PAPER_PROTOCOL_NAMES
from benchmark.tracking.layout import IMITATION_ACCURACY, eval_metric_key, experiment_name
from benchmark.tracking.query import RunQuery
from reports.aggregates import interquartile_mean, probability_of_improvement, stratified_interval
from reports.tables import interval_text, markdown_table


def arm_scores(sources: list[tuple[str, str]], agent: str) -> tuple[np.ndarray, list[float],
                                                                      list[int]]:
    """(seeds, protocols) success rates, imitation accuracies and seeds of ``agent``'s unit runs
    in the (uri, suite) ``sources``."""
    rows, imitation, seeds = [], [], []
    for uri, suite in sources:
        query = RunQuery(uri)
        experiment = query.find_experiment(experiment_name(suite))
        units = query.finished_unit_runs(experiment) if experiment else []
        for run in (run for run in units if run.data.tags.get("agent") == agent):
            seed = int(run.data.tags["seed"])
            if seed in seeds:
                raise BenchError(f"seed {seed} of {agent} twice in one arm ({uri}, {suite})")
            metrics = run.data.metrics
            rows.append([metrics[eval_metric_key(slug(name), "success_rate")]
                         for name in PAPER_PROTOCOL_NAMES])
            imitation.append(metrics[IMITATION_ACCURACY])
            seeds.append(seed)
    if not rows:
        raise BenchError(f"no FINISHED {agent} unit runs in {sources}")
    return np.array(rows), imitation, seeds


def parse_arm(text: str) -> tuple[str, str, str]:
    name, _, rest = text.partition("=")
    uri, _, suite = rest.rpartition(":")
    if not (name and uri and suite):
        raise BenchError(f"--arm {text!r}: expected NAME=URI:SUITE")
    return name, uri, suite


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", required=True)
    parser.add_argument("--arm", action="append", required=True, help="NAME=URI:SUITE")
    args = parser.parse_args(argv)
    try:
        arms: dict[str, list[tuple[str, str]]] = {}
        for name, uri, suite in map(parse_arm, args.arm):
            arms.setdefault(name, []).append((uri, suite))
        scores = {name: arm_scores(sources, args.agent) for name, sources in arms.items()}
    except BenchError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    first = next(iter(scores.values()))[0]
    header = ["arm", "seeds", *PAPER_PROTOCOL_NAMES, "imitation", "IQM [95 %]",
              "P(arm > first) [95 %]"]
    rows = []
    for name, (matrix, imitation, seeds) in scores.items():
        rows.append([name, ",".join(map(str, sorted(seeds))),
                     *(f"{100 * value:.1f}" for value in matrix.mean(axis=0)),
                     f"{100 * np.mean(imitation):.1f}",
                     interval_text(stratified_interval(matrix, interquartile_mean), 100),
                     interval_text(probability_of_improvement(matrix, first), 100)])
    print("\n".join(markdown_table(header, rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
