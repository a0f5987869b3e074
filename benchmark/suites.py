"""Suites (what to run) and presets (how big), both declared in TOML files."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from benchmark.errors import BenchError
from benchmark.limits import known_keys
from benchmark.protocols import get_protocol
from benchmark.storage import confined_name

SUITE_KEYS = {"name", "description", "agents", "protocols", "seeds", "preset", "agent_config",
              "observation", "environment", "presets", "reference_results"}
PRESET_KEYS = {"description", "observation", "device", "imitation_samples", "dataset", "train",
               "eval", "analysis"}
OBSERVATIONS = ("image", "symbolic")
DEFAULT_ENVIRONMENT = "craftworld"
ENVIRONMENTS = (DEFAULT_ENVIRONMENT, "navigation")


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


def protocol_lookup(environment: str):
    """The protocol getter of an environment (navigation's is imported only when asked for)."""
    if environment == "navigation":
        from benchmark.navigation.protocols import get_protocol as navigation_protocol

        return navigation_protocol
    return get_protocol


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
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise BenchError(f"malformed suite file {path}: {error}") from None
    except OSError as error:
        raise BenchError(f"cannot read suite file {path}: {error.strerror}") from None
    except UnicodeDecodeError as error:
        raise BenchError(f"suite file {path} is not UTF-8 text ({error.reason} at byte "
                         f"{error.start})") from None


def load_suite(name_or_path: str) -> Suite:
    """A built-in suite by name, or a suite file by path."""
    path = Path(name_or_path)
    if not (path.suffix == ".toml" or path.exists()):
        if name_or_path not in builtin_suites():
            raise BenchError(f"unknown suite {name_or_path!r}; allowed: "
                             f"{', '.join(builtin_suites())} or a path to a .toml file")
        path = _suite_folder() / f"{name_or_path}.toml"
    if not path.is_file():
        raise BenchError(f"suite file {path} does not exist")
    data = _read_toml(path)
    unknown = set(data) - SUITE_KEYS
    if unknown:
        raise BenchError(f"suite file {path}: unknown key {sorted(unknown)[0]!r}; allowed: "
                         f"{', '.join(sorted(SUITE_KEYS))}")
    try:
        suite = Suite(
            name=confined_name(data.get("name", path.stem), f"suite file {path}: name"),
            agents=tuple(_strings(data["agents"], "agents", path)),
            protocols=tuple(_strings(data["protocols"], "protocols", path)),
            seeds=tuple(_integers(data.get("seeds", [0]), path)),
            preset=str(data.get("preset", "cpu")),
            description=str(data.get("description", "")),
            agent_config=_tables(data.get("agent_config", {}), "agent_config", path,
                                 "[agent_config.AGENT] tables of config fields"),
            observation=data.get("observation"),
            environment=str(data.get("environment", DEFAULT_ENVIRONMENT)),
            presets=_tables(data.get("presets", {}), "presets", path,
                            "[presets.NAME] tables of preset settings"),
            reference_results=tuple(_list_of_tables(data.get("reference_results", []),
                                                    "reference_results", path)),
        )
    except KeyError as error:
        raise BenchError(f"suite file {path}: missing key {error.args[0]!r}") from None
    if suite.environment not in ENVIRONMENTS:
        raise BenchError(f"suite file {path}: environment {suite.environment!r}; allowed: "
                         f"{', '.join(ENVIRONMENTS)}")
    for protocol in suite.protocols:
        protocol_lookup(suite.environment)(protocol)
    if suite.observation is not None and suite.observation not in OBSERVATIONS:
        raise BenchError(f"suite file {path}: observation {suite.observation!r}; allowed: "
                         f"{', '.join(OBSERVATIONS)}")
    return suite


def _strings(value: Any, key: str, path: Path) -> list[str]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise BenchError(f"suite file {path}: {key} must be a non-empty list of strings, "
                         f"got {value!r}")
    return value


def _tables(value: Any, key: str, path: Path, allowed: str) -> dict[str, dict[str, Any]]:
    """A table whose every value is itself a table (agent_config, presets)."""
    if not isinstance(value, dict):
        raise BenchError(f"suite file {path}: {key} must be a table of tables ({allowed}), "
                         f"got {value!r}")
    for name, entry in value.items():
        if not isinstance(entry, dict):
            raise BenchError(f"suite file {path}: {key}.{name} must be a table ({allowed}), "
                             f"got {entry!r}")
    return dict(value)


def _list_of_tables(value: Any, key: str, path: Path) -> list[dict[str, Any]]:
    if not isinstance(value, list) or not all(isinstance(entry, dict) for entry in value):
        raise BenchError(f"suite file {path}: {key} must be an array of tables "
                         f"([[{key}]] entries), got {value!r}")
    return value


def _integers(value: Any, path: Path) -> list[int]:
    if (not isinstance(value, list) or not value
            or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0
                       for v in value)):
        raise BenchError(f"suite file {path}: seeds must be a non-empty list of non-negative "
                         f"integers, got {value!r}")
    return value


def builtin_presets() -> list[str]:
    return sorted(_read_toml(_suite_folder() / "presets.toml"))


def load_preset(name: str, presets: dict[str, Any] | None = None) -> Preset:
    """A preset of presets.toml, or of ``presets`` (a suite's own) when given."""
    presets = presets or _read_toml(_suite_folder() / "presets.toml")
    confined_name(name, "preset name")  # it names runs and folders
    if name not in presets:
        raise BenchError(f"unknown preset {name!r}; allowed: {', '.join(sorted(presets))}")
    data = presets[name]
    if not isinstance(data, dict):
        raise BenchError(f"preset {name} must be a table of settings, got {data!r}")
    unknown = set(data) - PRESET_KEYS
    if unknown:
        raise BenchError(f"preset {name}: unknown key {sorted(unknown)[0]!r}")
    if data.get("observation") not in OBSERVATIONS:
        raise BenchError(f"preset {name}: observation {data.get('observation')!r}; allowed: "
                         f"{', '.join(OBSERVATIONS)}")
    samples = data.get("imitation_samples", 1024)
    if not isinstance(samples, int) or isinstance(samples, bool) or samples < 1:
        raise BenchError(f"preset {name}: imitation_samples must be a positive integer, got "
                         f"{samples!r}")
    for key in ("dataset", "train", "eval", "analysis"):
        if not isinstance(data.get(key, {}), dict):
            raise BenchError(f"preset {name}: {key} must be a table ([...{key}] settings), "
                             f"got {data[key]!r}")
    for key in ("device", "description"):
        if not isinstance(data.get(key, ""), str):
            raise BenchError(f"preset {name}: {key} must be a string, got {data[key]!r}")
    from benchmark.training import TrainSettings  # here: suites stay light to import

    _check_settings(f"preset {name}: [train]", data.get("train", {}), TrainSettings)
    return Preset(name=name, observation=data["observation"], device=data.get("device", "cpu"),
                  imitation_samples=int(data.get("imitation_samples", 1024)),
                  dataset=dict(data.get("dataset", {})), train=dict(data.get("train", {})),
                  eval=dict(data.get("eval", {})), description=data.get("description", ""),
                  analysis=dict(data.get("analysis", {})))


def _check_settings(what: str, values: dict[str, Any], settings: type) -> None:
    """Every key of ``values`` is a field of the dataclass ``settings``, and every value has
    the type of that field's default (an integer where a count belongs, a finite number where a
    rate does): a one-line error here, not a TypeError from deep inside a run."""
    defaults = {}
    for item in dataclasses.fields(settings):
        if item.default is not dataclasses.MISSING:
            defaults[item.name] = item.default
        elif item.default_factory is not dataclasses.MISSING:
            defaults[item.name] = item.default_factory()
        else:
            defaults[item.name] = None
    known_keys(what, values, set(defaults))
    for key, value in values.items():
        default, bad = defaults[key], None
        if isinstance(default, bool):
            bad = None if isinstance(value, bool) else "true or false"
        elif isinstance(default, int):
            bad = None if isinstance(value, int) and not isinstance(value, bool) else (
                "an integer")
        elif isinstance(default, float):
            fine = isinstance(value, int | float) and not isinstance(value, bool)
            bad = None if fine and math.isfinite(value) else "a finite number"
        elif isinstance(default, str):
            bad = None if isinstance(value, str) else "a string"
        if bad:
            raise BenchError(f"{what}: {key} must be {bad}, got {value!r:.60}")


def preset_for(suite: Suite, preset_name: str | None = None,
               observation: str | None = None) -> Preset:
    """The preset a run uses: named (or the suite's), observation overridden by the suite file
    and then by the command line."""
    preset = load_preset(preset_name or suite.preset, suite.presets or None)
    chosen = observation or suite.observation
    if chosen is None:
        return preset
    if chosen not in OBSERVATIONS:
        raise BenchError(f"unknown observation {chosen!r}; allowed: {', '.join(OBSERVATIONS)}")
    return dataclasses.replace(preset, observation=chosen)
