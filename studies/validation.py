"""Validation references and worlds for studies: a search must never see the test references.

The dataset stores the protocols' test references (``test_references.npz``), generated in chunks
seeded ``[seed, TEST_PURPOSE, n, chunk]`` with chunk 0, 1, 2, ... Validation references come from
the same generator at chunks counted from ``VALIDATION_CHUNK_BASE``: another random stream of the
same distribution (successful n-skill expert demonstrations in fresh worlds), disjoint from the
test chunks, which would need a million chunks to reach it. They are regenerated on use (a
fraction of a second) rather than stored, so the dataset format does not change.

Validation worlds: a protocol draws its episode worlds from ``[eval seed, protocol]``; test
evaluations use the unit's seed (0, 1, 2, ...), validation evaluations ``VALIDATION_EVAL_SEED +
seed``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from benchmark.data import generate
from benchmark.data.dataset import CraftDataset, DatasetConfig
from benchmark.data.generate import DemoBlock

VALIDATION_CHUNK_BASE = 1_000_000
VALIDATION_EVAL_SEED = 1_000_000


def validation_references(config: DatasetConfig, lengths: list[int]) -> dict[int, DemoBlock]:
    """As many n-skill validation references as the dataset has test references, per n."""
    blocks = {}
    for n in sorted(set(lengths)):
        wanted = config.test_references_per_skill * n
        pieces, kept, chunk = [], 0, VALIDATION_CHUNK_BASE
        while kept < wanted:
            block = generate.test_reference_chunk((config.seed, n, chunk, config.expert_style))
            pieces.append(block)
            kept += len(block.initial)
            chunk += 1
        blocks[n] = DemoBlock.concatenate(pieces).take(np.arange(wanted))
    return blocks


def validation_dataset(dataset: CraftDataset, lengths: list[int]) -> CraftDataset:
    """The dataset with its test references swapped for validation references: the harness's
    own protocol rollouts then evaluate on validation data."""
    return dataclasses.replace(dataset,
                               test_references=validation_references(dataset.config, lengths))
