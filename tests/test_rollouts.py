"""Rollout pictures (benchmark.rollouts): evaluation episodes drawn as animated GIFs that open
with PIL, have more than one frame, and repeat under the same seed.

Real parts: the smoke dataset, an agent, the environments' readable pictures, Pillow.
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from benchmark.agents import get_agent, make_config
from benchmark.data.batches import observation_shape
from benchmark.data.dataset import CraftDataset
from benchmark.protocols import EvalSettings, get_protocol
from benchmark.rollouts import (
    MAX_FRAMES,
    Episode,
    craftworld_episodes,
    draw_rollouts,
    navigation_episodes,
    write_gif,
)

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def dataset(smoke_dataset) -> CraftDataset:
    return CraftDataset.load(smoke_dataset)


def craft_agent():
    agent = get_agent("cpv-full")(make_config("cpv-full", {}), observation_shape("symbolic"),
                                  "cpu", 0)
    agent.eval_mode()
    return agent


def frames_of(path) -> list[np.ndarray]:
    with Image.open(path) as gif:
        assert gif.format == "GIF" and gif.is_animated
        frames = []
        for index in range(gif.n_frames):
            gif.seek(index)
            frames.append(np.asarray(gif.convert("RGB")))
    return frames


@pytest.mark.parametrize("protocol", ["2-skills", "1,1"])
def test_craftworld_rollouts_are_animated_gifs(protocol, dataset, tmp_path):
    settings = EvalSettings(seed=2)
    paths = draw_rollouts("craftworld", craft_agent(), dataset, get_protocol(protocol),
                          settings, "symbolic", 2, tmp_path)
    slug = get_protocol(protocol).slug
    assert [p.name for p in paths] == [f"{slug}-0.gif", f"{slug}-1.gif"]
    for path in paths:
        assert path.stat().st_size > 0
        frames = frames_of(path)
        assert len(frames) > 1
        assert len({frame.tobytes() for frame in frames}) > 1  # the world changes as it acts
    again = draw_rollouts("craftworld", craft_agent(), dataset, get_protocol(protocol),
                          settings, "symbolic", 2, tmp_path / "again")
    assert [p.read_bytes() for p in again] == [p.read_bytes() for p in paths]


def test_craftworld_episode_frames_follow_the_protocol(dataset):
    """Each episode shows its start and one frame per step, until its end or its step cap."""
    settings = EvalSettings(seed=0)
    episodes = craftworld_episodes(craft_agent(), dataset, get_protocol("2-skills"), settings,
                                   "symbolic", 3)
    assert len(episodes) == 3
    for episode in episodes:
        assert episode.cap == settings.cap(2)
        assert len(episode.frames) == episode.length + 1
        assert episode.success or episode.length == episode.cap
        assert episode.frames.shape[-1] == 3 and episode.frames.dtype == np.uint8


def test_long_episodes_are_thinned_to_the_frame_limit(tmp_path):
    frames = np.zeros((MAX_FRAMES * 2, 20, 24, 3), dtype=np.uint8)
    frames[:, :, :, 0] = np.arange(len(frames))[:, None, None] % 256
    path = write_gif(Episode(frames, False, len(frames) - 1, len(frames) - 1, ""), "long",
                     tmp_path / "long.gif")
    assert 1 < len(frames_of(path)) <= MAX_FRAMES


@pytest.fixture(scope="module")
def nav_dataset(tmp_path_factory):
    from benchmark.navigation.data import NavDataset, NavDatasetConfig, make_dataset

    folder, _ = make_dataset(NavDatasetConfig(num_samples=64, num_maps=4),
                             tmp_path_factory.mktemp("nav-data"), progress=False)
    return NavDataset.load(folder)


def test_navigation_rollouts_are_animated_gifs(nav_dataset, tmp_path):
    from benchmark.navigation.protocols import NavEvalSettings
    from benchmark.navigation.protocols import get_protocol as nav_protocol

    size = nav_dataset.config.grid_size
    agent = get_agent("cpv-full")(make_config("cpv-full", {}), (3, size, size), "cpu", 0)
    agent.eval_mode()
    settings = NavEvalSettings(seed=1)
    episodes = navigation_episodes(agent, nav_dataset, nav_protocol("procedural"), settings,
                                   "image", 2)
    for episode in episodes:
        assert len(episode.frames) == episode.length + 1 > 1
        assert episode.success or episode.length == episode.cap
    paths = draw_rollouts("navigation", agent, nav_dataset, nav_protocol("procedural"),
                          settings, "image", 2, tmp_path)
    assert [p.name for p in paths] == ["procedural-0.gif", "procedural-1.gif"]
    assert all(len(frames_of(path)) > 1 for path in paths)
