"""CraftWorld as the harness sees it (the default environment, registered as "craftworld" in
benchmark/environments.py): its datasets, batches, protocols and SKILL's analysis behind the
``environments.Environment`` interface, beside navigation's adapter of the same shape.

Module functions are looked up at call time, so that a test may patch
``benchmark.craftworld.harness.run_protocol`` to inject a fault into a real run.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd
import torch

from benchmark import schema
from benchmark.agents import Agent
from benchmark.craftworld.env import ENV_VERSION
from benchmark.data.batches import BatchSampler, observation_shape
from benchmark.data.dataset import CraftDataset, DatasetConfig, make_dataset
from benchmark.data.dataset import table as dataset_table
from benchmark.protocols import (
    PROTOCOLS,
    EvalSettings,
    Protocol,
    get_protocol,
    run_protocol,
    summarise,
)
from benchmark.rollouts import Episode, craftworld_episodes

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from benchmark.environments import PresetTables


class CraftWorld:
    name, version = "craftworld", ENV_VERSION
    protocols: Mapping[str, Protocol] = PROTOCOLS

    def get_protocol(self, name: str) -> Protocol:
        return get_protocol(name)

    def data_config(self, values: Mapping[str, Any]) -> DatasetConfig:
        return DatasetConfig.from_dict(dict(values), "the preset's [dataset]")

    def load_dataset(self, config: DatasetConfig, root: Path, progress: bool
                     ) -> tuple[CraftDataset, Path, bool]:
        folder, reused = make_dataset(config, root, progress=progress)
        return CraftDataset.load(folder), folder, reused

    def sampler(self, dataset: CraftDataset, split: str, observation: str,
                device: torch.device, partners: bool = False) -> BatchSampler:
        return BatchSampler(dataset, split, observation, device, partners=partners)

    def observation_shape(self, observation: str, dataset: CraftDataset
                          ) -> tuple[int, int, int]:
        return observation_shape(observation)

    def frame_shape(self, observation: str, config: DatasetConfig) -> tuple[int, int, int]:
        return observation_shape(observation)

    def eval_settings(self, values: Mapping[str, Any]) -> EvalSettings:
        return EvalSettings.from_mapping(values)

    def preset_tables(self) -> PresetTables:
        return {"dataset": dataset_table(),
                "eval": schema.table_model(EvalSettings, schema.CRAFT_EVAL)}

    def with_map_set(self, eval_table: Mapping[str, Any], map_set: Path) -> None:
        return None  # its worlds are generated: no map set to read

    def check(self, protocols: tuple[str, ...], observation: str, settings: EvalSettings,
              dataset_config: DatasetConfig) -> None:
        pass  # the suite and preset loaders have checked everything CraftWorld needs

    def run_protocol(self, agent: Agent, dataset: CraftDataset, protocol: Protocol,
                     settings: EvalSettings, observation: str, progress: bool
                     ) -> pd.DataFrame:
        return run_protocol(agent, dataset, protocol, settings, observation, progress)

    def summarise(self, episodes: pd.DataFrame) -> dict[str, float]:
        return summarise(episodes)

    def validation_scorer(self, dataset: CraftDataset, protocols: tuple[str, ...],
                          settings: EvalSettings, observation: str, episodes: int
                          ) -> Callable[[Agent], dict[str, float]]:
        from benchmark.validation import craftworld_scorer

        return craftworld_scorer(self, dataset, protocols, settings, observation, episodes)

    def rollout_episodes(self, agent: Agent, dataset: CraftDataset, protocol: Protocol,
                         settings: EvalSettings, observation: str, count: int
                         ) -> list[Episode]:
        return craftworld_episodes(agent, dataset, protocol, settings, observation, count)

    def supports_analysis(self, agent: Agent) -> bool:
        """SKILL's own analysis draws CraftWorld demonstrations: the agents that have one."""
        return type(agent).analyse is not Agent.analyse

    def analyse(self, agent: Agent, observation: str, settings: Mapping[str, Any],
                dataset_config: DatasetConfig) -> tuple[dict[str, float], dict[str, Figure]] | None:
        return agent.analyse(observation, settings)  # its own worlds, whatever the dataset

    def key_fields(self) -> dict[str, str]:
        # CraftWorld's keys hold its version only, as they did before environments had names,
        # so that stored CraftWorld runs keep their keys.
        return {"env": ENV_VERSION}
