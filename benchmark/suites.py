"""Suites (what to run) and presets (how big), both declared in TOML files."""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from benchmark import limits, schema
from benchmark.environments import DEFAULT_ENVIRONMENT, get_environment
from benchmark.errors import BenchError
from benchmark.schema import OBSERVATIONS

if TYPE_CHECKING:
    from collections.abc import Callable

    from benchmark.evaluation import EvalProtocol


@dataclass(frozen=True)
class Suite:
    name: str
    agents: tuple[str, ...]
    protocols: tuple[str, ...]
    seeds: tuple[int, ...]
    preset: str
    description: str = ""
    agent_config: dict[str, dict[str, Any]] = field(default_factory=dict)
    """per-agent config overrides, e.g. [agent_config.cpv-full] learning_rate = 3e-4"""
    observation: str | None = None
    """'image' or 'symbolic' to override the preset's observation"""
    environment: str = DEFAULT_ENVIRONMENT
    """'craftworld' or 'navigation': whose data, protocols and presets the suite uses"""
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)
    """the suite's own presets ([presets.smoke] ...), used instead of presets.toml when given"""
    reference_results: tuple[dict[str, Any], ...] = ()
    """figures cited from the literature ([[reference_results]]), logged, never reproduced"""


def protocol_lookup(environment: str) -> Callable[[str], EvalProtocol]:
    """The protocol getter of a registered environment (benchmark.environments imports an
    environment only when it is asked for)."""
    return get_environment(environment).get_protocol


@dataclass(frozen=True)
class Preset:
    name: str
    observation: str
    device: str
    imitation_samples: int
    dataset: dict[str, Any]
    train: dict[str, Any]
    eval: dict[str, Any]
    description: str = ""
    analysis: dict[str, Any] = field(default_factory=dict)
    """settings of an agent's own analysis (SKILL: skill.analysis.AnalysisSettings)"""

    def to_dict(self) -> dict[str, Any]:
        return {"observation": self.observation, "device": self.device,
                "imitation_samples": self.imitation_samples, "dataset": self.dataset,
                "train": self.train, "eval": self.eval, "analysis": self.analysis}


def _suite_folder() -> Path:
    return Path(str(resources.files("benchmark") / "suites"))


def builtin_suites() -> list[str]:
    return sorted(p.stem for p in _suite_folder().glob("*.toml") if p.stem != "presets")


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = schema.read_text(path, f"suite file {path}")
        return schema.check_nesting(tomllib.loads(text), f"suite file {path}")
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise BenchError(f"suite file {path} nests tables or lists deeper than "
                         f"{limits.MAX_NESTING_DEPTH} levels (limit MAX_NESTING_DEPTH)") from None
    except tomllib.TOMLDecodeError as error:
        raise BenchError(f"malformed suite file {path}: {error}") from None
    except OSError as error:
        raise BenchError(f"cannot read suite file {path}: {error.strerror}") from None
    except UnicodeDecodeError as error:
        raise BenchError(f"suite file {path} is not UTF-8 text ({error.reason} at byte "
                         f"{error.start})") from None


def is_suite_file(name_or_path: str) -> bool:
    """Whether ``name_or_path`` is a suite file's path (as load_suite reads it), not a name."""
    path = Path(name_or_path)
    return path.suffix == ".toml" or path.is_file()  # a folder named sota hides no suite


def has_definition(name_or_path: str) -> bool:
    """Whether load_suite can read the suite's definition: a built-in name or a suite file (a
    store may also hold runs of suites that are neither)."""
    return name_or_path in builtin_suites() or is_suite_file(name_or_path)


def suite_name(name_or_path: str) -> str:
    """The name a suite's runs are stored under: a suite file's own name (its ``name``, else
    the file's stem), or the name given (a store may hold suites that are not built in)."""
    return load_suite(name_or_path).name if is_suite_file(name_or_path) else name_or_path


def load_suite(name_or_path: str) -> Suite:
    """A built-in suite by name, or a suite file by path, checked against schema.SuiteTable
    (its own presets against the environment's preset table, its agent_config tables against
    each agent's config schema)."""
    path = Path(name_or_path)
    if not is_suite_file(name_or_path):
        if name_or_path not in builtin_suites():
            raise BenchError(f"unknown suite {name_or_path!r}; allowed: "
                             f"{', '.join(builtin_suites())} or a path to a .toml file")
        path = _suite_folder() / f"{name_or_path}.toml"
    schema.check_readable_file(path, "suite file")
    what = f"suite file {path}"
    data = _read_toml(path)
    table = schema.validated(schema.SuiteTable, data, what)
    for protocol in table.protocols:
        protocol_lookup(table.environment)(protocol)
    from benchmark.agents import make_config  # here: the agent registry imports every agent

    for agent, values in data.get("agent_config", {}).items():
        make_config(agent, values, what, f"agent_config.{agent}")
    presets = data.get("presets", {})
    for name in presets:
        load_preset(name, presets, table.environment, what, f"presets.{name}")
    # The tables as written (validated, never rewritten): unit keys and params hash them.
    name = table.name or schema.plain_name(path.stem, f"{what} has no name, and its stem")
    return Suite(name=name, agents=tuple(table.agents),
                 protocols=tuple(table.protocols), seeds=tuple(table.seeds),
                 preset=table.preset, description=table.description,
                 agent_config=dict(data.get("agent_config", {})),
                 observation=table.observation, environment=table.environment,
                 presets=dict(presets),
                 reference_results=tuple(data.get("reference_results", [])))


def builtin_presets() -> list[str]:
    return sorted(_read_toml(_suite_folder() / "presets.toml"))


def load_preset(name: str, presets: dict[str, Any] | None = None,
                environment: str = DEFAULT_ENVIRONMENT, what: str | None = None,
                at: str = "") -> Preset:
    """A preset of presets.toml, or of ``presets`` (a suite's own) when given, checked against
    the ``environment``'s preset table (``preset_table``); ``what`` and ``at`` name the file
    and the table the preset sits in, for errors."""
    presets = presets or _read_toml(_suite_folder() / "presets.toml")
    name = schema.plain_name(name, "preset name")  # it names runs and folders
    if name not in presets:
        raise BenchError(f"unknown preset {name!r}; allowed: {', '.join(sorted(presets))}")
    data = presets[name]
    table = schema.validated(preset_table(environment), data, what or f"preset {name}", at)
    for protocol in table.eval.episode_counts:
        protocol_lookup(environment)(protocol)
    return Preset(name=name, observation=table.observation, device=table.device,
                  imitation_samples=table.imitation_samples,
                  dataset=dict(data.get("dataset", {})), train=dict(data.get("train", {})),
                  eval=dict(data.get("eval", {})), description=table.description,
                  analysis=dict(data.get("analysis", {})))


def preset_table(environment: str) -> type:
    """The schema of an ``environment``'s presets: schema.preset_model over its own [dataset]
    and [eval] tables (the registered adapter's ``preset_tables``) and the [train] and
    [analysis] tables every environment shares (schema.TRAIN ... say what each field may
    hold)."""
    from benchmark.training import TrainSettings  # here: suites stay light to import
    from skill.analysis import AnalysisSettings

    own = get_environment(environment).preset_tables()
    return schema.preset_model((("dataset", own["dataset"]),
                                ("train", schema.table_model(TrainSettings, schema.TRAIN)),
                                ("eval", own["eval"]),
                                ("analysis", schema.table_model(AnalysisSettings,
                                                                schema.ANALYSIS))))


def check_episodes(suite: Suite, preset: Preset) -> None:
    """The episodes a unit of ``suite`` evaluates under ``preset``, per protocol and in all,
    within limits.MAX_EPISODES and MAX_EPISODES_TOTAL (each protocol's episodes step in one
    batch): the reference's counts times episodes_scale, or the preset's episode_counts."""
    scale = preset.eval.get("episodes_scale", 1.0)
    fixed = preset.eval.get("episode_counts", {})
    total = 0
    for name in suite.protocols:
        protocol = protocol_lookup(suite.environment)(name)
        episodes = fixed.get(protocol.name, max(1, round(protocol.episodes * scale)))
        if episodes > limits.MAX_EPISODES:
            raise BenchError(f"preset {preset.name}: protocol {name} would run {episodes} "
                             f"episodes; allowed: at most {limits.MAX_EPISODES} (limit "
                             "MAX_EPISODES)")
        total += episodes
    if total > limits.MAX_EPISODES_TOTAL:
        raise BenchError(f"preset {preset.name}: the suite's protocols would run {total} "
                         f"episodes; allowed: at most {limits.MAX_EPISODES_TOTAL} (limit "
                         "MAX_EPISODES_TOTAL)")


def preset_for(suite: Suite, preset_name: str | None = None,
               observation: str | None = None) -> Preset:
    """The preset a run uses: named (or the suite's), observation overridden by the suite file
    and then by the command line."""
    preset = load_preset(preset_name or suite.preset, suite.presets or None, suite.environment)
    check_episodes(suite, preset)
    chosen = observation or suite.observation
    if chosen is None:
        return preset
    if chosen not in OBSERVATIONS:
        raise BenchError(f"unknown observation {chosen!r}; allowed: {', '.join(OBSERVATIONS)}")
    return dataclasses.replace(preset, observation=chosen)


def preset_on_map_set(environment: str, preset: Preset, map_set: Path) -> Preset | None:
    """``preset`` evaluating on the maps of ``map_set`` (`bench run --map-set`): the same
    preset where it reads that folder already (unit keys unchanged), None for an environment
    whose protocols read no map set. A run on another map set has it in its unit key, so
    `bench run` and the report's key sets both make the preset here."""
    table = get_environment(environment).with_map_set(preset.eval, map_set)
    if table is None:
        return None
    return preset if table == preset.eval else dataclasses.replace(preset, eval=table)
