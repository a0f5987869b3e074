"""The navigation environment as the runner sees it (``environment = "navigation"`` in a suite):
its datasets, batches, protocols and presets behind the same interface as CraftWorld's, so the
MLflow layout (tags, eval/<protocol>/ metrics, the per-episode table) is the same."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
import torch

from benchmark.errors import BenchError
from benchmark.navigation import protocols
from benchmark.navigation.data import NavBatchSampler, NavDataset, NavDatasetConfig, make_dataset
from benchmark.navigation.env import ENV_VERSION

OBSERVATION = "image"


class Navigation:
    name, version = "navigation", ENV_VERSION

    def __init__(self) -> None:
        self.config: NavDatasetConfig | None = None
        """the loaded dataset's config (the analysis draws its maps alike)"""

    def data_config(self, values: dict[str, Any]) -> NavDatasetConfig:
        return NavDatasetConfig.from_dict(values, "the preset's [dataset]")

    def load_dataset(self, config: NavDatasetConfig, root: Path, progress: bool
                     ) -> tuple[NavDataset, Path, bool]:
        folder, reused = make_dataset(config, root, progress=progress)
        self.config = config
        return NavDataset.load(folder), folder, reused

    def sampler(self, dataset: NavDataset, split: str, observation: str, device: torch.device,
                partners: bool = False) -> NavBatchSampler:
        return NavBatchSampler(dataset, split, observation, device, partners=partners)

    def observation_shape(self, observation: str, dataset: NavDataset) -> tuple[int, int, int]:
        _check_observation(observation)
        return (3, dataset.config.grid_size, dataset.config.grid_size)

    def get_protocol(self, name: str) -> protocols.NavProtocol:
        return protocols.get_protocol(name)

    def eval_settings(self, values: dict[str, Any]) -> protocols.NavEvalSettings:
        return protocols.NavEvalSettings.from_mapping(values)

    def check(self, names: tuple[str, ...], observation: str,
              settings: protocols.NavEvalSettings, config: NavDatasetConfig) -> None:
        """Up front, before any run starts: the observation, and a usable map set when a
        protocol evaluates on real maps."""
        _check_observation(observation)
        if any(protocols.get_protocol(name).worlds == "real" for name in names):
            protocols.real_windows(settings.map_set, config.grid_size, config.cell_size,
                                   settings.min_free)

    def run_protocol(self, agent, dataset: NavDataset, protocol: protocols.NavProtocol,
                     settings: protocols.NavEvalSettings, observation: str,
                     progress: bool) -> pd.DataFrame:
        return protocols.run_protocol(agent, dataset, protocol, settings, observation, progress)

    def summarise(self, episodes: pd.DataFrame) -> dict[str, float]:
        return protocols.summarise(episodes)

    def analyse(self, agent, observation: str, settings: dict[str, Any]):
        """SKILL agents (those with a latent to split) get navigation's disentanglement
        analysis; SKILL's own would draw CraftWorld demonstrations."""
        if not agent.can_embed or agent.latent_parts() is None or self.config is None:
            return None
        from benchmark.navigation.analysis import disentanglement
        from skill.analysis import AnalysisSettings

        try:
            chosen = AnalysisSettings(**settings)
        except TypeError as error:
            raise BenchError(f"bad analysis settings: {error}") from None
        metrics, figure = disentanglement(agent, self.config, chosen)
        return metrics, {"disentanglement.png": figure}


def _check_observation(observation: str) -> None:
    if observation != OBSERVATION:
        raise BenchError(f"navigation has one observation, {OBSERVATION!r}; got {observation!r}")
