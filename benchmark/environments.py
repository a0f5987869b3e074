"""The environment registry: every environment the harness runs, registered under a name.

A suite names its environment (``environment = "navigation"``); the runner, the unit, the suite
loader and the reports look that name up here and drive the adapter they get through the
``Environment`` protocol below, never through an if-chain of names. An adapter is a class whose
instances hold nothing between calls; they bring one environment's data, batches, protocols,
evaluation, analysis and unit-key identity (benchmark/craftworld/harness.py,
benchmark/navigation/harness.py).

Adding an environment is one new module with its adapter and one line in ``BUILT_IN`` (in
``benchmark.environment_registry``, beside the names; or a
``register_environment`` call, for an environment defined outside this package). Built-in
adapters are named as "module:attribute" and imported when first asked for, so that loading a
suite does not import every environment.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

# The names and what each is registered as live in environment_registry, which the schema
# reads (this module's interface names modules that use the schema); they are offered here too.
from benchmark.environment_registry import (
    BUILT_IN,
    DEFAULT_ENVIRONMENT,
    check_environment,
    environment_names,
    register_environment,
    registered_adapter,
    unregister_environment,
)

if TYPE_CHECKING:
    import numpy as np
    import pandas as pd
    import torch
    from matplotlib.figure import Figure
    from pydantic import BaseModel

    from benchmark.agents import Agent
    from benchmark.evaluation import EpisodeSettings, EvalProtocol
    from benchmark.sampling import SplitSampler

class DataConfig(Protocol):
    """What the harness reads of any environment's dataset config."""

    @property
    def validation_fraction(self) -> float: ...
    def digest(self) -> str: ...
    def to_dict(self) -> dict[str, Any]: ...


class Dataset(Protocol):
    """What the harness reads of any environment's loaded dataset."""

    @property
    def config(self) -> DataConfig: ...
    @property
    def folder(self) -> Path: ...
    def split_indices(self, split: str) -> np.ndarray: ...


class PicturedEpisode(Protocol):
    """One evaluation episode as pictures (benchmark.rollouts.Episode is one)."""

    frames: np.ndarray
    """(T, H, W, 3) RGB, every frame it showed"""
    success: bool
    length: int


Analysis = tuple[dict[str, float], dict[str, "Figure"]]
"""an analysis's metrics and its figures by artifact file name"""

PresetTables = dict[str, type["BaseModel"]]
"""schema models of an environment's own preset tables, by table name ("dataset", "eval")"""

ConfigT = TypeVar("ConfigT", bound=DataConfig)
DatasetT = TypeVar("DatasetT", bound=Dataset)
ProtocolT = TypeVar("ProtocolT", bound="EvalProtocol")
SettingsT = TypeVar("SettingsT", bound="EpisodeSettings")


class Environment(Protocol[ConfigT, DatasetT, ProtocolT, SettingsT]):
    """What the harness needs from an environment. The tracking layout around it (tags,
    eval/<protocol>/ metrics, the per-episode table, checkpoints) is the same for every one."""

    name: str
    version: str

    @property
    def protocols(self) -> Mapping[str, ProtocolT]:
        """Its evaluation protocols by name (what ``bench suites`` lists)."""
        ...

    def get_protocol(self, name: str) -> ProtocolT:
        """A protocol by name or metric slug; BenchError naming the allowed ones."""
        ...

    def data_config(self, values: Mapping[str, Any]) -> ConfigT:
        """The dataset config of a preset's [dataset] table (unknown keys: BenchError)."""
        ...

    def load_dataset(self, config: ConfigT, root: Path, progress: bool
                     ) -> tuple[DatasetT, Path, bool]:
        """The dataset of ``config``, built under ``root`` unless cached: (dataset, its folder,
        whether the cached one was reused)."""
        ...

    def sampler(self, dataset: DatasetT, split: str, observation: str, device: torch.device,
                partners: bool = False) -> SplitSampler:
        """Training batches of a split ('train' or 'validation')."""
        ...

    def observation_shape(self, observation: str, dataset: DatasetT) -> tuple[int, int, int]:
        """Channels-first shape of what the agents see."""
        ...

    def frame_shape(self, observation: str, config: ConfigT) -> tuple[int, int, int]:
        """The same shape, from the dataset's config alone (before any dataset is built):
        an unknown observation is a one-line error."""
        ...

    def eval_settings(self, values: Mapping[str, Any]) -> SettingsT:
        """The eval settings of a preset's [eval] table."""
        ...

    def preset_tables(self) -> PresetTables:
        """The schemas (benchmark.schema.table_model) of a preset's [dataset] and [eval]
        tables in this environment, that the suite loader checks every preset against."""
        ...

    def with_map_set(self, eval_table: Mapping[str, Any], map_set: Path
                     ) -> dict[str, Any] | None:
        """A preset's [eval] table evaluating on the maps of the folder ``map_set`` (``bench
        run --map-set``), equal to ``eval_table`` when it reads that folder already; None for
        an environment whose protocols read no map set."""
        ...

    def check(self, protocols: tuple[str, ...], observation: str, settings: SettingsT,
              dataset_config: ConfigT) -> None:
        """Whatever else must hold before any run starts (BenchError when it does not)."""
        ...

    def run_protocol(self, agent: Agent, dataset: DatasetT, protocol: ProtocolT,
                     settings: SettingsT, observation: str, progress: bool) -> pd.DataFrame:
        """Every episode of one protocol, one row each (``success`` and ``length`` at least)."""
        ...

    def summarise(self, episodes: pd.DataFrame) -> dict[str, float]:
        """One protocol's episodes as the metrics logged under eval/<protocol>/."""
        ...

    def validation_scorer(self, dataset: DatasetT, protocols: tuple[str, ...],
                          settings: SettingsT, observation: str, episodes: int
                          ) -> Callable[[Agent], dict[str, float]]:
        """Validation while training (benchmark.validation): a scorer of ``episodes`` episodes
        per protocol built from the dataset's validation split, never from test episodes,
        returning the val/ metrics (``val/success`` among them)."""
        ...

    def rollout_episodes(self, agent: Agent, dataset: DatasetT, protocol: ProtocolT,
                         settings: SettingsT, observation: str, count: int
                         ) -> list[PicturedEpisode]:
        """``count`` evaluation episodes with every frame they showed as readable RGB pictures
        (a unit's rollout GIFs); none where the environment draws none."""
        ...

    def supports_analysis(self, agent: Agent) -> bool:
        """Whether ``analyse`` has an analysis for this agent here."""
        ...

    def analyse(self, agent: Agent, observation: str, settings: Mapping[str, Any],
                dataset_config: ConfigT) -> Analysis | None:
        """The agent's disentanglement analysis in this environment (its worlds drawn like
        those of the dataset the agent learnt from), or None when it has none."""
        ...

    def key_fields(self) -> dict[str, str]:
        """What a unit key holds of the environment (its name and version)."""
        ...


def get_environment(name: str) -> Environment[Any, Any, Any, Any]:
    """The adapter of the environment registered under ``name`` (a new instance each time:
    adapters hold no state, so that is cheap and never shared by accident)."""
    adapter = registered_adapter(name)
    if isinstance(adapter, str):
        module, _, attribute = adapter.partition(":")
        adapter = getattr(importlib.import_module(module), attribute)
    return adapter()


__all__ = ["BUILT_IN", "DEFAULT_ENVIRONMENT", "Analysis", "DataConfig", "Dataset", "Environment",
           "PicturedEpisode", "PresetTables", "check_environment", "environment_names",
           "get_environment", "register_environment", "unregister_environment"]
