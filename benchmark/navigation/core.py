"""The batched navigation core: B grids, agents and targets as numpy arrays that step together,
the BFS shortest-path expert, task sampling and the observation image.

Actions are Discrete(4): up, right, down, left (rows grow downwards). A move into a blocked cell
or off the grid leaves the agent where it is.
"""

from __future__ import annotations

import numpy as np

from benchmark.errors import BenchError

ACTION_NAMES = ("up", "right", "down", "left")
NUM_ACTIONS = len(ACTION_NAMES)
MOVES = np.array([[-1, 0], [0, 1], [1, 0], [0, -1]], dtype=np.int64)
UNREACHABLE = -1
# Observation channels: occupancy (255 = blocked), the agent, the target.
CHANNELS = ("occupancy", "agent", "target")


def _shift(array: np.ndarray, move: np.ndarray, fill) -> np.ndarray:
    """out[:, r, c] = array[:, r + dr, c + dc] (``fill`` beyond the edge)."""
    out = np.full_like(array, fill)
    dr, dc = int(move[0]), int(move[1])
    rows, cols = array.shape[1:]
    src_r, dst_r = slice(max(dr, 0), rows + min(dr, 0)), slice(max(-dr, 0), rows + min(-dr, 0))
    src_c, dst_c = slice(max(dc, 0), cols + min(dc, 0)), slice(max(-dc, 0), cols + min(-dc, 0))
    out[:, dst_r, dst_c] = array[:, src_r, src_c]
    return out


def distance_fields(free: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """BFS step distances (B, H, W) from each grid's source cell over its free cells
    (UNREACHABLE where no path leads); all grids expand one wavefront per iteration."""
    count = free.shape[0]
    distance = np.full(free.shape, UNREACHABLE, dtype=np.int32)
    rows = np.arange(count)
    frontier = np.zeros(free.shape, dtype=bool)
    frontier[rows, sources[:, 0], sources[:, 1]] = True
    frontier &= free
    step = 0
    while frontier.any():
        distance[frontier] = step
        grown = np.zeros_like(frontier)
        for move in MOVES:
            grown |= _shift(frontier, move, False)
        frontier = grown & free & (distance == UNREACHABLE)
        step += 1
    return distance


def random_cells(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One uniformly drawn True cell (B, 2) of each (H, W) mask; BenchError if one is empty."""
    flat = mask.reshape(mask.shape[0], -1)
    if not flat.any(axis=1).all():
        raise BenchError("a grid has no cell to place the agent or the target on")
    scores = np.where(flat, rng.random(flat.shape), -1.0)
    index = scores.argmax(axis=1)
    return np.stack(np.divmod(index, mask.shape[2]), axis=1).astype(np.int64)


def sample_tasks(free: np.ndarray, rng: np.random.Generator, min_distance: int = 1
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(start, target, shortest distance) per grid: a uniform free start, then a uniform target
    among the free cells at least ``min_distance`` steps away."""
    start = random_cells(free, rng)
    distance = distance_fields(free, start)
    target = random_cells(distance >= min_distance, rng)
    return start, target, distance[np.arange(len(free)), target[:, 0], target[:, 1]]


def expert_paths(free: np.ndarray, start: np.ndarray, target: np.ndarray,
                 rng: np.random.Generator) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Shortest paths by BFS: per grid, the actions (L,) and the cells visited (L + 1, 2).

    Among equally short moves the expert draws one from ``rng`` (so paths vary, yet repeat
    under a seed). BenchError when a target is unreachable."""
    count = len(free)
    distance = distance_fields(free, target)
    rows = np.arange(count)
    remaining = distance[rows, start[:, 0], start[:, 1]]
    if (remaining == UNREACHABLE).any():
        raise BenchError("a target cannot be reached from its start")
    position = start.copy()
    steps = int(remaining.max())
    actions = np.full((count, steps), -1, dtype=np.int64)
    cells = np.zeros((count, steps + 1, 2), dtype=np.int64)
    cells[:, 0] = position
    height, width = free.shape[1:]
    for step in range(steps):
        moving = remaining > 0
        candidates = position[:, None, :] + MOVES[None, :, :]
        inside = ((candidates >= 0) & (candidates < (height, width))).all(axis=2)
        clipped = np.clip(candidates, 0, (height - 1, width - 1))
        neighbour = distance[rows[:, None], clipped[..., 0], clipped[..., 1]]
        good = inside & (neighbour == (remaining - 1)[:, None])
        scores = np.where(good, rng.random(good.shape), -1.0)
        choice = scores.argmax(axis=1)
        actions[moving, step] = choice[moving]
        position = np.where(moving[:, None], position + MOVES[choice], position)
        remaining = np.where(moving, remaining - 1, remaining)
        cells[:, step + 1] = position
    lengths = distance[rows, start[:, 0], start[:, 1]]
    return ([actions[i, :lengths[i]] for i in range(count)],
            [cells[i, :lengths[i] + 1] for i in range(count)])


def step_cap(distance: np.ndarray | int, factor: float, floor: int) -> np.ndarray:
    """The episode's step limit: a multiple of its shortest path, at least ``floor``."""
    return np.maximum(floor, np.ceil(factor * np.asarray(distance))).astype(np.int64)


def render_images(free: np.ndarray, agent: np.ndarray, target: np.ndarray,
                  pixels_per_cell: int = 1) -> np.ndarray:
    """Observation images (B, H, W, 3) uint8: occupancy, agent and target channels (0 / 255)."""
    count, height, width = free.shape
    image = np.zeros((count, height, width, 3), dtype=np.uint8)
    image[..., 0] = np.where(free, 0, 255)
    rows = np.arange(count)
    image[rows, agent[:, 0], agent[:, 1], 1] = 255
    image[rows, target[:, 0], target[:, 1], 2] = 255
    if pixels_per_cell > 1:
        image = image.repeat(pixels_per_cell, axis=1).repeat(pixels_per_cell, axis=2)
    return image


READABLE_COLOURS = {"free": (245, 245, 240), "blocked": (40, 40, 48),
                    "agent": (30, 110, 230), "target": (225, 40, 40)}


def readable_picture(free: np.ndarray, agent: np.ndarray, target: np.ndarray,
                     scale: int = 12, path: np.ndarray | None = None) -> np.ndarray:
    """An RGB picture (H * scale, W * scale, 3) of one grid for people: light free space, dark
    blocked cells, the target as a red square, the agent as a blue one (and an optional path)."""
    picture = np.where(free[..., None], READABLE_COLOURS["free"],
                       READABLE_COLOURS["blocked"]).astype(np.uint8)
    if path is not None:
        picture[path[:, 0], path[:, 1]] = (150, 200, 255)
    picture[target[0], target[1]] = READABLE_COLOURS["target"]
    picture[agent[0], agent[1]] = READABLE_COLOURS["agent"]
    picture = picture.repeat(scale, axis=0).repeat(scale, axis=1)
    if scale >= 4:  # thin grid lines make the cells countable
        picture[::scale, :] = (picture[::scale, :] * 0.85).astype(np.uint8)
        picture[:, ::scale] = (picture[:, ::scale] * 0.85).astype(np.uint8)
    return picture


class NavigationBatch:
    """B navigation episodes stepping together; ``reached`` stays True once a target is hit."""

    def __init__(self, free: np.ndarray, agent: np.ndarray, target: np.ndarray) -> None:
        free = np.asarray(free, dtype=bool)
        if free.ndim != 3:
            raise BenchError(f"free must be (B, H, W), got shape {free.shape}")
        self.free = free
        self.agent = np.array(agent, dtype=np.int64).reshape(len(free), 2)
        self.target = np.array(target, dtype=np.int64).reshape(len(free), 2)
        for name, cells in (("start", self.agent), ("target", self.target)):
            inside = ((cells >= 0) & (cells < free.shape[1:])).all(axis=1)
            if not inside.all() or not free[np.arange(len(free)), cells[:, 0], cells[:, 1]].all():
                raise BenchError(f"a {name} cell is off the grid or blocked")
        self.steps = np.zeros(len(free), dtype=np.int64)
        self.reached = (self.agent == self.target).all(axis=1)

    def __len__(self) -> int:
        return len(self.free)

    def step(self, actions: np.ndarray) -> np.ndarray:
        """Apply one action per episode (-1: none); returns which episodes reached their target
        on this step."""
        actions = np.asarray(actions, dtype=np.int64)
        acting = actions >= 0
        if (actions >= NUM_ACTIONS).any():
            raise BenchError(f"actions must be in 0..{NUM_ACTIONS - 1} (or -1 for none)")
        wanted = self.agent + MOVES[np.where(acting, actions, 0)] * acting[:, None]
        inside = ((wanted >= 0) & (wanted < self.free.shape[1:])).all(axis=1)
        clipped = np.clip(wanted, 0, np.array(self.free.shape[1:]) - 1)
        open_cell = self.free[np.arange(len(self)), clipped[:, 0], clipped[:, 1]]
        self.agent = np.where((inside & open_cell)[:, None], wanted, self.agent)
        self.steps += acting
        now = (self.agent == self.target).all(axis=1) & acting & ~self.reached
        self.reached |= now
        return now

    def images(self, pixels_per_cell: int = 1) -> np.ndarray:
        return render_images(self.free, self.agent, self.target, pixels_per_cell)


__all__ = ["ACTION_NAMES", "CHANNELS", "MOVES", "NUM_ACTIONS", "NavigationBatch",
           "distance_fields", "expert_paths", "random_cells", "readable_picture",
           "render_images", "sample_tasks", "step_cap"]
