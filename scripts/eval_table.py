"""A suite's units against their `bench eval` children of other settings: success per protocol
(mean over seeds) at the unit's own evaluation and at its newest FINISHED eval child whose
params match every --where, with that child's mean episode length of successes.

    bench eval RUN_ID --set step_caps.16=1100 ...       # for each unit run, then:
    .venv/bin/python scripts/eval_table.py sqlite:///mlflow.db --suite sota \
        --where eval.step_caps.16=1100

Used for docs/cpu-default.md's step-cap measurement. Units without such a child are left out
and counted on the last line.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

import pandas as pd

from benchmark.evaluate import finished_eval_children
from benchmark.evaluation import slug
from benchmark.protocols import PAPER_PROTOCOL_NAMES
from benchmark.suites import suite_name
from benchmark.tracking.layout import eval_metric_key, experiment_name
from benchmark.tracking.query import RunQuery
from reports.store import suite_agents
from reports.tables import markdown_table


def matching_child(query: RunQuery, unit, where: dict[str, str]):
    """The unit's newest FINISHED eval child whose params hold every ``where`` value."""
    return next((child for child in finished_eval_children(query, unit)
                 if all(child.data.params.get(k) == v for k, v in where.items())), None)


def rows(tracking_uri: str, suite: str, where: dict[str, str]) -> tuple[pd.DataFrame, int]:
    """One row per (unit, protocol): the unit's success %, the child's, the child's mean
    length of successes; and the number of units without a matching child."""
    query = RunQuery(tracking_uri)
    name = experiment_name(suite_name(suite))  # a suite file's runs are under its name
    experiment_id = query.find_experiment(name)
    if experiment_id is None:
        raise SystemExit(f"error: no experiment {name!r} in {tracking_uri}")
    table, missing = [], 0
    for unit in query.finished_unit_runs(experiment_id):
        child = matching_child(query, unit, where)
        if child is None:
            missing += 1
            continue
        for protocol in PAPER_PROTOCOL_NAMES:
            success = eval_metric_key(slug(protocol), "success_rate")
            if success not in unit.data.metrics or success not in child.data.metrics:
                continue
            table.append({"agent": unit.data.tags["agent"], "seed": unit.data.tags["seed"],
                          "protocol": protocol, "own": 100 * unit.data.metrics[success],
                          "child": 100 * child.data.metrics[success],
                          "child_length": child.data.metrics.get(
                              eval_metric_key(slug(protocol), "episode_length"))})
    return pd.DataFrame(table), missing


def markdown(table: pd.DataFrame, agent_order: list[str]) -> list[str]:
    """Per agent (``agent_order`` first, then the rest by name) and protocol: own success ->
    the child's (its mean length), seeds."""
    rank = {agent: index for index, agent in enumerate(agent_order)}
    table = table.sort_values("agent", key=lambda names: names.map(
        lambda name: (rank.get(name, len(rank)), name)), kind="stable")
    protocols = [p for p in PAPER_PROTOCOL_NAMES if p in set(table["protocol"])]
    rows = []
    means = table.groupby(["agent", "protocol"], sort=False)[["own", "child", "child_length"]]
    for agent, own in table.groupby("agent", sort=False):
        cells = []
        for protocol in protocols:
            if (agent, protocol) not in means.groups:
                cells.append("-")
                continue
            row = means.get_group((agent, protocol)).mean()
            cells.append(f"{row['own']:.1f} -> {row['child']:.1f} ({row['child_length']:.0f})")
        rows.append([f"{agent} ({own['seed'].nunique()})", *cells])
    return markdown_table(["agent (seeds)", *protocols], rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tracking_uri")
    parser.add_argument("--suite", required=True)
    parser.add_argument("--where", nargs="+", required=True, metavar="PARAM=VALUE")
    args = parser.parse_args(argv)
    where = dict(item.partition("=")[::2] for item in args.where)
    table, missing = rows(args.tracking_uri, args.suite, where)
    if table.empty:
        print(f"error: no unit has a finished eval child with {args.where}", file=sys.stderr)
        return 2
    print("\n".join(markdown(table, suite_agents(args.suite))))
    print(f"\nunits without a matching eval child: {missing}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
