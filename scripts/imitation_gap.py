"""Where SKILL's imitation gap to CPV-full comes from: train CPV-full and SKILL with parts of its
design switched off, on one dataset, and record validation imitation accuracy along the way.

At the CPU default SKILL's imitation accuracy is about 55 % against CPV-full's 68 %
(docs/skill-disentanglement.md). Each arm is an agent plus config overrides; the same seed, data
and batches for all. No disentanglement analysis: this measures the policy only.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/imitation_gap.py --data DATASET_FOLDER \
        --out rows.csv --only 0 1 2   # (3-5 in a second process)

DATASET_FOLDER is a built CraftWorld dataset (`bench run` leaves one under .bench/data/).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from experiment_rows import append_row, validation_accuracy

from benchmark.agents import get_agent, make_config
from benchmark.data.batches import BatchSampler, observation_shape
from benchmark.data.dataset import CraftDataset
from benchmark.training import step_rng

# 16 batches of 128: a 2,048-sample accuracy, as the cpu preset's imitation_samples.
VALIDATION_BATCHES = 16
# (name, agent, overrides): arms 1-6 each switch off one more part of SKILL than the one before;
# 7-8 change the policy's depth.
ARMS: list[tuple[str, str, dict[str, object]]] = [
    ("cpv-full", "cpv-full", {}),
    ("skill-fs (default)", "skill-fs", {}),
    ("skill-fs, no similarity", "skill-fs", {"similarity_weight": 0.0}),
    ("skill-fs, no similarity, gate reconstruction", "skill-fs",
     {"similarity_weight": 0.0, "gate_scope": "reconstruction"}),
    ("skill-fs, no reconstruction, no similarity", "skill-fs",
     {"similarity_weight": 0.0, "reconstruction_weight": 0.0}),
    ("skill-fs, no reconstruction, no similarity, no KL, gate reconstruction", "skill-fs",
     {"similarity_weight": 0.0, "reconstruction_weight": 0.0, "kl_weight": 0.0,
      "gate_scope": "reconstruction"}),
    # CPV-full's losses in SKILL's network: only the architecture is left different.
    ("skill-fs, CPV's losses (the above, L_C from the demonstration)", "skill-fs",
     {"similarity_weight": 0.0, "reconstruction_weight": 0.0, "kl_weight": 0.0,
      "gate_scope": "reconstruction", "composition_form": "demonstration"}),
    # The policy's depth apart: CPV's 2 hidden layers instead of the paper's 4.
    ("skill-fs, 2 policy hidden layers", "skill-fs", {"policy_hidden_layers": 2}),
    ("skill-fs, CPV's losses, 2 policy hidden layers", "skill-fs",
     {"similarity_weight": 0.0, "reconstruction_weight": 0.0, "kl_weight": 0.0,
      "gate_scope": "reconstruction", "composition_form": "demonstration",
      "policy_hidden_layers": 2}),
]


def arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a built CraftWorld dataset")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--check-every", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", type=int, nargs="*", help=f"arm numbers (0-{len(ARMS) - 1})")
    return parser.parse_args()


def train_arm(args: argparse.Namespace, arm: tuple[str, str, dict[str, object]],
              samplers: dict[str, BatchSampler]) -> dict[str, object]:
    name, agent_name, overrides = arm
    agent = get_agent(agent_name)(make_config(agent_name, overrides),
                                  observation_shape("symbolic"), seed=args.seed)
    row: dict[str, object] = {"arm": name, "steps": args.steps, "batch_size": args.batch_size}
    began = time.perf_counter()
    for step in range(1, args.steps + 1):
        agent.train_step(samplers["train"].batch(step_rng(args.seed, step), args.batch_size))
        if step % args.check_every == 0:
            row[f"validation_{step}"] = validation_accuracy(
                agent, samplers["validation"], args.seed, batches=VALIDATION_BATCHES)
    row["seconds"] = time.perf_counter() - began
    return row


def main() -> None:
    args = arguments()
    torch.set_num_threads(1)
    dataset = CraftDataset.load(args.data)
    samplers = {split: BatchSampler(dataset, split, "symbolic", partners=True)
                for split in ("train", "validation")}
    chosen = ARMS if args.only is None else [ARMS[index] for index in args.only]
    for arm in chosen:
        row = train_arm(args, arm, samplers)
        append_row(args.out, row)
        print(row, flush=True)


if __name__ == "__main__":
    main()
