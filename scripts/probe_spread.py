"""How much of a SKILL run's probe accuracy is the probe's own noise: the analysis's probes of a
tracked run's checkpoint retrained with other initialisations and other held-out rows.

    .venv/bin/python scripts/probe_spread.py --tracking-uri sqlite:///mlflow.db --run RUN_ID \
        [--run RUN_ID ...] [--repeats 10]

For each run: the run's agent is rebuilt from its checkpoint artifact and embeds the analysis's
frames (the default analysis settings at the run's seed, as a unit's last analysis). Its four
probes (skill and knowledge part, standardised and not) are trained

- as the analysis trains them (the same generator and rows: this reproduces the logged values,
  which the script checks and prints beside them),
- with `--repeats` other probe initialisations on the same rows ("init"),
- with `--repeats` other draws of the held-out rows, the analysis's initialisation seed
  ("rows"),

and the Wilson 95 % interval of the logged accuracy on its held-out rows. The encoder is the
same in every row: the spread is the estimator's, not training's. A measurement tool for
issue 15 (its knowledge-part target reads a single probe), not part of `bench`.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

import torch

from benchmark.analyze import load_run_agent
from benchmark.errors import BenchError
from benchmark.evaluation import wilson_interval
from benchmark.tracking import Tracker
from skill.analysis import AnalysisSettings, embedded_parts, probe_accuracies

PREFIX = "analysis/probe_accuracy_"


def probe_row(skill_part: torch.Tensor, knowledge_part: torch.Tensor, labels: torch.Tensor,
              settings: AnalysisSettings, seed: int, order: torch.Tensor | None = None
              ) -> dict[str, float]:
    """The four probes' held-out accuracies by metric key, trained as the analysis trains them
    (skill.analysis.probe_accuracies from a generator seeded ``seed``), on the rows reordered
    by ``order`` when given."""
    rows = slice(None) if order is None else order
    return probe_accuracies(skill_part[rows], knowledge_part[rows], labels[rows], settings,
                            torch.Generator().manual_seed(seed))


def spread(values: list[float]) -> str:
    """Mean ± standard deviation [min, max], in percent."""
    percent = [100 * value for value in values]
    return (f"{statistics.mean(percent):.1f} ± {statistics.stdev(percent):.1f} "
            f"[{min(percent):.1f}, {max(percent):.1f}]")


def run_table(tracker: Tracker, run_id: str, repeats: int) -> str:
    """The markdown rows of one run."""
    agent, run = load_run_agent(tracker, run_id)
    settings = AnalysisSettings(seed=int(run.data.tags.get("seed", 0)))
    skill_part, knowledge_part, labels_t, _ = embedded_parts(
        agent, run.data.params.get("observation", "image"), settings)
    parts = (skill_part.detach(), knowledge_part.detach(), labels_t, settings)
    as_analysed = probe_row(*parts, settings.seed)
    inits = [probe_row(*parts, 1000 + draw) for draw in range(repeats)]
    shuffles = [probe_row(*parts, settings.seed, torch.randperm(
        len(labels_t), generator=torch.Generator().manual_seed(2000 + draw)))
        for draw in range(repeats)]
    name = (f"{run.data.tags.get('agent')} seed {settings.seed}, "
            f"{run.data.params.get('train.steps', '?')} steps")
    lines = []
    for key, accuracy in as_analysed.items():
        logged = run.data.metrics.get(key, float("nan"))
        low, high = wilson_interval(round(accuracy * settings.held_out), settings.held_out)
        probe = key.removeprefix(PREFIX).replace("_unstandardised", " raw")
        lines.append(
            f"| {name} | {probe} | {100 * logged:.1f} | {100 * accuracy:.1f} | "
            f"{100 * low:.1f}-{100 * high:.1f} | {spread([row[key] for row in inits])} | "
            f"{spread([row[key] for row in shuffles])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tracking-uri", required=True)
    parser.add_argument("--run", action="append", required=True, help="a SKILL unit run")
    parser.add_argument("--repeats", type=int, default=10, choices=range(2, 101),
                        metavar="2..100")
    args = parser.parse_args(argv)
    tracker = Tracker(args.tracking_uri, create=False)
    print("| run | probe | logged | recomputed | Wilson 95 % | init: mean ± sd [min, max] | "
          "rows: mean ± sd [min, max] |")
    print("|---|---|---|---|---|---|---|")
    try:
        for run_id in args.run:
            print(run_table(tracker, run_id, args.repeats), flush=True)
    except BenchError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
