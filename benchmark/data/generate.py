"""Generating demonstrations from one seed (spec section 7 and the test references of section 8).

Work is cut into fixed chunks, each with its own seed ``[seed, purpose, chunk]``, so the result
depends only on the config: not on the number of worker processes nor on their timing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from benchmark.craftworld.core import count_types, pack_states, random_worlds
from benchmark.craftworld.expert import demonstrate
from benchmark.craftworld.rules import NUM_SKILLS, required_counts

# The six demonstrations of a training sample (spec 7): the demonstration, its CPV reference, and
# for each of those two a knowledge partner (same initial world, another skill list) and a skill
# partner (same skill list, another world).
ROLES = ("current", "reference", "current_knowledge", "reference_knowledge",
         "current_skill", "reference_skill")
CHUNK_SIZE = 256
_TRAIN_PURPOSE, _TEST_PURPOSE = 1, 2


@dataclass
class DemoBlock:
    """Demonstrations stored compactly: initial packed state, skill list and actions of each."""

    initial: np.ndarray  # (M, 103) uint8
    skills: np.ndarray  # (M, L) int8, -1 padded
    actions: np.ndarray  # (sum of lengths,) uint8
    offsets: np.ndarray  # (M + 1,) int64 into actions
    events: np.ndarray  # (M, 16) int16

    @staticmethod
    def concatenate(blocks: list[DemoBlock]) -> DemoBlock:
        lengths = np.concatenate([np.diff(b.offsets) for b in blocks]) if blocks else np.zeros(0)
        return DemoBlock(
            initial=np.concatenate([b.initial for b in blocks]),
            skills=np.concatenate([b.skills for b in blocks]),
            actions=np.concatenate([b.actions for b in blocks]),
            offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            events=np.concatenate([b.events for b in blocks]),
        )

    def take(self, rows: np.ndarray) -> DemoBlock:
        pieces = [self.actions[self.offsets[r] : self.offsets[r + 1]] for r in rows]
        lengths = np.array([len(p) for p in pieces], dtype=np.int64)
        return DemoBlock(
            initial=self.initial[rows],
            skills=self.skills[rows],
            actions=np.concatenate(pieces) if pieces else np.zeros(0, np.uint8),
            offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            events=self.events[rows],
        )

    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)


def _draw_lists(rng: np.random.Generator, count: int, low: int, high: int) -> np.ndarray:
    lengths = rng.integers(low, high + 1, size=count)
    skills = rng.integers(0, NUM_SKILLS, size=(count, high)).astype(np.int8)
    skills[np.arange(high)[None, :] >= lengths[:, None]] = -1
    return skills


def _knowledge_lists(rng: np.random.Generator, lists: np.ndarray, counts: np.ndarray,
                     low: int, high: int, attempts: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Knowledge partners' lists: another task that the very same world can host.

    The world was reset for the sample's own list only (as evaluation worlds are), so the
    partner's list is redrawn until it differs and its min_obj needs fit the world's counts.
    Returns (lists, found); samples without a fitting list after ``attempts`` are dropped."""
    others = _draw_lists(rng, len(lists), low, high)
    for _ in range(attempts):
        bad = np.all(others == lists, axis=1) | np.any(_needs(others) > counts, axis=1)
        if not bad.any():
            break
        others[bad] = _draw_lists(rng, int(bad.sum()), low, high)
    found = ~(np.all(others == lists, axis=1) | np.any(_needs(others) > counts, axis=1))
    return others, found


def _needs(lists: np.ndarray) -> np.ndarray:
    return np.stack([required_counts(row[row >= 0]) for row in lists])


def run_expert(worlds: dict[str, np.ndarray], lists: np.ndarray, style: str,
               seeds: np.ndarray) -> tuple[list[list[int]], np.ndarray, np.ndarray]:
    """The expert on each world row: (actions per demonstration, success, events)."""
    actions, success, events = [], np.zeros(len(lists), bool), np.zeros((len(lists), 16), np.int16)
    for row in range(len(lists)):
        state = {key: value[row] for key, value in worlds.items()}
        demo = demonstrate(state, [int(s) for s in lists[row] if s >= 0], style, int(seeds[row]))
        actions.append(demo.actions)
        success[row] = demo.success
        events[row] = demo.events
    return actions, success, events


def demo_block(worlds: dict[str, np.ndarray], lists: np.ndarray, actions: list[list[int]],
               events: np.ndarray, rows: np.ndarray) -> DemoBlock:
    """The listed rows as a DemoBlock (initial states packed, actions concatenated)."""
    kept = [actions[r] for r in rows]
    lengths = np.array([len(a) for a in kept], dtype=np.int64)
    return DemoBlock(
        initial=pack_states(*(worlds[k][rows] for k in ("grid", "agent", "holding", "hunger"))),
        skills=lists[rows],
        actions=np.array([a for demo in kept for a in demo], dtype=np.uint8),
        offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        events=events[rows],
    )


def training_chunk(args: tuple[int, int, int, int, str]) -> dict[str, DemoBlock]:
    """One chunk of candidate samples; only samples whose six demonstrations all succeed stay."""
    seed, chunk, low, high, style = args
    rng = np.random.default_rng([seed, _TRAIN_PURPOSE, chunk])
    lists = _draw_lists(rng, CHUNK_SIZE, low, high)
    need = _needs(lists)
    worlds = {role: random_worlds(rng, CHUNK_SIZE, need)
              for role in ("current", "reference", "current_skill", "reference_skill")}
    keep = np.ones(CHUNK_SIZE, dtype=bool)
    partner_lists = {}
    for side in ("current", "reference"):
        # A knowledge partner starts from the very same world as its demonstration.
        worlds[f"{side}_knowledge"] = worlds[side]
        counts = count_types(worlds[side]["grid"], worlds[side]["holding"])
        partner_lists[f"{side}_knowledge"], found = _knowledge_lists(rng, lists, counts, low,
                                                                     high)
        keep &= found
    role_lists = {role: partner_lists.get(role, lists) for role in ROLES}
    results = {}
    for role in ROLES:
        seeds = rng.integers(0, 2**31 - 1, size=CHUNK_SIZE)
        results[role] = run_expert(worlds[role], role_lists[role], style, seeds)
        keep &= results[role][1]
    rows = np.nonzero(keep)[0]
    return {
        role: demo_block(worlds[role], role_lists[role], results[role][0], results[role][2], rows)
        for role in ROLES
    }


def test_reference_chunk(args: tuple[int, int, int, str]) -> DemoBlock:
    """Successful n-skill reference demonstrations for the evaluation protocols."""
    seed, num_skills, chunk, style = args
    rng = np.random.default_rng([seed, _TEST_PURPOSE, num_skills, chunk])
    lists = _draw_lists(rng, CHUNK_SIZE, num_skills, num_skills)
    worlds = random_worlds(rng, CHUNK_SIZE, _needs(lists))
    seeds = rng.integers(0, 2**31 - 1, size=CHUNK_SIZE)
    actions, success, events = run_expert(worlds, lists, style, seeds)
    return demo_block(worlds, lists, actions, events, np.nonzero(success)[0])
