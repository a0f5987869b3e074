"""Map to move: what a robot needs from a trained navigation run, without ROS.

Given a map_server map, the robot's pose and a goal in metres, and a trained agent (an MLflow run
of the nav suite, or a checkpoint file), ``plan`` rasterises the map the way training saw it
(quantised cells, a grid_size x grid_size window, occupancy / agent / target channels), asks the
policy for its next move and rolls the policy on in the grid to give its planned cell path. When
the goal lies farther than one window, the window's target is a waypoint: the farthest cell of
the BFS shortest path that still fits in the window with the robot. A pose that falls in an
obstacle or unknown space (a robot's localisation is never cell-exact) moves to the nearest free
cell from which the goal can be reached, and the plan says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage

from benchmark import schema
from benchmark.agents import Agent, get_agent, make_config, read_checkpoint, restore_checkpoint
from benchmark.errors import BenchError
from benchmark.evaluation import choose
from benchmark.navigation.core import (
    ACTION_NAMES,
    NUM_ACTIONS,
    NavigationBatch,
    expert_paths,
    step_cap,
)
from benchmark.navigation.data import FrameRenderer
from benchmark.navigation.grid import FOUR_NEIGHBOURS, GridSettings, NavGrid, crop, quantise
from benchmark.navigation.maps import load_map
from benchmark.storage import scratch_directory


@dataclass(frozen=True)
class Policy:
    agent: Agent
    cell_size: float
    """metres per cell of the data the agent was trained on"""

    @property
    def grid_size(self) -> int:
        return self.agent.observation_shape[1]


@dataclass(frozen=True)
class Plan:
    move: int
    """the next action: 0 up (+y on an unrotated map), 1 right (+x), 2 down, 3 left; -1 when
    the robot already stands on the goal's cell"""
    move_name: str
    path: list[tuple[int, int]]
    """the policy's planned cells (map grid rows and columns), from the robot's cell on"""
    path_metres: list[tuple[float, float]]
    """the same cells' centres in world metres"""
    reached: bool
    """whether the planned path ends on the window's target within the step cap"""
    shortest_path: list[tuple[int, int]]
    """BFS shortest path to the goal (the expert's), for comparison"""
    robot_cell: tuple[int, int]
    goal_cell: tuple[int, int]
    target_cell: tuple[int, int]
    """the goal, or the waypoint on the way to it when the goal is beyond the window"""
    window: tuple[int, int] = field(default=(0, 0))
    """(top, left) of the window in the map grid"""
    grid: NavGrid | None = field(default=None, repr=False, compare=False)
    """the map quantised at the policy's cell size: the grid the cells above index"""
    moved_pose: tuple[float, float] | None = None
    """where the pose was moved to (the nearest free cell's centre) when it lay in an
    obstacle or unknown space; None when it stood on a free cell"""


def load_policy(checkpoint: str | Path, cell_size: float = 0.5) -> Policy:
    """A trained agent from a checkpoint file (``checkpoint.pt`` of a run)."""
    path = Path(checkpoint)
    state = read_checkpoint(path)
    name, config, shape = state["agent"], dict(state["config"]), tuple(state["observation_shape"])
    if shape[0] != 3 or shape[1] != shape[2]:  # 3 sizes: read_checkpoint checked
        raise BenchError(f"checkpoint {path} is not a navigation agent (observations {shape})")
    agent = get_agent(name)(make_config(name, config), shape, "cpu")
    restore_checkpoint(agent, state, path)
    return Policy(agent, cell_size)


def load_run(run_id: str, tracking_uri: str | None = None) -> Policy:
    """A trained agent from a nav-suite run in MLflow (its checkpoint.pt artifact)."""
    from mlflow.exceptions import MlflowException

    from benchmark.tracking import open_existing_store
    from benchmark.tracking.store import quiet_downloads

    tracker = open_existing_store(tracking_uri)
    run = tracker.get_run(run_id)
    if run.data.tags.get("environment") != "navigation":
        raise BenchError(f"run {run_id} is not a navigation run")
    cell_size = schema.flag(f"run {run_id}: param data.cell_size",
                            run.data.params.get("data.cell_size", "0.5"), schema.CellSize)
    with scratch_directory() as scratch, quiet_downloads():  # stderr stays for errors
        try:
            path = tracker.download_artifact(run_id, "checkpoint.pt", scratch)
        except (MlflowException, OSError):
            raise BenchError(f"run {run_id} has no checkpoint.pt artifact") from None
        return load_policy(path, cell_size)


def _inside(grid: NavGrid, what: str, x: float, y: float) -> tuple[int, int]:
    row, col = grid.world_to_cell(x, y)
    if not (0 <= row < grid.shape[0] and 0 <= col < grid.shape[1]):
        raise BenchError(f"{what} ({x:g}, {y:g}) m is outside the map")
    return row, col


def nearest_free(free: np.ndarray, cell: tuple[int, int]) -> tuple[int, int]:
    """The free cell nearest to ``cell`` (Euclidean distance in cells; ties: the first in
    row-major order, as the distance transform picks it)."""
    _, (rows, cols) = ndimage.distance_transform_edt(~free, return_indices=True)
    return int(rows[cell]), int(cols[cell])


def _goal_cell(grid: NavGrid, goal: tuple[float, float]) -> tuple[int, int]:
    x, y = float(goal[0]), float(goal[1])
    cell = _inside(grid, "goal", x, y)
    if not grid.free[cell]:
        near = grid.cell_to_world(*nearest_free(grid.free, cell))
        raise BenchError(f"goal ({x:g}, {y:g}) m lies in an obstacle or unknown space "
                         f"(cell {cell[0]}, {cell[1]}); the nearest free cell is at "
                         f"--goal={near[0]:.2f},{near[1]:.2f}")
    return cell


def _robot_cell(grid: NavGrid, pose: tuple[float, ...], region: np.ndarray
                ) -> tuple[tuple[int, int], tuple[float, float] | None]:
    """The robot's cell, moved to the nearest cell of the goal's free region when the pose
    lies off it in an obstacle or unknown space; and where it moved (None: it did not)."""
    x, y = float(pose[0]), float(pose[1])
    cell = _inside(grid, "pose", x, y)
    if grid.free[cell]:
        return cell, None
    moved = nearest_free(region, cell)
    return moved, grid.cell_to_world(*moved)


def _waypoint(path: np.ndarray, size: int) -> int:
    """Index of the last cell of ``path`` such that the path up to it fits in a window of
    ``size`` with a one-cell margin."""
    low = np.minimum.accumulate(path, axis=0)
    high = np.maximum.accumulate(path, axis=0)
    fits = ((high - low) <= size - 3).all(axis=1)
    return int(np.nonzero(fits)[0][-1])


@torch.no_grad()
def plan(map_file: str | Path, pose: tuple[float, ...], goal: tuple[float, float],
         policy: Policy, greedy: bool = True, step_cap_factor: float = 3.0,
         step_cap_floor: int = 20) -> Plan:
    """The policy's next move and planned path from ``pose`` (x, y[, yaw]) to ``goal`` (x, y)."""
    grid = quantise(load_map(map_file), GridSettings(cell_size=policy.cell_size,
                                                     largest_region=False))
    goal_cell = _goal_cell(grid, goal)
    labels, _ = ndimage.label(grid.free, structure=FOUR_NEIGHBOURS)
    region = labels == labels[goal_cell]
    robot, moved_pose = _robot_cell(grid, pose, region)
    if not region[robot]:
        raise BenchError(f"goal ({goal[0]:g}, {goal[1]:g}) m cannot be reached from the pose: "
                         "no free path joins them")
    rng = np.random.default_rng(0)
    _, cells = expert_paths(region[None], np.array([robot]), np.array([goal_cell]), rng)
    shortest = cells[0]
    size = policy.grid_size
    target = tuple(int(v) for v in shortest[_waypoint(shortest, size)])
    centre = (np.array(robot) + np.array(target)) // 2
    top, left = int(centre[0] - size // 2), int(centre[1] - size // 2)
    window = crop(region, top, left, size)
    local_robot = np.array([robot[0] - top, robot[1] - left])
    local_target = np.array([target[0] - top, target[1] - left])
    moves, visited, reached = _roll_out(policy.agent, window, local_robot, local_target,
                                        greedy, step_cap_factor, step_cap_floor, rng)
    path = [(int(r) + top, int(c) + left) for r, c in visited]
    move = moves[0] if moves else -1
    return Plan(move=move, move_name=ACTION_NAMES[move] if moves else "arrived", path=path,
                path_metres=[grid.cell_to_world(r, c) for r, c in path], reached=reached,
                shortest_path=[(int(r), int(c)) for r, c in shortest], robot_cell=robot,
                goal_cell=goal_cell, target_cell=target, window=(top, left), grid=grid,
                moved_pose=moved_pose)


def _roll_out(agent: Agent, window: np.ndarray, start: np.ndarray, target: np.ndarray,
              greedy: bool, factor: float, floor: int, rng: np.random.Generator
              ) -> tuple[list[int], list[np.ndarray], bool]:
    """(moves, cells visited, reached): the policy in the window, from start until the target
    or the step cap."""
    free = window[None]
    _, cells = expert_paths(free, start[None], target[None], rng)
    cap = int(step_cap(len(cells[0]) - 1, factor, floor))
    render = FrameRenderer(free, agent.device)
    world = np.zeros(1, dtype=np.int64)
    task = agent.encode_task(render(world, start[None], target[None]),
                             render(world, target[None], target[None]))
    first = render(world, start[None], target[None])
    batch = NavigationBatch(free, start, target)
    generator = torch.Generator().manual_seed(0)
    visited, moves = [batch.agent[0].copy()], []
    while not batch.reached[0] and batch.steps[0] < cap:
        logits = agent.action_logits(task, first, render(world, batch.agent, target[None]))
        action = int(choose(logits[:, :NUM_ACTIONS], greedy, generator)[0])
        moves.append(action)
        batch.step(np.array([action]))
        visited.append(batch.agent[0].copy())
    return moves, visited, bool(batch.reached[0])


__all__ = ["Plan", "Policy", "load_policy", "load_run", "nearest_free", "plan"]
