"""Success criteria of spec section 8: event multiset inclusion and skills in order."""

from __future__ import annotations

import numpy as np
import pytest

from benchmark.craftworld import rules, skills
from benchmark.craftworld.core import CraftWorldBatch
from benchmark.craftworld.skills import EventInclusionCheck, OrderedSkillCheck

TYPE = {name: i for i, name in enumerate(rules.OBJECT_TYPES)}


def change(**deltas: int) -> np.ndarray:
    """One per-step count change vector (8,), e.g. change(tree=-1, sticks=1)."""
    out = np.zeros(8, dtype=np.int8)
    for name, value in deltas.items():
        out[TYPE[name]] = value
    return out


def events(*steps: np.ndarray) -> np.ndarray:
    """The (16,) event vector of a sequence of per-step changes (a reference trajectory)."""
    return skills.event_counts(np.stack(steps)).sum(axis=0)


def kind(name: str, sign: int) -> int:
    return 2 * TYPE[name] + (1 if sign > 0 else 0)


# --- events ------------------------------------------------------------------------------
def test_event_counts_layout() -> None:
    vector = skills.event_counts(change(tree=-1, sticks=1))
    assert vector.shape == (16,)
    expected = np.zeros(16, dtype=int)
    expected[kind("tree", -1)] = 1
    expected[kind("sticks", +1)] = 1
    np.testing.assert_array_equal(vector, expected)
    assert skills.event_name(kind("tree", -1)) == "tree -1"
    assert skills.event_name(kind("sticks", 1)) == "sticks +1"
    batch = skills.event_counts(np.stack([change(rock=-1), change(), change(house=1, sticks=-1)]))
    assert batch.shape == (3, 16)
    assert batch[0, kind("rock", -1)] == 1 and batch[0].sum() == 1
    assert not batch[1].any()
    assert batch[2, kind("house", 1)] == 1 and batch[2, kind("sticks", -1)] == 1


def test_inclusion_extra_events_allowed_and_order_free() -> None:
    required = events(change(tree=-1, sticks=1), change(bread=-1))[None]
    check = EventInclusionCheck(required)
    assert not check.succeeded()[0]
    assert not check.update(change(rock=-1)[None])[0]  # extra event
    assert not check.update(change(bread=-1)[None])[0]  # the reference's order is not needed
    assert not check.update(change()[None])[0]
    assert check.update(change(tree=-1, sticks=1)[None])[0]
    assert check.update(change(wheat=-1, bread=1)[None])[0]  # stays succeeded


def test_inclusion_sign_matters() -> None:
    check = EventInclusionCheck(events(change(bread=-1))[None])
    assert not check.update(change(bread=1, wheat=-1)[None])[0]
    assert check.update(change(bread=-1)[None])[0]


def test_inclusion_repeated_event_needs_distinct_matches() -> None:
    required = events(change(tree=-1, sticks=1), change(tree=-1, sticks=1))[None]
    assert required[0, kind("tree", -1)] == 2
    check = EventInclusionCheck(required)
    assert not check.update(change(tree=-1, sticks=1)[None])[0]
    assert not check.update(change(sticks=-1, house=1)[None])[0]
    assert not check.update(change(tree=-1)[None])[0]  # tree x2 but sticks only 1 left
    assert check.update(change(sticks=1, wheat=-1)[None])[0]


def test_inclusion_composed_references_summed() -> None:
    first = events(change(tree=-1, sticks=1))
    second = events(change(tree=-1, sticks=1), change(sticks=-1, house=1))
    check = EventInclusionCheck((first + second)[None])
    assert check.required[0, kind("tree", -1)] == 2
    assert check.required[0, kind("sticks", 1)] == 2
    # Satisfying either reference alone is not enough.
    for step in (change(tree=-1, sticks=1), change(sticks=-1, house=1)):
        assert not check.update(step[None])[0]
    assert check.update(change(tree=-1, sticks=1)[None])[0]


def test_inclusion_batched_and_empty() -> None:
    required = np.stack([events(change(rock=-1)), np.zeros(16, dtype=int),
                         events(change(rock=-1), change(rock=-1))])
    check = EventInclusionCheck(required)
    np.testing.assert_array_equal(check.succeeded(), [False, True, False])
    np.testing.assert_array_equal(
        check.update(np.stack([change(rock=-1)] * 3)), [True, True, False]
    )
    np.testing.assert_array_equal(
        check.update(np.stack([change(), change(), change(rock=-1)])), [True, True, True]
    )


def test_inclusion_on_a_real_world() -> None:
    """The reference's events, recorded from a hand-made world, are found in a rollout."""
    grid = np.zeros((2, 100), dtype=np.int8)
    for b in range(2):
        grid[b, 1] = rules.TREE
        grid[b, 2] = rules.WHEAT
        grid[b, 10] = rules.TREE
    state = {"grid": grid, "agent": np.array([0, 0], dtype=np.int16),
             "holding": np.array([rules.AXE] * 2, dtype=np.int8),
             "hunger": np.ones(2, dtype=np.float32)}
    reference = CraftWorldBatch(2)
    reference.load(state)
    recorded = [reference.step(np.array([1, 1]))]  # chop tree at (0,1)
    required = skills.event_counts(np.stack(recorded)).sum(axis=0)
    assert required[0, kind("tree", -1)] == 1 and required[0].sum() == 2
    rollout = CraftWorldBatch(2)
    rollout.load({**state, "holding": np.array([rules.AXE, 0], dtype=np.int8)})
    check = EventInclusionCheck(required)
    # World 0 chops the other tree (a distinct but equal event); world 1, empty-handed, is
    # blocked by both trees.
    np.testing.assert_array_equal(check.update(rollout.step(np.array([2, 2]))), [True, False])
    for actions in ([0, 4], [1, 1], [4, 5]):
        np.testing.assert_array_equal(check.update(rollout.step(np.array(actions))),
                                      [True, False])
    assert rollout.agent[1] == 0


# --- skills in order ---------------------------------------------------------------------
def counts(**values: int) -> np.ndarray:
    base = {"rock": 5, "hammer": 1, "tree": 5, "axe": 1, "bread": 2, "sticks": 3,
            "house": 1, "wheat": 4}
    base.update(values)
    return np.array([[base[name] for name in rules.OBJECT_TYPES]], dtype=np.int16)


def idx(*names: str) -> list[int]:
    return rules.parse_skills(list(names))


@pytest.mark.parametrize(
    "skill, before, after, satisfied",
    [
        ("ChopTree", counts(), counts(tree=4, sticks=4), True),
        ("ChopTree", counts(), counts(), False),
        ("ChopRock", counts(), counts(rock=4), True),
        ("ChopRock", counts(), counts(rock=6), False),
        ("BuildHouse", counts(), counts(house=2, sticks=2), True),
        ("BuildHouse", counts(), counts(sticks=2), False),
        ("MakeBread", counts(), counts(wheat=3, bread=3), True),
        ("MakeBread", counts(), counts(bread=3), False),
        ("EatBread", counts(), counts(bread=1), True),
        ("EatBread", counts(), counts(wheat=3, bread=3), False),
    ],
)
def test_skill_predicates(skill: str, before: np.ndarray, after: np.ndarray,
                          satisfied: bool) -> None:
    got = skills.skill_satisfied(np.array(idx(skill)), before, after)
    assert got.tolist() == [satisfied]


def test_ordered_chop_tree_then_build_house() -> None:
    check = OrderedSkillCheck([idx("ChopTree", "BuildHouse")], counts())
    # BuildHouse happens first: it does not count.
    assert not check.update(counts(house=2, sticks=2))[0]
    assert check.done[0] == 0
    # ChopTree now.
    assert not check.update(counts(house=2, sticks=3, tree=4))[0]
    assert check.done[0] == 1
    # The earlier house still does not count; nothing new happens.
    assert not check.update(counts(house=2, sticks=3, tree=4))[0]
    assert check.done[0] == 1
    # A house built after the chop completes the list.
    assert check.update(counts(house=3, sticks=2, tree=4))[0]
    assert check.done[0] == 2


def test_ordered_eat_bread_after_make_bread() -> None:
    check = OrderedSkillCheck([idx("MakeBread", "EatBread")], counts())
    assert not check.update(counts(bread=1))[0]  # eating first does nothing for the list
    assert check.done[0] == 0
    assert not check.update(counts(bread=2, wheat=3))[0]  # MakeBread
    assert check.done[0] == 1
    assert check.update(counts(bread=1, wheat=3))[0]  # EatBread after it
    assert check.done[0] == 2


def test_ordered_repeated_skill_needs_two_events() -> None:
    check = OrderedSkillCheck([idx("ChopTree", "ChopTree")], counts())
    assert not check.update(counts(tree=4, sticks=4))[0]
    assert check.done[0] == 1
    assert not check.update(counts(tree=4, sticks=4))[0]
    assert check.update(counts(tree=3, sticks=5))[0]


def test_ordered_batch_of_different_lengths() -> None:
    lists = [idx("EatBread"), [], idx("ChopRock", "EatBread", "ChopRock")]
    check = OrderedSkillCheck(lists, np.concatenate([counts()] * 3))
    np.testing.assert_array_equal(check.succeeded(), [False, True, False])
    sequence = [
        counts(bread=1),  # EatBread
        counts(bread=1, rock=4),  # ChopRock
        counts(bread=0, rock=4),  # EatBread
        counts(bread=0, rock=4),
        counts(bread=0, rock=3),  # ChopRock
    ]
    expected_done = [[1, 0, 0], [1, 0, 1], [1, 0, 2], [1, 0, 2], [1, 0, 3]]
    for step, (value, done) in enumerate(zip(sequence, expected_done, strict=True)):
        check.update(np.concatenate([value] * 3))
        np.testing.assert_array_equal(check.done, done, err_msg=f"step {step}")
    np.testing.assert_array_equal(check.succeeded(), [True, True, True])


def test_ordered_check_on_a_real_world() -> None:
    """ChopTree then BuildHouse, driven by CraftWorldBatch counts."""
    grid = np.zeros((1, 100), dtype=np.int8)
    grid[0, 1] = rules.TREE  # right of the agent
    grid[0, 10] = rules.STICKS  # below the agent
    grid[0, 11] = rules.HAMMER
    state = {"grid": grid, "agent": np.array([0], dtype=np.int16),
             "holding": np.array([rules.AXE], dtype=np.int8),
             "hunger": np.ones(1, dtype=np.float32)}
    world = CraftWorldBatch(1)
    world.load(state)
    check = OrderedSkillCheck([idx("ChopTree", "BuildHouse")], world.counts())
    world.step(np.array([1]))  # chop (0,1): sticks there
    assert not check.update(world.counts())[0] and check.done[0] == 1
    world.step(np.array([5]))  # drop fails (sticks here)
    world.step(np.array([2]))  # to (1,1), on the hammer
    assert world.holding[0] == rules.AXE
    world.step(np.array([3]))  # to (1,0), on the sticks
    world.step(np.array([5]))  # cannot drop on sticks
    world.step(np.array([0]))  # back to (0,0)
    world.step(np.array([5]))  # drop the axe at (0,0)
    world.step(np.array([2]))  # (1,0) sticks
    world.step(np.array([1]))  # (1,1) hammer
    world.step(np.array([4]))  # pick up the hammer
    assert world.holding[0] == rules.HAMMER
    assert not check.update(world.counts())[0]
    world.step(np.array([3]))  # onto the sticks at (1,0) with the hammer: a house
    assert world.grid[0, 10] == rules.HOUSE
    assert check.update(world.counts())[0]


def test_inclusion_counts_the_matched_events_and_names_the_missed():
    # Reference: tree -1 twice and sticks +1 (kinds 4 and 11); the rollout chops one tree and
    # breaks a rock (kind 0), an extra event that matches nothing.
    required = np.zeros((1, 16), dtype=np.int32)
    required[0, 4], required[0, 11] = 2, 1
    check = EventInclusionCheck(required)
    changes = np.zeros((1, 8), dtype=np.int16)
    changes[0, 2], changes[0, 0] = -1, -1  # tree -1, rock -1
    check.update(changes)
    assert check.matched().sum() == 1 and check.matched()[0, 4] == 1
    assert check.missed() == ["tree-1 sticks+1"]  # one of the two trees is matched
    assert not check.succeeded()[0]
