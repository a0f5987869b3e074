"""Statistics of the expert and of built datasets: success, length and incidental events.

An *incidental* event is a count change that the skills of a demonstration do not cause by
themselves (a hammer-holding expert walking through sticks builds a house on the way). The
success criterion of spec section 8 makes a rollout reproduce every event of its reference, so
the share of demonstrations with incidental events says how hard a dataset's references are.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from benchmark.craftworld.core import random_worlds
from benchmark.craftworld.expert import demonstrate
from benchmark.craftworld.rules import (
    EMPTY,
    NUM_SKILLS,
    SKILL_NAMES,
    SKILL_PRODUCT,
    SKILL_TARGET,
    required_counts,
)
from benchmark.craftworld.skills import NUM_EVENT_KINDS
from benchmark.data.dataset import CraftDataset, read_manifest
from benchmark.data.generate import ROLES

EXPERT_LENGTHS = (1, 2, 4, 8, 16)


def _skill_events() -> np.ndarray:
    """(5, 16): the events one skill causes: its target fell and, if any, its product rose."""
    table = np.zeros((NUM_SKILLS, NUM_EVENT_KINDS), dtype=np.int16)
    for skill in range(NUM_SKILLS):
        table[skill, 2 * (int(SKILL_TARGET[skill]) - 1)] += 1
        product = int(SKILL_PRODUCT[skill])
        if product != EMPTY:
            table[skill, 2 * (product - 1) + 1] += 1
    return table


SKILL_EVENTS = _skill_events()


def nominal_events(skills: list[int] | np.ndarray) -> np.ndarray:
    """The event counts (16,) that the listed skills cause themselves (skills.event_counts order).

    ChopTree: tree -1, sticks +1; ChopRock: rock -1; BuildHouse: sticks -1, house +1;
    MakeBread: wheat -1, bread +1; EatBread: bread -1. Negative entries (-1 padding) are ignored.
    """
    skills = np.asarray(skills, dtype=np.int64).reshape(-1)
    return SKILL_EVENTS[skills[skills >= 0]].sum(axis=0, dtype=np.int16)


def nominal_events_rows(skill_lists: np.ndarray) -> np.ndarray:
    """nominal_events of every row of a (M, L) -1-padded skill array, as (M, 16)."""
    skill_lists = np.asarray(skill_lists, dtype=np.int64)
    padded = np.concatenate([SKILL_EVENTS, np.zeros((1, NUM_EVENT_KINDS), np.int16)])
    return padded[np.where(skill_lists >= 0, skill_lists, NUM_SKILLS)].sum(axis=1,
                                                                         dtype=np.int16)


def has_incidental_events(events: np.ndarray, skills: list[int] | np.ndarray) -> bool:
    """Whether a demonstration's events go beyond the nominal multiset of its skills."""
    extra = np.asarray(events, dtype=np.int32) - nominal_events(skills)
    return bool(np.any(extra > 0))


def incidental_rows(events: np.ndarray, skill_lists: np.ndarray) -> np.ndarray:
    """has_incidental_events for every row of (M, 16) events and (M, L) padded skill lists."""
    extra = np.asarray(events, dtype=np.int32) - nominal_events_rows(skill_lists)
    return np.any(extra > 0, axis=1)


# --- the expert ----------------------------------------------------------------------------
def expert_statistics(
    style: str,
    lengths: tuple[int, ...] = EXPERT_LENGTHS,
    episodes: int = 500,
    seed: int = 0,
) -> list[dict]:
    """The expert on random skill lists, one row per list length.

    Each episode draws a list of n skills with replacement and a fresh world reset with the
    list's min_obj, and runs ``expert.demonstrate``; everything random comes from
    ``[seed, n]``. A row holds the success rate, the mean frames (actions + 1) and the
    incidental-event rate of the successful demonstrations, and the successful demonstrations
    per second (world generation included, as in the reference's figure).
    """
    rows = []
    for length in lengths:
        rng = np.random.default_rng([seed, length])
        started = time.perf_counter()
        lists = rng.integers(0, NUM_SKILLS, size=(episodes, length))
        worlds = random_worlds(rng, episodes, np.stack([required_counts(s) for s in lists]))
        seeds = rng.integers(0, 2**31 - 1, size=episodes)
        successes, frames, incidental = 0, 0, 0
        for episode in range(episodes):
            skills = [int(s) for s in lists[episode]]
            state = {key: value[episode] for key, value in worlds.items()}
            demo = demonstrate(state, skills, style, seed=int(seeds[episode]))
            if demo.success:
                successes += 1
                frames += len(demo.actions) + 1
                incidental += has_incidental_events(demo.events, skills)
        seconds = time.perf_counter() - started
        rows.append(_expert_row(style, length, episodes, successes, frames, incidental, seconds))
    return rows


def _expert_row(style: str, length: int, episodes: int, successes: int, frames: int,
                incidental: int, seconds: float) -> dict:
    return {
        "style": style,
        "skills": length,
        "episodes": episodes,
        "successes": successes,
        "successful_frames": frames,
        "incidental_demos": incidental,
        "success_rate": successes / episodes if episodes else None,
        "mean_frames": frames / successes if successes else None,
        "incidental_rate": incidental / successes if successes else None,
        "demos_per_second": successes / seconds if seconds > 0 else None,
        "seconds": seconds,
    }


def pool_expert_statistics(runs: list[list[dict]]) -> list[dict]:
    """Rows of several expert_statistics runs (other seeds) pooled per list length; the rate
    becomes the median of the runs' rates (a timing), the rest are totals over all episodes."""
    pooled = []
    for same_length in zip(*runs, strict=True):
        episodes = sum(row["episodes"] for row in same_length)
        successes = sum(row["successes"] for row in same_length)
        frames = sum(row["successful_frames"] for row in same_length)
        incidental = sum(row["incidental_demos"] for row in same_length)
        row = _expert_row(same_length[0]["style"], same_length[0]["skills"], episodes,
                          successes, frames, incidental,
                          sum(row["seconds"] for row in same_length))
        rates = [r["demos_per_second"] for r in same_length if r["demos_per_second"] is not None]
        row["demos_per_second"] = float(np.median(rates)) if rates else None
        row["repeats"] = len(same_length)
        pooled.append(row)
    return pooled


# --- datasets ------------------------------------------------------------------------------
def dataset_summary(folder: Path) -> dict:
    """What ``bench data info`` shows: manifest, counts, per-role length and incidental-event
    rate, the skill-list length histogram of the training samples and the test references.
    Everything is plain JSON (str keys, ints, floats, lists)."""
    manifest = read_manifest(folder, verify=True)
    dataset = CraftDataset.load(folder, verify=False)
    roles = {}
    for role in ROLES:
        block = dataset.roles[role]
        lengths = block.lengths()
        roles[role] = {
            "demonstrations": len(lengths),
            "mean_actions": float(lengths.mean()) if len(lengths) else None,
            "mean_frames": float(lengths.mean() + 1) if len(lengths) else None,
            "incidental_rate": float(incidental_rows(block.events, block.skills).mean())
            if len(lengths) else None,
        }
    train = dataset.split_indices("train")
    list_lengths = (dataset.roles["current"].skills[train] >= 0).sum(axis=1)
    histogram = np.bincount(list_lengths, minlength=dataset.config.max_skills + 1)
    listed = dataset.roles["current"].skills[train].reshape(-1).astype(np.int64)
    skill_use = np.bincount(listed[listed >= 0], minlength=NUM_SKILLS)
    tests = {}
    for n, block in sorted(dataset.test_references.items()):
        lengths = block.lengths()
        tests[str(n)] = {
            "references": len(lengths),
            "mean_frames": float(lengths.mean() + 1) if len(lengths) else None,
            "incidental_rate": float(incidental_rows(block.events, block.skills).mean())
            if len(lengths) else None,
        }
    return {
        "folder": str(Path(folder)),
        "manifest": manifest,
        "counts": manifest["counts"],
        "roles": roles,
        "train_list_lengths": {str(n): int(histogram[n])
                               for n in range(dataset.config.min_skills, len(histogram))},
        "train_skill_use": {name: int(count) for name, count in zip(SKILL_NAMES, skill_use,
                                                                     strict=True)},
        "test_references": tests,
    }


def format_table(headers: list[str], rows: list[list[object]], title: str | None = None) -> str:
    """A plain-text table: numbers right-aligned, everything else left-aligned."""
    cells = [[_cell(value) for value in row] for row in rows]
    widths = [max([len(header)] + [len(row[i]) for row in cells])
              for i, header in enumerate(headers)]
    numeric = [all(isinstance(row[i], int | float) or row[i] is None for row in rows)
               for i in range(len(headers))]

    def line(values: list[str]) -> str:
        return "  ".join(value.rjust(width) if right else value.ljust(width)
                         for value, width, right in zip(values, widths, numeric, strict=True))

    out = [title] if title else []
    out += [line(headers), line(["-" * width for width in widths])]
    out += [line(row) for row in cells]
    return "\n".join(text.rstrip() for text in out)


def _cell(value: object) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        if 0 < abs(value) < 0.01:
            return f"{value:.3g}"
        return f"{value:.3f}" if abs(value) < 10 else f"{value:,.1f}"
    if isinstance(value, int):
        return f"{value:,}"
    return str(value)


def format_summary(summary: dict) -> str:
    """dataset_summary as text for a terminal."""
    manifest, counts = summary["manifest"], summary["counts"]
    config = manifest["config"]
    settings = ", ".join(f"{key}={value}" for key, value in config.items())
    head = [
        f"dataset   {summary['folder']}",
        f"format    {manifest['format_version']}   env {manifest['env_version']}   "
        f"config hash {manifest['config_hash']}",
        f"config    {settings}",
        f"samples   {counts['samples']:,} ({counts['train']:,} train, "
        f"{counts['validation']:,} validation); {counts['demonstrations']:,} demonstrations, "
        f"{counts['frames']:,} frames",
    ]
    roles = format_table(
        ["role", "demonstrations", "mean frames", "incidental rate"],
        [[role, r["demonstrations"], r["mean_frames"], r["incidental_rate"]]
         for role, r in summary["roles"].items()],
        title="training demonstrations",
    )
    lengths = format_table(
        ["skills", "train samples"],
        [[int(n), count] for n, count in summary["train_list_lengths"].items()],
        title="skill-list lengths of the training samples",
    )
    tests = format_table(
        ["skills", "references", "mean frames", "incidental rate"],
        [[int(n), t["references"], t["mean_frames"], t["incidental_rate"]]
         for n, t in summary["test_references"].items()],
        title="test references",
    )
    return "\n\n".join(["\n".join(head), roles, lengths, tests])
