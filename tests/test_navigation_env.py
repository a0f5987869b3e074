"""SkillBench/Navigation-v0: registration, checks, moves, the BFS expert, seeds, the vector env."""

from __future__ import annotations

import warnings
from collections import deque

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import benchmark  # noqa: F401 (registers the ids)
from benchmark.errors import BenchError
from benchmark.navigation.core import (
    MOVES,
    NavigationBatch,
    distance_fields,
    expert_paths,
    sample_tasks,
)
from benchmark.navigation.env import NavigationEnv
from benchmark.navigation.grid import GridSettings, quantise, windows
from benchmark.navigation.maps import load_map
from benchmark.navigation.procedural import procedural_grids
from tests.test_navigation_maps import MAPS, needs_maps

NAVIGATION = sorted(
    env_id for env_id, spec in gym.registry.items()
    if isinstance(spec.entry_point, str) and spec.entry_point.startswith("benchmark.navigation.")
)


def test_the_navigation_id_is_registered() -> None:
    assert NAVIGATION == ["SkillBench/Navigation-v0"]
    assert gym.registry["SkillBench/Navigation-v0"].vector_entry_point is not None


@pytest.mark.parametrize("env_id", NAVIGATION)
def test_check_env(env_id: str) -> None:
    env = gym.make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert not [w for w in caught if "gymnasium" in str(w.filename)]
    assert env.action_space == gym.spaces.Discrete(4)
    env.close()


@pytest.mark.parametrize("env_id", NAVIGATION)
def test_observation_channels_and_picture(env_id: str) -> None:
    env = gym.make(env_id, render_mode="rgb_array")
    observation, info = env.reset(seed=5)
    assert observation.shape == (24, 24, 3) and observation.dtype == np.uint8
    assert (observation[..., 1] == 255).sum() == 1 and (observation[..., 2] == 255).sum() == 1
    agent = np.argwhere(observation[..., 1])[0]
    assert observation[agent[0], agent[1], 0] == 0  # the agent stands on free ground
    assert info["step_cap"] == max(20, 3 * info["shortest_distance"])
    picture = env.render()
    assert picture.shape == (24 * 12, 24 * 12, 3) and len(np.unique(picture.reshape(-1, 3),
                                                                     axis=0)) >= 4


def _bfs(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> int:
    """A plain queue BFS to check the vectorised one against."""
    seen = {start: 0}
    queue = deque([start])
    while queue:
        cell = queue.popleft()
        if cell == goal:
            return seen[cell]
        for dr, dc in MOVES:
            nxt = (cell[0] + dr, cell[1] + dc)
            if (0 <= nxt[0] < free.shape[0] and 0 <= nxt[1] < free.shape[1] and free[nxt]
                    and nxt not in seen):
                seen[nxt] = seen[cell] + 1
                queue.append(nxt)
    return -1


def test_expert_paths_are_shortest_and_valid() -> None:
    free = procedural_grids(1, 16, 24, GridSettings())
    rng = np.random.default_rng(0)
    start, target, distance = sample_tasks(free, rng)
    actions, cells = expert_paths(free, start, target, rng)
    for i in range(len(free)):
        assert len(actions[i]) == distance[i] == _bfs(free[i], tuple(start[i]), tuple(target[i]))
        batch = NavigationBatch(free[i:i + 1], start[i], target[i])
        for step, action in enumerate(actions[i]):
            batch.step(np.array([action]))
            assert (batch.agent[0] == cells[i][step + 1]).all()
        assert batch.reached[0]


def test_expert_and_tasks_repeat_under_a_seed() -> None:
    free = procedural_grids(2, 8, 24, GridSettings())

    def run(seed: int):
        rng = np.random.default_rng(seed)
        start, target, _ = sample_tasks(free, rng)
        return start, target, expert_paths(free, start, target, rng)[0]

    first, again, other = run(7), run(7), run(8)
    assert all(np.array_equal(a, b) for a, b in zip(first[0:2], again[0:2], strict=True))
    assert all(np.array_equal(a, b) for a, b in zip(first[2], again[2], strict=True))
    assert not np.array_equal(first[0], other[0])


def test_blocked_moves_are_no_ops() -> None:
    free = np.zeros((1, 3, 3), dtype=bool)
    free[0, 1, :] = True  # a corridor along the middle row
    batch = NavigationBatch(free, (1, 0), (1, 2))
    for action in (0, 2, 3):  # up and down are walls, left is the edge
        batch.step(np.array([action]))
        assert batch.agent[0].tolist() == [1, 0]
    batch.step(np.array([1]))
    reached = batch.step(np.array([1]))
    assert reached[0] and batch.steps[0] == 5


@needs_maps
def test_quantised_real_maps_keep_targets_reachable() -> None:
    rng = np.random.default_rng(0)
    for path in sorted(MAPS.glob("*.yaml")):
        grid = quantise(load_map(path))
        found = windows(grid.free, 24, 20) or []
        if not found:  # a map smaller than its window: the whole grid is one world
            continue
        free = np.stack([w.free for w in found])
        start, target, distance = sample_tasks(free, rng)
        assert (distance >= 1).all(), path.name
        actions, _ = expert_paths(free, start, target, rng)
        assert [len(a) for a in actions] == distance.tolist()
        # and over the whole quantised map, not only inside windows
        whole = grid.free[None]
        start, target, distance = sample_tasks(whole, rng)
        assert distance[0] == distance_fields(whole, start)[0][tuple(target[0])] >= 1


def test_env_repeats_under_a_seed_and_options_set_the_episode() -> None:
    env = gym.make("SkillBench/Navigation-v0")
    first, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    assert np.array_equal(first, again)
    free = np.ones((24, 24), dtype=bool)
    observation, info = env.reset(options={"free": free, "start": (0, 0), "target": (0, 2)})
    assert info["shortest_distance"] == 2 and observation[0, 0, 1] == 255
    _, reward, terminated, truncated, _ = env.step(1)
    assert (reward, terminated, truncated) == (0.0, False, False)
    _, reward, terminated, _, _ = env.step(1)
    assert reward == 1.0 and terminated
    with pytest.raises(BenchError, match="blocked"):
        env.reset(options={"free": ~free, "start": (0, 0), "target": (0, 2)})


def test_truncation_at_the_step_cap() -> None:
    env = gym.make("SkillBench/Navigation-v0", step_cap_floor=5, step_cap_factor=1.0)
    free = np.ones((24, 24), dtype=bool)
    env.reset(options={"free": free, "start": (5, 5), "target": (5, 7)})
    for step in range(5):
        _, _, terminated, truncated, _ = env.step(0 if step % 2 == 0 else 2)  # up and down
    assert truncated and not terminated


def test_vector_env_matches_and_autoresets() -> None:
    vector = gym.make_vec("SkillBench/Navigation-v0", num_envs=6, step_cap_floor=3,
                          step_cap_factor=0.1)
    observations, _ = vector.reset(seed=11)
    assert observations.shape == (6, 24, 24, 3)
    again, _ = vector.reset(seed=11)
    assert np.array_equal(observations, again)
    free = np.ones((24, 24), dtype=bool)
    vector.reset(options={"free": free, "start": (20, 0), "target": (20, 23)})
    for _ in range(3):  # up, up, up: never there, truncated at the cap of 3
        _, _, terminated, truncated, _ = vector.step(np.zeros(6, dtype=np.int64))
    assert truncated.all() and not terminated.any()
    _, rewards, terminated, truncated, _ = vector.step(np.zeros(6, dtype=np.int64))
    assert not (terminated | truncated).any() and (rewards == 0).all()


def test_bad_arguments_are_bench_errors() -> None:
    with pytest.raises(BenchError, match="render_mode"):
        NavigationEnv(render_mode="human")  # gym.make would wrap it in HumanRendering
    with pytest.raises(BenchError, match="grid_size"):
        gym.make("SkillBench/Navigation-v0", grid_size=2)
    with pytest.raises(BenchError, match="num_envs"):
        gym.make_vec("SkillBench/Navigation-v0", num_envs=0)
