"""The composite expert (spec section 6): success per list length, determinism, replay through
the batched core, incidental events of the two styles, and the nominal-event bookkeeping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmark.craftworld import core, expert, rules
from benchmark.craftworld.core import CraftWorldBatch
from benchmark.craftworld.skills import OrderedSkillCheck, event_counts
from benchmark.data import stats
from benchmark.errors import BenchError

STYLES = ("reference", "clean")
# The reference expert's measured success rates (spec 6) and how many episodes we run per length.
REFERENCE_SUCCESS = {1: 0.99, 2: 0.98, 4: 0.94, 8: 0.78, 16: 0.30}
EPISODES = {1: 1000, 2: 1000, 4: 1000, 8: 500, 16: 500}


def success_lower_bound(rate: float, episodes: int) -> float:
    """The reference's rate minus three binomial standard errors at our episode count: an
    expert exactly as good as the reference passes with probability about 99.9 %, and the
    seeds are fixed, so the test is deterministic (1: 0.981, 2: 0.967, 4: 0.917, 8: 0.724,
    16: 0.239)."""
    return rate - 3 * math.sqrt(rate * (1 - rate) / episodes)


def random_tasks(seed: int, count: int, length: int) -> list[tuple[dict, list[int]]]:
    """``count`` (world, skill list) pairs: lists drawn with replacement, worlds with min_obj."""
    rng = np.random.default_rng(seed)
    lists = rng.integers(0, rules.NUM_SKILLS, size=(count, length))
    worlds = core.random_worlds(rng, count, np.stack([rules.required_counts(s) for s in lists]))
    return [({key: value[row] for key, value in worlds.items()}, [int(s) for s in lists[row]])
            for row in range(count)]


def stack_states(states: list[dict]) -> dict[str, np.ndarray]:
    return {key: np.stack([state[key] for state in states]) for key in states[0]}


def replay(states: list[dict], demos: list[expert.Demonstration],
           skill_lists: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Step every demonstration's actions through CraftWorldBatch: (events (M, 16), ordered
    skill success (M,))."""
    world = CraftWorldBatch(len(states), keep_images=False)
    world.load(stack_states(states))
    check = OrderedSkillCheck(skill_lists, world.counts())
    width = max(len(demo.actions) for demo in demos)
    actions = np.full((len(demos), width), -1, dtype=np.int16)
    for row, demo in enumerate(demos):
        actions[row, : len(demo.actions)] = demo.actions
    events = np.zeros((len(demos), 2 * rules.NUM_TYPES), dtype=np.int32)
    for step in range(width):
        events += event_counts(world.step(actions[:, step]))
        check.update(world.counts())
    return events, check.succeeded()


@pytest.mark.parametrize("style", STYLES)
def test_success_rate_at_least_the_reference(style: str) -> None:
    for length, episodes in EPISODES.items():
        (row,) = stats.expert_statistics(style, (length,), episodes, seed=11)
        bound = success_lower_bound(REFERENCE_SUCCESS[length], episodes)
        assert row["success_rate"] >= bound, (
            f"{style} expert at {length} skills: success {row['success_rate']:.3f} "
            f"< {bound:.3f} (reference {REFERENCE_SUCCESS[length]})")


@pytest.mark.parametrize("style", STYLES)
def test_same_seed_same_demonstration(style: str) -> None:
    for state, skills in random_tasks(1, 30, 4):
        first = expert.demonstrate(state, skills, style, seed=5)
        again = expert.demonstrate(state, skills, style, seed=5)
        assert first.actions == again.actions
        assert first.success == again.success
        np.testing.assert_array_equal(first.events, again.events)


def test_demonstrate_does_not_change_its_input() -> None:
    state, skills = random_tasks(2, 1, 4)[0]
    before = {key: np.copy(value) for key, value in state.items()}
    expert.demonstrate(state, skills, "reference", seed=0)
    for key, value in before.items():
        np.testing.assert_array_equal(state[key], value)


def test_reference_style_depends_on_the_seed() -> None:
    differ = 0
    for state, skills in random_tasks(3, 30, 4):
        differ += (expert.demonstrate(state, skills, "reference", seed=1).actions
                   != expert.demonstrate(state, skills, "reference", seed=2).actions)
    # The random end move and the shuffled BFS make most demonstrations differ.
    assert differ >= 20


@pytest.mark.parametrize("length", [1, 4, 8])
@pytest.mark.parametrize("style", STYLES)
def test_replay_reproduces_events_and_skills(style: str, length: int) -> None:
    tasks = random_tasks(4 + length, 150, length)
    states = [state for state, _ in tasks]
    lists = [skills for _, skills in tasks]
    demos = [expert.demonstrate(state, skills, style, seed=row)
             for row, (state, skills) in enumerate(tasks)]
    events, ordered = replay(states, demos, lists)
    for row, demo in enumerate(demos):
        np.testing.assert_array_equal(events[row], demo.events, err_msg=f"demonstration {row}")
        assert rules.EXIT not in demo.actions
        assert all(0 <= action < rules.NUM_ACTIONS for action in demo.actions)
    success = np.array([demo.success for demo in demos])
    assert success.mean() > 0.6
    if style == "clean":
        # The clean expert's count changes are its skills' own, so the strict ordered criterion
        # holds on every success. (A reference-style walk can make bread on its way to eat one,
        # so an EatBread's net bread change may be 0 there.)
        assert ordered[success].all(), np.nonzero(success & ~ordered)[0]
        # ...and a failed one stops before its list is done. (Not so for the reference style:
        # an incidental event can satisfy the next skill before its target turns out to be
        # unreachable.)
        assert not ordered[~success].any()


@pytest.mark.parametrize("style", STYLES)
def test_successful_demonstrations_contain_the_nominal_events(style: str) -> None:
    for row, (state, skills) in enumerate(random_tasks(5, 100, 3)):
        demo = expert.demonstrate(state, skills, style, seed=row)
        if demo.success:
            assert np.all(demo.events >= stats.nominal_events(skills)), (skills, demo.events)


def test_incidental_event_rates_of_the_styles() -> None:
    (clean,) = stats.expert_statistics("clean", (4,), 300, seed=12)
    (reference,) = stats.expert_statistics("reference", (4,), 300, seed=12)
    assert clean["incidental_rate"] < 0.05
    # The reference expert's 4-skill references: about 60-66 % carry incidental events (spec 6).
    assert 0.40 <= reference["incidental_rate"] <= 0.80


def test_unknown_style_is_a_bench_error() -> None:
    state, skills = random_tasks(6, 1, 1)[0]
    with pytest.raises(BenchError, match="unknown expert style 'fancy'"):
        expert.demonstrate(state, skills, "fancy")
    with pytest.raises(BenchError, match="fancy"):
        stats.expert_statistics("fancy", (1,), 2)


def test_nominal_events_of_each_skill() -> None:
    def kinds(*pairs: tuple[int, int]) -> np.ndarray:
        vector = np.zeros(16, dtype=np.int16)
        for code, sign in pairs:
            vector[2 * (code - 1) + (sign > 0)] += 1
        return vector

    tree, rock, sticks, house = rules.TREE, rules.ROCK, rules.STICKS, rules.HOUSE
    wheat, bread = rules.WHEAT, rules.BREAD
    expected = {
        "ChopTree": kinds((tree, -1), (sticks, 1)),
        "ChopRock": kinds((rock, -1)),
        "BuildHouse": kinds((sticks, -1), (house, 1)),
        "MakeBread": kinds((wheat, -1), (bread, 1)),
        "EatBread": kinds((bread, -1)),
    }
    for name, vector in expected.items():
        np.testing.assert_array_equal(stats.nominal_events([rules.skill_index(name)]), vector)
    both = stats.nominal_events([0, 0, 2])
    np.testing.assert_array_equal(both, 2 * expected["ChopTree"] + expected["BuildHouse"])
    np.testing.assert_array_equal(stats.nominal_events([]), np.zeros(16))
    padded = np.array([[0, 2, -1], [4, -1, -1]])
    np.testing.assert_array_equal(stats.nominal_events_rows(padded),
                                  [stats.nominal_events([0, 2]), stats.nominal_events([4])])


def test_has_incidental_events() -> None:
    chop = stats.nominal_events([0])
    assert not stats.has_incidental_events(chop, [0])
    assert not stats.has_incidental_events(np.zeros(16), [0])  # fewer events: not incidental
    extra = chop.copy()
    extra[2 * (rules.HOUSE - 1) + 1] += 1
    assert stats.has_incidental_events(extra, [0])
    assert not stats.has_incidental_events(extra, [0, 2])  # ChopTree, BuildHouse
    assert stats.has_incidental_events(2 * chop, [0])


def test_expert_statistics_rows_and_determinism() -> None:
    first = stats.expert_statistics("reference", (1, 4), 40, seed=3)
    again = stats.expert_statistics("reference", (1, 4), 40, seed=3)
    timing = ("demos_per_second", "seconds")
    strip = [{k: v for k, v in row.items() if k not in timing} for row in first]
    assert strip == [{k: v for k, v in row.items() if k not in timing} for row in again]
    assert [row["skills"] for row in first] == [1, 4]
    for row in first:
        assert row["episodes"] == 40
        assert 0 <= row["success_rate"] <= 1
        assert row["mean_frames"] > row["skills"]  # at least one move per skill, plus frame 0
        assert row["demos_per_second"] > 0
