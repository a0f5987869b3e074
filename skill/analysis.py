"""The disentanglement analysis of SKILL-IL section IV-B, on a trained SKILL agent.

With the encoder frozen, every single-skill demonstration of a fresh set is embedded (the mean
latent of its first and last frames). A small classifier learns the skill from u_s alone and
from u_k alone (accuracy on held-out embeddings; the paper: 99.2 % vs 12.7 %), with and without
per-dimension standardisation of its input, and a decoder learns to rebuild the frame pair from
each part alone, to its best loss on a validation split (the paper: "trained until they reach
their peak accuracy"; the knowledge part's loss about 300 times lower). Beside every ratio
stands its ceiling: the same analysis of a hand-built, perfectly split encoder of the same
frames (hand_built_parts), what this analysis can show at best. Task labels: the 5 skills (the
paper counts 6 task labels; its task set is not published).

The agent is read through its ``embed``, ``latent_parts()``, ``reconstruction_empty_weight()``,
``device`` and ``observation_shape``; skill.agent runs this module and is not imported by it.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from benchmark import schema
from benchmark.agents import Agent
from benchmark.craftworld import render
from benchmark.craftworld.core import random_worlds
from benchmark.craftworld.rules import NUM_SKILLS, SKILL_NAMES, required_counts
from benchmark.data.batches import TorchRenderer
from benchmark.data.generate import demo_block, run_expert
from benchmark.data.replay import replay_final
from skill.losses import Decoder, masked_l1, weighted_bce

CELL_ROWS = render.SYMBOLIC_SHAPE[0] - 1  # symbolic rows 0-9 are cells; row 10 is the status


@dataclass(frozen=True)
class AnalysisSettings(schema.Settings):
    """A preset's [analysis] table (and bench analyze's --demonstrations and --held-out)."""

    demonstrations: int = 2500
    """single-skill demonstrations embedded (equal numbers per skill)"""
    held_out: int = 500
    """embeddings kept for evaluation (the paper: 500)"""
    probe_steps: int = 400
    decoder_steps: int = 3000
    """the most steps a part decoder trains (it stops earlier once its validation loss has not
    improved for decoder_patience checks; the best checkpoint is evaluated)"""
    decoder_check_every: int = 100
    """steps between two validation checks of a part decoder"""
    decoder_patience: int = 3
    """checks without a better validation loss before a part decoder stops"""
    validation: int = 250
    """embeddings of the training rows held back to pick each decoder's best step"""
    ceiling: bool = True
    """also analyse the hand-built, perfectly split encoder of the same frames (the ceiling
    reported beside every ratio)"""
    batch_size: int = 128
    decoder_channels: int = 16
    """the analysis decoder's width (skill.agent.Decoder channels); 16 matches the agent's
    default decoder width (SkillConfig.decoder_channels) and costs about half of 32"""
    expert_style: str = "reference"
    seed: int = 0
    every: int = 0
    """a unit's training steps between two analyses before its last (the split's curve over
    training, logged at each step; each costs one analysis); 0: the last one only"""

    # What each field may hold and the rule between held_out and demonstrations:
    # benchmark.schema's [analysis] table, checked whenever settings are made (schema.Settings).
    table_bounds = schema.ANALYSIS
    table_rules = (schema.held_out_below_demonstrations,)
    label = "analysis settings"

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> AnalysisSettings:
        """From a preset's [analysis] table (what the agents' and environments' analyses
        receive)."""
        return cls.from_dict(values)


def single_skill_frames(settings: AnalysisSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The analysis's single-skill demonstrations at ``settings.seed``: first frames, last
    frames (replayed) and skill labels, equal numbers per skill, in a shuffled order."""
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
                steps: int, generator: torch.Generator, num_classes: int | None = None,
                standardised: bool = True) -> float:
    """Held-out accuracy of a small classifier of ``labels`` (0 .. num_classes - 1; default:
    the largest label + 1) from ``features``, trained on the ``train`` rows; with
    ``standardised`` False the features go in as they are (a part whose dimensions differ
    in scale then shows what a plain reader of it would find)."""
    classes = int(labels.max()) + 1 if num_classes is None else num_classes
    probe = nn.Sequential(nn.Linear(features.shape[1], 64), nn.ReLU(), nn.Linear(64, classes))
    for layer in probe:
        if isinstance(layer, nn.Linear):
            nn.init.kaiming_normal_(layer.weight, generator=generator)
            nn.init.zeros_(layer.bias)
    optimiser = torch.optim.Adam(probe.parameters(), lr=3e-3)
    inputs = standardise(features, train) if standardised else features
    for _ in range(steps):
        loss = F.cross_entropy(probe(inputs[train]), labels[train])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        return float((probe(inputs[test]).argmax(1) == labels[test]).float().mean())


def _validation_rows(train: slice, count: int, settings: AnalysisSettings
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """(fit rows, validation rows) of the ``train`` rows: the first ``settings.validation`` of
    them (at most half) pick the decoder's best step, the rest train it."""
    rows = torch.arange(count)[train]
    held = min(settings.validation, len(rows) // 2)
    return rows[held:], rows[:held]


def fit_decoder(part: torch.Tensor, targets: torch.Tensor, train: slice,
                settings: AnalysisSettings, shape: tuple[int, int, int], empty_weight: float,
                generator: torch.Generator) -> tuple[Decoder, int]:
    """(the decoder at its best validation masked L1, the steps it trained) of ``part`` ->
    ``targets``: trained on the weighted cross-entropy until its validation loss has not
    improved for ``decoder_patience`` checks, or ``decoder_steps``."""
    channels, height, width = shape
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(torch.randint(2**31, (1,), generator=generator)))
        decoder = Decoder(part.shape[1], 2 * channels, height, width,
                          settings.decoder_channels)
    optimiser = torch.optim.Adam(decoder.parameters(), lr=1e-3)
    fit_rows, validation_rows = _validation_rows(train, part.shape[0], settings)
    best, best_state, best_step, stale = float("inf"), None, 0, 0
    for step in range(1, settings.decoder_steps + 1):
        pick = fit_rows[torch.randint(len(fit_rows), (settings.batch_size,),
                                      generator=generator)]
        loss = weighted_bce(decoder(part[pick]), targets[pick], empty_weight).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if step % settings.decoder_check_every and step != settings.decoder_steps:
            continue
        with torch.no_grad():
            validation = float(masked_l1(decoder(part[validation_rows]),
                                         targets[validation_rows], empty_weight).mean())
        if validation < best:
            best, best_state, best_step, stale = validation, copy.deepcopy(
                decoder.state_dict()), step, 0
        else:
            stale += 1
            if stale >= settings.decoder_patience:
                break
    if best_state is not None:
        decoder.load_state_dict(best_state)
    return decoder, best_step


def train_decoder(part: torch.Tensor, targets: torch.Tensor, train: slice, test: slice,
                  settings: AnalysisSettings, shape: tuple[int, int, int], empty_weight: float,
                  generator: torch.Generator) -> tuple[float, torch.Tensor]:
    """(held-out masked L1 loss, reconstructions) of a decoder rebuilding ``targets`` from
    ``part`` alone (fit_decoder: its best step on a validation split of the train rows).

    The decoder is trained on the cross-entropy with masked_l1's pixel weights, not on
    masked_l1 itself. Trained on masked_l1, whose gradient through the sigmoid vanishes once a
    pixel is pushed towards 0, and whose empty pixels outweigh the objects in all, every
    decoder first painted the pair empty and stayed there whatever its input: its held-out
    loss was the empty pair's (about 0.18 on symbolic frames) and the skill/knowledge ratio 1
    by construction, even for a perfectly disentangled latent. The weighted cross-entropy keeps
    its gradient, and its best sigmoid is above 0.5 exactly where masked_l1's best call is
    "object". The reported loss is still masked_l1."""
    decoder, _ = fit_decoder(part, targets, train, settings, shape, empty_weight, generator)
    with torch.no_grad():
        logits = decoder(part[test])
        return float(masked_l1(logits, targets[test], empty_weight).mean()), torch.sigmoid(logits)


def hand_built_parts(first: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
    """A perfectly split latent of symbolic CraftWorld frame pairs (N, 9, 11, 10), as
    [skill part (9 dims), knowledge part (900)]: the skill part is what changed (the per-type
    count difference between the last and the first frame, nothing of where things are), the
    knowledge part the world before the skill (the first frame's cells; in a single-skill world
    every type is present once or more whatever the skill, so the first frame does not tell the
    skill). What the analysis reports for it is the best a split latent can show (the
    ceiling)."""
    skill = (last[:, :, :CELL_ROWS] - first[:, :, :CELL_ROWS]).sum((2, 3))
    return torch.cat([skill, first[:, :, :CELL_ROWS].flatten(1)], 1)


HAND_BUILT_SKILL_SIZE = render.SYMBOLIC_SHAPE[2]  # one count per symbolic plane


def probe_accuracies(skill_part: torch.Tensor, knowledge_part: torch.Tensor,
                     labels: torch.Tensor, settings: AnalysisSettings,
                     generator: torch.Generator, prefix: str = "analysis/") -> dict[str, float]:
    """The skill label's held-out probe accuracy from each part, standardised and not, each
    probe initialised from ``generator`` in that order (part_metrics draws its decoders from
    the same generator after them)."""
    train, test = slice(settings.held_out, None), slice(0, settings.held_out)
    accuracies = {}
    for name, part in (("skill", skill_part), ("knowledge", knowledge_part)):
        for standardised, suffix in ((True, ""), (False, "_unstandardised")):
            accuracies[f"{prefix}probe_accuracy_{name}{suffix}"] = train_probe(
                part, labels, train, test, settings.probe_steps, generator, NUM_SKILLS,
                standardised)
    return accuracies


def part_metrics(skill_part: torch.Tensor, knowledge_part: torch.Tensor, labels: torch.Tensor,
                 targets: torch.Tensor, settings: AnalysisSettings,
                 shape: tuple[int, int, int], empty_weight: float, prefix: str = "analysis/"
                 ) -> tuple[dict[str, float], dict[str, torch.Tensor]]:
    """Probe accuracies (standardised and not) and part decoders' held-out losses and their
    ratio for one split latent, with the held-out reconstructions of each part."""
    train, test = slice(settings.held_out, None), slice(0, settings.held_out)
    generator = torch.Generator().manual_seed(settings.seed)
    metrics = probe_accuracies(skill_part, knowledge_part, labels, settings, generator, prefix)
    reconstructions = {}
    for name, part in (("full", torch.cat([skill_part, knowledge_part], 1)),
                       ("skill", skill_part), ("knowledge", knowledge_part)):
        decoder, steps = fit_decoder(part, targets, train, settings, shape, empty_weight,
                                     generator)
        with torch.no_grad():
            logits = decoder(part[test])
        metrics[f"{prefix}reconstruction_loss_{name}"] = float(
            masked_l1(logits, targets[test], empty_weight).mean())
        metrics[f"{prefix}decoder_best_step_{name}"] = float(steps)
        reconstructions[name] = torch.sigmoid(logits)
    metrics[f"{prefix}reconstruction_ratio_skill_to_knowledge"] = (
        metrics[f"{prefix}reconstruction_loss_skill"]
        / max(metrics[f"{prefix}reconstruction_loss_knowledge"], 1e-12))
    return metrics, reconstructions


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


@functools.lru_cache(maxsize=4)
def ceiling_metrics(settings: AnalysisSettings, observation: str, shape: tuple[int, int, int],
                    empty_weight: float) -> dict[str, float]:
    """part_metrics of the hand-built encoder (hand_built_parts) on the analysis's frames, as
    analysis/ceiling_*. It depends on the settings and the frames alone, not on the agent, so
    a process analysing several units computes it once."""
    first, last, labels = single_skill_frames(settings)
    renderer, symbolic = TorchRenderer(observation), TorchRenderer("symbolic")
    targets = torch.cat([renderer(first), renderer(last)], 1)
    hand_built = hand_built_parts(symbolic(first), symbolic(last))
    metrics, _ = part_metrics(hand_built[:, :HAND_BUILT_SKILL_SIZE],
                              hand_built[:, HAND_BUILT_SKILL_SIZE:], torch.as_tensor(labels),
                              targets, settings, shape, empty_weight, "analysis/ceiling_")
    return metrics


def embedded_parts(agent: Agent, observation: str, settings: AnalysisSettings
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The agent's skill and knowledge parts of the analysis's demonstrations, their skill
    labels and the frames (first and last, stacked on channels) the part decoders rebuild."""
    first, last, labels = single_skill_frames(settings)
    renderer = TorchRenderer(observation, agent.device)
    frames_first, frames_last = renderer(first).cpu(), renderer(last).cpu()
    latent = agent.embed(frames_first, frames_last).cpu()
    skill_size, _ = agent.latent_parts()
    return (latent[:, :skill_size], latent[:, skill_size:], torch.as_tensor(labels),
            torch.cat([frames_first, frames_last], 1))


def disentanglement(agent: Agent, observation: str,
                    settings: AnalysisSettings | None = None) -> tuple[dict[str, float],
                                                                      plt.Figure]:
    """Probe accuracies, decoder losses and their ratio, each beside the hand-built encoder's
    (analysis/ceiling_*), and the reconstruction figure."""
    settings = settings or AnalysisSettings()
    skill_part, knowledge_part, labels_t, targets = embedded_parts(agent, observation, settings)
    shape, empty = agent.observation_shape, agent.reconstruction_empty_weight()
    metrics, reconstructions = part_metrics(skill_part, knowledge_part, labels_t, targets,
                                            settings, shape, empty)
    if settings.ceiling:
        metrics.update(ceiling_metrics(settings, observation, tuple(shape), empty))
    metrics["analysis/chance_accuracy"] = 1.0 / NUM_SKILLS
    held_out = slice(0, settings.held_out)
    figure = _figure(targets[held_out], reconstructions, labels_t[held_out].numpy(),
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
