"""Navigation datasets: a pool of procedural training maps and, per sample, three shortest-path
demonstrations, all from one seed.

A sample is a demonstration (map, start, target, the expert's actions) with two partners:
the knowledge partner (the same map, another start and target) and the skill partner (the same
start-to-target displacement placed where both cells are free in another map; every free cell of
a map is connected, so the partner's task is solvable). The reference of a navigation episode is
its own task: the first frame and the goal frame (the agent on the target), which evaluation can
render without an expert.

A dataset folder holds ``manifest.json`` (config, counts, sha256 of each file) and
``dataset.npz``, written atomically and cached by the config's hash, like CraftWorld's.
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from tqdm import tqdm

from benchmark import schema
from benchmark.dataset_config import DatasetSettings
from benchmark.errors import BenchError
from benchmark.navigation.core import MOVES, expert_paths, sample_tasks
from benchmark.navigation.env import ENV_VERSION
from benchmark.navigation.grid import GridSettings
from benchmark.navigation.procedural import procedural_grid
from benchmark.sampling import SplitSampler, draw_modes, label_times
from benchmark.storage import (
    building,
    check_archive_size,
    check_files,
    hashed_split,
    read_manifest_object,
    sha256,
    split_indices,
    write_manifest,
)

FORMAT_VERSION = 1
GENERATOR_VERSION = 1
ROLES = ("demonstration", "skill", "knowledge")
DATA_FILE = "dataset.npz"
CHUNK = 4096
_MAPS_PURPOSE, _TASKS_PURPOSE = 0, 1
HELD_OUT_PURPOSE = 2
"""the seed stream of the procedural evaluation maps (training maps use _MAPS_PURPOSE)"""


@dataclass(frozen=True)
class NavDatasetConfig(DatasetSettings):
    """Everything that decides a navigation dataset's content (its hash names the folder)."""

    num_samples: int = 50_000
    """training samples (each a demonstration with a skill and a knowledge partner)"""
    num_maps: int = 2_000
    """procedural training maps the samples are spread over"""
    grid_size: int = 24
    """cells per side of a world (the observation is grid_size x grid_size)"""
    cell_size: float = 0.5
    """metres per cell"""
    min_distance: int = 1
    """shortest start-to-target distance of a task, in steps"""
    validation_fraction: float = 0.05
    seed: int = 0

    table_bounds = schema.NAV_DATASET
    table_rules = (schema.nav_world_fits,)
    label = "navigation dataset config"
    versions: ClassVar[Mapping[str, Any]] = {"format": FORMAT_VERSION,
                                             "generator": GENERATOR_VERSION,
                                             "env": f"navigation-{ENV_VERSION}"}

    @property
    def grid_settings(self) -> GridSettings:
        return GridSettings(cell_size=self.cell_size)


@dataclass
class Demonstrations:
    """One role's demonstrations: map index, start, target and the expert's actions."""

    map_index: np.ndarray  # (N,) int32
    start: np.ndarray  # (N, 2) int16
    target: np.ndarray  # (N, 2) int16
    actions: np.ndarray  # (sum of lengths,) int8
    offsets: np.ndarray  # (N + 1,) int64

    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def cells(self) -> tuple[np.ndarray, np.ndarray]:
        """Every visited cell (sum of lengths + N, 2) and each demonstration's first row: the
        expert never bumps into a wall, so the cells are the start plus the summed moves."""
        lengths = self.lengths()
        frame_offsets = np.concatenate([[0], np.cumsum(lengths + 1)]).astype(np.int64)
        steps = np.zeros((frame_offsets[-1], 2), dtype=np.int64)
        owner = np.repeat(np.arange(len(lengths)), lengths)
        position_in = np.arange(len(self.actions)) - self.offsets[:-1][owner]
        steps[frame_offsets[:-1][owner] + position_in + 1] = MOVES[self.actions]
        cells = np.cumsum(steps, axis=0)
        base = cells[frame_offsets[:-1]] - self.start
        return cells - np.repeat(base, lengths + 1, axis=0), frame_offsets


def _paths(free: np.ndarray, index: np.ndarray, start: np.ndarray, target: np.ndarray,
           rng: np.random.Generator) -> Demonstrations:
    pieces = []
    for begin in range(0, len(index), CHUNK):
        rows = slice(begin, begin + CHUNK)
        pieces += expert_paths(free[index[rows]], start[rows], target[rows], rng)[0]
    lengths = np.array([len(p) for p in pieces], dtype=np.int64)
    return Demonstrations(index.astype(np.int32), start.astype(np.int16),
                          target.astype(np.int16), np.concatenate(pieces).astype(np.int8),
                          np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64))


def _tasks(free: np.ndarray, index: np.ndarray, rng: np.random.Generator,
           min_distance: int) -> tuple[np.ndarray, np.ndarray]:
    starts, targets = [], []
    for begin in range(0, len(index), CHUNK):
        start, target, _ = sample_tasks(free[index[begin:begin + CHUNK]], rng, min_distance)
        starts.append(start)
        targets.append(target)
    return np.concatenate(starts), np.concatenate(targets)


def place_displacements(free: np.ndarray, displacement: np.ndarray, rng: np.random.Generator
                        ) -> tuple[np.ndarray, np.ndarray]:
    """For each grid (N, H, W) and displacement (N, 2): a uniformly drawn start whose start +
    displacement is free too, and whether one exists."""
    count, height, width = free.shape
    rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    end_rows = rows[None] + displacement[:, 0, None, None]
    end_cols = cols[None] + displacement[:, 1, None, None]
    inside = (end_rows >= 0) & (end_rows < height) & (end_cols >= 0) & (end_cols < width)
    grids = np.arange(count)[:, None, None]
    end_free = free[grids, np.clip(end_rows, 0, height - 1), np.clip(end_cols, 0, width - 1)]
    fits = free & inside & end_free
    found = fits.reshape(count, -1).any(axis=1)
    scores = np.where(fits.reshape(count, -1), rng.random((count, height * width)), -1.0)
    start = np.stack(np.divmod(scores.argmax(axis=1), width), axis=1)
    return start, found


def _skill_partners(free: np.ndarray, index: np.ndarray, start: np.ndarray, target: np.ndarray,
                    rng: np.random.Generator, tries: int = 50
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(map, start) of each sample's skill partner: another map where its displacement fits
    (map -1 where none of ``tries`` drawn maps has room for it)."""
    count = len(index)
    partner_map = np.full(count, -1, dtype=np.int64)
    partner_start = np.zeros((count, 2), dtype=np.int64)
    displacement = target.astype(np.int64) - start
    for _ in range(tries):
        pending = np.nonzero(partner_map < 0)[0]
        if not len(pending):
            break
        # Another map than the sample's own: a shift of 1 .. num_maps - 1.
        drawn = (index[pending] + rng.integers(1, len(free), size=len(pending))) % len(free)
        for begin in range(0, len(pending), CHUNK):
            rows = pending[begin:begin + CHUNK]
            maps = drawn[begin:begin + CHUNK]
            cells, found = place_displacements(free[maps], displacement[rows], rng)
            partner_map[rows[found]] = maps[found]
            partner_start[rows[found]] = cells[found]
    return partner_map, partner_start


def _tasks_with_skill_partners(free: np.ndarray, index: np.ndarray, rng: np.random.Generator,
                               min_distance: int, rounds: int = 20) -> tuple[np.ndarray, ...]:
    """Tasks and their skill partners' (map, start); a task whose displacement fits no other
    map (a long diagonal across an open map, say) is redrawn on its own map."""
    start, target = _tasks(free, index, rng, min_distance)
    partner_map, partner_start = _skill_partners(free, index, start, target, rng)
    for _ in range(rounds):
        lost = np.nonzero(partner_map < 0)[0]
        if not len(lost):
            return start, target, partner_map, partner_start
        start[lost], target[lost] = _tasks(free, index[lost], rng, min_distance)
        partner_map[lost], partner_start[lost] = _skill_partners(
            free, index[lost], start[lost], target[lost], rng)
    raise BenchError(f"{int((partner_map < 0).sum())} tasks found no skill partner map")


def _knowledge_tasks(free: np.ndarray, index: np.ndarray, start: np.ndarray,
                     target: np.ndarray, rng: np.random.Generator, min_distance: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Another task on the same map (redrawn until it differs from the sample's)."""
    other_start, other_target = _tasks(free, index, rng, min_distance)
    for _ in range(100):
        same = ((other_start == start) & (other_target == target)).all(axis=1)
        if not same.any():
            return other_start, other_target
        rows = np.nonzero(same)[0]
        redrawn = _tasks(free, index[rows], rng, min_distance)
        other_start[rows], other_target[rows] = redrawn
    raise BenchError("a map has a single task: no knowledge partner can differ from it")


def training_maps(config: NavDatasetConfig, progress: bool = False) -> np.ndarray:
    """The pool of procedural training maps (num_maps, G, G); map i depends on (seed, i)."""
    maps = [procedural_grid(np.random.default_rng([config.seed, _MAPS_PURPOSE, i]),
                            config.grid_size, config.grid_settings).free
            for i in tqdm(range(config.num_maps), desc="training maps", unit="map",
                          disable=not progress)]
    return np.stack(maps)


def generate(config: NavDatasetConfig, progress: bool = False
             ) -> tuple[np.ndarray, dict[str, Demonstrations]]:
    """(maps, {role: demonstrations}) of a config; a pure function of it."""
    free = training_maps(config, progress)
    rng = np.random.default_rng([config.seed, _TASKS_PURPOSE])
    index = rng.integers(0, config.num_maps, size=config.num_samples)
    with tqdm(total=3, desc="demonstrations", unit="role", disable=not progress) as bar:
        start, target, skill_map, skill_start = _tasks_with_skill_partners(
            free, index, rng, config.min_distance)
        roles = {"demonstration": _paths(free, index, start, target, rng)}
        bar.update(1)
        roles["skill"] = _paths(free, skill_map, skill_start, skill_start + target - start, rng)
        bar.update(1)
        other_start, other_target = _knowledge_tasks(free, index, start, target, rng,
                                                     config.min_distance)
        roles["knowledge"] = _paths(free, index, other_start, other_target, rng)
        bar.update(1)
    return free, roles


def _validation_split(config: NavDatasetConfig) -> np.ndarray:
    """Validation samples by storage.hashed_split; seed + 1 keeps the split that stored
    navigation datasets were built with."""
    return hashed_split(config.num_samples, config.seed + 1, config.validation_fraction)


_FIELDS = ("map_index", "start", "target", "actions", "offsets")


def build_dataset(config: NavDatasetConfig, folder: Path, progress: bool = True) -> Path:
    """Generate into ``folder`` atomically (storage.building: a scratch folder beside it,
    renamed into place; a killed build's scratch is removed by the next one)."""
    folder = Path(folder)
    with building(folder) as scratch:
        free, roles = generate(config, progress)
        validation = _validation_split(config)
        arrays = {"maps": free, "validation": validation}
        for role, demos in roles.items():
            arrays.update({f"{role}/{name}": getattr(demos, name) for name in _FIELDS})
        np.savez(scratch / DATA_FILE, **arrays)
        lengths = roles["demonstration"].lengths()
        write_manifest(scratch, {
            "format_version": FORMAT_VERSION, "environment": "navigation",
            "env_version": ENV_VERSION, "config": config.to_dict(),
            "config_hash": config.digest(), "seed": config.seed,
            "counts": {"samples": config.num_samples, "maps": config.num_maps,
                       "validation": int(validation.sum()),
                       "train": int((~validation).sum()),
                       "mean_length": float(lengths.mean()), "max_length": int(lengths.max())},
            "files": {DATA_FILE: sha256(scratch / DATA_FILE)},
        })
    return folder


def read_manifest(folder: Path, verify: bool = True) -> dict:
    manifest = read_manifest_object(folder, "navigation dataset")  # it holds a config table
    path = Path(folder) / "manifest.json"
    config = NavDatasetConfig.from_dict(manifest["config"], str(path), "config")
    if (manifest.get("format_version") != FORMAT_VERSION
            or manifest.get("config_hash") != config.digest()):
        raise BenchError(f"{path}: format or config hash does not match this version")
    check_files(folder, manifest.get("files", {}), (DATA_FILE,), verify)
    return manifest


def make_dataset(config: NavDatasetConfig, root: Path, progress: bool = True,
                 force: bool = False) -> tuple[Path, bool]:
    """The cached dataset of ``config`` under ``root``, built if missing or broken; returns
    (folder, reused)."""
    folder = Path(root) / f"navigation-{config.digest()}"
    if folder.exists() and not force:
        try:
            read_manifest(folder)
            return folder, True
        except BenchError:
            pass  # a broken cache entry is rebuilt
    return build_dataset(config, folder, progress), False


@dataclass
class NavDataset:
    folder: Path
    manifest: dict
    config: NavDatasetConfig
    maps: np.ndarray
    roles: dict[str, Demonstrations]
    validation: np.ndarray

    @classmethod
    def load(cls, folder: Path, verify: bool = True) -> NavDataset:
        manifest = read_manifest(folder, verify)
        config = NavDatasetConfig(**manifest["config"])
        check_archive_size(Path(folder) / DATA_FILE, config.num_samples,
                           config.num_maps * config.grid_size ** 2)
        try:
            with np.load(Path(folder) / DATA_FILE, allow_pickle=False) as archive:
                maps, validation = archive["maps"], archive["validation"]
                roles = {role: Demonstrations(*(archive[f"{role}/{name}"] for name in _FIELDS))
                         for role in ROLES}
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as error:
            raise BenchError(f"{folder}: cannot read {DATA_FILE} ({error})") from None
        if len(validation) != config.num_samples or maps.shape[0] != config.num_maps:
            raise BenchError(f"{folder}: the arrays do not hold what the manifest says")
        return cls(Path(folder), manifest, config, maps, roles, validation)

    def split_indices(self, split: str) -> np.ndarray:
        return split_indices(self.validation, split)


class FrameRenderer:
    """(grid, agent cell, target cell) -> observations (N, 3, G, G) float32 in [0, 1] on a
    device: the same picture as the environment's image divided by 255, channels first."""

    def __init__(self, maps: np.ndarray, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        self.blocked = torch.as_tensor(~np.asarray(maps, dtype=bool), device=self.device).float()

    def __call__(self, map_index: np.ndarray, agent: np.ndarray, target: np.ndarray
                 ) -> torch.Tensor:
        count = len(map_index)
        frames = torch.zeros((count, 3, *self.blocked.shape[1:]), device=self.device)
        frames[:, 0] = self.blocked[torch.as_tensor(map_index, device=self.device).long()]
        rows = torch.arange(count, device=self.device)
        agent = torch.as_tensor(np.asarray(agent), device=self.device).long()
        target = torch.as_tensor(np.asarray(target), device=self.device).long()
        frames[rows, 1, agent[:, 0], agent[:, 1]] = 1.0
        frames[rows, 2, target[:, 0], target[:, 1]] = 1.0
        return frames


class NavBatchSampler(SplitSampler):
    """Navigation's training batches (the keys of ``benchmark.sampling``): frames drawn from
    the demonstrations' cells; the reference is the demonstration itself."""

    def __init__(self, dataset: NavDataset, split: str, observation: str = "image",
                 device: torch.device | str = "cpu", partners: bool = False) -> None:
        if observation != "image":
            raise BenchError(f"navigation has one observation, 'image'; got {observation!r}")
        super().__init__(dataset, split, partners)
        self.render = FrameRenderer(dataset.maps, device)
        self.roles = dataset.roles
        self.cells = {role: demos.cells() for role, demos in dataset.roles.items()}

    def _frames(self, role: str, samples: np.ndarray, step: np.ndarray) -> torch.Tensor:
        demos = self.roles[role]
        cells, offsets = self.cells[role]
        return self.render(demos.map_index[samples], cells[offsets[samples] + step],
                           demos.target[samples])

    def _share(self, role: str, samples: np.ndarray, share: np.ndarray) -> np.ndarray:
        return np.rint(share * self.roles[role].lengths()[samples]).astype(np.int64)

    def batch(self, rng: np.random.Generator, size: int) -> dict[str, torch.Tensor]:
        samples = self.draw_samples(rng, size)
        demos = self.roles["demonstration"]
        lengths = demos.lengths()[samples]
        t = label_times(lengths, rng.random(size))  # every action is a label
        first, last = np.zeros(size, np.int64), lengths
        batch = {"start": self._frames("demonstration", samples, first),
                 "current": self._frames("demonstration", samples, t),
                 "end": self._frames("demonstration", samples, last)}
        batch["ref_start"], batch["ref_end"] = batch["start"], batch["end"]
        device = self.render.device
        batch["action"] = torch.as_tensor(demos.actions[demos.offsets[samples] + t],
                                          device=device).long()
        if self.partners:
            self._partner_targets(batch, rng, samples, t / lengths)
        return batch

    def _partner_targets(self, batch: dict[str, torch.Tensor], rng: np.random.Generator,
                         samples: np.ndarray, share: np.ndarray) -> None:
        """Each branch's reconstruction target, from the sample (mode 0), its skill partner
        (1) or its knowledge partner (2): (first, last) for the reference branch, (first, frame
        at the same share of its length as t) for the current one."""
        modes = draw_modes(rng, len(samples))
        batch["ref_current"] = batch["current"]  # the reference is the demonstration itself
        for key in ("ref_target_start", "ref_target_end", "target_start", "target_current"):
            batch[key] = torch.empty_like(batch["start"])
        for mode, role in enumerate(ROLES):
            for branch, chosen in (("ref", modes[0] == mode), ("current", modes[1] == mode)):
                if not chosen.any():
                    continue
                rows, picked = np.nonzero(chosen)[0], samples[chosen]
                first = self._frames(role, picked, np.zeros(len(picked), np.int64))
                if branch == "ref":
                    batch["ref_target_start"][rows] = first
                    batch["ref_target_end"][rows] = self._frames(
                        role, picked, self.roles[role].lengths()[picked])
                else:
                    batch["target_start"][rows] = first
                    batch["target_current"][rows] = self._frames(
                        role, picked, self._share(role, picked, share[chosen]))
        batch["ref_mode"] = torch.as_tensor(modes[0], device=self.render.device)
        batch["mode"] = torch.as_tensor(modes[1], device=self.render.device)


__all__ = ["ROLES", "Demonstrations", "FrameRenderer", "NavBatchSampler", "NavDataset",
           "NavDatasetConfig", "build_dataset", "generate", "make_dataset",
           "place_displacements", "read_manifest", "training_maps"]
