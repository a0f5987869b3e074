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
import math
import os
import statistics
import sys

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

import torch

from benchmark.analyze import load_run_agent
from benchmark.craftworld.rules import NUM_SKILLS
from benchmark.errors import BenchError
from benchmark.tracking import Tracker
from skill.analysis import AnalysisSettings, embedded_parts, train_probe

PROBES = [(part, standardised) for part in ("skill", "knowledge") for standardised in (True, False)]
WILSON_Z = 1.96


def metric_name(part: str, standardised: bool) -> str:
    """The analysis's metric key of one probe."""
    return f"analysis/probe_accuracy_{part}{'' if standardised else '_unstandardised'}"


def probe_row(parts: dict[str, torch.Tensor], labels: torch.Tensor, settings: AnalysisSettings,
              seed: int, order: torch.Tensor | None = None) -> list[float]:
    """The four probes' held-out accuracies, trained as part_metrics trains them (one generator
    through all four, in its order), on the rows reordered by ``order`` when given."""
    generator = torch.Generator().manual_seed(seed)
    train, test = slice(settings.held_out, None), slice(0, settings.held_out)
    rows = slice(None) if order is None else order
    return [train_probe(parts[part][rows], labels[rows], train, test, settings.probe_steps,
                        generator, NUM_SKILLS, standardised) for part, standardised in PROBES]


def wilson(accuracy: float, count: int) -> tuple[float, float]:
    """The Wilson score interval (95 %) of an accuracy measured on ``count`` rows."""
    centre = (accuracy + WILSON_Z**2 / (2 * count)) / (1 + WILSON_Z**2 / count)
    half = (WILSON_Z / (1 + WILSON_Z**2 / count)) * math.sqrt(
        accuracy * (1 - accuracy) / count + WILSON_Z**2 / (4 * count**2))
    return centre - half, centre + half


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
    parts = {"skill": skill_part.detach(), "knowledge": knowledge_part.detach()}
    as_analysed = probe_row(parts, labels_t, settings, settings.seed)
    inits = [probe_row(parts, labels_t, settings, 1000 + draw) for draw in range(repeats)]
    shuffles = [probe_row(parts, labels_t, settings, settings.seed,
                          torch.randperm(len(labels_t), generator=torch.Generator().manual_seed(
                              2000 + draw))) for draw in range(repeats)]
    name = (f"{run.data.tags.get('agent')} seed {settings.seed}, "
            f"{run.data.params.get('train.steps', '?')} steps")
    lines = []
    for column, (part, standardised) in enumerate(PROBES):
        logged = run.data.metrics.get(metric_name(part, standardised), float("nan"))
        low, high = wilson(as_analysed[column], settings.held_out)
        lines.append(
            f"| {name} | {part}{'' if standardised else ' raw'} | {100 * logged:.1f} | "
            f"{100 * as_analysed[column]:.1f} | {100 * low:.1f}-{100 * high:.1f} | "
            f"{spread([row[column] for row in inits])} | "
            f"{spread([row[column] for row in shuffles])} |")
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
