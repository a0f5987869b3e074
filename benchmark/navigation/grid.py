"""Quantisation: an occupancy map pooled to the coarse navigation grid ("quantized state space").

A navigation cell covers ``cell_size`` metres on each side. It is blocked when the share of its
pixels that are occupied, or unknown (pixels beyond the image count as unknown), is above the
configured limit; by default any occupied pixel blocks a cell, and more than a quarter of unknown
pixels does, which keeps the mid-grey (unknown) walls of probability-style maps watertight while
laser speckle in free space does not block. Only the
largest 4-connected free region is kept, so every free cell can reach every other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from benchmark import schema
from benchmark.errors import BenchError
from benchmark.navigation.maps import OCCUPIED, UNKNOWN, OccupancyMap

FOUR_NEIGHBOURS = ndimage.generate_binary_structure(2, 1)


@dataclass(frozen=True)
class GridSettings(schema.Settings):
    """How a map becomes a navigation grid; recorded with every result."""

    cell_size: float = 0.5
    """metres per navigation cell"""
    occupied_share: float = 0.0
    """a cell is blocked when more than this share of its pixels is occupied"""
    unknown_share: float = 0.25
    """... or when more than this share is unknown. Not 0: laser speckle (stray unknown pixels
    in free space) would then break the free space of stata_basement, warehouse and
    willow-2010 apart (warehouse keeps 9 free cells at 0.5 m, against 4,604)"""
    largest_region: bool = True
    """keep only the largest 4-connected free region (other free cells become blocked)"""

    # What each field may hold (cell_size within MAX_CELL_METRES, the shares in [0, 1)):
    # benchmark.schema's grid table, checked whenever settings are made (schema.Settings).
    table_bounds = schema.NAV_GRID
    label = "navigation grid settings"


@dataclass(frozen=True)
class NavGrid:
    """A quantised map: ``free[r, c]`` is True where the agent may stand."""

    free: np.ndarray
    """(rows, cols) bool"""
    cell_size: float
    pixels_per_cell: float
    source: OccupancyMap | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape  # type: ignore[return-value]

    def world_to_cell(self, x: float, y: float) -> tuple[int, int]:
        if self.source is None:
            raise BenchError("this grid has no source map, so it has no world coordinates")
        row, col = self.source.world_to_pixel(x, y)
        return math.floor(row / self.pixels_per_cell), math.floor(col / self.pixels_per_cell)

    def cell_to_world(self, row: int, col: int) -> tuple[float, float]:
        """World (x, y) of a cell's centre."""
        if self.source is None:
            raise BenchError("this grid has no source map, so it has no world coordinates")
        half = self.pixels_per_cell / 2 - 0.5
        return self.source.pixel_to_world(row * self.pixels_per_cell + half,
                                          col * self.pixels_per_cell + half)


def pool_counts(classes: np.ndarray, pixels_per_cell: float) -> tuple[np.ndarray, ...]:
    """Per cell: (occupied pixels, unknown pixels, pixels) of a class image; a pixel belongs to
    the cell that holds its top-left corner."""
    height, width = classes.shape
    rows = np.floor(np.arange(height) / pixels_per_cell).astype(np.int64)
    cols = np.floor(np.arange(width) / pixels_per_cell).astype(np.int64)
    shape = (int(rows[-1]) + 1, int(cols[-1]) + 1)
    flat = (rows[:, None] * shape[1] + cols[None, :]).ravel()
    size = shape[0] * shape[1]

    def count(mask: np.ndarray | None) -> np.ndarray:
        weights = None if mask is None else mask.ravel()
        return np.bincount(flat, weights=weights, minlength=size).reshape(shape)

    return (count(classes == OCCUPIED), count(classes == UNKNOWN), count(None))


def largest_region(free: np.ndarray) -> np.ndarray:
    """The largest 4-connected component of ``free`` (ties: the one found first)."""
    labels, count = ndimage.label(free, structure=FOUR_NEIGHBOURS)
    if count == 0:
        return np.zeros_like(free, dtype=bool)
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


def blocked_cells(classes: np.ndarray, pixels_per_cell: float,
                  settings: GridSettings) -> np.ndarray:
    occupied, unknown, pixels = pool_counts(classes, pixels_per_cell)
    full = pixels.max()
    unknown = unknown + (full - pixels)  # the part of an edge cell beyond the image
    return (occupied > settings.occupied_share * full) | (unknown > settings.unknown_share * full)


def quantise(occupancy: OccupancyMap, settings: GridSettings | None = None) -> NavGrid:
    """The navigation grid of a map; BenchError when no free cell is left."""
    settings = settings or GridSettings()
    pixels_per_cell = settings.cell_size / occupancy.resolution
    if pixels_per_cell < 1:
        raise BenchError(f"cell_size {settings.cell_size} m is finer than the map "
                         f"{occupancy.name}'s resolution {occupancy.resolution} m")
    free = ~blocked_cells(occupancy.classes, pixels_per_cell, settings)
    if settings.largest_region:
        free = largest_region(free)
    if not free.any():
        raise BenchError(f"map {occupancy.name} has no free navigation cell at "
                         f"{settings.cell_size} m per cell")
    return NavGrid(free=free, cell_size=settings.cell_size, pixels_per_cell=pixels_per_cell,
                   source=occupancy)


@dataclass(frozen=True)
class Window:
    """A size x size piece of a larger grid (padded with blocked cells beyond its edge), reduced
    to its own largest free region: one world of the navigation canvas."""

    free: np.ndarray
    top: int
    left: int


def crop(free: np.ndarray, top: int, left: int, size: int) -> np.ndarray:
    """free[top:top + size, left:left + size], blocked beyond the grid's edge."""
    out = np.zeros((size, size), dtype=bool)
    rows = slice(max(top, 0), min(top + size, free.shape[0]))
    cols = slice(max(left, 0), min(left + size, free.shape[1]))
    out[rows.start - top:rows.stop - top, cols.start - left:cols.stop - left] = free[rows, cols]
    return out


def windows(free: np.ndarray, size: int, min_free: int) -> list[Window]:
    """The windows of a grid at a stride of half a window (one centred window when the grid is
    smaller) whose largest free region holds at least ``min_free`` cells."""
    def starts(extent: int) -> list[int]:
        if extent <= size:
            return [(extent - size) // 2]
        stride = max(1, size // 2)
        return sorted({*range(0, extent - size + 1, stride), extent - size})

    found = []
    for top in starts(free.shape[0]):
        for left in starts(free.shape[1]):
            region = largest_region(crop(free, top, left, size))
            if region.sum() >= min_free:
                found.append(Window(region, top, left))
    return found


__all__ = ["GridSettings", "NavGrid", "Window", "blocked_cells", "crop", "largest_region",
           "pool_counts", "quantise", "windows"]
