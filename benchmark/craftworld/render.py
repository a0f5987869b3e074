"""Observation pictures: the 33 x 30 x 3 image (spec 5), the one-hot symbolic view, a readable RGB.

A cell's 3 x 3 patch depends only on (object code, agent there, held object), so every patch is
precomputed once; rendering is then one gather, and a step only rewrites the cells it touched.
"""

from __future__ import annotations

import numpy as np

from benchmark.craftworld.rules import GRID_SIZE, NUM_TYPES

CELL_PIXELS = 3
IMAGE_SHAPE = (GRID_SIZE * CELL_PIXELS + CELL_PIXELS, GRID_SIZE * CELL_PIXELS, 3)  # (33, 30, 3)
SYMBOLIC_SHAPE = (GRID_SIZE + 1, GRID_SIZE, NUM_TYPES + 1)  # (11, 10, 9)

# Pixel inside the cell and colour, in the reference's channel order (B, G, R).
AGENT_PIXEL, AGENT_COLOUR = (0, 0), (0, 0, 255)
TYPE_PIXELS = {  # by cell code
    1: ((0, 1), (211, 211, 211)),  # rock
    2: ((0, 2), (204, 204, 0)),  # hammer
    3: ((1, 0), (34, 133, 34)),  # tree
    4: ((2, 1), (255, 102, 102)),  # axe
    5: ((1, 1), (0, 215, 255)),  # bread
    6: ((2, 0), (45, 82, 160)),  # sticks
    7: ((2, 2), (153, 52, 255)),  # house
    8: ((1, 2), (10, 215, 100)),  # wheat
}


def _patch_table() -> np.ndarray:
    """PATCHES[code, agent_here, held_code] -> the 3 x 3 x 3 patch of one cell.

    Every type owns its own pixel, so overlapping sprites never add up: a pixel is either
    its colour or 0 (the reference's uint8 overflow cannot happen here).
    """
    codes = NUM_TYPES + 1
    table = np.zeros((codes, 2, codes, CELL_PIXELS, CELL_PIXELS, 3), dtype=np.uint8)
    for code in range(codes):
        for agent_here in (0, 1):
            for held in range(codes):
                patch = table[code, agent_here, held]
                if code:
                    (row, col), colour = TYPE_PIXELS[code]
                    patch[row, col] = colour
                if agent_here:
                    patch[AGENT_PIXEL] = AGENT_COLOUR
                    if held:
                        (row, col), colour = TYPE_PIXELS[held]
                        patch[row, col] = colour
    return table


PATCHES = _patch_table()


def render_images(
    grid: np.ndarray, agent: np.ndarray, holding: np.ndarray, hunger: np.ndarray
) -> np.ndarray:
    """Full render of B worlds: grid (B, 100) codes, agent (B,) cells -> (B, 33, 30, 3) uint8."""
    batch = grid.shape[0]
    cells = np.arange(grid.shape[1])
    agent_here = (cells[None, :] == agent[:, None]).astype(np.intp)
    held = np.where(agent_here == 1, holding[:, None], 0)
    patches = PATCHES[grid, agent_here, held]  # (B, 100, 3, 3, 3)
    image = np.zeros((batch, *IMAGE_SHAPE), dtype=np.uint8)
    view = image_cells(image)
    view[:, :GRID_SIZE] = patches.reshape(batch, GRID_SIZE, GRID_SIZE, 3, 3, 3).transpose(
        0, 1, 3, 2, 4, 5
    )
    write_status(image, holding, hunger)
    return image


def image_cells(image: np.ndarray) -> np.ndarray:
    """A (B, 11, 3, 10, 3, 3) view of (B, 33, 30, 3) images.

    Axes: cell row, pixel row, cell column, pixel column, channel."""
    batch = image.shape[0]
    return image.reshape(batch, GRID_SIZE + 1, CELL_PIXELS, GRID_SIZE, CELL_PIXELS, 3)


def write_status(image: np.ndarray, holding: np.ndarray, hunger: np.ndarray) -> None:
    """The 11th row: cell (10,0) channel 0 = hunger x 255, cell (10,1) white while holding."""
    status = image[:, GRID_SIZE * CELL_PIXELS :]
    status[:, :, 0:CELL_PIXELS, 0] = np.rint(np.clip(hunger, 0, 1) * 255).astype(np.uint8)[
        :, None, None
    ]
    status[:, :, CELL_PIXELS : 2 * CELL_PIXELS, :] = np.where(holding > 0, 255, 0).astype(
        np.uint8
    )[:, None, None, None]


def render_symbolic(
    grid: np.ndarray, agent: np.ndarray, holding: np.ndarray, hunger: np.ndarray
) -> np.ndarray:
    """One-hot planes (B, 11, 10, 9) uint8: plane 0 the agent, plane c the object of code c.

    The held object is marked in the agent's cell, as in the image. Status row 10:
    (10, 0, 0) hunger, (10, 1, 0) holding anything, (10, 2, code) what is held.
    """
    batch = grid.shape[0]
    planes = np.zeros((batch, GRID_SIZE + 1, GRID_SIZE, NUM_TYPES + 1), dtype=np.uint8)
    flat = planes[:, :GRID_SIZE].reshape(batch, GRID_SIZE * GRID_SIZE, NUM_TYPES + 1)
    rows = np.arange(batch)
    occupied = grid > 0
    world, cell = np.nonzero(occupied)
    flat[world, cell, grid[world, cell]] = 1
    flat[rows, agent, 0] = 1
    holders = np.nonzero(holding > 0)[0]
    flat[holders, agent[holders], holding[holders]] = 1
    planes[:, :GRID_SIZE] = flat.reshape(batch, GRID_SIZE, GRID_SIZE, NUM_TYPES + 1)
    planes[:, GRID_SIZE, 0, 0] = (hunger > 0.5).astype(np.uint8)
    planes[holders, GRID_SIZE, 1, 0] = 1
    planes[holders, GRID_SIZE, 2, holding[holders]] = 1
    return planes


def readable_picture(image: np.ndarray, scale: int = 8) -> np.ndarray:
    """An RGB picture a person can read: channels to RGB, each pixel a scale x scale block,
    thin grey lines between cells."""
    rgb = image[..., ::-1]
    big = np.repeat(np.repeat(rgb, scale, axis=-3), scale, axis=-2).copy()
    cell = CELL_PIXELS * scale
    big[..., ::cell, :, :] = 64
    big[..., :, ::cell, :] = 64
    return big
