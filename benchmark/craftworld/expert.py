"""The composite expert that makes every demonstration (spec section 6).

One scripted sub-policy per skill, in order: drop a wrong tool (walk to the nearest empty cell),
pick up the needed tool (walk to the nearest one), walk onto the nearest target. Paths come from
BFS over the cells the agent may enter with what it holds. Each path is planned once: cells it
crosses stay enterable while it is followed (a chopped tree becomes sticks, eaten bread empties).

Two styles, both deterministic under a seed:
- ``reference`` keeps what the reference expert does: a tool-holding expert walks through what it
  can enter (chopping trees, making bread, building houses on the way), BFS neighbour order is
  shuffled, and each skill ends with one random move. Its demonstrations carry incidental count
  changes as the data behind the paper's numbers do.
- ``clean`` plans around every cell whose entry would change a count (falling back to the
  reference's passability only when no clean path exists) and makes no random move.

The simulator here is a scalar twin of the batched core, driven by the same lookup tables; the
dataset replays every demonstration through the batched core, so the two cannot drift apart.
"""

from __future__ import annotations

import random
from collections import deque
from dataclasses import dataclass

import numpy as np

from benchmark.craftworld.rules import (
    AGENT_ENTERS,
    CELL_AFTER_ENTRY,
    DROP,
    EMPTY,
    ENTRY_FEEDS,
    GRID_SIZE,
    HOLDER_KIND,
    MOVE_DELTAS,
    NUM_CELLS,
    NUM_TYPES,
    PICKUP,
    PICKUPABLE,
    SKILL_TARGET,
    SKILL_TOOL,
)
from benchmark.errors import BenchError
from benchmark.schema import EXPERT_STYLES  # the one list of allowed styles

MAX_DEMO_STEPS = 1000

_AFTER = CELL_AFTER_ENTRY.tolist()
_ENTERS = AGENT_ENTERS.tolist()
_FEEDS = ENTRY_FEEDS.tolist()
_KIND = HOLDER_KIND.tolist()
_TOOL = SKILL_TOOL.tolist()
_TARGET = SKILL_TARGET.tolist()


def _neighbour_table() -> list[list[tuple[int, int]]]:
    table = []
    for cell in range(NUM_CELLS):
        row, col = divmod(cell, GRID_SIZE)
        moves = []
        for action, (d_row, d_col) in enumerate(MOVE_DELTAS):
            r, c = row + d_row, col + d_col
            if 0 <= r < GRID_SIZE and 0 <= c < GRID_SIZE:
                moves.append((action, r * GRID_SIZE + c))
        table.append(moves)
    return table


_NEIGHBOURS = _neighbour_table()
# _MOVE_TARGET[cell][action]: the cell a move leads to, -1 off the grid.
_MOVE_TARGET = [[-1] * 4 for _ in range(NUM_CELLS)]
for _cell, _moves in enumerate(_NEIGHBOURS):
    for _action, _target in _moves:
        _MOVE_TARGET[_cell][_action] = _target
# Cell codes whose entry changes a count, per holder kind (what the clean style avoids).
_EVENTFUL = [
    [code != _AFTER[code][kind] for code in range(NUM_TYPES + 1)] for kind in range(3)
]


@dataclass
class Demonstration:
    """A demonstration: the policy actions taken (no exit marker) and whether every skill ended."""

    actions: list[int]
    success: bool
    events: np.ndarray  # (16,) event counts, see skills.event_counts


class _World:
    """Scalar CraftWorld state with the batched core's rules."""

    __slots__ = ("agent", "events", "grid", "holding", "hunger")

    def __init__(self, grid: list[int], agent: int, holding: int, hunger: float) -> None:
        self.grid, self.agent, self.holding, self.hunger = grid, agent, holding, hunger
        self.events = [0] * (2 * NUM_TYPES)

    def step(self, action: int) -> None:
        grid = self.grid
        if action < 4:
            target = _MOVE_TARGET[self.agent][action]
            if target < 0:
                return  # off the grid
            code = grid[target]
            kind = _KIND[self.holding]
            new_code = _AFTER[code][kind]
            if _FEEDS[code]:
                self.hunger = 0.0
            if new_code != code:
                grid[target] = new_code
                if code:
                    self.events[2 * (code - 1)] += 1
                if new_code:
                    self.events[2 * (new_code - 1) + 1] += 1
            if _ENTERS[code][kind]:
                self.agent = target
        elif action == PICKUP:
            here = grid[self.agent]
            if self.holding == EMPTY and here in PICKUPABLE:
                self.holding, grid[self.agent] = here, EMPTY
        elif action == DROP and self.holding != EMPTY and grid[self.agent] == EMPTY:
            grid[self.agent], self.holding = self.holding, EMPTY


def _path_to(
    world: _World, goals: set[int], rng: random.Random | None, clean: bool, skip_start: bool
) -> list[int] | None:
    """Actions of a shortest path to the nearest goal cell, or None when none is reachable.

    A goal is entered whatever it holds (entering it is the point); other cells must be enterable
    with the held object and, for the clean style, must not change a count.
    """
    start = world.agent
    if start in goals and not skip_start:
        return []
    kind = _KIND[world.holding]
    enters = [_ENTERS[code][kind] for code in range(NUM_TYPES + 1)]
    avoid = _EVENTFUL[kind] if clean else [False] * (NUM_TYPES + 1)
    order = [0, 1, 2, 3]
    if rng is not None:
        rng.shuffle(order)
    grid = world.grid
    parent = {start: (-1, -1)}
    frontier = deque([start])
    while frontier:
        cell = frontier.popleft()
        moves = _NEIGHBOURS[cell]
        for index in order:
            if index >= len(moves):
                continue
            action, nxt = moves[index]
            if nxt in parent:
                continue
            if nxt in goals:
                parent[nxt] = (cell, action)
                return _unwind(parent, nxt)
            code = grid[nxt]
            if enters[code] and not avoid[code]:
                parent[nxt] = (cell, action)
                frontier.append(nxt)
    return None


def _unwind(parent: dict[int, tuple[int, int]], cell: int) -> list[int]:
    actions = []
    while parent[cell][0] != -1:
        cell, action = parent[cell]
        actions.append(action)
    actions.reverse()
    return actions


def _walk(world: _World, goals: set[int], rng: random.Random, style: str,
          actions: list[int], skip_start: bool = False) -> bool:
    """Walk onto the nearest goal; False when no goal is reachable."""
    if not goals:
        return False
    shuffle_rng = rng if style == "reference" else None
    path = None
    if style == "clean":
        path = _path_to(world, goals, None, clean=True, skip_start=skip_start)
    if path is None:
        path = _path_to(world, goals, shuffle_rng, clean=False, skip_start=skip_start)
    if path is None:
        return False
    for action in path:
        world.step(action)
        actions.append(action)
    return True


def _cells_with(world: _World, code: int) -> set[int]:
    return {cell for cell, value in enumerate(world.grid) if value == code}


def _run_skill(world: _World, skill: int, rng: random.Random, style: str,
               actions: list[int]) -> bool:
    tool, target = _TOOL[skill], _TARGET[skill]
    if tool != EMPTY and world.holding not in (EMPTY, tool):
        if not _walk(world, _cells_with(world, EMPTY), rng, style, actions):
            return False
        world.step(DROP)
        actions.append(DROP)
    if tool != EMPTY and world.holding != tool:
        if not _walk(world, _cells_with(world, tool), rng, style, actions):
            return False
        world.step(PICKUP)
        actions.append(PICKUP)
    # The target must be entered by a move, so the cell the agent stands on does not count.
    return _walk(world, _cells_with(world, target), rng, style, actions, skip_start=True)


def demonstrate(
    state: dict[str, np.ndarray] | tuple[list[int], int, int, float],
    skills: list[int],
    style: str = "reference",
    seed: int = 0,
) -> Demonstration:
    """Run the expert on one world (a packed-state dict row or (grid, agent, holding, hunger))."""
    if style not in EXPERT_STYLES:
        raise BenchError(f"unknown expert style {style!r}; allowed: {', '.join(EXPERT_STYLES)}")
    if isinstance(state, dict):
        world = _World(list(map(int, state["grid"])), int(state["agent"]),
                       int(state["holding"]), float(state["hunger"]))
    else:
        grid, agent, holding, hunger = state
        world = _World(list(grid), agent, holding, hunger)
    rng = random.Random(seed)
    actions: list[int] = []
    success = True
    for skill in skills:
        if not _run_skill(world, skill, rng, style, actions) or len(actions) > MAX_DEMO_STEPS:
            success = False
            break
        if style == "reference":
            move = rng.randrange(4)
            world.step(move)
            actions.append(move)
    return Demonstration(actions, success, np.array(world.events, dtype=np.int16))
