"""The batched CraftWorld core: B worlds are a few numpy arrays that step together.

State of world b: ``grid[b]`` (100 cell codes, row-major), ``agent[b]`` (its cell), ``holding[b]``
(code of the held object, 0 for none), ``hunger[b]`` and ``steps[b]``. At most one object lies on a
cell that the agent does not hold: resets place objects on distinct cells, transitions change
objects in place and a drop needs an empty cell, so one code per cell is exact. A held object is not
on the grid but counts towards the type counts, as in the reference.
"""

from __future__ import annotations

import numpy as np

from benchmark.craftworld import render
from benchmark.craftworld.rules import (
    AGENT_ENTERS,
    CELL_AFTER_ENTRY,
    DROP,
    ENTRY_FEEDS,
    FILL_PROBABILITIES,
    GRID_SIZE,
    HOLDER_KIND,
    MAX_OBJECTS,
    MIN_OBJECTS,
    MOVE_DELTAS,
    NUM_CELLS,
    NUM_TYPES,
    PICKUP,
    PICKUPABLE,
)
from benchmark.errors import BenchError

# A packed state is 103 bytes: 100 cell codes, the agent's cell, the held code, hunger x 255.
PACKED_SIZE = NUM_CELLS + 3
_MOVE_ROW = np.array([d[0] for d in MOVE_DELTAS] + [0, 0, 0], dtype=np.int16)
_MOVE_COL = np.array([d[1] for d in MOVE_DELTAS] + [0, 0, 0], dtype=np.int16)
_IS_PICKUPABLE = np.isin(np.arange(NUM_TYPES + 1), PICKUPABLE)


def count_types(grid: np.ndarray, holding: np.ndarray) -> np.ndarray:
    """Per-type object counts (B, 8), the held object included."""
    onehot_counts = np.zeros((grid.shape[0], NUM_TYPES + 1), dtype=np.int16)
    np.add.at(onehot_counts, (np.arange(grid.shape[0])[:, None], grid), 1)
    onehot_counts[np.arange(grid.shape[0]), holding] += 1
    return onehot_counts[:, 1:]


def random_worlds(
    rng: np.random.Generator, num_worlds: int, min_counts: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Spec 1's random reset for B worlds, with extra copies where ``min_counts`` (B, 8) asks."""
    num_objects = rng.integers(MIN_OBJECTS, MAX_OBJECTS + 1, size=num_worlds)
    slots = np.arange(MAX_OBJECTS)
    fill = rng.choice(np.arange(1, NUM_TYPES + 1), size=(num_worlds, MAX_OBJECTS),
                      p=FILL_PROBABILITIES)
    codes = np.where(slots[None, :] < num_objects[:, None], fill, 0)
    codes[:, :NUM_TYPES] = np.arange(1, NUM_TYPES + 1)  # one of each type
    if min_counts is not None:
        have = np.zeros((num_worlds, NUM_TYPES + 1), dtype=np.int16)
        np.add.at(have, (np.arange(num_worlds)[:, None], codes), 1)
        extra = np.maximum(np.broadcast_to(min_counts, (num_worlds, NUM_TYPES)) - have[:, 1:], 0)
        codes = np.concatenate([codes, _repeat_types(extra)], axis=1)
    if int((codes > 0).sum(axis=1).max()) >= NUM_CELLS:
        raise BenchError("min_counts asks for more objects than a 10 x 10 world holds "
                         f"(at most {NUM_CELLS - 1} besides the agent)")
    # Padding zeros go last, so that every real object finds one of the 99 free cells.
    codes = np.take_along_axis(codes, np.argsort(codes == 0, axis=1, kind="stable"), axis=1)
    codes = codes[:, : NUM_CELLS - 1]
    cells = np.argsort(rng.random((num_worlds, NUM_CELLS)), axis=1)
    grid = np.zeros((num_worlds, NUM_CELLS), dtype=np.int8)
    np.put_along_axis(grid, cells[:, 1 : 1 + codes.shape[1]], codes.astype(np.int8), axis=1)
    return {
        "grid": grid,
        "agent": cells[:, 0].astype(np.int16),
        "holding": np.zeros(num_worlds, dtype=np.int8),
        "hunger": np.ones(num_worlds, dtype=np.float32),
    }


def _repeat_types(extra: np.ndarray) -> np.ndarray:
    """(B, 8) copies per type -> (B, E) codes, each row its types repeated, padded with 0."""
    cumulative = np.cumsum(extra, axis=1)
    width = int(cumulative[:, -1].max()) if extra.size else 0
    slot = np.arange(width)
    type_index = (slot[None, :, None] >= cumulative[:, None, :]).sum(axis=2)
    return np.where(slot[None, :] < cumulative[:, -1:], type_index + 1, 0)


class CraftWorldBatch:
    """B CraftWorlds stepping together; images are kept current by rewriting touched cells."""

    def __init__(self, num_worlds: int, keep_images: bool = True) -> None:
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be positive, got {num_worlds}")
        self.num_worlds = num_worlds
        self.grid = np.zeros((num_worlds, NUM_CELLS), dtype=np.int8)
        self.agent = np.zeros(num_worlds, dtype=np.int16)
        self.holding = np.zeros(num_worlds, dtype=np.int8)
        self.hunger = np.ones(num_worlds, dtype=np.float32)
        self.steps = np.zeros(num_worlds, dtype=np.int32)
        # Replaying stored demonstrations needs states only; skipping the images saves the
        # memory and time of pictures nobody looks at.
        self.keep_images = keep_images
        self.images = np.zeros((num_worlds if keep_images else 0, *render.IMAGE_SHAPE),
                               dtype=np.uint8)
        self._rows = np.arange(num_worlds)

    # --- state in and out -------------------------------------------------------------
    def reset(
        self,
        rng: np.random.Generator,
        min_counts: np.ndarray | None = None,
        worlds: np.ndarray | None = None,
    ) -> None:
        """Fresh random worlds for all (or the listed) slots."""
        worlds = self._rows if worlds is None else np.asarray(worlds)
        fresh = random_worlds(rng, len(worlds), min_counts)
        self.load(fresh, worlds)

    def load(self, state: dict[str, np.ndarray], worlds: np.ndarray | None = None) -> None:
        """Put given states (arrays keyed grid/agent/holding/hunger) into the listed slots."""
        worlds = self._rows if worlds is None else np.asarray(worlds)
        self.grid[worlds] = state["grid"]
        self.agent[worlds] = state["agent"]
        self.holding[worlds] = state["holding"]
        self.hunger[worlds] = state["hunger"]
        self.steps[worlds] = 0
        if self.keep_images:
            self.images[worlds] = render.render_images(
                self.grid[worlds], self.agent[worlds], self.holding[worlds], self.hunger[worlds]
            )

    def pack(self) -> np.ndarray:
        """Every world as a 103-byte row (see PACKED_SIZE)."""
        return pack_states(self.grid, self.agent, self.holding, self.hunger)

    def counts(self) -> np.ndarray:
        return count_types(self.grid, self.holding)

    def symbolic(self) -> np.ndarray:
        return render.render_symbolic(self.grid, self.agent, self.holding, self.hunger)

    # --- dynamics ---------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> np.ndarray:
        """Apply one action per world; returns the per-type count changes (B, 8) int8.

        Actions 0-3 move, 4 picks up, 5 drops; anything else (the expert's exit) is a no-op.
        """
        actions = np.asarray(actions, dtype=np.int16)
        rows, grid = self._rows, self.grid
        before = self.agent.copy()
        row, col = before // GRID_SIZE, before % GRID_SIZE
        safe = np.clip(actions, 0, 6)
        new_row, new_col = row + _MOVE_ROW[safe], col + _MOVE_COL[safe]
        inside = (new_row >= 0) & (new_row < GRID_SIZE) & (new_col >= 0) & (new_col < GRID_SIZE)
        moving = (actions >= 0) & (actions < 4) & inside
        target = np.where(moving, new_row * GRID_SIZE + new_col, before)
        old_code = grid[rows, target]
        kind = HOLDER_KIND[self.holding]
        new_code = np.where(moving, CELL_AFTER_ENTRY[old_code, kind], old_code)
        enters = moving & AGENT_ENTERS[old_code, kind]
        self.hunger[moving & ENTRY_FEEDS[old_code]] = 0.0
        grid[rows, target] = new_code
        self.agent = np.where(enters, target, before).astype(np.int16)

        here = grid[rows, self.agent]
        picks = (actions == PICKUP) & (self.holding == 0) & _IS_PICKUPABLE[here]
        drops = (actions == DROP) & (self.holding != 0) & (here == 0)
        picked = np.where(picks, here, 0)
        grid[rows, self.agent] = np.where(picks, 0, np.where(drops, self.holding, here))
        self.holding = np.where(picks, picked, np.where(drops, 0, self.holding)).astype(np.int8)
        self.steps += 1

        if self.keep_images:
            self._redraw(before, target)
        changes = np.zeros((self.num_worlds, NUM_TYPES + 1), dtype=np.int8)
        changed = old_code != new_code
        np.subtract.at(changes, (rows[changed], old_code[changed]), 1)
        np.add.at(changes, (rows[changed], new_code[changed]), 1)
        return changes[:, 1:]

    def _redraw(self, before: np.ndarray, target: np.ndarray) -> None:
        """Rewrite the two cells a step can touch (where the agent was, where it tried to go)."""
        cells = render.image_cells(self.images)
        for cell in (before, target):
            agent_here = (cell == self.agent).astype(np.intp)
            held = np.where(agent_here == 1, self.holding, 0)
            patch = render.PATCHES[self.grid[self._rows, cell], agent_here, held]
            cells[self._rows, cell // GRID_SIZE, :, cell % GRID_SIZE] = patch
        render.write_status(self.images, self.holding, self.hunger)


def pack_states(
    grid: np.ndarray, agent: np.ndarray, holding: np.ndarray, hunger: np.ndarray
) -> np.ndarray:
    packed = np.empty((grid.shape[0], PACKED_SIZE), dtype=np.uint8)
    packed[:, :NUM_CELLS] = grid
    packed[:, NUM_CELLS] = agent
    packed[:, NUM_CELLS + 1] = holding
    packed[:, NUM_CELLS + 2] = np.rint(np.clip(hunger, 0, 1) * 255)
    return packed


def unpack_states(packed: np.ndarray) -> dict[str, np.ndarray]:
    packed = np.asarray(packed, dtype=np.uint8).reshape(-1, PACKED_SIZE)
    return {
        "grid": packed[:, :NUM_CELLS].astype(np.int8),
        "agent": packed[:, NUM_CELLS].astype(np.int16),
        "holding": packed[:, NUM_CELLS + 1].astype(np.int8),
        "hunger": packed[:, NUM_CELLS + 2].astype(np.float32) / 255.0,
    }


def render_packed(packed: np.ndarray, observation: str = "image") -> np.ndarray:
    """Observations of packed states: (N, 33, 30, 3) images or (N, 11, 10, 9) one-hot planes."""
    state = unpack_states(packed)
    if observation == "image":
        return render.render_images(**state)
    if observation == "symbolic":
        return render.render_symbolic(**state)
    raise BenchError(f"unknown observation {observation!r}; allowed: image, symbolic")
