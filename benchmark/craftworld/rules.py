"""CraftWorld's fixed facts: object types, actions, skills and the transition tables.

Every other module (the batched core, the scalar simulator inside the expert, the renderers)
reads these tables, so the rules of the world live in exactly one place.
"""

from __future__ import annotations

import numpy as np

from benchmark.errors import BenchError

GRID_SIZE = 10
NUM_CELLS = GRID_SIZE * GRID_SIZE

# Cell codes: 0 is an empty cell, type i (in the reference's order) has code i + 1.
OBJECT_TYPES: tuple[str, ...] = (
    "rock", "hammer", "tree", "axe", "bread", "sticks", "house", "wheat",
)
NUM_TYPES = len(OBJECT_TYPES)
EMPTY = 0
ROCK, HAMMER, TREE, AXE, BREAD, STICKS, HOUSE, WHEAT = range(1, NUM_TYPES + 1)
PICKUPABLE = (HAMMER, AXE, STICKS)

# Policy actions (Discrete(6)); EXIT is only an end-of-demonstration marker.
UP, RIGHT, DOWN, LEFT, PICKUP, DROP = range(6)
EXIT = 6
NUM_ACTIONS = 6
ACTION_NAMES: tuple[str, ...] = ("up", "right", "down", "left", "pickup", "drop")
MOVE_DELTAS: tuple[tuple[int, int], ...] = ((-1, 0), (0, 1), (1, 0), (0, -1))

# Random reset (spec 1): one of each type, then i.i.d. fill with these probabilities.
MIN_OBJECTS, MAX_OBJECTS = 15, 24
FILL_PROBABILITIES = np.zeros(NUM_TYPES)
for _code, _p in ((ROCK, 0.25), (TREE, 0.25), (BREAD, 0.1), (STICKS, 0.2), (WHEAT, 0.2)):
    FILL_PROBABILITIES[_code - 1] = _p

# What the agent holds decides what a move does: 0 anything else, 1 axe, 2 hammer.
HOLDER_KIND = np.zeros(NUM_TYPES + 1, dtype=np.int8)
HOLDER_KIND[AXE] = 1
HOLDER_KIND[HAMMER] = 2


def _transition_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spec section 3 as lookup tables indexed by [cell code, holder kind]."""
    codes = NUM_TYPES + 1
    after = np.tile(np.arange(codes, dtype=np.int8)[:, None], (1, 3))
    enters = np.ones((codes, 3), dtype=bool)
    feeds = np.zeros(codes, dtype=bool)
    enters[TREE, [0, 2]] = False
    after[TREE, 1] = STICKS
    enters[ROCK, [0, 1]] = False
    after[ROCK, 2] = EMPTY
    after[BREAD, :] = EMPTY
    feeds[BREAD] = True
    feeds[HOUSE] = True
    after[STICKS, 2] = HOUSE
    after[WHEAT, 1] = BREAD
    return after, enters, feeds


CELL_AFTER_ENTRY, AGENT_ENTERS, ENTRY_FEEDS = _transition_tables()

# Skills (spec 4): the tool, the target type, the type whose count judges it and the direction.
SKILL_NAMES: tuple[str, ...] = ("ChopTree", "ChopRock", "BuildHouse", "MakeBread", "EatBread")
NUM_SKILLS = len(SKILL_NAMES)
SKILL_ALIASES = {"BreakRock": "ChopRock"}
SKILL_TOOL = np.array([AXE, HAMMER, HAMMER, AXE, EMPTY], dtype=np.int8)
SKILL_TARGET = np.array([TREE, ROCK, STICKS, WHEAT, BREAD], dtype=np.int8)
# The count that proves the skill: (type code, +1 rose / -1 fell).
SKILL_JUDGED_TYPE = np.array([TREE, ROCK, HOUSE, WHEAT, BREAD], dtype=np.int8)
SKILL_JUDGED_SIGN = np.array([-1, -1, 1, -1, -1], dtype=np.int8)
# What a skill turns its target into (for min_obj's running counts); 0 = nothing.
SKILL_PRODUCT = np.array([STICKS, EMPTY, HOUSE, BREAD, EMPTY], dtype=np.int8)


def skill_index(name: str) -> int:
    """The index of a skill by name (case-insensitive, 'BreakRock' accepted)."""
    canonical = SKILL_ALIASES.get(name, name)
    for index, skill in enumerate(SKILL_NAMES):
        if skill.lower() == canonical.lower():
            return index
    raise BenchError(f"unknown skill {name!r}; allowed: {', '.join(SKILL_NAMES)}")


def parse_skills(skills: list[str] | tuple[str, ...] | list[int]) -> list[int]:
    """Skill names or indices to indices, with a clear error for anything else."""
    indices = []
    for skill in skills:
        if isinstance(skill, str):
            indices.append(skill_index(skill))
        elif isinstance(skill, int | np.integer) and 0 <= int(skill) < NUM_SKILLS:
            indices.append(int(skill))
        else:
            raise BenchError(f"unknown skill {skill!r}; allowed: {', '.join(SKILL_NAMES)}")
    return indices


def required_counts(skills: list[int] | tuple[int, ...] | np.ndarray) -> np.ndarray:
    """min_obj: the per-type counts a world needs so that every skill in the list has an input.

    Walk the list keeping a running count of what earlier skills produced; whenever a skill
    would consume an input that is not there, ask the world for one more copy.
    """
    need = np.zeros(NUM_TYPES, dtype=np.int16)
    running = np.zeros(NUM_TYPES + 1, dtype=np.int16)
    for skill in skills:
        target = int(SKILL_TARGET[skill])
        if running[target] == 0:
            need[target - 1] += 1
            running[target] += 1
        running[target] -= 1
        running[int(SKILL_PRODUCT[skill])] += 1
    return need
