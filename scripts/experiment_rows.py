"""What the experiment scripts share: imitation accuracy on fixed validation batches, and CSV
rows appended as each arm finishes (a stopped run keeps the rows it wrote)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from benchmark.data.batches import BatchSampler


def validation_accuracy(agent, sampler: BatchSampler, seed: int, batches: int = 8) -> float:
    """Imitation accuracy on validation batches of 128, acting in the demonstration itself; the
    same batches for every agent trained under ``seed``."""
    correct = total = 0
    rng = np.random.default_rng([seed, 99])
    for _ in range(batches):
        batch = sampler.batch(rng, 128)
        task = agent.encode_task(batch["ref_start"], batch["ref_end"])
        logits = agent.action_logits(task, batch["start"], batch["current"])
        correct += int((logits.argmax(1) == batch["action"]).sum())
        total += len(batch["action"])
    return correct / total


def append_row(path: Path, row: dict[str, object]) -> None:
    """One CSV row, with a header line when the file is new."""
    new = not path.exists()
    with path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)
