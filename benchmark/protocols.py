"""The evaluation protocols of spec section 8, rolled out in batch.

All episodes of a protocol step together in one CraftWorldBatch with one policy call per step.
Every episode runs in a fresh random world (never the reference's), holding what the skill list
needs (min_obj). ``n-skills`` gives one n-skill reference per episode; ``a,a`` sums the plan
vectors of two a-skill references and merges their events.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from benchmark import schema
from benchmark.agents import Agent
from benchmark.craftworld.core import CraftWorldBatch, random_worlds
from benchmark.craftworld.rules import required_counts
from benchmark.craftworld.skills import EventInclusionCheck, OrderedSkillCheck
from benchmark.data.batches import TorchRenderer
from benchmark.data.dataset import CraftDataset
from benchmark.data.replay import replay_final
from benchmark.errors import BenchError
from benchmark.evaluation import (
    EpisodeSettings,
    EvalProtocol,
    choose,
    imitation_accuracy,
    lookup_protocol,
    slug,
    wilson_interval,
)
from benchmark.evaluation import summarise as summarise_episodes

# The reference's step caps, keyed by the total number of skills of an episode.
STEP_CAPS = {1: 90, 2: 90, 4: 160, 8: 280, 16: 550}


@dataclass(frozen=True)
class Protocol(EvalProtocol):
    parts: int
    """1 for 'n skills'; 2 for 'a,a' (two references composed)"""
    skills_per_part: int

    @property
    def total_skills(self) -> int:
        return self.parts * self.skills_per_part


PROTOCOLS: dict[str, Protocol] = {
    p.name: p
    for p in (
        # Not in the paper's tables; the prototype's learning check reports 1 and 2 skills.
        Protocol("1-skills", 20, parts=1, skills_per_part=1),
        Protocol("2-skills", 40, parts=1, skills_per_part=2),
        Protocol("4-skills", 80, parts=1, skills_per_part=4),
        Protocol("8-skills", 160, parts=1, skills_per_part=8),
        Protocol("16-skills", 320, parts=1, skills_per_part=16),
        Protocol("1,1", 20, parts=2, skills_per_part=1),
        Protocol("2,2", 40, parts=2, skills_per_part=2),
        Protocol("4,4", 80, parts=2, skills_per_part=4),
    )
}


PAPER_PROTOCOL_NAMES = ("4-skills", "8-skills", "16-skills", "1,1", "2,2", "4,4")
"""the protocols of the paper's CraftWorld tables (Tables I and III), in their column order"""


def get_protocol(name: str) -> Protocol:
    """A protocol by name ('4-skills', '1,1') or by metric slug ('1_1')."""
    return lookup_protocol(PROTOCOLS, name, "protocol")


@dataclass(frozen=True)
class EvalSettings(EpisodeSettings):
    """How CraftWorld episodes are run: the shared settings, the success criterion and the
    step caps by total skills."""

    criterion: str = "inclusion"
    """which success criterion ends an episode: 'inclusion' (reference events) or 'ordered'"""
    step_caps: tuple[tuple[int, int], ...] = tuple(STEP_CAPS.items())
    """(total skills, step cap) pairs"""

    table_bounds = schema.CRAFT_EVAL
    protocols = PROTOCOLS

    def cap(self, total_skills: int) -> int:
        caps = dict(self.step_caps)
        if total_skills not in caps:
            raise BenchError(f"no step cap for {total_skills} skills; caps given for "
                             f"{sorted(caps)}")
        return caps[total_skills]

    @classmethod
    def _from_tables(cls, values: dict[str, Any]) -> dict[str, Any]:
        """The caps table (its keys, numbers of skills, are text in TOML) as pairs."""
        values = super()._from_tables(values)
        if "step_caps" in values:
            values["step_caps"] = tuple((int(k), v) for k, v in values["step_caps"].items())
        return values

    def to_dict(self) -> dict[str, Any]:
        values = super().to_dict()
        values["step_caps"] = {str(k): v for k, v in self.step_caps}
        return values


def _episode_references(dataset: CraftDataset, protocol: Protocol, count: int,
                        rng: np.random.Generator) -> np.ndarray:
    """(episodes, parts) rows of the test references: one rollout per reference, the
    partner of a composed episode drawn from a seeded permutation."""
    available = len(dataset.test_references[protocol.skills_per_part].initial)
    first = np.arange(count) % available
    columns = [first]
    for _ in range(protocol.parts - 1):
        # A shift of 1..available-1: the partner is always another reference.
        shift = rng.integers(1, available, size=count) if available > 1 else 0
        columns.append((first + shift) % available)
    return np.stack(columns, axis=1)


@torch.no_grad()
def encode_references(agent: Agent, render: TorchRenderer, block: Any,
                      references: np.ndarray) -> tuple[torch.Tensor, list[list[int]]]:
    """Each episode's task, the sum of its parts' encoded references (plan vectors add up), and
    the skills its references list, in order; ``references`` holds a row of ``block`` per part."""
    finals = replay_final(block)
    task = 0
    for part in range(references.shape[1]):
        rows = references[:, part]
        task = task + agent.encode_task(render(block.initial[rows]), render(finals[rows]))
    skill_lists = [[int(s) for row in refs for s in block.skills[row] if s >= 0]
                   for refs in references]
    return task, skill_lists


def run_protocol(agent: Agent, dataset: CraftDataset, protocol: Protocol,
                 settings: EvalSettings, observation: str, progress: bool = False
                 ) -> pd.DataFrame:
    """Roll out every episode of one protocol; one row per episode."""
    if protocol.skills_per_part not in dataset.test_references:
        raise BenchError(f"dataset has no {protocol.skills_per_part}-skill test references "
                         f"(protocol {protocol.name})")
    rng = np.random.default_rng([settings.seed, sum(map(ord, protocol.name))])
    torch_rng = torch.Generator(device="cpu").manual_seed(int(rng.integers(2**31)))
    agent.seed_acting(int(rng.integers(2**31)))
    device = agent.device
    render = TorchRenderer(observation, device)
    count = settings.episodes(protocol)
    references = _episode_references(dataset, protocol, count, rng)
    block = dataset.test_references[protocol.skills_per_part]
    task, skill_lists = encode_references(agent, render, block, references)
    required = block.events[references].sum(axis=1)

    world = CraftWorldBatch(count, keep_images=False)
    world.load(random_worlds(rng, count, np.stack([required_counts(s) for s in skill_lists])))
    start = render(world.pack())
    inclusion = EventInclusionCheck(required)
    ordered = OrderedSkillCheck(skill_lists, world.counts())
    cap = settings.cap(protocol.total_skills)
    length = np.full(count, cap, dtype=np.int32)
    active = np.ones(count, dtype=bool)
    ever_inclusion = np.zeros(count, dtype=bool)
    ever_ordered = np.zeros(count, dtype=bool)
    for step in tqdm(range(cap), desc=protocol.name, leave=False, disable=not progress):
        live = np.nonzero(active)[0]
        if not len(live):
            break
        logits = agent.action_logits(task[live], start[live], render(world.pack()[live]))
        actions = np.full(count, -1, dtype=np.int16)
        actions[live] = choose(logits, settings.greedy, torch_rng)
        changes = world.step(actions)
        ever_inclusion |= inclusion.update(changes) & active
        ever_ordered |= ordered.update(world.counts()) & active
        finished = active & (ever_inclusion if settings.criterion == "inclusion"
                             else ever_ordered)
        length[finished] = step + 1
        active &= ~finished
    return pd.DataFrame({
        "protocol": protocol.name,
        "episode": np.arange(count),
        "references": [",".join(map(str, refs)) for refs in references],
        "skills": [" ".join(map(str, s)) for s in skill_lists],
        "success": ever_inclusion if settings.criterion == "inclusion" else ever_ordered,
        "success_inclusion": ever_inclusion,
        "success_ordered": ever_ordered,
        # How far the episode got, by each criterion, at its end: the reference's events
        # matched (order-free, as the task's frames are) and the skills done in list order.
        # What a report reads to say where the failed episodes stopped.
        "events_matched": inclusion.matched().sum(axis=1).astype(np.int32),
        "events_required": inclusion.required.sum(axis=1).astype(np.int32),
        "events_missed": inclusion.missed(),
        "skills_done": ordered.done.astype(np.int32),
        "skills_total": ordered.lengths.astype(np.int32),
        "length": length,
        "step_cap": cap,
    })


def summarise(episodes: pd.DataFrame) -> dict[str, float]:
    """Success rate with its 95 % interval, mean length over successes, and the rate by each
    criterion, for one protocol."""
    return summarise_episodes(episodes, lambda all_episodes, _: {
        "success_ordered_rate": float(all_episodes["success_ordered"].mean()),
        "success_inclusion_rate": float(all_episodes["success_inclusion"].mean()),
    })


__all__ = ["PROTOCOLS", "EvalSettings", "Protocol", "choose", "get_protocol",
           "imitation_accuracy", "run_protocol", "slug", "summarise", "wilson_interval"]
