"""Rollout pictures: a few evaluation episodes of a unit drawn as animated GIFs.

The protocols' batched evaluation keeps no frames (it would cost every episode the memory and the
time of pictures nobody looks at). The pictured episodes are rolled out again here, a handful at
a time, as the protocol sets its episodes up (its seed, its references or worlds, its step caps)
but with ``count`` episodes instead of the protocol's: the same seed draws the same pictures, yet
they are not rows of episodes.csv, whose worlds and action draws depend on the protocol's whole
batch. Frames are the environments' readable RGB pictures (CraftWorld's ``readable_picture``,
navigation's), with a caption strip saying the protocol, the step and the outcome.

Navigation's pictured episodes go through its one episode loop (benchmark.navigation.episodes),
the protocols' and validation's, recording the agents' cells.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

from benchmark.agents import Agent
from benchmark.craftworld import render as craft_render
from benchmark.craftworld.core import CraftWorldBatch, random_worlds
from benchmark.craftworld.rules import required_counts
from benchmark.craftworld.skills import EventInclusionCheck, OrderedSkillCheck
from benchmark.data.batches import TorchRenderer
from benchmark.errors import BenchError
from benchmark.evaluation import choose
from benchmark.navigation.core import readable_picture, sample_tasks
from benchmark.navigation.core import step_cap as navigation_step_cap
from benchmark.navigation.episodes import navigation_rollout
from benchmark.navigation.protocols import protocol_worlds
from benchmark.protocols import encode_references

FRAME_MS = 120
"""display time of a frame; the last is held LAST_FRAME_MS so that the outcome can be read"""
LAST_FRAME_MS = 1500
CAPTION_PIXELS = 14
MAX_FRAMES = 300
"""frames kept per GIF: a longer episode keeps every n-th step (and its last), so that a
550-step failure costs no more to encode than a 300-step one"""


@dataclass
class Episode:
    """One pictured episode: its frames (T, H, W, 3) RGB and what the caption says."""

    frames: np.ndarray
    success: bool
    length: int
    cap: int
    description: str


def _protocol_rng(seed: int, name: str) -> np.random.Generator:
    """The protocols' own seeding: one stream per (eval seed, protocol name)."""
    return np.random.default_rng([seed, sum(map(ord, name))])


@torch.no_grad()
def craftworld_episodes(agent: Agent, dataset, protocol, settings, observation: str,
                        count: int) -> list[Episode]:
    """``count`` episodes of a CraftWorld protocol, each with every frame it showed."""
    block = dataset.test_references.get(protocol.skills_per_part)
    if block is None:
        raise BenchError(f"dataset has no {protocol.skills_per_part}-skill test references "
                         f"(protocol {protocol.name})")
    rng = _protocol_rng(settings.seed, protocol.name)
    torch_rng = torch.Generator(device="cpu").manual_seed(int(rng.integers(2**31)))
    agent.seed_acting(int(rng.integers(2**31)))
    render = TorchRenderer(observation, agent.device)
    references = _references(len(block.initial), protocol.parts, count, rng)
    task, skill_lists = encode_references(agent, render, block, references)
    world = CraftWorldBatch(count, keep_images=True)
    world.load(random_worlds(rng, count, np.stack([required_counts(s) for s in skill_lists])))
    start = render(world.pack())
    inclusion = EventInclusionCheck(block.events[references].sum(axis=1))
    ordered = OrderedSkillCheck(skill_lists, world.counts())
    cap = settings.cap(protocol.total_skills)
    done = np.zeros(count, dtype=bool)
    length = np.full(count, cap)
    frames = [world.images.copy()]
    for step in range(cap):
        live = np.nonzero(~done)[0]
        if not len(live):
            break
        logits = agent.action_logits(task[live], start[live], render(world.pack()[live]))
        actions = np.full(count, -1, dtype=np.int16)
        actions[live] = choose(logits, settings.greedy, torch_rng)
        won_inclusion = inclusion.update(world.step(actions))
        won_ordered = ordered.update(world.counts())
        won = won_inclusion if settings.criterion == "inclusion" else won_ordered
        finished = ~done & won
        length[finished] = step + 1
        done |= finished
        frames.append(world.images.copy())
    stack = np.stack(frames, axis=1)  # (count, T, 33, 30, 3)
    return [Episode(craft_render.readable_picture(stack[i, :length[i] + 1]), bool(done[i]),
                    int(length[i]), cap, f"skills {' '.join(map(str, skill_lists[i]))}")
            for i in range(count)]


def _references(available: int, parts: int, count: int, rng: np.random.Generator
                ) -> np.ndarray:
    """(count, parts) reference rows, as the protocols draw them: the first ``count`` in
    order, a composed episode's partner another reference by a seeded shift."""
    first = np.arange(count) % available
    columns = [first]
    for _ in range(parts - 1):
        shift = rng.integers(1, available, size=count) if available > 1 else 0
        columns.append((first + shift) % available)
    return np.stack(columns, axis=1)


def navigation_episodes(agent: Agent, dataset, protocol, settings, observation: str,
                        count: int) -> list[Episode]:
    """``count`` episodes of a navigation protocol, each with every frame it showed."""
    rng = _protocol_rng(settings.seed, protocol.name)
    seeds = np.random.default_rng(rng.integers(2**63, size=2))  # the rollout's own draws
    free, _ = protocol_worlds(protocol, dataset, settings, count, rng)
    start, target, distance = sample_tasks(free, rng)
    caps = navigation_step_cap(distance, settings.step_cap_factor, settings.step_cap_floor)
    reached, steps, cells = navigation_rollout(agent, free, start, target, caps,
                                               settings.greedy, seeds, record=True)
    visited = np.stack(cells, axis=1)  # (count, T, 2)
    episodes = []
    for i in range(count):
        trail = visited[i, :steps[i] + 1]
        frames = np.stack([readable_picture(free[i], trail[t], target[i], path=trail[:t + 1])
                           for t in range(len(trail))])
        episodes.append(Episode(frames, bool(reached[i]), int(steps[i]), int(caps[i]),
                                f"shortest path {int(distance[i])}"))
    return episodes


def write_gif(episode: Episode, title: str, path: Path) -> Path:
    """The episode as an animated GIF at ``path``: one frame per step (every n-th beyond
    MAX_FRAMES) under a caption strip (the title, a bar filling with the steps taken out of the
    cap, the outcome on the last frame, which is held)."""
    steps = np.arange(len(episode.frames))
    if len(steps) > MAX_FRAMES:
        keep = np.unique(np.linspace(0, len(steps) - 1, MAX_FRAMES).round().astype(int))
        steps = steps[keep]
    width = episode.frames.shape[2]
    # Text is drawn twice per GIF, not once per frame (drawing it costs more than the frame).
    caption = _caption(title, width)
    closing = _caption(f"{title}: {_outcome(episode)}", width)
    pictures = []
    for t in steps:
        strip = (closing if t == steps[-1] else caption).copy()
        strip[-3:, : round(width * t / max(episode.cap, 1))] = BAR_COLOUR
        pictures.append(np.concatenate([strip, episode.frames[t]], axis=0))
    palette = Image.fromarray(pictures[-1]).quantize(colors=128,
                                                     method=Image.Quantize.FASTOCTREE)
    frames = [Image.fromarray(picture).quantize(palette=palette, dither=Image.Dither.NONE)
              for picture in pictures]
    durations = [FRAME_MS] * (len(frames) - 1) + [LAST_FRAME_MS]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=durations, loop=0,
                   optimize=False, disposal=1)
    return path


BAR_COLOUR = (40, 120, 220)


def _outcome(episode: Episode) -> str:
    return f"success in {episode.length}" if episode.success else "failed (step cap)"


def _caption(text: str, width: int) -> np.ndarray:
    """A white strip (CAPTION_PIXELS, width, 3) holding ``text`` in black."""
    strip = Image.new("RGB", (width, CAPTION_PIXELS), (255, 255, 255))
    ImageDraw.Draw(strip).text((2, 0), text, fill=(0, 0, 0))
    return np.asarray(strip).copy()


def draw_rollouts(environment: str, agent: Agent, dataset, protocol, settings,
                  observation: str, count: int, folder: Path) -> list[Path]:
    """``count`` episodes of ``protocol`` as GIFs ``<protocol slug>-<k>.gif`` in ``folder``."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    from benchmark.environments import get_environment  # its adapter names its pictures

    episodes = get_environment(environment).rollout_episodes(agent, dataset, protocol, settings,
                                                             observation, count)
    written = []
    for k, episode in enumerate(episodes):
        title = f"{protocol.name} #{k}"
        written.append(write_gif(episode, title, Path(folder) / f"{protocol.slug}-{k}.gif"))
    return written


__all__ = ["Episode", "craftworld_episodes", "draw_rollouts", "navigation_episodes",
           "write_gif"]
