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
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from benchmark.agents import Agent
from benchmark.errors import BenchError
from benchmark.navigation.core import NUM_ACTIONS, NavigationBatch, sample_tasks, step_cap
from benchmark.navigation.data import HELD_OUT_PURPOSE, FrameRenderer, NavDataset
from benchmark.navigation.grid import GridSettings, quantise, windows
from benchmark.navigation.maps import load_map
from benchmark.navigation.procedural import procedural_grid
from benchmark.protocols import choose, wilson_interval

DEFAULT_MAP_SET = Path(".bench/maps")


@dataclass(frozen=True)
class NavProtocol:
    name: str
    worlds: str
    """'procedural' (held-out seeds) or 'real' (windows of the map set)"""
    episodes: int

    @property
    def slug(self) -> str:
        return self.name


PROTOCOLS: dict[str, NavProtocol] = {
    p.name: p for p in (NavProtocol("procedural", "procedural", 500),
                        NavProtocol("real-maps", "real", 350))
}


def get_protocol(name: str) -> NavProtocol:
    if name not in PROTOCOLS:
        raise BenchError(f"unknown navigation protocol {name!r}; allowed: {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]


@dataclass(frozen=True)
class NavEvalSettings:
    """How navigation episodes are run; recorded with every result."""

    episodes_scale: float = 1.0
    """multiplies each protocol's episode count (at least 1 episode)"""
    episode_counts: tuple[tuple[str, int], ...] = ()
    greedy: bool = False
    """argmax actions instead of sampling from the softmax"""
    step_cap_factor: float = 3.0
    step_cap_floor: int = 20
    map_set: str = str(DEFAULT_MAP_SET)
    """folder of map_server YAML files for 'real-maps'"""
    min_free: int = 20
    """a real map's window needs this many connected free cells"""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.episodes_scale <= 0:
            raise BenchError(f"episodes_scale must be positive, got {self.episodes_scale}")
        if self.step_cap_factor <= 0 or self.step_cap_floor < 1:
            raise BenchError("step_cap_factor must be positive and step_cap_floor at least 1")

    def episodes(self, protocol: NavProtocol) -> int:
        fixed = dict(self.episode_counts)
        if protocol.name in fixed:
            return int(fixed[protocol.name])
        return max(1, round(protocol.episodes * self.episodes_scale))

    @classmethod
    def from_mapping(cls, values: dict) -> NavEvalSettings:
        values = dict(values)
        if isinstance(values.get("episode_counts"), dict):
            for name in values["episode_counts"]:
                get_protocol(name)
            values["episode_counts"] = tuple(values["episode_counts"].items())
        try:
            return cls(**values)
        except TypeError as error:
            raise BenchError(f"bad navigation eval settings: {error}") from None

    def to_dict(self) -> dict:
        values = asdict(self)
        values["episode_counts"] = dict(self.episode_counts)
        return values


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


def _worlds(protocol: NavProtocol, dataset: NavDataset, settings: NavEvalSettings,
            count: int, rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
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
    """Roll out every episode of one protocol; one row per episode."""
    rng = np.random.default_rng([settings.seed, sum(map(ord, protocol.name))])
    torch_rng = torch.Generator(device="cpu").manual_seed(int(rng.integers(2**31)))
    agent.seed_acting(int(rng.integers(2**31)))
    count = settings.episodes(protocol)
    free, map_names = _worlds(protocol, dataset, settings, count, rng)
    start, target, distance = sample_tasks(free, rng)
    caps = step_cap(distance, settings.step_cap_factor, settings.step_cap_floor)
    device = agent.device
    render = FrameRenderer(free, device)
    worlds = np.arange(count)
    task = agent.encode_task(render(worlds, start, target), render(worlds, target, target))
    first = render(worlds, start, target)
    batch = NavigationBatch(free, start, target)
    active = np.ones(count, dtype=bool)
    for _ in tqdm(range(int(caps.max())), desc=protocol.name, leave=False,
                  disable=not progress):
        live = np.nonzero(active)[0]
        if not len(live):
            break
        current = render(live, batch.agent[live], target[live])
        logits = agent.action_logits(task[live], first[live], current)[:, :NUM_ACTIONS]
        actions = np.full(count, -1, dtype=np.int64)
        actions[live] = choose(logits, settings.greedy, torch_rng)
        batch.step(actions)
        active &= ~batch.reached & (batch.steps < caps)
    return pd.DataFrame({
        "protocol": protocol.name, "episode": worlds, "map": map_names,
        "start_row": start[:, 0], "start_col": start[:, 1],
        "target_row": target[:, 0], "target_col": target[:, 1],
        "shortest_length": distance, "success": batch.reached, "length": batch.steps,
        "step_cap": caps,
    })


def summarise(episodes: pd.DataFrame) -> dict[str, float]:
    """Success rate with its 95 % Wilson interval; mean episode length, shortest length and
    their ratio over the successful episodes."""
    trials = len(episodes)
    successes = int(episodes["success"].sum())
    low, high = wilson_interval(successes, trials)
    won = episodes[episodes["success"]]
    return {
        "success_rate": successes / trials if trials else math.nan,
        "success_low": low,
        "success_high": high,
        "episode_length": float(won["length"].mean()) if len(won) else math.nan,
        "shortest_length": float(won["shortest_length"].mean()) if len(won) else math.nan,
        "length_ratio": float((won["length"] / won["shortest_length"]).mean())
        if len(won) else math.nan,
        "episodes": trials,
    }


__all__ = ["DEFAULT_MAP_SET", "PROTOCOLS", "NavEvalSettings", "NavProtocol",
           "get_protocol", "map_set_files", "real_windows", "run_protocol", "summarise"]
