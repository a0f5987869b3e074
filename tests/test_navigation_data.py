"""Navigation datasets: one seed decides everything; partners are what they claim; batches carry
the keys the agents read; every agent trains on them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmark.agents import get_agent, make_config
from benchmark.data.batches import FRAME_KEYS, PARTNER_KEYS
from benchmark.errors import BenchError
from benchmark.navigation.core import distance_fields
from benchmark.navigation.data import (
    NavBatchSampler,
    NavDataset,
    NavDatasetConfig,
    generate,
    make_dataset,
)

SMALL = NavDatasetConfig(num_samples=300, num_maps=12, seed=3)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> NavDataset:
    folder, reused = make_dataset(SMALL, tmp_path_factory.mktemp("nav-data"), progress=False)
    assert not reused
    return NavDataset.load(folder)


def test_generation_is_a_function_of_the_seed() -> None:
    maps, roles = generate(SMALL)
    again_maps, again = generate(SMALL)
    assert np.array_equal(maps, again_maps)
    for role in roles:
        for name in ("map_index", "start", "target", "actions", "offsets"):
            assert np.array_equal(getattr(roles[role], name), getattr(again[role], name))
    other_maps, _ = generate(NavDatasetConfig(num_samples=300, num_maps=12, seed=4))
    assert not np.array_equal(maps, other_maps)


def test_partners_and_expert_paths(dataset: NavDataset) -> None:
    demo, skill, knowledge = (dataset.roles[r] for r in ("demonstration", "skill", "knowledge"))
    displacement = demo.target.astype(int) - demo.start
    assert np.array_equal(skill.target.astype(int) - skill.start, displacement)
    assert (skill.map_index != demo.map_index).all()
    assert np.array_equal(knowledge.map_index, demo.map_index)
    same_task = ((knowledge.start == demo.start) & (knowledge.target == demo.target)).all(1)
    assert not same_task.any()
    for demos in (demo, skill, knowledge):
        free = dataset.maps[demos.map_index]
        distance = distance_fields(free, demos.target.astype(np.int64))
        rows = np.arange(len(free))
        shortest = distance[rows, demos.start[:, 0], demos.start[:, 1]]
        assert np.array_equal(demos.lengths(), shortest)  # the expert is optimal
        cells, offsets = demos.cells()
        assert np.array_equal(cells[offsets[1:] - 1], demos.target)
        owner = np.repeat(rows, demos.lengths() + 1)
        assert free[owner, cells[:, 0], cells[:, 1]].all()  # never through a wall


def test_cache_is_reused_and_a_corrupt_file_rebuilt(tmp_path: Path) -> None:
    config = NavDatasetConfig(num_samples=40, num_maps=4)
    folder, reused = make_dataset(config, tmp_path, progress=False)
    assert not reused and make_dataset(config, tmp_path, progress=False) == (folder, True)
    with open(folder / "dataset.npz", "r+b") as handle:
        handle.seek(100)
        handle.write(b"garbage")
    with pytest.raises(BenchError, match="checksum"):
        NavDataset.load(folder)
    assert make_dataset(config, tmp_path, progress=False) == (folder, False)
    NavDataset.load(folder)


BUILD = ("import sys; from pathlib import Path; from benchmark.navigation.data import "
         "NavDatasetConfig, make_dataset; make_dataset(NavDatasetConfig(num_samples=300, "
         "num_maps=12, seed=3), Path(sys.argv[1]), progress=False)")


def test_a_killed_build_leaves_no_scratch_after_the_next(tmp_path: Path) -> None:
    """SIGKILL a navigation build as soon as its scratch folder appears; the next build of the
    same dataset removes that scratch and builds the very dataset an unkilled build makes."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]),
           "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen([sys.executable, "-c", BUILD, str(tmp_path)], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while process.poll() is None and time.monotonic() < deadline:
        if any(path.name.startswith(".navigation-") for path in tmp_path.iterdir()):
            process.kill()
            break
        time.sleep(0.002)
    assert process.wait() == -signal.SIGKILL, "the build ended before its scratch was seen"
    assert [path.name for path in tmp_path.iterdir() if ".tmp~" in path.name]
    folder, reused = make_dataset(SMALL, tmp_path, progress=False)
    assert not reused
    assert sorted(path.name for path in tmp_path.iterdir()) == [folder.name]
    fresh, _ = make_dataset(SMALL, tmp_path / "fresh", progress=False)
    assert (folder / "manifest.json").read_text() == (fresh / "manifest.json").read_text()


@pytest.mark.parametrize(("field", "value"), [("num_maps", 1), ("num_samples", 0),
                                              ("cell_size", 0.0), ("grid_size", 2)])
def test_bad_dataset_config(field: str, value) -> None:
    with pytest.raises(BenchError):
        NavDatasetConfig(**{field: value})


def test_batches_carry_the_agents_keys(dataset: NavDataset) -> None:
    sampler = NavBatchSampler(dataset, "train", partners=True)
    batch = sampler.batch(np.random.default_rng(0), 16)
    assert set(batch) == {*FRAME_KEYS, *PARTNER_KEYS, "action", "mode", "ref_mode"}
    for key in (*FRAME_KEYS, *PARTNER_KEYS):
        frames = batch[key]
        assert frames.shape == (16, 3, 24, 24)
        assert (frames[:, 1].flatten(1).sum(1) == 1).all()  # one agent cell
        assert (frames[:, 2].flatten(1).sum(1) == 1).all()  # one target cell
    end = batch["end"]
    assert torch.equal(end[:, 1], end[:, 2])  # the last frame stands on the target
    assert batch["action"].max() < 4
    again = sampler.batch(np.random.default_rng(0), 16)
    assert all(torch.equal(batch[key], again[key]) for key in batch)
    with pytest.raises(BenchError, match="one observation"):
        NavBatchSampler(dataset, "train", "symbolic")


@pytest.mark.parametrize("name", ["cpv-full", "skill-fs", "skill-fs-dl", "skill-fs-kl",
                                  "skill-fs-sl"])
def test_agents_train_on_navigation_batches(dataset: NavDataset, name: str,
                                            torch_one_thread) -> None:
    agent_class = get_agent(name)
    agent = agent_class(make_config(name), (3, 24, 24), "cpu", 0)
    sampler = NavBatchSampler(dataset, "train", partners=agent_class.needs_partners)
    metrics = agent.train_step(sampler.batch(np.random.default_rng(1), 8))
    assert np.isfinite(metrics["losses/total"])
    batch = sampler.batch(np.random.default_rng(2), 4)
    logits = agent.action_logits(agent.encode_task(batch["ref_start"], batch["ref_end"]),
                                 batch["start"], batch["current"])
    assert logits.shape[0] == 4 and logits.shape[1] >= 4
