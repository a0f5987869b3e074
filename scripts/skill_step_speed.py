"""Cost of a SKILL train step with the disentanglement options against the step before them
(issue 15: at most 1.3x), measured interleaved in one process on one thread.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/skill_step_speed.py --agent skill-fs-dl

"before": the agent at its old defaults on a batch without the new keys (what a step cost
before the options: no partner pairs, no acting episode; the batch renders only the old keys).
"old defaults": the same agent on a full batch (the partner distances are computed each step).
"new defaults": the variant's defaults now (gate_scope all, similarity_weight 0.3), full batch.
"all options": those plus training_modes acting, full batch.
Each round times one batch draw plus one train step of every setting in turn; reports the
median wall and CPU seconds and their ratios to "before".
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from benchmark.agents import get_agent, make_config
from benchmark.data.batches import FRAME_KEYS, PARTNER_KEYS, BatchSampler, observation_shape
from benchmark.data.dataset import CraftDataset, DatasetConfig, make_dataset

OLD_KEYS = FRAME_KEYS + PARTNER_KEYS
ALL_OPTIONS = {"gate_scope": "all", "training_modes": "acting", "similarity_weight": 0.3}
OLD_DEFAULTS = {"gate_scope": "reconstruction", "similarity_weight": 0.0}


def old_batch(sampler: BatchSampler, rng: np.random.Generator, size: int) -> dict:
    packed = sampler.packed_batch(rng, size)
    images = sampler.render(np.concatenate([packed[key] for key in OLD_KEYS])).split(size)
    batch = dict(zip(OLD_KEYS, images, strict=True))
    for key in ("action", "mode", "ref_mode"):
        batch[key] = torch.as_tensor(packed[key])
    return batch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", default="skill-fs-dl")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--data-root", type=Path, default=Path("work/ablation-data"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    folder, _ = make_dataset(DatasetConfig(num_samples=3000, seed=0), args.data_root,
                             workers=1, progress=False)
    sampler = BatchSampler(CraftDataset.load(folder), "train", "symbolic", partners=True)
    shape = observation_shape("symbolic")
    settings = {"before": (OLD_DEFAULTS, old_batch), "old defaults": (OLD_DEFAULTS, None),
                "new defaults": ({}, None), "all options": (ALL_OPTIONS, None)}
    agents = {name: get_agent(args.agent)(make_config(args.agent, overrides), shape, seed=0)
              for name, (overrides, _) in settings.items()}
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in settings}
    for round_ in range(args.rounds + 2):  # two warm-up rounds
        for name, (_, draw) in settings.items():
            rng = np.random.default_rng([0, round_])
            wall, cpu = time.perf_counter(), time.process_time()
            batch = (draw or (lambda s, r, n: s.batch(r, n)))(sampler, rng, args.batch_size)
            agents[name].train_step(batch)
            if round_ >= 2:
                times[name].append((time.perf_counter() - wall, time.process_time() - cpu))
    base = [statistics.median(t[i] for t in times["before"]) for i in (0, 1)]
    print(f"agent {args.agent}, batch {args.batch_size}, {args.rounds} rounds, 1 thread, "
          f"load average {os.getloadavg()[0]:.1f}")
    for name, values in times.items():
        wall, cpu = (statistics.median(v[i] for v in values) for i in (0, 1))
        print(f"{name:12s} wall {wall:.3f} s ({wall / base[0]:.2f}x)  "
              f"cpu {cpu:.3f} s ({cpu / base[1]:.2f}x)")


if __name__ == "__main__":
    main()
