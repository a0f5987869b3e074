"""CraftWorld's rules (spec sections 1-3): transitions, pickup and drop, min_obj and the reset."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from benchmark.craftworld import core, render, rules
from benchmark.craftworld.core import CraftWorldBatch
from benchmark.craftworld.rules import (
    AXE,
    BREAD,
    EMPTY,
    HAMMER,
    HOUSE,
    ROCK,
    STICKS,
    TREE,
    WHEAT,
)
from benchmark.errors import BenchError

UP, RIGHT, DOWN, LEFT, PICKUP, DROP, EXIT = range(7)
DELTAS = {UP: (-1, 0), RIGHT: (0, 1), DOWN: (1, 0), LEFT: (0, -1)}
CODE_NAMES = {
    EMPTY: "empty", ROCK: "rock", HAMMER: "hammer", TREE: "tree", AXE: "axe",
    BREAD: "bread", STICKS: "sticks", HOUSE: "house", WHEAT: "wheat",
}
HOLDERS = {"nothing": EMPTY, "axe": AXE, "hammer": HAMMER, "sticks": STICKS}


def cell(row: int, col: int) -> int:
    return row * 10 + col


def world(
    objects: list[dict[int, int]],
    agents: list[int],
    holding: list[int] | None = None,
    hunger: list[float] | None = None,
) -> CraftWorldBatch:
    """A batch of hand-made worlds: objects[b] maps cell index -> code."""
    batch = len(objects)
    grid = np.zeros((batch, 100), dtype=np.int8)
    for b, placed in enumerate(objects):
        for where, code in placed.items():
            grid[b, where] = code
    state = {
        "grid": grid,
        "agent": np.array(agents, dtype=np.int16),
        "holding": np.array(holding if holding is not None else [0] * batch, dtype=np.int8),
        "hunger": np.array(hunger if hunger is not None else [1.0] * batch, dtype=np.float32),
    }
    batch_world = CraftWorldBatch(batch)
    batch_world.load(state)
    return batch_world


def expected_entry(code: int, held: int) -> tuple[int, bool, bool]:
    """Spec section 3, written out: (cell code after, agent enters, hunger set to 0)."""
    if code == TREE:
        return (STICKS, True, False) if held == AXE else (TREE, False, False)
    if code == ROCK:
        return (EMPTY, True, False) if held == HAMMER else (ROCK, False, False)
    if code == BREAD:
        return EMPTY, True, True
    if code == HOUSE:
        return HOUSE, True, True
    if code == STICKS:
        return (HOUSE, True, False) if held == HAMMER else (STICKS, True, False)
    if code == WHEAT:
        return (BREAD, True, False) if held == AXE else (WHEAT, True, False)
    return code, True, False


def expected_changes(before: int, after: int) -> np.ndarray:
    changes = np.zeros(8, dtype=np.int64)
    if before != after:
        if before:
            changes[before - 1] -= 1
        if after:
            changes[after - 1] += 1
    return changes


# --- section 3: the transition table, every row, every holder, every direction -------------
@pytest.mark.parametrize("holder", list(HOLDERS), ids=list(HOLDERS))
@pytest.mark.parametrize("code", list(CODE_NAMES), ids=list(CODE_NAMES.values()))
def test_move_into_cell_follows_transition_table(code: int, holder: str) -> None:
    held = HOLDERS[holder]
    start = cell(5, 5)
    # One world per direction, the object in the neighbouring cell of that direction.
    directions = [UP, RIGHT, DOWN, LEFT]
    targets = [cell(5 + DELTAS[a][0], 5 + DELTAS[a][1]) for a in directions]
    objects = [{t: code} if code else {} for t in targets]
    w = world(objects, [start] * 4, holding=[held] * 4, hunger=[1.0] * 4)
    counts_before = w.counts().copy()

    changes = w.step(np.array(directions))

    after, enters, feeds = expected_entry(code, held)
    for b, target in enumerate(targets):
        assert w.grid[b, target] == after, f"world {b}: cell code"
        assert w.agent[b] == (target if enters else start), f"world {b}: agent position"
        assert w.hunger[b] == pytest.approx(0.0 if feeds else 1.0), f"world {b}: hunger"
        assert w.holding[b] == held, f"world {b}: holding changed"
        np.testing.assert_array_equal(changes[b], expected_changes(code, after))
        # No other cell changed.
        others = np.delete(w.grid[b], target)
        assert not others.any()
    np.testing.assert_array_equal(w.counts().astype(int) - counts_before, changes.astype(int))
    assert changes.shape == (4, 8)


def test_transition_tables_match_spec() -> None:
    """The lookup tables in rules.py, checked against the spec written out here."""
    for code, kind_held in itertools.product(range(9), (EMPTY, AXE, HAMMER)):
        kind = int(rules.HOLDER_KIND[kind_held])
        after, enters, feeds = expected_entry(code, kind_held)
        assert rules.CELL_AFTER_ENTRY[code, kind] == after
        assert rules.AGENT_ENTERS[code, kind] == enters
        assert rules.ENTRY_FEEDS[code] == feeds
    assert rules.HOLDER_KIND[STICKS] == 0


@pytest.mark.parametrize(
    "agent, action",
    [
        (cell(0, 0), UP), (cell(0, 0), LEFT), (cell(9, 9), DOWN), (cell(9, 9), RIGHT),
        (cell(0, 4), UP), (cell(9, 3), DOWN), (cell(6, 0), LEFT), (cell(2, 9), RIGHT),
    ],
)
def test_moving_off_grid_is_noop(agent: int, action: int) -> None:
    # The agent holds a hammer and stands on sticks: a no-op must not build a house there.
    neighbours = {cell(r, c): ROCK for r in range(10) for c in range(10) if cell(r, c) != agent}
    objects = {**neighbours, agent: STICKS}
    w = world([objects], [agent], holding=[HAMMER], hunger=[1.0])
    grid_before = w.grid.copy()
    image_before = w.images.copy()
    changes = w.step(np.array([action]))
    assert w.agent[0] == agent
    np.testing.assert_array_equal(w.grid, grid_before)
    np.testing.assert_array_equal(w.images, image_before)
    assert not changes.any()
    assert w.holding[0] == HAMMER
    assert w.hunger[0] == 1.0


def test_objects_created_by_move_do_not_act_wheat_to_bread() -> None:
    w = world([{cell(3, 4): WHEAT}], [cell(3, 3)], holding=[AXE], hunger=[1.0])
    changes = w.step(np.array([RIGHT]))
    assert w.agent[0] == cell(3, 4)
    assert w.grid[0, cell(3, 4)] == BREAD  # the agent stands on the new bread
    assert changes[0, BREAD - 1] == 1 and changes[0, WHEAT - 1] == -1
    assert w.hunger[0] == 1.0
    assert w.counts()[0, BREAD - 1] == 1
    # Stepping away and back onto it eats it.
    w.step(np.array([LEFT]))
    changes = w.step(np.array([RIGHT]))
    assert w.grid[0, cell(3, 4)] == EMPTY
    assert changes[0, BREAD - 1] == -1
    assert w.hunger[0] == 0.0


def test_objects_created_by_move_do_not_act_sticks_to_house() -> None:
    """The house a hammer builds does not feed the agent on the move that built it."""
    w = world([{cell(7, 7): STICKS}], [cell(6, 7)], holding=[HAMMER], hunger=[1.0])
    changes = w.step(np.array([DOWN]))
    assert w.agent[0] == cell(7, 7)
    assert w.grid[0, cell(7, 7)] == HOUSE
    assert w.hunger[0] == 1.0
    np.testing.assert_array_equal(changes[0], expected_changes(STICKS, HOUSE))


def test_tree_to_sticks_then_hammer_builds_house_on_reentry() -> None:
    w = world([{cell(1, 2): TREE}], [cell(1, 1)], holding=[AXE])
    w.step(np.array([RIGHT]))
    assert w.grid[0, cell(1, 2)] == STICKS
    assert w.agent[0] == cell(1, 2)
    # Stepping onto sticks with the axe does nothing more.
    w.step(np.array([LEFT]))
    changes = w.step(np.array([RIGHT]))
    assert w.grid[0, cell(1, 2)] == STICKS and not changes.any()


def test_held_object_moves_with_agent_and_counts() -> None:
    w = world([{cell(2, 2): AXE}], [cell(2, 2)])
    assert w.counts()[0, AXE - 1] == 1
    w.step(np.array([PICKUP]))
    assert w.holding[0] == AXE and w.grid[0, cell(2, 2)] == EMPTY
    assert w.counts()[0, AXE - 1] == 1  # the held axe still counts
    for action in (DOWN, DOWN, RIGHT):
        w.step(np.array([action]))
        assert w.holding[0] == AXE
        assert not w.grid[0].any()  # it is not left on the grid
        assert w.counts()[0, AXE - 1] == 1
    assert w.agent[0] == cell(4, 3)
    w.step(np.array([DROP]))
    assert w.grid[0, cell(4, 3)] == AXE and w.holding[0] == EMPTY
    assert w.counts()[0, AXE - 1] == 1


@pytest.mark.parametrize("code", [HAMMER, AXE, STICKS], ids=["hammer", "axe", "sticks"])
def test_pickup_with_empty_hands(code: int) -> None:
    w = world([{cell(4, 4): code}], [cell(4, 4)])
    changes = w.step(np.array([PICKUP]))
    assert w.holding[0] == code
    assert w.grid[0, cell(4, 4)] == EMPTY
    assert not changes.any()
    assert w.counts()[0, code - 1] == 1


@pytest.mark.parametrize("code", [ROCK, TREE, BREAD, HOUSE, WHEAT, EMPTY],
                         ids=["rock", "tree", "bread", "house", "wheat", "empty"])
def test_pickup_of_non_pickupable_is_noop(code: int) -> None:
    objects = {cell(4, 4): code} if code else {}
    w = world([objects], [cell(4, 4)])
    grid_before = w.grid.copy()
    changes = w.step(np.array([PICKUP]))
    assert w.holding[0] == EMPTY
    np.testing.assert_array_equal(w.grid, grid_before)
    assert not changes.any()


@pytest.mark.parametrize(
    "held, code",
    # (A hammer turns sticks into a house on entry, so that pair cannot arise by walking.)
    [(h, c) for h in (HAMMER, AXE, STICKS) for c in (HAMMER, AXE, STICKS)
     if (h, c) != (HAMMER, STICKS)],
    ids=lambda code: CODE_NAMES[code],
)
def test_pickup_with_full_hands_is_noop(held: int, code: int) -> None:
    # Walk onto the pickupable while holding something.
    w = world([{cell(4, 5): code}], [cell(4, 4)], holding=[held])
    w.step(np.array([RIGHT]))
    assert w.agent[0] == cell(4, 5) and w.grid[0, cell(4, 5)] == code
    changes = w.step(np.array([PICKUP]))
    assert w.holding[0] == held
    assert w.grid[0, cell(4, 5)] == code
    assert not changes.any()


@pytest.mark.parametrize("code", [HAMMER, AXE, STICKS, WHEAT, HOUSE],
                         ids=["hammer", "axe", "sticks", "wheat", "house"])
def test_drop_onto_occupied_cell_fails_silently(code: int) -> None:
    w = world([{cell(8, 8): code}], [cell(8, 8)], holding=[AXE])
    grid_before = w.grid.copy()
    changes = w.step(np.array([DROP]))
    assert w.holding[0] == AXE
    np.testing.assert_array_equal(w.grid, grid_before)
    assert not changes.any()


@pytest.mark.parametrize("held", [HAMMER, AXE, STICKS], ids=["hammer", "axe", "sticks"])
def test_drop_onto_empty_cell(held: int) -> None:
    w = world([{}], [cell(0, 9)], holding=[held])
    changes = w.step(np.array([DROP]))
    assert w.holding[0] == EMPTY
    assert w.grid[0, cell(0, 9)] == held
    assert not changes.any()
    assert w.counts()[0, held - 1] == 1
    # A dropped object can be picked up again.
    w.step(np.array([PICKUP]))
    assert w.holding[0] == held and w.grid[0, cell(0, 9)] == EMPTY


def test_drop_with_empty_hands_is_noop() -> None:
    w = world([{}], [cell(5, 5)])
    changes = w.step(np.array([DROP]))
    assert w.holding[0] == EMPTY and not w.grid.any() and not changes.any()


@pytest.mark.parametrize("action", [EXIT, -1])
def test_exit_and_minus_one_are_noops(action: int) -> None:
    rng = np.random.default_rng(11)
    state = core.random_worlds(rng, 16)
    state["holding"][::2] = AXE
    state["hunger"][::3] = 0.0
    w = CraftWorldBatch(16)
    w.load(state)
    before = {
        "grid": w.grid.copy(), "agent": w.agent.copy(), "holding": w.holding.copy(),
        "hunger": w.hunger.copy(), "images": w.images.copy(),
    }
    for _ in range(3):
        changes = w.step(np.full(16, action))
        assert not changes.any()
    for name, value in before.items():
        np.testing.assert_array_equal(getattr(w, name), value, err_msg=name)


def test_batch_worlds_step_independently() -> None:
    # World 0 chops a tree with the axe, world 1 is blocked by the same tree with nothing held,
    # world 2 breaks a rock with the hammer, world 3 eats bread.
    w = world(
        [{cell(0, 1): TREE}, {cell(0, 1): TREE}, {cell(1, 0): ROCK}, {cell(1, 0): BREAD}],
        [cell(0, 0)] * 4,
        holding=[AXE, EMPTY, HAMMER, EMPTY],
    )
    changes = w.step(np.array([RIGHT, RIGHT, DOWN, DOWN]))
    np.testing.assert_array_equal(w.agent, [cell(0, 1), cell(0, 0), cell(1, 0), cell(1, 0)])
    np.testing.assert_array_equal(w.hunger, [1.0, 1.0, 1.0, 0.0])
    np.testing.assert_array_equal(changes[0], expected_changes(TREE, STICKS))
    np.testing.assert_array_equal(changes[1], np.zeros(8))
    np.testing.assert_array_equal(changes[2], expected_changes(ROCK, EMPTY))
    np.testing.assert_array_equal(changes[3], expected_changes(BREAD, EMPTY))


def test_count_changes_match_counts_over_random_play() -> None:
    """Over random play, the returned changes are exactly the differences of counts()."""
    rng = np.random.default_rng(5)
    w = CraftWorldBatch(64)
    w.reset(rng)
    total_events = 0
    for _ in range(300):
        before = w.counts().astype(int)
        changes = w.step(rng.integers(-1, 7, size=64))
        assert changes.dtype.kind == "i"
        np.testing.assert_array_equal(w.counts().astype(int) - before, changes.astype(int))
        # A step changes at most one cell: at most one type falls and one rises, by one.
        assert np.all(np.abs(changes).sum(axis=1) <= 2)
        total_events += int(np.abs(changes).sum())
        # The agent never stands on a rock, tree or bread.
        under = w.grid[np.arange(64), w.agent]
        assert not np.isin(under, [ROCK, TREE, BREAD]).any()
    assert total_events > 0


# --- skills and min_obj -----------------------------------------------------------------
def test_skill_names_and_aliases() -> None:
    assert rules.SKILL_NAMES == ("ChopTree", "ChopRock", "BuildHouse", "MakeBread", "EatBread")
    assert rules.skill_index("BreakRock") == rules.skill_index("ChopRock") == 1
    assert rules.skill_index("choptree") == 0
    assert rules.parse_skills(["EatBread", 2, np.int64(3)]) == [4, 2, 3]


@pytest.mark.parametrize("bad", ["Fly", 7, -1, 2.5])
def test_parse_skills_rejects_unknown(bad: object) -> None:
    with pytest.raises(BenchError, match=repr(bad).replace(".", r"\.")):
        rules.parse_skills(["ChopTree", bad])


def named(*names: str) -> list[int]:
    return rules.parse_skills(list(names))


def need(**counts: int) -> np.ndarray:
    out = np.zeros(8, dtype=int)
    for name, value in counts.items():
        out[rules.OBJECT_TYPES.index(name)] = value
    return out


@pytest.mark.parametrize(
    "skills, expected",
    [
        ((), need()),
        (("ChopTree",), need(tree=1)),
        (("ChopTree", "ChopTree"), need(tree=2)),
        (("ChopTree", "BuildHouse"), need(tree=1)),
        (("BuildHouse",), need(sticks=1)),
        (("BuildHouse", "BuildHouse"), need(sticks=2)),
        (("ChopTree", "BuildHouse", "BuildHouse"), need(tree=1, sticks=1)),
        (("BuildHouse", "ChopTree", "BuildHouse"), need(tree=1, sticks=1)),
        (("MakeBread", "EatBread"), need(wheat=1)),
        (("EatBread", "MakeBread"), need(wheat=1, bread=1)),
        (("EatBread", "EatBread"), need(bread=2)),
        (("MakeBread", "EatBread", "EatBread"), need(wheat=1, bread=1)),
        (("ChopRock", "BreakRock", "ChopRock"), need(rock=3)),
    ],
)
def test_required_counts(skills: tuple[str, ...], expected: np.ndarray) -> None:
    got = rules.required_counts(named(*skills))
    assert got.shape == (8,)
    np.testing.assert_array_equal(got, expected)


def _feasible(skills: list[int], counts: np.ndarray) -> bool:
    """Walk the list consuming each target and producing its product (spec 1's min_obj walk)."""
    running = np.concatenate([[0], counts]).astype(int)
    products = {"ChopTree": STICKS, "ChopRock": EMPTY, "BuildHouse": HOUSE,
                "MakeBread": BREAD, "EatBread": EMPTY}
    targets = {"ChopTree": TREE, "ChopRock": ROCK, "BuildHouse": STICKS,
               "MakeBread": WHEAT, "EatBread": BREAD}
    for skill in skills:
        name = rules.SKILL_NAMES[skill]
        if running[targets[name]] <= 0:
            return False
        running[targets[name]] -= 1
        running[products[name]] += 1
    return True


def test_required_counts_sufficient_and_minimal_on_random_lists() -> None:
    rng = np.random.default_rng(0)
    for _ in range(300):
        skills = [int(s) for s in rng.integers(0, 5, size=rng.integers(1, 17))]
        got = rules.required_counts(skills).astype(int)
        assert _feasible(skills, got), skills
        for t in np.nonzero(got)[0]:
            fewer = got.copy()
            fewer[t] -= 1
            assert not _feasible(skills, fewer), (skills, t)


def test_random_worlds_honour_min_counts() -> None:
    rng = np.random.default_rng(1)
    lists = [named("ChopTree", "ChopTree", "ChopTree", "ChopTree"),
             named("BuildHouse", "BuildHouse", "BuildHouse"),
             named("EatBread", "EatBread", "EatBread", "MakeBread", "EatBread"),
             named(*(["ChopRock"] * 12))]
    for skills in lists:
        minimum = rules.required_counts(skills)
        state = core.random_worlds(rng, 500, minimum)
        counts = core.count_types(state["grid"], state["holding"])
        assert np.all(counts >= minimum), skills
        # Extra copies do not take away one-of-each or the agent's empty cell.
        assert np.all(counts >= 1)
        assert not state["grid"][np.arange(500), state["agent"]].any()
    # Per-world min_counts (B, 8).
    per_world = np.zeros((3, 8), dtype=int)
    per_world[0, TREE - 1] = 20
    per_world[1, WHEAT - 1] = 15
    per_world[2, ROCK - 1] = 30
    state = core.random_worlds(rng, 3, per_world)
    counts = core.count_types(state["grid"], state["holding"])
    assert np.all(counts >= per_world)


def test_random_world_invariants() -> None:
    rng = np.random.default_rng(2)
    n = 5000
    state = core.random_worlds(rng, n)
    grid, agent = state["grid"], state["agent"]
    assert grid.shape == (n, 100) and grid.dtype == np.int8
    assert agent.shape == (n,)
    counts = core.count_types(grid, state["holding"]).astype(int)
    totals = counts.sum(axis=1)
    assert totals.min() == 15 and totals.max() == 24
    assert set(np.unique(totals)) == set(range(15, 25))
    # Roughly uniform over 15..24: each value ~500 of 5000.
    hist = np.bincount(totals, minlength=25)[15:25]
    assert hist.min() > 380 and hist.max() < 620
    assert abs(totals.mean() - 19.5) < 0.15
    for code in (HAMMER, AXE, HOUSE):
        assert np.all(counts[:, code - 1] == 1), CODE_NAMES[code]
    assert np.all(counts >= 1)  # one of each type
    # The agent starts on an empty cell inside the grid; nothing held; hunger 1.
    assert np.all((agent >= 0) & (agent < 100))
    assert not grid[np.arange(n), agent].any()
    assert not state["holding"].any()
    assert np.all(state["hunger"] == 1.0)
    # Every object sits on its own cell: the number of occupied cells is the object count.
    assert np.array_equal((grid > 0).sum(axis=1), totals)
    # Agent positions cover the whole grid.
    assert len(np.unique(agent)) == 100


def test_fill_distribution() -> None:
    rng = np.random.default_rng(3)
    state = core.random_worlds(rng, 5000)
    counts = core.count_types(state["grid"], state["holding"]).astype(int)
    fill = (counts - 1).sum(axis=0)  # beyond the one of each type
    share = fill / fill.sum()
    expected = {ROCK: 0.25, TREE: 0.25, BREAD: 0.1, STICKS: 0.2, WHEAT: 0.2,
                HAMMER: 0.0, AXE: 0.0, HOUSE: 0.0}
    for code, p in expected.items():
        assert share[code - 1] == pytest.approx(p, abs=0.015), CODE_NAMES[code]


def test_random_worlds_seeded() -> None:
    a = core.random_worlds(np.random.default_rng(9), 50)
    b = core.random_worlds(np.random.default_rng(9), 50)
    c = core.random_worlds(np.random.default_rng(10), 50)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["grid"], c["grid"])


def test_pack_roundtrip() -> None:
    rng = np.random.default_rng(4)
    w = CraftWorldBatch(32)
    w.reset(rng)
    for _ in range(50):
        w.step(rng.integers(0, 6, size=32))
    state = core.unpack_states(w.pack())
    np.testing.assert_array_equal(state["grid"], w.grid)
    np.testing.assert_array_equal(state["agent"], w.agent)
    np.testing.assert_array_equal(state["holding"], w.holding)
    np.testing.assert_allclose(state["hunger"], w.hunger, atol=1 / 255)
    np.testing.assert_array_equal(core.render_packed(w.pack()), w.images)
    np.testing.assert_array_equal(core.render_packed(w.pack(), "symbolic"), w.symbolic())
    assert render.IMAGE_SHAPE == (33, 30, 3)
