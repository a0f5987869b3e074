"""`bench maps`: a local map set for navigation (import with a preview picture, list) and
`bench maps plan`, the inference API from the command line. Registered by benchmark.cli."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from benchmark import limits
from benchmark.cli_values import output_folder, output_png
from benchmark.storage import write_whole

if TYPE_CHECKING:
    from benchmark.navigation.maps import OccupancyMap

DEFAULT_MAP_SET = Path(".bench/maps")
PREVIEW_SUFFIX = ".preview.png"


def _pair(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be X,Y in metres, got {text!r:.80}") from None
    if len(values) not in (2, 3):
        raise argparse.ArgumentTypeError(f"must be X,Y (or X,Y,YAW), got {text!r:.80}")
    bound = limits.MAX_WORLD_METRES
    if not all(math.isfinite(value) and abs(value) <= bound for value in values):
        raise argparse.ArgumentTypeError(
            f"{text!r:.80}: allowed: finite numbers within +-{bound:,.0f} "
            "(metres; limit MAX_WORLD_METRES)")
    return values


def register(commands: argparse._SubParsersAction) -> None:
    """Adds `bench maps import|list|plan` to the command line."""
    maps = commands.add_parser("maps", help="navigation map sets and the map-to-move API")
    maps.set_defaults(handler=command_maps)
    # The nested parsers are of bench's own class, whose usage errors are one line, exit 2.
    sub = maps.add_subparsers(dest="maps_command", required=True, parser_class=type(maps))
    add = sub.add_parser("import", help="add map_server maps (YAML + PGM/PNG) to a map set")
    add.add_argument("files", nargs="+", type=Path, help="map YAML files")
    add.add_argument("--map-set", type=output_folder, default=str(DEFAULT_MAP_SET),
                     help=f"map set folder (default {DEFAULT_MAP_SET})")
    add.add_argument("--cell-size", type=float, default=0.5, help="metres per navigation cell")
    add.add_argument("--show", action="store_true",
                     help="also open the preview picture (without a display: says where the "
                     "file is)")
    listing = sub.add_parser("list", help="the maps of a map set")
    listing.add_argument("--map-set", type=Path, default=DEFAULT_MAP_SET,
                         help=f"map set folder (default {DEFAULT_MAP_SET})")
    route = sub.add_parser("plan", help="next move and planned cells of a trained run")
    route.add_argument("--map", required=True, type=Path, help="map YAML file")
    route.add_argument("--pose", required=True, type=_pair,
                       help="robot X,Y in metres (write --pose=-1.5,2 when X is negative)")
    route.add_argument("--goal", required=True, type=_pair, help="goal X,Y in metres")
    source = route.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", help="MLflow run id of a nav-suite unit")
    source.add_argument("--checkpoint", type=Path, help="a checkpoint.pt file")
    route.add_argument("--cell-size", type=float, default=0.5,
                       help="metres per cell for --checkpoint (a run records its own)")
    route.add_argument("--tracking-uri", help="MLflow store (default sqlite:///mlflow.db)")
    route.add_argument("--picture", type=output_png,
                       help="write a PNG of the window in metres: the agent's planned path "
                       "beside the shortest one")


def command_maps(args: argparse.Namespace) -> None:
    if args.maps_command == "import":
        for path in args.files:
            print(import_map(path, args.map_set, args.cell_size, show=args.show))
    elif args.maps_command == "list":
        from benchmark.navigation.protocols import map_set_files

        for path in map_set_files(args.map_set):
            print(path)
    else:
        _command_plan(args)


def preview_picture(occupancy: OccupancyMap, cell_size: float) -> tuple[np.ndarray, str]:
    """(RGB picture, one-line summary) of a map: its classes beside its navigation grid."""
    from benchmark.navigation.grid import GridSettings, quantise

    grid = quantise(occupancy, GridSettings(cell_size=cell_size))
    shades = np.array([[250, 250, 250], [20, 20, 20], [160, 160, 170]], dtype=np.uint8)
    left = shades[occupancy.classes]
    cells = np.where(grid.free[..., None], [250, 250, 250], [20, 20, 20]).astype(np.uint8)
    rows = np.minimum((np.arange(left.shape[0]) / grid.pixels_per_cell).astype(int),
                      grid.shape[0] - 1)
    cols = np.minimum((np.arange(left.shape[1]) / grid.pixels_per_cell).astype(int),
                      grid.shape[1] - 1)
    right = cells[rows[:, None], cols[None, :]]
    gap = np.full((left.shape[0], 8, 3), 255, dtype=np.uint8)
    fractions = occupancy.fractions()
    summary = (f"{occupancy.name}: {occupancy.shape[1]} x {occupancy.shape[0]} pixels at "
               f"{occupancy.resolution:g} m; free {fractions['free']:.3f}, occupied "
               f"{fractions['occupied']:.3f}, unknown {fractions['unknown']:.3f}; navigation "
               f"grid {grid.shape[1]} x {grid.shape[0]} cells at {cell_size:g} m, "
               f"{int(grid.free.sum())} free and connected")
    return np.concatenate([left, gap, right], axis=1), summary


def import_map(yaml_path: Path, map_set: Path, cell_size: float = 0.5,
               show: bool = False) -> str:
    """Copy a map (YAML and image) into the map set and write its preview; returns a line to
    print. The YAML's image is rewritten to the copied file's bare name. Each file is read
    once: the bytes checked and decoded are the bytes copied."""
    import yaml
    from PIL import Image

    from benchmark.navigation.maps import image_suffix, occupancy_of, read_source

    source = read_source(yaml_path)
    # Decoding refuses unusable maps before anything is written.
    picture, summary = preview_picture(occupancy_of(source), cell_size)
    name = source.yaml_path.stem
    document = dict(source.document)
    # Named by what it is, not by its own suffix: an image named pic.yaml was copied over
    # the map's YAML of the same stem.
    document["image"] = f"{name}{image_suffix(source.image_bytes)}"
    write_whole(map_set / document["image"],
                lambda scratch: scratch.write_bytes(source.image_bytes))
    text = yaml.safe_dump(document, sort_keys=False)
    write_whole(map_set / f"{name}.yaml", lambda scratch: scratch.write_text(text))
    preview = write_whole(map_set / f"{name}{PREVIEW_SUFFIX}",
                          lambda scratch: Image.fromarray(picture).save(scratch, format="PNG"))
    if show and has_display():
        Image.fromarray(picture).show()
    elif show:
        print(f"no display to show it on (DISPLAY and WAYLAND_DISPLAY unset): the preview is "
              f"the file {preview.resolve()}")
    return f"imported {summary}; preview {preview}"


def has_display() -> bool:
    """Whether a picture viewer could open a window here (Linux: an X or Wayland display;
    macOS and Windows always have one). Without it PIL's show() runs xdg-open, which fails
    noisily and leaves temporary files."""
    import sys

    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _command_plan(args: argparse.Namespace) -> None:
    from benchmark.navigation.inference import load_policy, load_run, plan

    if args.checkpoint is not None:
        policy = load_policy(args.checkpoint, args.cell_size)
    else:
        policy = load_run(args.run, args.tracking_uri)
    result = plan(args.map, args.pose, args.goal, policy)
    if result.moved_pose is not None:
        print(f"pose ({args.pose[0]:g}, {args.pose[1]:g}) m lies in an obstacle or unknown "
              f"space: planning from the nearest free cell, ({result.moved_pose[0]:.2f}, "
              f"{result.moved_pose[1]:.2f}) m")
    print(f"move: {result.move_name} ({result.move})")
    print(f"robot cell {result.robot_cell}, goal cell {result.goal_cell}, window target "
          f"{result.target_cell}; planned {len(result.path) - 1} moves "
          f"({'reaches' if result.reached else 'does not reach'} it), shortest "
          f"{len(result.shortest_path) - 1}")
    print("path (x, y m): " + compact_path(result.path_metres))
    if args.picture:
        _save_plan_picture(args.picture, result, policy.grid_size)


def compact_path(points: list[tuple[float, float]]) -> str:
    """Cells in order, a cell the agent stays on (a move into a wall) written once with its
    count: "(1.00,2.00) (1.50,2.00) x47"."""
    groups: list[list] = []
    for point in points:
        if groups and groups[-1][0] == point:
            groups[-1][1] += 1
        else:
            groups.append([point, 1])
    return " ".join(f"({x:.2f},{y:.2f})" + (f" x{count}" if count > 1 else "")
                    for (x, y), count in groups)


def plan_figure(result, size: int):
    """The policy's window in world metres (free cells light, blocked dark), the agent's planned
    path beside the shortest path, the robot, the window's target and the goal, with a legend
    and a title. Cells are drawn at their world centres, so a rotated map stays true."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from benchmark.navigation.grid import crop

    grid = result.grid
    top, left = result.window
    window = crop(grid.free, top, left, size)
    rows, cols = np.mgrid[top : top + size, left : left + size]
    centres = np.array([grid.cell_to_world(r, c) for r, c in zip(rows.ravel(), cols.ravel(),
                                                                    strict=True)])
    xs, ys = centres[:, 0].reshape(size, size), centres[:, 1].reshape(size, size)
    figure, axis = plt.subplots(figsize=(7.0, 6.2))
    axis.pcolormesh(xs, ys, window.astype(float), cmap="gray", vmin=-0.3, vmax=1.0,
                    shading="nearest")
    inside = [(r, c) for r, c in result.shortest_path
              if top <= r < top + size and left <= c < left + size]
    shortest = np.array([grid.cell_to_world(r, c) for r, c in inside])
    agent = np.array(result.path_metres)
    axis.plot(shortest[:, 0], shortest[:, 1], "--", color="tab:blue", lw=2,
              label=f"shortest path ({len(result.shortest_path) - 1} moves to the goal)")
    axis.plot(agent[:, 0], agent[:, 1], "-", color="tab:orange", lw=2, alpha=0.9,
              label=f"agent's planned path ({len(result.path) - 1} moves, "
                    f"{'reaches' if result.reached else 'does not reach'} the target)")
    target = grid.cell_to_world(*result.target_cell)
    goal = grid.cell_to_world(*result.goal_cell)
    axis.plot(*agent[0], "o", color="tab:green", ms=9, label="robot")
    axis.plot(*target, "X", color="tab:red", ms=10, label="window target")
    if result.goal_cell != result.target_cell:
        axis.plot(*goal, "*", color="tab:purple", ms=12, label="goal (beyond the window)")
    if result.moved_pose is not None:
        axis.set_title("plan from the nearest free cell to the pose (it lay in an obstacle)",
                       fontsize=9, loc="left")
    axis.set_xlabel("x (m)")
    axis.set_ylabel("y (m)")
    axis.set_aspect("equal")
    figure.suptitle(f"next move: {result.move_name}; window {size} x {size} cells of "
                    f"{grid.cell_size:g} m")
    axis.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0, -0.1), ncol=2)
    figure.tight_layout()
    return figure


def _save_plan_picture(picture: Path, result, size: int) -> None:
    """The plan's picture, drawn on the grid the plan was made on (the map at the policy's cell
    size, not --cell-size, which a run's own cell size overrides)."""
    import matplotlib.pyplot as plt

    figure = plan_figure(result, size)
    write_whole(picture, lambda scratch: figure.savefig(scratch, dpi=110, format="png"))
    plt.close(figure)
    print(f"picture {picture}")


__all__ = ["command_maps", "compact_path", "has_display", "import_map", "plan_figure",
           "preview_picture", "register"]
