"""The SKILL option ablation (issue 15): gate scope x training modes x partner similarity, one
seed each, at a budget that fits a shared CPU. Trains ``skill-fs`` with each combination on one
dataset, then runs the disentanglement analysis (skill.analysis) on it, and writes one CSV row
per combination as soon as it is done (a stopped run keeps its rows).

    OMP_NUM_THREADS=1 .venv/bin/python scripts/skill_ablation.py --out results.csv

Columns: the options; probe accuracy from each part (standardised and not); the part decoders'
losses and ratio beside the hand-built encoder's (the ceiling, computed once: it does not depend
on the agent); the partner distances (mean of the last 50 steps); training and validation
imitation accuracy; seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import time
from pathlib import Path

import numpy as np
import torch
from experiment_rows import append_row, validation_accuracy

from benchmark.agents import get_agent, make_config
from benchmark.data.batches import BatchSampler, observation_shape
from benchmark.data.dataset import CraftDataset, DatasetConfig, make_dataset
from benchmark.training import step_rng
from skill.analysis import AnalysisSettings, disentanglement

OPTIONS = {"gate_scope": ("reconstruction", "all"), "training_modes": ("target", "acting"),
           "similarity_weight": (0.0, 0.3)}
WATCHED = ("metrics/accuracy", "metrics/partner_distance_skill_part_to_skill_partner",
           "metrics/partner_distance_skill_part_to_knowledge_partner",
           "metrics/partner_distance_knowledge_part_to_skill_partner",
           "metrics/partner_distance_knowledge_part_to_knowledge_partner")


def arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--agent", default="skill-fs")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--samples", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data-root", type=Path, default=Path("work/ablation-data"))
    parser.add_argument("--only", type=int, nargs="*", help="combination numbers (0-7) to run")
    parser.add_argument("--demonstrations", type=int, default=1500)
    parser.add_argument("--held-out", type=int, default=500)
    parser.add_argument("--decoder-steps", type=int, default=1500)
    parser.add_argument("--analysis-batch", type=int, default=64)
    parser.add_argument("--check-every", type=int, default=100)
    parser.add_argument("--probe-steps", type=int, default=400)
    parser.add_argument("--no-ceiling", action="store_true",
                        help="skip the hand-built ceiling (another run's rows carry it)")
    return parser.parse_args()


def combinations() -> list[dict[str, object]]:
    return [dict(zip(OPTIONS, values, strict=True))
            for values in itertools.product(*OPTIONS.values())]


def train_one(args, overrides, samplers) -> tuple[object, dict[str, float]]:
    agent = get_agent(args.agent)(make_config(args.agent, overrides),
                                  observation_shape("symbolic"), seed=args.seed)
    history: dict[str, list[float]] = {key: [] for key in WATCHED}
    for step in range(args.steps):
        values = agent.train_step(samplers["train"].batch(step_rng(args.seed, step),
                                                          args.batch_size))
        if step >= args.steps - 50:
            for key in WATCHED:
                history[key].append(values[key])
    row = {key.split("/")[1] + ("_train" if key == "metrics/accuracy" else ""):
           float(np.mean(history[key])) for key in WATCHED}
    row["accuracy_validation"] = validation_accuracy(agent, samplers["validation"], args.seed)
    return agent, row


def main() -> None:
    args = arguments()
    torch.set_num_threads(1)
    folder, _ = make_dataset(DatasetConfig(num_samples=args.samples, seed=args.seed),
                             args.data_root, workers=1, progress=False)
    dataset = CraftDataset.load(folder)
    samplers = {split: BatchSampler(dataset, split, "symbolic", partners=True)
                for split in ("train", "validation")}
    settings = AnalysisSettings(demonstrations=args.demonstrations, held_out=args.held_out,
                                decoder_steps=args.decoder_steps,
                                batch_size=args.analysis_batch, seed=args.seed,
                                decoder_check_every=args.check_every,
                                probe_steps=args.probe_steps)
    ceiling: dict[str, float] = {"skipped": 1.0} if args.no_ceiling else {}
    chosen = combinations() if args.only is None else [combinations()[i] for i in args.only]
    for overrides in chosen:
        began = time.perf_counter()
        agent, row = train_one(args, overrides, samplers)
        metrics, _ = disentanglement(agent, "symbolic", dataclasses.replace(
            settings, ceiling=not ceiling))
        ceiling = ceiling or {key: value for key, value in metrics.items() if "ceiling" in key}
        metrics.update({key: value for key, value in ceiling.items() if key != "skipped"})
        row.update({key.split("/")[1]: value for key, value in metrics.items()})
        row = {"agent": args.agent, **overrides, "steps": args.steps,
               "batch_size": args.batch_size, **row,
               "seconds": time.perf_counter() - began}
        append_row(args.out, row)
        print({key: (round(value, 3) if isinstance(value, float) else value)
               for key, value in row.items()}, flush=True)


if __name__ == "__main__":
    main()
