"""CraftWorld datasets on disk: config, manifest, atomic build, cache by config hash, loading.

A dataset folder holds ``manifest.json`` and two ``.npz`` archives of plain arrays (loaded with
``allow_pickle=False``): ``train.npz`` (six demonstrations per sample, see generate.ROLES) and
``test_references.npz`` (20 n successful n-skill references for each n). Demonstrations are
stored as initial state plus actions; frames are replayed through the batched core on load.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from tqdm import tqdm

from benchmark import schema
from benchmark.craftworld.env import ENV_VERSION
from benchmark.data import generate
from benchmark.data.generate import ROLES, DemoBlock
from benchmark.dataset_config import DatasetSettings
from benchmark.errors import BenchError
from benchmark.signals import forkserver_context, signals_deferred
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
# Bumped whenever generation changes what a config produces, so that old caches are not reused.
GENERATOR_VERSION = 2
TEST_LENGTHS = (1, 2, 4, 8, 16)
_ARRAYS = ("initial", "skills", "actions", "offsets", "events")
DATA_FILES = ("train.npz", "test_references.npz")


@dataclass(frozen=True)
class DatasetConfig(DatasetSettings):
    """Everything that decides a dataset's content (its hash names the cache folder)."""

    num_samples: int = 50_000
    """training samples kept (each with its reference and four partners)"""
    min_skills: int = 1
    """shortest skill list of a training demonstration"""
    max_skills: int = 3
    """longest skill list of a training demonstration"""
    expert_style: str = "reference"
    """'reference' (incidental events, as the paper's data) or 'clean'"""
    validation_fraction: float = 0.05
    """share of samples held out for validation (imitation accuracy, studies)"""
    test_references_per_skill: int = 20
    """the protocol keeps this many times n references of n skills"""
    test_lengths: tuple[int, ...] = field(default=TEST_LENGTHS)
    """list lengths n of the test references"""
    seed: int = 0

    # Built in code (bench data make, studies) as well as from files: the schema checks both.
    table_bounds = schema.CRAFT_DATASET
    table_rules = (schema.min_skills_first,)
    label = "dataset config"
    versions: ClassVar[Mapping[str, Any]] = {"format": FORMAT_VERSION,
                                             "generator": GENERATOR_VERSION, "env": ENV_VERSION}

    def to_dict(self) -> dict:
        values = asdict(self)
        values["test_lengths"] = list(self.test_lengths)
        return values

    @classmethod
    def _from_tables(cls, values: dict[str, Any]) -> dict[str, Any]:
        if "test_lengths" in values:
            values["test_lengths"] = tuple(values["test_lengths"])
        return values


def table() -> type:
    """The schema of a [dataset] table and a manifest's config (schema.CRAFT_DATASET)."""
    return DatasetConfig.table()


# --- building ------------------------------------------------------------------------------
@contextlib.contextmanager
def _parallel(function, jobs: Iterator, workers: int) -> Iterator[Iterator]:
    """``map(function, jobs)`` over ``workers`` processes, as a block: the pool is ended when
    the block ends (not when a garbage collector gets round to it, where a Ctrl-C would be
    swallowed as "Exception ignored"). Workers ignore Ctrl-C: it reaches the whole process
    group, and only this process should answer it (they are terminated as the block unwinds)."""
    if workers <= 1:
        yield map(function, jobs)
        return
    # Not "fork": forking a process whose torch or BLAS threads hold a lock can deadlock the
    # child (seen here in the test suite). A fork server starts clean and forks from there.
    context = (forkserver_context() if "forkserver" in multiprocessing.get_all_start_methods()
               else multiprocessing.get_context("spawn"))
    with signals_deferred():  # a parent stopped while a worker unpickles its start: a traceback
        pool = context.Pool(workers, initializer=_ignore_interrupts)
    try:
        yield pool.imap(function, jobs)
    finally:
        pool.terminate()
        pool.join()


def _ignore_interrupts() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _training_blocks(config: DatasetConfig, workers: int, progress: bool) -> dict[str, DemoBlock]:
    def jobs() -> Iterator:
        chunk = 0
        while True:
            yield (config.seed, chunk, config.min_skills, config.max_skills, config.expert_style)
            chunk += 1

    pieces: dict[str, list[DemoBlock]] = {role: [] for role in ROLES}
    with (tqdm(total=config.num_samples, desc="training samples", unit="sample",
               disable=not progress) as bar,
          _parallel(generate.training_chunk, jobs(), workers) as results):
        _take_training(results, pieces, bar, config.num_samples)
    rows = np.arange(config.num_samples)
    return {role: DemoBlock.concatenate(pieces[role]).take(rows) for role in ROLES}


def _take_training(results: Iterator, pieces: dict[str, list[DemoBlock]], bar: tqdm,
                   wanted: int) -> None:
    """Collect training chunks into ``pieces`` until they hold ``wanted`` samples."""
    kept = 0
    for result in results:
        for role in ROLES:
            pieces[role].append(result[role])
        got = len(result["current"].initial)
        bar.update(min(got, wanted - kept))
        kept += got
        if kept >= wanted:
            return


def _test_blocks(config: DatasetConfig, workers: int, progress: bool) -> dict[int, DemoBlock]:
    blocks = {}
    for n in tqdm(config.test_lengths, desc="test references", unit="length",
                  disable=not progress):
        wanted = config.test_references_per_skill * n
        pieces, kept, chunk = [], 0, 0
        while kept < wanted:
            batch = [(config.seed, n, chunk + i, config.expert_style) for i in range(workers)]
            with _parallel(generate.test_reference_chunk, iter(batch), workers) as made:
                for block in made:
                    pieces.append(block)
                    kept += len(block.initial)
            chunk += workers
        blocks[n] = DemoBlock.concatenate(pieces).take(np.arange(wanted))
    return blocks


def _validation_split(config: DatasetConfig) -> np.ndarray:
    """True for validation samples (storage.hashed_split of the config's seed)."""
    return hashed_split(config.num_samples, config.seed, config.validation_fraction)


def _save_block_arrays(prefix: str, block: DemoBlock, arrays: dict[str, np.ndarray]) -> None:
    for name in _ARRAYS:
        arrays[f"{prefix}/{name}"] = getattr(block, name)


def build_dataset(config: DatasetConfig, folder: Path, workers: int = 2,
                  progress: bool = True) -> Path:
    """Generate the dataset into ``folder`` atomically (storage.building: a scratch folder
    beside it, renamed into place). A failure or a kill leaves nothing behind."""
    folder = Path(folder)
    with building(folder) as scratch:
        training = _training_blocks(config, workers, progress)
        tests = _test_blocks(config, workers, progress)
        train_arrays: dict[str, np.ndarray] = {"validation": _validation_split(config)}
        for role, block in training.items():
            _save_block_arrays(role, block, train_arrays)
        test_arrays: dict[str, np.ndarray] = {}
        for n, block in tests.items():
            _save_block_arrays(f"n{n}", block, test_arrays)
        np.savez(scratch / "train.npz", **train_arrays)
        np.savez(scratch / "test_references.npz", **test_arrays)
        validation = int(train_arrays["validation"].sum())
        write_manifest(scratch, {
            "format_version": FORMAT_VERSION,
            "env_version": ENV_VERSION,
            "config": config.to_dict(),
            "config_hash": config.digest(),
            "seed": config.seed,
            "counts": {
                "samples": config.num_samples,
                "train": config.num_samples - validation,
                "validation": validation,
                "test_references": {str(n): len(b.initial) for n, b in tests.items()},
                "demonstrations": config.num_samples * len(ROLES),
                "frames": int(sum(b.lengths().sum() + len(b.initial) for b in training.values())),
            },
            "files": {name: sha256(scratch / name) for name in DATA_FILES},
        })
    return folder


def dataset_folder(config: DatasetConfig, root: Path) -> Path:
    return Path(root) / f"craftworld-{config.digest()}"


def make_dataset(config: DatasetConfig, root: Path, workers: int = 2,
                 progress: bool = True, force: bool = False) -> tuple[Path, bool]:
    """The cached dataset of this config under ``root``, built if missing or broken.

    Returns (folder, reused)."""
    folder = dataset_folder(config, root)
    if folder.exists() and not force:
        try:
            read_manifest(folder, verify=True)
            return folder, True
        except BenchError:
            pass  # a broken cache entry is rebuilt below
    return build_dataset(config, folder, workers, progress), False


# --- loading -------------------------------------------------------------------------------
def read_manifest(folder: Path, verify: bool = True) -> dict:
    """The manifest of a dataset folder, checked against its files; BenchError when it does not
    match (missing, another format, altered or truncated files)."""
    folder = Path(folder)
    path = folder / "manifest.json"
    manifest = read_manifest_object(folder)
    if manifest.get("format_version") != FORMAT_VERSION:
        raise BenchError(f"{path}: format_version {manifest.get('format_version')!r}; "
                         f"this version reads {FORMAT_VERSION}")
    config = DatasetConfig.from_dict(manifest["config"], str(path), "config")
    if manifest.get("config_hash") != config.digest():
        raise BenchError(f"{path}: config_hash does not match its config")
    check_files(folder, manifest.get("files", {}), DATA_FILES, verify)
    return manifest


def _stated(count: Any) -> int:
    """A manifest's count as a number of rows (0 for one that is none: the counts' own check
    names it after the load)."""
    return count if type(count) is int and count >= 0 else 0


def _load_block(archive: np.lib.npyio.NpzFile, prefix: str) -> DemoBlock:
    return DemoBlock(**{name: archive[f"{prefix}/{name}"] for name in _ARRAYS})


def _check_counts(folder: Path, counts: dict, roles: dict[str, DemoBlock],
                  validation: np.ndarray, tests: dict[int, DemoBlock]) -> None:
    found = {"samples": len(validation), "validation": int(validation.sum()),
             "train": int((~validation).sum())}
    found.update({f"test_references.{n}": len(b.initial) for n, b in tests.items()})
    stated = {key: counts.get(key) for key in ("samples", "validation", "train")}
    stated.update({f"test_references.{n}": counts.get("test_references", {}).get(str(n))
                   for n in tests})
    for key, value in found.items():
        if stated[key] != value:
            raise BenchError(f"{folder}: manifest says {key} = {stated[key]}, the files hold "
                             f"{value}")
    if any(len(block.initial) != len(validation) for block in roles.values()):
        raise BenchError(f"{folder}: demonstration blocks and split have different lengths")


@dataclass
class CraftDataset:
    """A loaded dataset: the six demonstration blocks, the split and the test references."""

    folder: Path
    manifest: dict
    config: DatasetConfig
    roles: dict[str, DemoBlock]
    validation: np.ndarray
    test_references: dict[int, DemoBlock]

    @classmethod
    def load(cls, folder: Path, verify: bool = True) -> CraftDataset:
        manifest = read_manifest(folder, verify)
        folder = Path(folder)
        config = DatasetConfig.from_dict(manifest["config"])
        counts = manifest["counts"]
        check_archive_size(folder / "train.npz", _stated(counts.get("samples")))
        check_archive_size(folder / "test_references.npz", sum(
            _stated(value) for value in dict(counts.get("test_references") or {}).values()))
        try:
            with np.load(folder / "train.npz", allow_pickle=False) as archive:
                roles = {role: _load_block(archive, role) for role in ROLES}
                validation = archive["validation"]
            with np.load(folder / "test_references.npz", allow_pickle=False) as archive:
                tests = {n: _load_block(archive, f"n{n}") for n in config.test_lengths}
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as error:
            raise BenchError(f"{folder}: cannot read the dataset files "
                             f"({str(error).splitlines()[0][:120]})") from None
        _check_counts(folder, manifest["counts"], roles, validation, tests)
        return cls(folder, manifest, config, roles, validation, tests)

    def split_indices(self, split: str) -> np.ndarray:
        return split_indices(self.validation, split)
