"""What every environment's training batches share: the samples of one split, the draw of a
sample's label time, and the reconstruction-target mode of each branch.

A batch is a dict of tensors with the keys the agents read (benchmark/data/batches.py lists
them): frames ref_start, ref_end, start, current, end, the expert ``action``, and for agents
that reconstruct partners (``partners=True``) the targets of each branch with its ``mode`` and
``ref_mode``. CraftWorld (benchmark/data/batches.py) and navigation
(benchmark/navigation/data.py) subclass ``SplitSampler`` with how they turn samples into frames.
"""

from __future__ import annotations

import abc
from typing import Protocol

import numpy as np
import torch

MODES = ("original", "skill", "knowledge")
"""a branch's reconstruction target: the sample itself (mode 0), its skill partner (1) or its
knowledge partner (2)"""


class SplitDataset(Protocol):
    def split_indices(self, split: str) -> np.ndarray: ...


class SplitSampler(abc.ABC):
    """Draws training batches of one split of a dataset; everything random comes from the
    ``rng`` a batch is asked with."""

    def __init__(self, dataset: SplitDataset, split: str, partners: bool = False) -> None:
        self.indices = dataset.split_indices(split)
        self.partners = partners

    def __len__(self) -> int:
        return len(self.indices)

    def draw_samples(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` samples of the split, drawn with replacement (the first draw of a batch)."""
        return self.indices[rng.integers(0, len(self.indices), size=size)]

    @abc.abstractmethod
    def batch(self, rng: np.random.Generator, size: int) -> dict[str, torch.Tensor]:
        """A batch of ``size`` samples, rendered on the sampler's device."""


def label_times(lengths: np.ndarray, draws: np.ndarray, skip_last: int = 0) -> np.ndarray:
    """The time t of each draw in [0, 1) in episodes of ``lengths`` actions: uniform over the
    actions that are labels, all but the last ``skip_last`` (at least one)."""
    choices = np.maximum(lengths - skip_last, 1)
    return np.minimum((draws * choices).astype(np.int64), choices - 1)


def draw_modes(rng: np.random.Generator, size: int) -> np.ndarray:
    """(2, size) modes: the reference branch's (row 0) and the current branch's (row 1)."""
    return rng.integers(0, len(MODES), size=(2, size))


__all__ = ["MODES", "SplitDataset", "SplitSampler", "draw_modes", "label_times"]
