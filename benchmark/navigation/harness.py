"""The navigation environment as the harness sees it (``environment = "navigation"`` in a suite,
registered in benchmark/environments.py): its datasets, batches, protocols and analysis behind
the ``environments.Environment`` interface, like CraftWorld's, so the MLflow layout (tags,
eval/<protocol>/ metrics, the per-episode table) is the same."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd
import torch

from benchmark import schema
from benchmark.agents import Agent
from benchmark.errors import BenchError
from benchmark.navigation import protocols as nav_protocols
from benchmark.navigation.data import NavBatchSampler, NavDataset, NavDatasetConfig, make_dataset
from benchmark.navigation.env import ENV_VERSION
from benchmark.rollouts import Episode, navigation_episodes

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from benchmark.environments import PresetTables

OBSERVATION = "image"


class Navigation:
    name, version = "navigation", ENV_VERSION
    protocols: Mapping[str, nav_protocols.NavProtocol] = nav_protocols.PROTOCOLS

    def data_config(self, values: Mapping[str, Any]) -> NavDatasetConfig:
        return NavDatasetConfig.from_dict(dict(values), "the preset's [dataset]")

    def load_dataset(self, config: NavDatasetConfig, root: Path, progress: bool
                     ) -> tuple[NavDataset, Path, bool]:
        folder, reused = make_dataset(config, root, progress=progress)
        return NavDataset.load(folder), folder, reused

    def sampler(self, dataset: NavDataset, split: str, observation: str, device: torch.device,
                partners: bool = False) -> NavBatchSampler:
        return NavBatchSampler(dataset, split, observation, device, partners=partners)

    def observation_shape(self, observation: str, dataset: NavDataset) -> tuple[int, int, int]:
        return self.frame_shape(observation, dataset.config)

    def frame_shape(self, observation: str, config: NavDatasetConfig) -> tuple[int, int, int]:
        _check_observation(observation)
        return (3, config.grid_size, config.grid_size)

    def get_protocol(self, name: str) -> nav_protocols.NavProtocol:
        return nav_protocols.get_protocol(name)

    def eval_settings(self, values: Mapping[str, Any]) -> nav_protocols.NavEvalSettings:
        return nav_protocols.NavEvalSettings.from_mapping(values)

    def preset_tables(self) -> PresetTables:
        return {"dataset": schema.table_model(NavDatasetConfig, schema.NAV_DATASET),
                "eval": schema.table_model(nav_protocols.NavEvalSettings, schema.NAV_EVAL)}

    def with_map_set(self, eval_table: Mapping[str, Any], map_set: Path) -> dict[str, Any]:
        """The real-maps protocol's map set: another folder is another evaluation, part of the
        units' keys (as it should be); the folder the table reads already keeps them."""
        current = Path(eval_table.get("map_set", nav_protocols.DEFAULT_MAP_SET))
        return dict(eval_table) if current == map_set else {**eval_table,
                                                            "map_set": str(map_set)}

    def check(self, names: tuple[str, ...], observation: str,
              settings: nav_protocols.NavEvalSettings, config: NavDatasetConfig) -> None:
        """Up front, before any run starts: the observation, and a usable map set when a
        protocol evaluates on real maps."""
        _check_observation(observation)
        if any(nav_protocols.get_protocol(name).worlds == "real" for name in names):
            nav_protocols.real_windows(settings.map_set, config.grid_size, config.cell_size,
                                   settings.min_free)

    def run_protocol(self, agent: Agent, dataset: NavDataset, protocol: nav_protocols.NavProtocol,
                     settings: nav_protocols.NavEvalSettings, observation: str,
                     progress: bool) -> pd.DataFrame:
        return nav_protocols.run_protocol(agent, dataset, protocol, settings, observation, progress)

    def summarise(self, episodes: pd.DataFrame) -> dict[str, float]:
        return nav_protocols.summarise(episodes)

    def validation_scorer(self, dataset: NavDataset, protocols: tuple[str, ...],
                          settings: nav_protocols.NavEvalSettings, observation: str,
                          episodes: int) -> Callable[[Agent], dict[str, float]]:
        """The validation samples' own tasks on their training maps, whatever the protocols."""
        from benchmark.validation import navigation_scorer

        return navigation_scorer(dataset, settings, episodes)

    def rollout_episodes(self, agent: Agent, dataset: NavDataset,
                         protocol: nav_protocols.NavProtocol,
                         settings: nav_protocols.NavEvalSettings, observation: str, count: int
                         ) -> list[Episode]:
        return navigation_episodes(agent, dataset, protocol, settings, observation, count)

    def supports_analysis(self, agent: Agent) -> bool:
        """SKILL agents (those with a latent split in two parts) get navigation's own
        disentanglement analysis (SKILL's own would draw CraftWorld demonstrations)."""
        return agent.can_embed and agent.latent_parts() is not None

    def analyse(self, agent: Agent, observation: str, settings: Mapping[str, Any],
                dataset_config: NavDatasetConfig
                ) -> tuple[dict[str, float], dict[str, Figure]] | None:
        """On maps drawn like those of ``dataset_config`` (their size, cells and seed)."""
        if not self.supports_analysis(agent):
            return None
        from benchmark.navigation.analysis import disentanglement
        from skill.analysis import AnalysisSettings

        chosen = AnalysisSettings.from_mapping(settings)
        metrics, figure = disentanglement(agent, dataset_config, chosen)
        return metrics, {"disentanglement.png": figure}

    def key_fields(self) -> dict[str, str]:
        return {"environment": self.name, "env": self.version}


def _check_observation(observation: str) -> None:
    if observation != OBSERVATION:
        raise BenchError(f"navigation has one observation, {OBSERVATION!r}; got {observation!r}")
