"""Navigation evaluation: episodes on held-out procedural maps and on windows of real maps.

All episodes of a protocol step together in one NavigationBatch with one policy call per step.
``procedural`` draws its maps from a seed stream that training never uses; ``real-maps`` cuts
grid_size x grid_size windows from every map of a map set folder (``bench maps import``),
spreading the episodes evenly over the maps. An episode's reference is its own task (its first
frame and its goal frame); it succeeds when the agent stands on the target within the step cap
(a multiple of the shortest path, with a floor). The agents score 6 actions (CraftWorld's
count); navigation uses the first 4 and never asks for the others.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from benchmark import schema
from benchmark.agents import Agent
from benchmark.errors import BenchError
from benchmark.evaluation import EpisodeSettings, EvalProtocol, lookup_protocol
from benchmark.evaluation import summarise as summarise_episodes
from benchmark.navigation.core import sample_tasks, step_cap
from benchmark.navigation.data import HELD_OUT_PURPOSE, NavDataset
from benchmark.navigation.episodes import acting_generator, roll_out
from benchmark.navigation.grid import GridSettings, quantise, windows
from benchmark.navigation.maps import load_map
from benchmark.navigation.procedural import procedural_grid

DEFAULT_MAP_SET = Path(".bench/maps")


@dataclass(frozen=True)
class NavProtocol(EvalProtocol):
    worlds: str
    """'procedural' (held-out seeds) or 'real' (windows of the map set)"""


PROTOCOLS: dict[str, NavProtocol] = {
    p.name: p for p in (NavProtocol("procedural", 500, worlds="procedural"),
                        NavProtocol("real-maps", 350, worlds="real"))
}


def get_protocol(name: str) -> NavProtocol:
    return lookup_protocol(PROTOCOLS, name, "navigation protocol")


@dataclass(frozen=True)
class NavEvalSettings(EpisodeSettings):
    """How navigation episodes are run: the shared settings, the step cap (a multiple of the
    shortest path, with a floor) and the map set of 'real-maps'."""

    step_cap_factor: float = 3.0
    step_cap_floor: int = 20
    map_set: str = str(DEFAULT_MAP_SET)
    """folder of map_server YAML files for 'real-maps'"""
    min_free: int = 20
    """a real map's window needs this many connected free cells"""

    table_bounds = schema.NAV_EVAL
    label = "navigation eval settings"
    protocols = PROTOCOLS
    protocol_kind = "navigation protocol"


def map_set_files(folder: str | Path) -> list[Path]:
    """The map YAML files of a map set; BenchError when there are none."""
    folder = Path(folder)
    files = sorted(folder.glob("*.yaml")) if folder.is_dir() else []
    if not files:
        raise BenchError(f"no maps in the map set {folder} (the real-maps protocol needs some: "
                         "add them with `bench maps import FILE.yaml`)")
    return files


def real_windows(folder: str | Path, grid_size: int, cell_size: float, min_free: int
                 ) -> dict[str, list[np.ndarray]]:
    """map name -> its windows (maps too small for a window at this size are left out)."""
    found = {}
    for path in map_set_files(folder):
        grid = quantise(load_map(path), GridSettings(cell_size=cell_size))
        pieces = [w.free for w in windows(grid.free, grid_size, min_free)]
        if pieces:
            found[path.stem] = pieces
    if not found:
        raise BenchError(f"no map in {folder} has a {grid_size} x {grid_size} window with "
                         f"{min_free} connected free cells")
    return found


def protocol_worlds(protocol: NavProtocol, dataset: NavDataset, settings: NavEvalSettings,
                    count: int, rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
    """The protocol's first ``count`` worlds and their map names: held-out procedural maps (the
    i-th depends on i alone) or windows of the map set's maps, an even share per map. The
    rollout pictures draw theirs here too."""
    config = dataset.config
    if protocol.worlds == "procedural":
        grids = [procedural_grid(np.random.default_rng(
            [config.seed, HELD_OUT_PURPOSE, settings.seed, i]), config.grid_size,
            config.grid_settings).free for i in range(count)]
        return np.stack(grids), [f"procedural-{settings.seed}-{i}" for i in range(count)]
    by_map = real_windows(settings.map_set, config.grid_size, config.cell_size,
                          settings.min_free)
    names = sorted(by_map)
    chosen = [names[i % len(names)] for i in range(count)]  # an even share per map
    picks = [int(rng.integers(len(by_map[name]))) for name in chosen]
    return (np.stack([by_map[name][pick] for name, pick in zip(chosen, picks, strict=True)]),
            chosen)


@torch.no_grad()
def run_protocol(agent: Agent, dataset: NavDataset, protocol: NavProtocol,
                 settings: NavEvalSettings, observation: str = "image",
                 progress: bool = False) -> pd.DataFrame:
    """Roll out every episode of one protocol in one batch (navigation's one episode loop,
    benchmark.navigation.episodes); one row per episode."""
    rng = np.random.default_rng([settings.seed, sum(map(ord, protocol.name))])
    generator = acting_generator(agent, rng)  # drawn first: the worlds come after
    count = settings.episodes(protocol)
    free, map_names = protocol_worlds(protocol, dataset, settings, count, rng)
    start, target, distance = sample_tasks(free, rng)
    caps = step_cap(distance, settings.step_cap_factor, settings.step_cap_floor)
    done = roll_out(agent, free, start, target, caps, settings.greedy, generator,
                    progress=protocol.name if progress else None)
    return pd.DataFrame({
        "protocol": protocol.name, "episode": np.arange(count), "map": map_names,
        "start_row": start[:, 0], "start_col": start[:, 1],
        "target_row": target[:, 0], "target_col": target[:, 1],
        "shortest_length": distance, "success": done.reached, "length": done.steps,
        "step_cap": caps,
    })


def summarise(episodes: pd.DataFrame) -> dict[str, float]:
    """Success rate with its 95 % Wilson interval; mean episode length, shortest length and
    their ratio over the successful episodes."""
    return summarise_episodes(episodes, lambda _, won: {
        "shortest_length": float(won["shortest_length"].mean()) if len(won) else math.nan,
        "length_ratio": float((won["length"] / won["shortest_length"]).mean())
        if len(won) else math.nan,
    })


__all__ = ["DEFAULT_MAP_SET", "PROTOCOLS", "NavEvalSettings", "NavProtocol",
           "get_protocol", "map_set_files", "protocol_worlds", "real_windows", "run_protocol",
           "summarise"]
