"""SKILL's disentanglement analysis (SKILL-IL section IV-B) on navigation.

With the encoder frozen, tasks on fresh procedural maps are embedded (the mean latent of the
first frame and the goal frame). A probe learns the task's skill label, the main direction of its
displacement (up, right, down or left: what transfers across maps), from u_s alone and from u_k
alone; a decoder learns to rebuild the frame pair from each part alone. The paper reports the
knowledge part's reconstruction loss about 250 times lower than the skill part's in navigation.
The probe and decoder training are skill.analysis's own.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from benchmark.navigation.core import readable_picture, sample_tasks
from benchmark.navigation.data import FrameRenderer, NavDatasetConfig
from benchmark.navigation.procedural import procedural_grid
from skill.analysis import AnalysisSettings, train_decoder, train_probe

ANALYSIS_PURPOSE = 3
DIRECTIONS = ("up", "right", "down", "left")


def direction_labels(displacement: np.ndarray) -> np.ndarray:
    """0 up, 1 right, 2 down, 3 left: the larger component of (d_row, d_col) decides."""
    rows, cols = displacement[:, 0], displacement[:, 1]
    vertical = np.abs(rows) >= np.abs(cols)
    return np.where(vertical, np.where(rows < 0, 0, 2), np.where(cols > 0, 1, 3))


def _tasks(config: NavDatasetConfig, settings: AnalysisSettings
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng([config.seed, ANALYSIS_PURPOSE, settings.seed])
    maps = max(2, settings.demonstrations // 5)  # five tasks per map: knowledge repeats
    free = np.stack([procedural_grid(rng, config.grid_size, config.grid_settings).free
                     for _ in range(maps)])
    free = free[np.arange(settings.demonstrations) % maps]
    start, target, _ = sample_tasks(free, rng, config.min_distance)
    return free, start, target


def disentanglement(agent, config: NavDatasetConfig, settings: AnalysisSettings
                    ) -> tuple[dict[str, float], plt.Figure]:
    free, start, target = _tasks(config, settings)
    render = FrameRenderer(free, "cpu")
    rows = np.arange(len(free))
    first, goal = render(rows, start, target), render(rows, target, target)
    latent = agent.embed(first, goal).cpu()
    skill_part, knowledge_part = latent.split(list(agent.latent_parts()), 1)
    labels = torch.as_tensor(direction_labels(target - start))
    train, test = slice(settings.held_out, None), slice(0, settings.held_out)
    generator = torch.Generator().manual_seed(settings.seed)
    metrics = {
        "analysis/probe_accuracy_skill": train_probe(skill_part, labels, train, test,
                                                     settings.probe_steps, generator,
                                                     len(DIRECTIONS)),
        "analysis/probe_accuracy_knowledge": train_probe(knowledge_part, labels, train, test,
                                                         settings.probe_steps, generator,
                                                         len(DIRECTIONS)),
        "analysis/chance_accuracy": float(np.bincount(labels[test],
                                                      minlength=len(DIRECTIONS)).max()
                                          / len(labels[test])),
    }
    targets = torch.cat([first, goal], 1)
    pictures = {}
    for name, part in (("full", latent), ("skill", skill_part), ("knowledge", knowledge_part)):
        loss, pictures[name] = train_decoder(part, targets, train, test, settings,
                                             agent.observation_shape,
                                             agent.reconstruction_empty_weight(), generator)
        metrics[f"analysis/reconstruction_loss_{name}"] = loss
    metrics["analysis/reconstruction_ratio_skill_to_knowledge"] = (
        metrics["analysis/reconstruction_loss_skill"]
        / max(metrics["analysis/reconstruction_loss_knowledge"], 1e-12))
    return metrics, _figure(targets[test], pictures)


def _picture(pair: torch.Tensor) -> np.ndarray:
    """The first frame of a (6, G, G) pair as a readable picture (agent and target by argmax)."""
    frame = pair[:3].clamp(0, 1).numpy()
    agent = np.unravel_index(frame[1].argmax(), frame[1].shape)
    target = np.unravel_index(frame[2].argmax(), frame[2].shape)
    return readable_picture(frame[0] < 0.5, np.array(agent), np.array(target), scale=4)


def _figure(targets: torch.Tensor, pictures: dict[str, torch.Tensor],
            columns: int = 5) -> plt.Figure:
    rows = [("ground truth", targets), ("full latent", pictures["full"]),
            ("knowledge only", pictures["knowledge"]), ("skill only", pictures["skill"])]
    figure, axes = plt.subplots(len(rows), columns, figsize=(2.2 * columns, 2.4 * len(rows)))
    for row, (title, pairs) in enumerate(rows):
        for column in range(min(columns, len(pairs))):
            axis = axes[row, column]
            axis.imshow(_picture(pairs[column]))
            axis.set_xticks([])
            axis.set_yticks([])
            if column == 0:
                axis.set_ylabel(title)
    figure.suptitle("Navigation: the first frame rebuilt from each part of the latent")
    figure.tight_layout()
    return figure


__all__ = ["direction_labels", "disentanglement"]
