"""CraftWorld's observations (spec section 5): the 33 x 30 x 3 image, symbolic planes, pictures."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import benchmark  # noqa: F401  (registers the environments)
from benchmark.craftworld import core, render
from benchmark.craftworld.core import CraftWorldBatch
from benchmark.craftworld.rules import AXE, HAMMER, HOUSE, OBJECT_TYPES, STICKS, WHEAT

# Spec section 5, written out: type -> (pixel in the cell, colour in the reference's B,G,R order).
SPEC_PIXELS = {
    "rock": ((0, 1), (211, 211, 211)),
    "hammer": ((0, 2), (204, 204, 0)),
    "tree": ((1, 0), (34, 133, 34)),
    "bread": ((1, 1), (0, 215, 255)),
    "wheat": ((1, 2), (10, 215, 100)),
    "sticks": ((2, 0), (45, 82, 160)),
    "axe": ((2, 1), (255, 102, 102)),
    "house": ((2, 2), (153, 52, 255)),
}
AGENT_PIXEL, AGENT_COLOUR = (0, 0), (0, 0, 255)
CODES = {name: OBJECT_TYPES.index(name) + 1 for name in OBJECT_TYPES}


def state(objects: dict[int, int], agent: int, holding: int = 0, hunger: float = 1.0) -> dict:
    grid = np.zeros((1, 100), dtype=np.int8)
    for where, code in objects.items():
        grid[0, where] = code
    return {
        "grid": grid,
        "agent": np.array([agent], dtype=np.int16),
        "holding": np.array([holding], dtype=np.int8),
        "hunger": np.array([hunger], dtype=np.float32),
    }


def image_of(st: dict) -> np.ndarray:
    image = render.render_images(**st)
    assert image.shape == (1, 33, 30, 3) and image.dtype == np.uint8
    # The batch keeps the same image after a load.
    batch = CraftWorldBatch(1)
    batch.load(st)
    np.testing.assert_array_equal(batch.images, image)
    return image[0]


def assert_only(image: np.ndarray, expected: dict[tuple[int, int], tuple[int, int, int]]) -> None:
    """The grid area (rows 0..29) holds exactly these pixels and zeros elsewhere."""
    grid_area = image[:30].copy()
    for (y, x), colour in expected.items():
        assert tuple(grid_area[y, x]) == colour, (y, x)
        grid_area[y, x] = 0
    nonzero = np.argwhere(grid_area.any(axis=-1))
    assert len(nonzero) == 0, f"unexpected pixels at {nonzero.tolist()}"


def test_type_pixels_table_matches_spec() -> None:
    assert render.AGENT_PIXEL == AGENT_PIXEL and tuple(render.AGENT_COLOUR) == AGENT_COLOUR
    for name, (pixel, colour) in SPEC_PIXELS.items():
        got_pixel, got_colour = render.TYPE_PIXELS[CODES[name]]
        assert tuple(got_pixel) == pixel, name
        assert tuple(got_colour) == colour, name


@pytest.mark.parametrize("name", list(SPEC_PIXELS))
@pytest.mark.parametrize("where", [(0, 0), (3, 7), (9, 9), (9, 0)])
def test_single_object_pixel(name: str, where: tuple[int, int]) -> None:
    row, col = where
    agent_row, agent_col = (5, 5) if where != (5, 5) else (1, 1)
    image = image_of(state({row * 10 + col: CODES[name]}, agent_row * 10 + agent_col))
    (pr, pc), colour = SPEC_PIXELS[name]
    assert_only(image, {
        (3 * row + pr, 3 * col + pc): colour,
        (3 * agent_row, 3 * agent_col): AGENT_COLOUR,
    })


@pytest.mark.parametrize("where", [(0, 0), (4, 6), (9, 9)])
def test_agent_pixel(where: tuple[int, int]) -> None:
    row, col = where
    image = image_of(state({}, row * 10 + col))
    assert_only(image, {(3 * row, 3 * col): AGENT_COLOUR})


@pytest.mark.parametrize("held", ["hammer", "axe", "sticks"])
def test_held_object_drawn_in_agent_cell(held: str) -> None:
    row, col = 4, 6
    image = image_of(state({}, row * 10 + col, holding=CODES[held]))
    (pr, pc), colour = SPEC_PIXELS[held]
    assert_only(image, {
        (3 * row, 3 * col): AGENT_COLOUR,
        (3 * row + pr, 3 * col + pc): colour,
    })


@pytest.mark.parametrize("held", ["hammer", "axe", "sticks"])
def test_no_overflow_when_sprites_overlap(held: str) -> None:
    """Holding a type while standing on the same type draws that type's colour exactly once."""
    row, col = 2, 3
    code = CODES[held]
    image = image_of(state({row * 10 + col: code}, row * 10 + col, holding=code))
    (pr, pc), colour = SPEC_PIXELS[held]
    assert_only(image, {
        (3 * row, 3 * col): AGENT_COLOUR,
        (3 * row + pr, 3 * col + pc): colour,
    })


def test_agent_on_object_and_holding_other() -> None:
    """Agent holding an axe on sticks: three distinct pixels in one cell, nothing added up."""
    row, col = 7, 1
    image = image_of(state({row * 10 + col: STICKS}, row * 10 + col, holding=AXE))
    assert_only(image, {
        (3 * row, 3 * col): AGENT_COLOUR,
        (3 * row + 2, 3 * col + 0): SPEC_PIXELS["sticks"][1],
        (3 * row + 2, 3 * col + 1): SPEC_PIXELS["axe"][1],
    })


def test_many_objects_each_in_its_cell() -> None:
    objects = {i * 11: CODES[name] for i, name in enumerate(SPEC_PIXELS)}  # on the diagonal
    image = image_of(state(objects, 9))
    expected = {(0, 27): AGENT_COLOUR}
    for where, code in objects.items():
        row, col = divmod(where, 10)
        (pr, pc), colour = render.TYPE_PIXELS[code]
        expected[(3 * row + pr, 3 * col + pc)] = colour
    assert_only(image, expected)


@pytest.mark.parametrize("hunger", [1.0, 0.0, 0.5, 0.2, 0.77])
@pytest.mark.parametrize("holding", [0, HAMMER, AXE, STICKS])
def test_status_row(hunger: float, holding: int) -> None:
    image = image_of(state({55: HOUSE}, 12, holding=holding, hunger=hunger))
    status = image[30:33].astype(int)
    expected_hunger = round(float(np.float32(hunger)) * 255)
    assert np.all(status[:, 0:3, 0] == expected_hunger)
    assert not status[:, 0:3, 1:].any()
    assert np.all(status[:, 3:6, :] == (255 if holding else 0))
    assert not status[:, 6:, :].any()


def test_incremental_image_matches_full_render() -> None:
    """CraftWorldBatch.step redraws only touched cells; the result must equal a full render."""
    rng = np.random.default_rng(21)
    num = 96
    w = CraftWorldBatch(num)
    w.reset(rng)
    # Some worlds start holding a tool or hungry, to exercise every patch kind.
    start = core.random_worlds(rng, num)
    start["holding"][: num // 3] = rng.choice([HAMMER, AXE, STICKS], size=num // 3)
    start["hunger"][::4] = 0.0
    w.load(start)
    probabilities = np.array([0.15, 0.15, 0.15, 0.15, 0.15, 0.15, 0.05, 0.05])
    held_seen, events = 0, 0
    for step in range(400):
        actions = rng.choice(np.arange(-1, 7), size=num, p=probabilities)
        events += int(np.abs(w.step(actions)).sum())
        held_seen += int((w.holding > 0).sum())
        if step % 10 == 0 or step == 399:
            full = render.render_images(w.grid, w.agent, w.holding, w.hunger)
            np.testing.assert_array_equal(w.images, full, err_msg=f"step {step}")
    assert events > 100 and held_seen > 1000


def test_incremental_image_every_step_small_batch() -> None:
    rng = np.random.default_rng(22)
    w = CraftWorldBatch(8)
    w.reset(rng)
    for step in range(300):
        w.step(rng.integers(-1, 7, size=8))
        full = render.render_images(w.grid, w.agent, w.holding, w.hunger)
        np.testing.assert_array_equal(w.images, full, err_msg=f"step {step}")


# --- symbolic planes --------------------------------------------------------------------
def test_symbolic_planes_one_hot() -> None:
    rng = np.random.default_rng(23)
    num = 64
    w = CraftWorldBatch(num)
    w.reset(rng)
    for _ in range(200):
        w.step(rng.integers(0, 6, size=num))
    planes = w.symbolic()
    assert planes.shape == (num, 11, 10, 9) and planes.dtype == np.uint8
    assert set(np.unique(planes)) <= {0, 1}
    grid = w.grid.reshape(num, 10, 10)
    for b in range(num):
        ar, ac = divmod(int(w.agent[b]), 10)
        agent_plane = np.zeros((10, 10), dtype=np.uint8)
        agent_plane[ar, ac] = 1
        np.testing.assert_array_equal(planes[b, :10, :, 0], agent_plane)
        for code in range(1, 9):
            expected = (grid[b] == code).astype(np.uint8)
            if w.holding[b] == code:
                expected[ar, ac] = 1
            np.testing.assert_array_equal(planes[b, :10, :, code], expected, err_msg=str(code))


@pytest.mark.parametrize("hunger", [1.0, 0.0])
@pytest.mark.parametrize("holding", [0, HAMMER, AXE, STICKS])
def test_symbolic_status_row(hunger: float, holding: int) -> None:
    st = state({3: WHEAT, 77: HAMMER if holding != HAMMER else AXE}, 45, holding, hunger)
    planes = render.render_symbolic(**st)[0]
    status = planes[10].copy()
    assert status[0, 0] == (1 if hunger > 0.5 else 0)
    assert status[1, 0] == (1 if holding else 0)
    if holding:
        assert status[2, holding] == 1
        assert status[2].sum() == 1
    else:
        assert not status[2].any()
    status[0, 0] = status[1, 0] = 0
    status[2, :] = 0
    assert not status.any(), "the rest of the status row is empty"
    # The held object appears in the agent's cell.
    if holding:
        assert planes[4, 5, holding] == 1


def test_symbolic_and_image_agree_on_batch_render() -> None:
    rng = np.random.default_rng(24)
    st = core.random_worlds(rng, 20)
    planes = render.render_symbolic(**st)
    images = render.render_images(**st)
    for b in range(20):
        for code, ((pr, pc), colour) in render.TYPE_PIXELS.items():
            drawn = np.all(images[b, pr:30:3, pc:30:3] == colour, axis=-1)
            np.testing.assert_array_equal(drawn, planes[b, :10, :, code] == 1)


# --- pictures for people ----------------------------------------------------------------
def test_readable_picture_shape_and_colours() -> None:
    image = image_of(state({0: HAMMER}, 99))
    picture = render.readable_picture(image)
    assert picture.shape == (33 * 8, 30 * 8, 3) and picture.dtype == np.uint8
    # The hammer pixel (0, 2) becomes an 8 x 8 RGB block (channels reversed from B,G,R).
    block = picture[1:8, 2 * 8 + 1 : 3 * 8]
    assert np.all(block == (0, 204, 204))
    batch = render.readable_picture(np.stack([image, image]), scale=4)
    assert batch.shape == (2, 33 * 4, 30 * 4, 3) and batch.dtype == np.uint8


@pytest.mark.parametrize("env_id", ["SkillBench/CraftWorld-v0", "SkillBench/CraftWorldSymbolic-v0"])
def test_env_render_rgb_array(env_id: str) -> None:
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape[0] > 33 and frame.shape[1] > 30
    env.close()
    quiet = gym.make(env_id).unwrapped
    quiet.reset(seed=0)
    assert quiet.render() is None
