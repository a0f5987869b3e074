"""Gymnasium faces of the navigation core: ``SkillBench/Navigation-v0`` and its VectorEnv.

Each episode is a world (a grid_size x grid_size grid) with a start and a target. By default a
reset draws a fresh procedural map; with ``map_file`` it draws a window of that real map. Reset
options ``{"free": (H, W) bool, "start": (r, c), "target": (r, c)}`` set the episode exactly.
The reward is 1 on reaching the target (which terminates); the episode is truncated at its
step cap, a multiple of the shortest path length with a floor.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

from benchmark.errors import BenchError
from benchmark.navigation.core import (
    NUM_ACTIONS,
    NavigationBatch,
    distance_fields,
    readable_picture,
    sample_tasks,
    step_cap,
)
from benchmark.navigation.grid import GridSettings, quantise, windows
from benchmark.navigation.maps import load_map
from benchmark.navigation.procedural import procedural_grid

ENV_VERSION = "v0"


@dataclass(frozen=True)
class WorldSource:
    """Where episodes' worlds come from: procedural maps, or windows of one real map."""

    grid_size: int = 24
    cell_size: float = 0.5
    map_file: str | None = None
    min_free: int = 20
    """a real map's window needs this many connected free cells"""

    def __post_init__(self) -> None:
        if self.grid_size < 4:
            raise BenchError(f"grid_size must be at least 4, got {self.grid_size}")

    def load_windows(self) -> list[np.ndarray]:
        grid = quantise(load_map(Path(self.map_file)), GridSettings(cell_size=self.cell_size))
        found = [w.free for w in windows(grid.free, self.grid_size, self.min_free)]
        if not found:
            raise BenchError(f"map {self.map_file} has no {self.grid_size} x {self.grid_size} "
                             f"window with {self.min_free} connected free cells")
        return found

    def draw(self, rng: np.random.Generator, count: int,
             real: list[np.ndarray] | None) -> np.ndarray:
        if real is not None:
            return np.stack([real[i] for i in rng.integers(0, len(real), size=count)])
        settings = GridSettings(cell_size=self.cell_size)
        return np.stack([procedural_grid(rng, self.grid_size, settings).free
                         for _ in range(count)])


def _check_render_mode(render_mode: str | None) -> None:
    if render_mode not in (None, "rgb_array"):
        raise BenchError(f"unknown render_mode {render_mode!r}; allowed: rgb_array")


def _observation_space(source: WorldSource, pixels_per_cell: int) -> gym.spaces.Box:
    side = source.grid_size * pixels_per_cell
    return gym.spaces.Box(0, 255, (side, side, 3), dtype=np.uint8)


class _Episodes:
    """The shared state of single and vector envs: B worlds, their caps and real windows."""

    def __init__(self, source: WorldSource, count: int, factor: float, floor: int) -> None:
        if factor <= 0 or floor < 1:
            raise BenchError(f"step cap needs factor > 0 and floor >= 1, got {factor}, {floor}")
        self.source, self.factor, self.floor = source, factor, floor
        self.real = source.load_windows() if source.map_file else None
        side = source.grid_size
        self.batch = NavigationBatch(np.ones((count, side, side), bool),
                                     np.zeros((count, 2), int), np.zeros((count, 2), int))
        self.caps = np.full(count, floor, dtype=np.int64)
        self.distance = np.zeros(count, dtype=np.int64)

    def reset(self, rng: np.random.Generator, rows: np.ndarray,
              options: dict[str, Any] | None = None) -> None:
        if options and "free" in options:
            free, start, target = _episode_from_options(options, self.source.grid_size)
            free = np.repeat(free[None], len(rows), axis=0)
            start = np.repeat(start[None], len(rows), axis=0)
            target = np.repeat(target[None], len(rows), axis=0)
            distance = distance_fields(free, target)[np.arange(len(rows)), start[:, 0],
                                                      start[:, 1]]
            if (distance < 0).any():
                raise BenchError("the target cannot be reached from the start")
        else:
            free = self.source.draw(rng, len(rows), self.real)
            start, target, distance = sample_tasks(free, rng)
        batch = self.batch
        batch.free[rows], batch.agent[rows], batch.target[rows] = free, start, target
        batch.steps[rows] = 0
        batch.reached[rows] = False
        self.distance[rows] = distance
        self.caps[rows] = step_cap(distance, self.factor, self.floor)


def _episode_from_options(options: dict[str, Any], size: int
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    free = np.asarray(options["free"], dtype=bool)
    if free.shape != (size, size):
        raise BenchError(f"options['free'] must be {size} x {size}, got {free.shape}")
    try:
        start = np.asarray(options["start"], dtype=np.int64).reshape(2)
        target = np.asarray(options["target"], dtype=np.int64).reshape(2)
    except (KeyError, ValueError):
        raise BenchError("options with 'free' need 'start' and 'target' cells (row, col)"
                         ) from None
    NavigationBatch(free[None], start, target)  # checks both cells are on free ground
    return free, start, target


class NavigationEnv(gym.Env):
    """One navigation episode at a time (a batch of one)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, grid_size: int = 24, cell_size: float = 0.5, map_file: str | None = None,
                 pixels_per_cell: int = 1, step_cap_factor: float = 3.0,
                 step_cap_floor: int = 20, render_mode: str | None = None) -> None:
        _check_render_mode(render_mode)
        self.render_mode = render_mode
        self.pixels_per_cell = pixels_per_cell
        source = WorldSource(grid_size, cell_size, map_file)
        self.observation_space = _observation_space(source, pixels_per_cell)
        self.action_space = gym.spaces.Discrete(NUM_ACTIONS)
        self.episodes = _Episodes(source, 1, step_cap_factor, step_cap_floor)
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.episodes.reset(self.np_random, np.array([0]), options)
        self._started = True
        return self._observe(), self._info()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("call reset() before step()")
        batch = self.episodes.batch
        reached = bool(batch.step(np.array([int(action)]))[0])
        truncated = not reached and bool(batch.steps[0] >= self.episodes.caps[0])
        return self._observe(), float(reached), reached, truncated, self._info()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        batch = self.episodes.batch
        return readable_picture(batch.free[0], batch.agent[0], batch.target[0])

    def _observe(self) -> np.ndarray:
        return self.episodes.batch.images(self.pixels_per_cell)[0]

    def _info(self) -> dict[str, Any]:
        return {"shortest_distance": int(self.episodes.distance[0]),
                "step_cap": int(self.episodes.caps[0]),
                "steps": int(self.episodes.batch.steps[0])}


class NavigationVectorEnv(VectorEnv):
    """B navigation episodes on the batched core (what ``gymnasium.make_vec`` builds), with
    next-step autoreset: an episode that ended is replaced by a fresh one on the next call."""

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(self, num_envs: int = 1, grid_size: int = 24, cell_size: float = 0.5,
                 map_file: str | None = None, pixels_per_cell: int = 1,
                 step_cap_factor: float = 3.0, step_cap_floor: int = 20,
                 render_mode: str | None = None) -> None:
        if num_envs < 1:
            raise BenchError(f"num_envs must be a positive integer, got {num_envs}")
        _check_render_mode(render_mode)
        self.num_envs, self.render_mode, self.pixels_per_cell = num_envs, render_mode, \
            pixels_per_cell
        source = WorldSource(grid_size, cell_size, map_file)
        self.single_observation_space = _observation_space(source, pixels_per_cell)
        self.single_action_space = gym.spaces.Discrete(NUM_ACTIONS)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space,
                                                              num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.episodes = _Episodes(source, num_envs, step_cap_factor, step_cap_floor)
        self._rng = np.random.default_rng()
        self._needs_reset = np.zeros(num_envs, dtype=bool)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.episodes.reset(self._rng, np.arange(self.num_envs), options)
        self._needs_reset[:] = False
        return self.episodes.batch.images(self.pixels_per_cell), {}

    def step(self, actions: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        resetting = np.nonzero(self._needs_reset)[0]
        actions = np.where(self._needs_reset, -1, np.asarray(actions, dtype=np.int64))
        batch = self.episodes.batch
        reached = batch.step(actions)
        if len(resetting):
            self.episodes.reset(self._rng, resetting)
        terminated = reached
        truncated = ~reached & (batch.steps >= self.episodes.caps)
        self._needs_reset = terminated | truncated
        return (batch.images(self.pixels_per_cell), reached.astype(np.float32), terminated,
                truncated, {"shortest_distance": self.episodes.distance.copy()})

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode != "rgb_array":
            return None
        batch = self.episodes.batch
        return tuple(readable_picture(f, a, t)
                     for f, a, t in zip(batch.free, batch.agent, batch.target, strict=True))


__all__ = ["ENV_VERSION", "NavigationEnv", "NavigationVectorEnv", "WorldSource"]
