"""Skill predicates, count-change events and the two success criteria of spec section 8.

An *event* is one nonzero per-step count change of one type, keyed (type, sign): tree -1 is
one event, sticks +1 another. A step changes at most one cell, so every change is +-1 and the
event multiset of a trajectory is a vector of 16 counts (type x {fell, rose}).
"""

from __future__ import annotations

import numpy as np

from benchmark.craftworld.rules import NUM_TYPES, SKILL_JUDGED_SIGN, SKILL_JUDGED_TYPE

NUM_EVENT_KINDS = 2 * NUM_TYPES


def event_counts(changes: np.ndarray) -> np.ndarray:
    """Per-step count changes (..., 8) -> event counts (..., 16): [type i fell, type i rose]."""
    changes = np.asarray(changes, dtype=np.int16)
    fell = np.maximum(-changes, 0)
    rose = np.maximum(changes, 0)
    return np.stack([fell, rose], axis=-1).reshape(*changes.shape[:-1], NUM_EVENT_KINDS)


def event_name(kind: int) -> str:
    from benchmark.craftworld.rules import OBJECT_TYPES

    return f"{OBJECT_TYPES[kind // 2]} {'+1' if kind % 2 else '-1'}"


def skill_satisfied(skill: np.ndarray, start_counts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Whether each skill's predicate holds between its start counts and the current counts."""
    judged = SKILL_JUDGED_TYPE[skill].astype(np.intp) - 1
    rows = np.arange(len(skill))
    change = counts[rows, judged].astype(np.int16) - start_counts[rows, judged]
    return change * SKILL_JUDGED_SIGN[skill] > 0


class EventInclusionCheck:
    """Success = every event of the reference matched by a distinct equal event of the rollout.

    ``required`` is (B, 16): the reference events of each episode (for composed protocols the
    two references' vectors are summed). Extra rollout events are allowed.
    """

    def __init__(self, required: np.ndarray) -> None:
        self.required = np.asarray(required, dtype=np.int32)
        self.achieved = np.zeros_like(self.required)

    def update(self, changes: np.ndarray) -> np.ndarray:
        self.achieved += event_counts(changes)
        return self.succeeded()

    def succeeded(self) -> np.ndarray:
        return np.all(self.achieved >= self.required, axis=1)

    def matched(self) -> np.ndarray:
        """(B, 16): the reference's events matched so far, per kind (extra events not counted)."""
        return np.minimum(self.achieved, self.required)

    def missed(self) -> list[str]:
        """Per episode, the reference's events not matched yet, named as ``tree-1`` and
        space-separated (a name repeated for each missing copy); '' when none is missing."""
        missing = self.required - self.matched()
        return [" ".join(event_name(kind).replace(" ", "")
                         for kind in np.repeat(np.arange(NUM_EVENT_KINDS), row))
                for row in missing]


class OrderedSkillCheck:
    """The strict criterion: the skills of the list satisfied one after another, in order."""

    def __init__(self, skill_lists: list[list[int]], initial_counts: np.ndarray) -> None:
        width = max((len(skills) for skills in skill_lists), default=0)
        self.skills = np.full((len(skill_lists), max(width, 1)), -1, dtype=np.int16)
        for row, skills in enumerate(skill_lists):
            self.skills[row, : len(skills)] = skills
        self.lengths = np.array([len(skills) for skills in skill_lists], dtype=np.int16)
        self.done = np.zeros(len(skill_lists), dtype=np.int16)
        self.start_counts = np.asarray(initial_counts, dtype=np.int16).copy()

    def update(self, counts: np.ndarray) -> np.ndarray:
        pending = np.nonzero(self.done < self.lengths)[0]
        if len(pending):
            current = self.skills[pending, self.done[pending]]
            hit = skill_satisfied(current, self.start_counts[pending], counts[pending])
            advanced = pending[hit]
            self.done[advanced] += 1
            self.start_counts[advanced] = counts[advanced]
        return self.succeeded()

    def succeeded(self) -> np.ndarray:
        return self.done >= self.lengths
