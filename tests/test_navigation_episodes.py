"""Navigation's one episode loop (benchmark.navigation.episodes), which the protocols, validation
during training and the rollout pictures all roll their episodes out with.

Real parts: procedural grids, tasks drawn as the protocols draw them, an untrained CPV agent
sampling its actions.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmark.agents import get_agent, make_config
from benchmark.navigation.core import sample_tasks, step_cap
from benchmark.navigation.data import NavDatasetConfig
from benchmark.navigation.episodes import acting_generator, navigation_rollout, roll_out
from benchmark.navigation.procedural import procedural_grids

pytestmark = pytest.mark.usefixtures("torch_one_thread")

EPISODES = 6


@pytest.fixture(scope="module")
def tasks():
    """(free, start, target, caps) of EPISODES procedural worlds, caps as the protocols' (a
    multiple of the shortest path with a floor)."""
    config = NavDatasetConfig()
    free = procedural_grids(7, EPISODES, config.grid_size, config.grid_settings)
    start, target, distance = sample_tasks(free, np.random.default_rng(7))
    return free, start, target, step_cap(distance, 3.0, 8)


def new_agent(free: np.ndarray):
    size = free.shape[1]
    agent = get_agent("cpv-full")(make_config("cpv-full", {}), (3, size, size), "cpu", 0)
    agent.eval_mode()
    return agent


def test_every_episode_ends_at_its_target_or_its_cap(tasks):
    free, start, target, caps = tasks
    done = roll_out(new_agent(free), free, start, target, caps, False,
                    acting_generator(new_agent(free), np.random.default_rng(1)), record=True)
    assert ((done.steps == caps) | done.reached).all()
    assert (done.steps <= caps).all() and (done.steps >= 1).all()
    cells = np.stack(done.cells, axis=1)  # (episodes, steps + 1, 2)
    assert (cells[:, 0] == start).all()
    for episode in range(EPISODES):
        last = cells[episode, done.steps[episode]]
        assert (last == target[episode]).all() == done.reached[episode]


def test_recording_the_cells_changes_no_outcome(tasks):
    """The pictures' episodes are the same episodes as the protocols' and validation's."""
    free, start, target, caps = tasks
    agent = new_agent(free)
    plain = navigation_rollout(agent, free, start, target, caps, False,
                               np.random.default_rng(3))
    pictured = navigation_rollout(agent, free, start, target, caps, False,
                                  np.random.default_rng(3), record=True)
    assert plain.cells == [] and len(pictured.cells) == pictured.steps.max() + 1
    assert (plain.reached == pictured.reached).all() and (plain.steps == pictured.steps).all()


def test_the_agents_move_one_cell_at_a_time(tasks):
    free, start, target, caps = tasks
    done = roll_out(new_agent(free), free, start, target, caps, True,
                    acting_generator(new_agent(free), np.random.default_rng(5)), record=True)
    moves = np.abs(np.diff(np.stack(done.cells, axis=1), axis=1)).sum(axis=2)
    assert (moves <= 1).all()  # a step, a blocked move, or an episode already over
    assert (moves.sum(axis=1) <= done.steps).all()


def test_the_acting_side_is_seeded_from_the_stream_in_the_protocols_order(tasks):
    """The action generator first, then the agent's own seed: the protocols' stored results
    depend on that order."""
    generator = acting_generator(new_agent(tasks[0]), np.random.default_rng(11))
    first = int(np.random.default_rng(11).integers(2**31))
    assert generator.initial_seed() == first
