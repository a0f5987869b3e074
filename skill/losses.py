"""Losses and latent helpers shared by the SKILL agent (skill.agent) and its disentanglement
analysis (skill.analysis): the reconstruction losses, the analysis decoder network, the partner
similarity loss and the partner distances. Kept apart so that neither module imports the other
(the analysis is run by the agent)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class Decoder(nn.Module):
    """4 layers from one latent part to the logits of a frame pair (2C channels).

    A linear layer onto the 11 x 10 cell grid, two convs, and a last conv after upsampling to
    the frame size (3 x 3 pixels per cell for images, none for the one-hot view)."""

    def __init__(self, part_dim: int, out_channels: int, height: int, width: int,
                 channels: int) -> None:
        super().__init__()
        self.cells = (11, 10)
        self.channels = channels
        self.out_size = (height, width)
        self.linear = nn.Linear(part_dim, channels * self.cells[0] * self.cells[1])
        self.body = nn.Sequential(
            nn.ReLU(),
            nn.Conv2d(channels, channels, kernel_size=3, padding=1),
            nn.ReLU(),
            nn.Conv2d(channels, channels, kernel_size=3, padding=1),
            nn.ReLU(),
        )
        self.out = nn.Conv2d(channels, out_channels, kernel_size=3, padding=1)

    def forward(self, part: torch.Tensor) -> torch.Tensor:
        grid = self.linear(part).view(-1, self.channels, *self.cells)
        grid = self.body(grid)
        if self.out_size != self.cells:
            grid = F.interpolate(grid, size=self.out_size, mode="nearest")
        return self.out(grid)


def masked_l1(logits: torch.Tensor, target: torch.Tensor, empty_weight: float) -> torch.Tensor:
    """Per-sample L1 between sigmoid(logits) and the target, over the target's non-zero pixels
    (empty pixels weighted by ``empty_weight``)."""
    weight = torch.where(target > 0, 1.0, empty_weight)
    error = (torch.sigmoid(logits) - target).abs() * weight
    return error.flatten(1).sum(1) / weight.flatten(1).sum(1).clamp_min(1e-6)


def weighted_bce(logits: torch.Tensor, target: torch.Tensor, empty_weight: float) -> torch.Tensor:
    """Per-sample binary cross-entropy of the logits against the target, with masked_l1's
    weights (1 on the target's non-zero pixels, ``empty_weight`` on its empty ones) and its
    per-sample normalisation. What the decoders train on by default (see
    SkillConfig.reconstruction_loss), and the analysis decoders always."""
    weight = torch.where(target > 0, 1.0, empty_weight)
    error = F.binary_cross_entropy_with_logits(logits, target, reduction="none") * weight
    return error.flatten(1).sum(1) / weight.flatten(1).sum(1).clamp_min(1e-6)


def info_nce(anchors: torch.Tensor, positives: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE of row i of ``anchors`` against row i of ``positives``, the other rows
    of the batch being the negatives, on cosine similarity over ``temperature``.

    Unlike a margin triplet it does not saturate: its gradient shrinks as the positive wins but
    never reaches zero while a negative is still close."""
    anchors, positives = F.normalize(anchors, dim=1), F.normalize(positives, dim=1)
    logits = anchors @ positives.T / temperature
    labels = torch.arange(len(anchors), device=anchors.device)
    return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels))


def relative_distance(part: torch.Tensor, partner: torch.Tensor) -> torch.Tensor:
    """Mean distance of each row of ``part`` to its partner's row, over its mean distance to
    another sample of the batch (the next row): 1 when the partner is no closer than a random
    sample, 0 when the partner's part is the same."""
    to_partner = (part - partner).norm(dim=1).mean()
    to_random = (part - part.roll(1, 0)).norm(dim=1).mean()
    return to_partner / to_random.clamp_min(1e-12)
