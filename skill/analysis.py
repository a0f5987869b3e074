"""The disentanglement analysis of SKILL-IL section IV-B, on a trained SKILL agent.

With the encoder frozen, every single-skill demonstration of a fresh set is embedded (the mean
latent of its first and last frames). A small classifier learns the skill from u_s alone and
from u_k alone (accuracy on held-out embeddings; the paper: 99.2 % vs 12.7 %), and a decoder
learns to rebuild the frame pair from each part alone (the paper: the knowledge part's loss about
300 times lower). Task labels: the 5 skills (the paper counts 6 task labels; its task set is not
published).
"""

from __future__ import annotations

from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from benchmark.craftworld import render
from benchmark.craftworld.core import random_worlds
from benchmark.craftworld.rules import NUM_SKILLS, SKILL_NAMES, required_counts
from benchmark.data.batches import TorchRenderer
from benchmark.data.generate import demo_block, run_expert
from benchmark.data.replay import replay_final
from skill.agent import Decoder, SkillAgent, masked_l1, weighted_bce


@dataclass(frozen=True)
class AnalysisSettings:
    demonstrations: int = 2500
    """single-skill demonstrations embedded (equal numbers per skill)"""
    held_out: int = 500
    """embeddings kept for evaluation (the paper: 500)"""
    probe_steps: int = 400
    decoder_steps: int = 600
    batch_size: int = 128
    decoder_channels: int = 16
    """the analysis decoder's width (skill.agent.Decoder channels); 16 matches the agent's
    default decoder width (SkillConfig.decoder_channels) and costs about half of 32"""
    expert_style: str = "reference"
    seed: int = 0


def _single_skill_frames(settings: AnalysisSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng([settings.seed, 404])
    per_skill = -(-settings.demonstrations // NUM_SKILLS) * 2  # failures are dropped below
    lists = np.repeat(np.arange(NUM_SKILLS, dtype=np.int8), per_skill)[:, None]
    worlds = random_worlds(rng, len(lists), np.stack([required_counts(row) for row in lists]))
    seeds = rng.integers(0, 2**31 - 1, size=len(lists))
    actions, success, events = run_expert(worlds, lists, settings.expert_style, seeds)
    rows = np.concatenate([np.nonzero(success & (lists[:, 0] == skill))[0][
        : settings.demonstrations // NUM_SKILLS] for skill in range(NUM_SKILLS)])
    rows = rng.permutation(rows)
    block = demo_block(worlds, lists, actions, events, rows)
    return block.initial, replay_final(block), lists[rows, 0].astype(np.int64)


def standardise(features: torch.Tensor, train: slice) -> torch.Tensor:
    """``features`` centred and scaled by the ``train`` rows' mean and standard deviation (parts
    can have very different scales; the probe should not care). A dimension constant over the
    train rows is only centred: divided by a std clamped at 1e-6, one constant non-zero
    dimension was an input of about 1e6 that left the probe at chance whatever the others
    held."""
    rows = features[train]
    std = rows.std(0)
    return (features - rows.mean(0)) / torch.where(std > 1e-6, std, torch.ones_like(std))


def train_probe(features: torch.Tensor, labels: torch.Tensor, train: slice, test: slice,
                steps: int, generator: torch.Generator, num_classes: int | None = None) -> float:
    """Held-out accuracy of a small classifier of ``labels`` (0 .. num_classes - 1; default:
    the largest label + 1) from ``features``, trained on the ``train`` rows."""
    classes = int(labels.max()) + 1 if num_classes is None else num_classes
    probe = nn.Sequential(nn.Linear(features.shape[1], 64), nn.ReLU(), nn.Linear(64, classes))
    for layer in probe:
        if isinstance(layer, nn.Linear):
            nn.init.kaiming_normal_(layer.weight, generator=generator)
            nn.init.zeros_(layer.bias)
    optimiser = torch.optim.Adam(probe.parameters(), lr=3e-3)
    inputs = standardise(features, train)
    for _ in range(steps):
        loss = F.cross_entropy(probe(inputs[train]), labels[train])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        return float((probe(inputs[test]).argmax(1) == labels[test]).float().mean())


def train_decoder(part: torch.Tensor, targets: torch.Tensor, train: slice, test: slice,
                  settings: AnalysisSettings, shape: tuple[int, int, int], empty_weight: float,
                  generator: torch.Generator) -> tuple[float, torch.Tensor]:
    """(held-out masked L1 loss, reconstructions) of a decoder rebuilding ``targets`` from
    ``part`` alone.

    The decoder is trained on the cross-entropy with masked_l1's pixel weights, not on
    masked_l1 itself. Trained on masked_l1, whose gradient through the sigmoid vanishes once a
    pixel is pushed towards 0, and whose empty pixels outweigh the objects in all, every
    decoder first painted the pair empty and stayed there whatever its input: its held-out
    loss was the empty pair's (about 0.18 on symbolic frames) and the skill/knowledge ratio 1
    by construction, even for a perfectly disentangled latent. The weighted cross-entropy keeps
    its gradient, and its best sigmoid is above 0.5 exactly where masked_l1's best call is
    "object". The reported loss is still masked_l1."""
    channels, height, width = shape
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(torch.randint(2**31, (1,), generator=generator)))
        decoder = Decoder(part.shape[1], 2 * channels, height, width,
                          settings.decoder_channels)
    optimiser = torch.optim.Adam(decoder.parameters(), lr=1e-3)
    train_rows = torch.arange(part.shape[0])[train]
    for _ in range(settings.decoder_steps):
        pick = train_rows[torch.randint(len(train_rows), (settings.batch_size,),
                                        generator=generator)]
        loss = weighted_bce(decoder(part[pick]), targets[pick], empty_weight).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        logits = decoder(part[test])
        return float(masked_l1(logits, targets[test], empty_weight).mean()), torch.sigmoid(logits)


def _picture(frame: torch.Tensor, observation: str) -> np.ndarray:
    """A readable RGB picture of one frame (C, H, W) in [0, 1], reconstructed or true."""
    if observation == "image":
        image = (frame.clamp(0, 1) * 255).round().byte().permute(1, 2, 0).numpy()
        return render.readable_picture(image, scale=4)
    planes = frame.permute(1, 2, 0).numpy()  # (11, 10, 9)
    cells = planes[:10].reshape(100, -1)
    grid = np.where(cells[:, 1:].max(1) > 0.5, cells[:, 1:].argmax(1) + 1, 0).astype(np.int8)
    agent = np.array([cells[:, 0].argmax()], dtype=np.int16)
    holding = np.zeros(1, dtype=np.int8)
    hunger = np.array([float(planes[10, 0, 0] > 0.5)], dtype=np.float32)
    image = render.render_images(grid[None], agent, holding, hunger)[0]
    return render.readable_picture(image, scale=4)


def disentanglement(agent: SkillAgent, observation: str,
                    settings: AnalysisSettings | None = None) -> tuple[dict[str, float],
                                                                      plt.Figure]:
    """Probe accuracies, decoder losses and their ratio, and the reconstruction figure."""
    settings = settings or AnalysisSettings()
    first, last, labels = _single_skill_frames(settings)
    renderer = TorchRenderer(observation, agent.device)
    frames_first, frames_last = renderer(first).cpu(), renderer(last).cpu()
    latent = agent.embed(frames_first, frames_last).cpu()
    skill_part, knowledge_part = latent.split(list(agent.latent_parts()), 1)
    labels_t = torch.as_tensor(labels)
    train, test = slice(settings.held_out, None), slice(0, settings.held_out)
    generator = torch.Generator().manual_seed(settings.seed)
    metrics = {
        "analysis/probe_accuracy_skill": train_probe(skill_part, labels_t, train, test,
                                                     settings.probe_steps, generator, NUM_SKILLS),
        "analysis/probe_accuracy_knowledge": train_probe(knowledge_part, labels_t, train, test,
                                                         settings.probe_steps, generator,
                                                         NUM_SKILLS),
    }
    targets = torch.cat([frames_first, frames_last], 1)
    shape = agent.observation_shape
    empty = agent.config.empty_pixel_weight
    reconstructions = {}
    for name, part in (("full", latent), ("skill", skill_part), ("knowledge", knowledge_part)):
        loss, pictures = train_decoder(part, targets, train, test, settings, shape, empty,
                                        generator)
        metrics[f"analysis/reconstruction_loss_{name}"] = loss
        reconstructions[name] = pictures
    metrics["analysis/reconstruction_ratio_skill_to_knowledge"] = (
        metrics["analysis/reconstruction_loss_skill"]
        / max(metrics["analysis/reconstruction_loss_knowledge"], 1e-12))
    metrics["analysis/chance_accuracy"] = 1.0 / NUM_SKILLS
    figure = _figure(targets[test], reconstructions, labels[test.start : test.stop],
                     observation, shape[0])
    return metrics, figure


def _figure(targets: torch.Tensor, reconstructions: dict[str, torch.Tensor],
            labels: np.ndarray, observation: str, channels: int, columns: int = 5) -> plt.Figure:
    rows = [("ground truth", targets), ("full latent", reconstructions["full"]),
            ("knowledge only", reconstructions["knowledge"]),
            ("skill only", reconstructions["skill"])]
    figure, axes = plt.subplots(len(rows), columns, figsize=(2.2 * columns, 2.6 * len(rows)))
    for row, (title, pairs) in enumerate(rows):
        for column in range(columns):
            axis = axes[row, column]
            axis.imshow(_picture(pairs[column, channels:], observation))  # the last frame
            axis.set_xticks([])
            axis.set_yticks([])
            if column == 0:
                axis.set_ylabel(title)
            if row == 0:
                axis.set_title(SKILL_NAMES[labels[column]], fontsize=9)
    figure.suptitle("Reconstructions of the final frame from each part of the latent")
    figure.tight_layout()
    return figure
