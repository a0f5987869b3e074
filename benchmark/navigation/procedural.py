"""Seeded procedural maps that look like gmapping output, for unlimited training worlds.

A map is drawn at the resolution of a laser SLAM map (5 cm pixels): a building footprint in
unknown space, split into rooms and corridors by walls with door gaps (a binary space
partition, so every room is reachable), some rooms left unexplored (unknown), clutter
(furniture, table legs), ragged wall edges, soft grey (unknown) fringes along walls and laser
speckle in free space. It is then quantised like a real map.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from benchmark import schema
from benchmark.errors import BenchError
from benchmark.navigation.grid import GridSettings, NavGrid, quantise
from benchmark.navigation.maps import FREE, OCCUPIED, UNKNOWN, OccupancyMap

RESOLUTION = schema.MAP_PIXEL_METRES  # metres per pixel, as gmapping's default delta


@dataclass(frozen=True)
class MapStyle:
    """The look of the generated maps (lengths in metres)."""

    min_room: float = 2.5
    """rooms are not split below twice this side"""
    wall_thickness: tuple[float, float] = (0.1, 0.2)
    door_width: tuple[float, float] = (1.1, 1.6)
    footprint_share: tuple[float, float] = (0.6, 1.0)
    """side of the building footprint as a share of the map's side"""
    unexplored_room_chance: float = 0.12
    clutter_per_room: tuple[int, int] = (0, 3)
    clutter_size: tuple[float, float] = (0.1, 0.8)
    fringe_chance: float = 0.35
    """chance that a free pixel touching a wall is soft grey (unknown)"""
    ragged_chance: float = 0.25
    """chance that a free pixel touching a wall becomes wall (ragged edges)"""
    speckle_chance: float = 0.002
    """chance of a stray unknown pixel in free space (laser noise)"""

    def to_dict(self) -> dict:
        return asdict(self)


def _split_rooms(rng: np.random.Generator, classes: np.ndarray, box: tuple[int, int, int, int],
                 style: MapStyle, rooms: list[tuple[int, int, int, int]]) -> None:
    """Binary space partition of ``box`` (top, left, bottom, right; exclusive ends): one wall
    with one door per split, so the rooms stay connected."""
    top, left, bottom, right = box
    min_side = int(style.min_room / RESOLUTION)
    height, width = bottom - top, right - left
    can_rows, can_cols = height >= 2 * min_side, width >= 2 * min_side
    if not (can_rows or can_cols) or (rooms and rng.random() < 0.15):
        rooms.append(box)
        return
    horizontal = can_rows and (not can_cols or rng.random() < height / (height + width))
    thickness = max(1, round(rng.uniform(*style.wall_thickness) / RESOLUTION))
    door = round(rng.uniform(*style.door_width) / RESOLUTION)
    if horizontal:
        at = int(rng.integers(top + min_side, bottom - min_side + 1))
        classes[at:at + thickness, left:right] = OCCUPIED
        gap = int(rng.integers(left, max(left + 1, right - door)))
        classes[at:at + thickness, gap:gap + door] = FREE
        halves = ((top, left, at, right), (at + thickness, left, bottom, right))
    else:
        at = int(rng.integers(left + min_side, right - min_side + 1))
        classes[top:bottom, at:at + thickness] = OCCUPIED
        gap = int(rng.integers(top, max(top + 1, bottom - door)))
        classes[gap:gap + door, at:at + thickness] = FREE
        halves = ((top, left, bottom, at), (top, at + thickness, bottom, right))
    for half in halves:
        _split_rooms(rng, classes, half, style, rooms)


def _clutter(rng: np.random.Generator, classes: np.ndarray, room: tuple[int, int, int, int],
             style: MapStyle) -> None:
    top, left, bottom, right = room
    for _ in range(int(rng.integers(style.clutter_per_room[0], style.clutter_per_room[1] + 1))):
        side = np.maximum(1, np.rint(rng.uniform(*style.clutter_size, size=2) / RESOLUTION))
        rows, cols = int(side[0]), int(side[1])
        if bottom - top <= rows or right - left <= cols:
            continue
        r = int(rng.integers(top, bottom - rows))
        c = int(rng.integers(left, right - cols))
        classes[r:r + rows, c:c + cols] = OCCUPIED


def _scan_texture(rng: np.random.Generator, classes: np.ndarray, style: MapStyle) -> None:
    """Ragged wall edges, soft grey fringes and speckle: what a laser scan leaves."""
    wall = classes == OCCUPIED
    touching = ndimage.binary_dilation(wall) & (classes == FREE)
    ragged = touching & (rng.random(classes.shape) < style.ragged_chance)
    classes[ragged] = OCCUPIED
    wall = classes == OCCUPIED
    fringe = ndimage.binary_dilation(wall) & (classes == FREE)
    classes[fringe & (rng.random(classes.shape) < style.fringe_chance)] = UNKNOWN
    speckle = (classes == FREE) & (rng.random(classes.shape) < style.speckle_chance)
    classes[speckle] = UNKNOWN


def procedural_map(rng: np.random.Generator, side: float, style: MapStyle | None = None,
                   name: str = "procedural") -> OccupancyMap:
    """One gmapping-like map of ``side`` x ``side`` metres."""
    style = style or MapStyle()
    pixels = round(side / RESOLUTION)
    classes = np.full((pixels, pixels), UNKNOWN, dtype=np.uint8)
    share = rng.uniform(*style.footprint_share, size=2)
    height, width = (np.maximum(share * pixels, 8)).astype(int)
    top = int(rng.integers(0, pixels - height + 1))
    left = int(rng.integers(0, pixels - width + 1))
    wall = max(1, round(rng.uniform(*style.wall_thickness) / RESOLUTION))
    bottom, right = top + height, left + width
    classes[top:bottom, left:right] = OCCUPIED
    inner = (top + wall, left + wall, bottom - wall, right - wall)
    classes[inner[0]:inner[2], inner[1]:inner[3]] = FREE
    rooms: list[tuple[int, int, int, int]] = []
    _split_rooms(rng, classes, inner, style, rooms)
    for room in rooms:
        if len(rooms) > 1 and rng.random() < style.unexplored_room_chance:
            classes[room[0]:room[2], room[1]:room[3]] = UNKNOWN
        else:
            _clutter(rng, classes, room, style)
    _scan_texture(rng, classes, style)
    occupancy = np.select([classes == FREE, classes == OCCUPIED], [0, 100], -1).astype(np.int8)
    return OccupancyMap(name=name, classes=classes, occupancy=occupancy,
                        resolution=RESOLUTION, origin=(0.0, 0.0, 0.0))


def procedural_grid(rng: np.random.Generator, grid_size: int, settings: GridSettings,
                    style: MapStyle | None = None, min_free_share: float = 0.2,
                    attempts: int = 50) -> NavGrid:
    """A grid_size x grid_size navigation grid from a procedural map, redrawn until its free
    region covers at least ``min_free_share`` of the cells."""
    for _ in range(attempts):
        occupancy = procedural_map(rng, grid_size * settings.cell_size, style)
        try:
            grid = quantise(occupancy, settings)
        except BenchError:
            continue
        if grid.shape == (grid_size, grid_size) and grid.free.mean() >= min_free_share:
            return grid
    raise BenchError(f"no procedural map with {min_free_share:.0%} free cells in {attempts} "
                     f"attempts (grid {grid_size}, cell {settings.cell_size} m)")


def procedural_grids(seed: int | list[int], count: int, grid_size: int, settings: GridSettings,
                     style: MapStyle | None = None) -> np.ndarray:
    """(count, grid_size, grid_size) free masks; map i depends only on (seed, i)."""
    keys = [seed] if isinstance(seed, int) else list(seed)
    return np.stack([procedural_grid(np.random.default_rng([*keys, i]), grid_size, settings,
                                     style).free for i in range(count)])


__all__ = ["RESOLUTION", "MapStyle", "procedural_grid", "procedural_grids", "procedural_map"]
