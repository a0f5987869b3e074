"""What every file and table the harness reads may hold, in one place: suites, presets (every
table), agent configs, map YAMLs, dataset manifests and checkpoint metadata.

Each kind is a pydantic model (or, for agent configs, one derived from the agent's own
dataclass): unknown keys are refused, types are strict (no "2000" or 20.5 for an integer, no
true for a number), numbers finite, and every count bounded by the limits of
``benchmark.limits``. ``validated`` turns the first violation into one BenchError line naming
the file, the key path, the bad value and what is allowed (the limit too, where one applies).
Command-line values (``flag``) are checked against the same types, so ``--episodes`` and a
preset's episode counts, ``--seeds`` and a suite's seeds allow the same and say it alike.

The models only check: callers keep the tables they read (unit keys and logged params are
computed from those, so they do not change for any valid input) and build their dataclasses
from them. A settings dataclass (``Settings``: TrainSettings, the eval settings, the dataset
configs) names its table's bounds and rules and is checked against them whenever it is made,
from a file or in code, so no module keeps a hand-written check of its own values. The allowed
choices (learning-rate schedules, precisions, criteria ...) are defined here and imported by
the modules that act on them.

This module sits low in the house (it imports only ``limits``, ``errors`` and the environment
registry, which imports nothing else of ours) so that dataset, agent and map code can use it
without an import cycle.
"""

import dataclasses
import io
import math
import os
import stat
import types
import typing
from collections.abc import Callable, Mapping
from functools import cache
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Self, Union

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    create_model,
    model_validator,
)

from benchmark import limits
from benchmark.environment_registry import DEFAULT_ENVIRONMENT, environment_names
from benchmark.errors import BenchError

STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)
"""Unknown keys refused, no type coercion, finite numbers only."""
LAX = ConfigDict(extra="forbid", strict=False, allow_inf_nan=False, frozen=True)
"""For values that arrive as text by design (MLflow params, command-line values): "2000" may
stand for 2000, but the range, the finiteness and the known keys are checked all the same."""

# The allowed choices, here once; the modules that act on them import them from here.
OBSERVATIONS = ("image", "symbolic")
LR_SCHEDULES = ("constant", "cosine")
PRECISIONS = ("auto", "float32", "bfloat16")
ACCELERATIONS = ("plain", "channels-last")
CRITERIA = ("inclusion", "ordered")
EXPERT_STYLES = ("reference", "clean")
MAP_MODES = ("trinary", "scale", "raw")
MAX_SKILL_LIST = 16
"""the longest skill list of a CraftWorld demonstration or test reference (the paper's 16)"""


@dataclasses.dataclass(frozen=True)
class Limit:
    """Annotation marker: the bound of this value is ``benchmark.limits.<name>``."""

    name: str


@dataclasses.dataclass(frozen=True)
class Allowed:
    """Annotation marker: what a value of this type may be, in words (for a pattern)."""

    text: str


def integer(low: int, high: int, limit: str | None = None) -> Any:
    """An integer type in ``low..high`` (``limit``: the name of the limit that is ``high``)."""
    return Annotated[int, Field(ge=low, le=high), *([Limit(limit)] if limit else [])]


def number(*, gt: float | None = None, ge: float | None = None, lt: float | None = None,
           le: float | None = None, limit: str | None = None) -> Any:
    """A finite number type within the bounds given."""
    return Annotated[float, Field(gt=gt, ge=ge, lt=lt, le=le), *([Limit(limit)] if limit else [])]


Seed = integer(0, limits.MAX_SEED, "MAX_SEED")
Samples = integer(1, limits.MAX_DATASET_SAMPLES, "MAX_DATASET_SAMPLES")
Steps = integer(1, limits.MAX_TRAIN_STEPS, "MAX_TRAIN_STEPS")
BatchSize = integer(1, limits.MAX_BATCH_SIZE, "MAX_BATCH_SIZE")
Width = integer(1, limits.MAX_NETWORK_WIDTH, "MAX_NETWORK_WIDTH")
PolicyLayers = integer(1, limits.MAX_POLICY_HIDDEN_LAYERS, "MAX_POLICY_HIDDEN_LAYERS")
Episodes = integer(1, limits.MAX_EPISODES, "MAX_EPISODES")
EpisodeSteps = integer(1, limits.MAX_EPISODE_STEPS, "MAX_EPISODE_STEPS")
Fraction = number(ge=0, lt=1)
Positive = number(gt=0)
NonNegative = number(ge=0)
SkillListLength = integer(1, MAX_SKILL_LIST)
Text = Annotated[str, Field(max_length=10_000)]
Name = Annotated[str, Field(min_length=1, max_length=200)]


def _no_climbing(value: str) -> str:
    if ".." in value:
        raise ValueError(f"{value!r:.80} is not a plain name (no '..')")
    return value


PlainName = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$"),
                      AfterValidator(_no_climbing),
                      Allowed("a plain name: up to 100 letters, digits, '.', '_' and '-', "
                              "starting with a letter or digit (no '/' and no '..')")]
"""a name that becomes one path component (a suite's, a preset's: they name runs and folders):
up to 100 letters, digits, '.', '_' and '-', starting with a letter or digit, never '..'"""
Device = Annotated[str, Field(pattern=r"^(cpu|cuda|cuda:[0-9]{1,3})$"),
                   Allowed("cpu, cuda or cuda:N")]
Rate = number(gt=0, le=limits.MAX_LEARNING_RATE, limit="MAX_LEARNING_RATE")
"""a learning rate: above 0, at most MAX_LEARNING_RATE"""
Weight = number(ge=0, le=limits.MAX_LOSS_WEIGHT, limit="MAX_LOSS_WEIGHT")
"""a loss weight or margin: 0 (off) up to MAX_LOSS_WEIGHT"""
CellSize = number(gt=0, le=limits.MAX_CELL_METRES, limit="MAX_CELL_METRES")
"""metres per navigation cell"""


def _registered(name: str) -> str:
    """The registry, not a list kept here, knows the environments: one registered by a plugin
    (or a test) may be named in a suite file and a manifest like the built-in ones."""
    registered = environment_names()
    if name not in registered:
        raise ValueError(f"{name!r:.80} is not a registered environment; allowed: "
                         f"{', '.join(registered)}")
    return name


EnvironmentName = Annotated[str, AfterValidator(_registered),
                            Allowed("the name of a registered environment (bench suites "
                                    "lists them)")]
"""the name of an environment of the registry (benchmark.environments)"""


class Table(BaseModel):
    model_config = STRICT


# --- presets ------------------------------------------------------------------------------
# A preset's tables are read into dataclasses that other modules own (TrainSettings,
# DatasetConfig, ...): those keep the field list and the defaults, and these tables say what
# each field may hold. A field named in no table keeps its dataclass type, strictly checked.
TRAIN = {  # [train]: benchmark.training.TrainSettings
    "steps": Steps, "batch_size": BatchSize, "checkpoint_every": Steps, "log_every": Steps,
    "seed": Seed, "lr_schedule": Literal[LR_SCHEDULES], "precision": Literal[PRECISIONS],
    "warmup_steps": integer(0, limits.MAX_TRAIN_STEPS, "MAX_TRAIN_STEPS"),
    "acceleration": Literal[ACCELERATIONS],
    "validate_every": integer(0, limits.MAX_TRAIN_STEPS, "MAX_TRAIN_STEPS"),
    "validation_episodes": Episodes, "eval_checkpoint": Literal["last", "best"],
    "rollout_episodes": integer(0, 16), "rollout_protocol": Annotated[str, Field(max_length=100)],
}
CRAFT_DATASET = {  # [dataset] and a manifest's config: benchmark.data.dataset.DatasetConfig
    "num_samples": Samples, "min_skills": SkillListLength, "max_skills": SkillListLength,
    "expert_style": Literal[EXPERT_STYLES], "validation_fraction": Fraction,
    "test_references_per_skill": integer(1, limits.MAX_TEST_REFERENCES, "MAX_TEST_REFERENCES"),
    "test_lengths": Annotated[list[SkillListLength], Field(min_length=1,
                                                           max_length=MAX_SKILL_LIST)],
    "seed": Seed,
}
NAV_DATASET = {  # navigation's [dataset]: benchmark.navigation.data.NavDatasetConfig
    "num_samples": Samples,
    "num_maps": integer(2, limits.MAX_MAPS, "MAX_MAPS"),  # skill partners need another map
    "grid_size": integer(4, limits.MAX_GRID_CELLS, "MAX_GRID_CELLS"),
    "cell_size": CellSize,
    "min_distance": integer(1, 2 * limits.MAX_GRID_CELLS), "validation_fraction": Fraction,
    "seed": integer(0, limits.MAX_SEED - 1, "MAX_SEED"),  # the split hashes seed + 1
}
NAV_GRID = {  # how a map becomes a navigation grid: benchmark.navigation.grid.GridSettings
    "cell_size": CellSize, "occupied_share": Fraction, "unknown_share": Fraction,
}
ProtocolName = Annotated[str, Field(min_length=1, max_length=100)]
EpisodeCounts = Annotated[dict[ProtocolName, Episodes], Field(max_length=100)]
EpisodesScale = number(gt=0, le=limits.MAX_EPISODES_SCALE, limit="MAX_EPISODES_SCALE")
EPISODES = {  # what every environment's [eval] holds: benchmark.evaluation.EpisodeSettings
    "episodes_scale": EpisodesScale, "greedy": bool, "episode_counts": EpisodeCounts,
    "seed": Seed,
}
CRAFT_EVAL = {  # [eval]: benchmark.protocols.EvalSettings (its pairs written as TOML tables)
    **EPISODES, "criterion": Literal[CRITERIA],
    "step_caps": dict[Annotated[str, Field(pattern=r"^[1-9][0-9]{0,2}$"),
                                Allowed("a number of skills, 1 to 999")], EpisodeSteps],
}
NAV_EVAL = {  # navigation's [eval]: benchmark.navigation.protocols.NavEvalSettings
    **EPISODES, "step_cap_factor": number(gt=0, le=1000), "step_cap_floor": EpisodeSteps,
    "map_set": Annotated[str, Field(min_length=1, max_length=4096)],
    "min_free": integer(1, limits.MAX_GRID_CELLS ** 2),
}
ANALYSIS = {  # [analysis]: skill.analysis.AnalysisSettings
    # two demonstrations a skill at least (CraftWorld's five skills share them out evenly)
    "demonstrations": integer(10, limits.MAX_DATASET_SAMPLES, "MAX_DATASET_SAMPLES"),
    "held_out": Samples, "probe_steps": Steps,
    "decoder_steps": Steps, "decoder_check_every": Steps, "decoder_patience": integer(1, 1000),
    "validation": Samples, "ceiling": bool, "batch_size": BatchSize, "decoder_channels": Width,
    "expert_style": Literal[EXPERT_STYLES], "seed": Seed,
    "every": integer(0, limits.MAX_TRAIN_STEPS, "MAX_TRAIN_STEPS"),
}


# Rules between the keys of one table (each raises ValueError, which ``validated`` words).
def min_skills_first(table: Any) -> None:
    """A CraftWorld dataset's rule between two keys."""
    if table.min_skills > table.max_skills:
        raise ValueError(f"min_skills {table.min_skills} > max_skills {table.max_skills}; "
                         f"allowed: 1 <= min_skills <= max_skills <= {MAX_SKILL_LIST}")


MAP_PIXEL_METRES = 0.05
"""metres per pixel of a procedural navigation map (a laser SLAM map's 5 cm, procedural.py)"""


def nav_world_fits(table: Any) -> None:
    """A navigation dataset's world is drawn at 5 cm pixels: grid_size x cell_size metres a
    side must fit MAX_MAP_PIXELS (512 cells of 100 m asked for 977 GiB), and a task's shortest
    distance at most the grid's cells (min_distance 1024 on 8 x 8 searched for good)."""
    side = table.grid_size * table.cell_size / MAP_PIXEL_METRES
    if side * side > limits.MAX_MAP_PIXELS:
        raise ValueError(f"grid_size {table.grid_size} x cell_size {table.cell_size:g} m is "
                         f"{side:,.0f} pixels a side at {MAP_PIXEL_METRES:g} m; allowed: at most "
                         f"{limits.MAX_MAP_PIXELS:,} pixels (limit MAX_MAP_PIXELS)")
    if table.min_distance >= table.grid_size ** 2:
        raise ValueError(f"min_distance {table.min_distance} on a {table.grid_size} x "
                         f"{table.grid_size} grid; allowed: below its {table.grid_size ** 2} "
                         "cells")


def best_needs_validation(table: Any) -> None:
    """[train]: the best checkpoint exists only where validation picks it."""
    if table.eval_checkpoint == "best" and not table.validate_every:
        raise ValueError("eval_checkpoint 'best' needs validation during training "
                         "(validate_every > 0)")


def warmup_within_steps(table: Any) -> None:
    """[train]: a warm-up longer than the training would never reach the configured rate."""
    if table.warmup_steps >= table.steps:
        raise ValueError(f"warmup_steps {table.warmup_steps} must be below steps "
                         f"{table.steps}")


def held_out_below_demonstrations(table: Any) -> None:
    """[analysis]: the probes need demonstrations left to train on."""
    if not table.held_out < table.demonstrations:
        raise ValueError(f"held_out {table.held_out} must be below demonstrations "
                         f"{table.demonstrations} (the rest train the probes)")


_TABLE_MODELS: dict[tuple, type[BaseModel]] = {}
_NO_BOUNDS: Mapping[str, Any] = types.MappingProxyType({})


def table_model(config_class: type, bounds: Mapping[str, Any] | None = None,
                lax: bool = False) -> type[BaseModel]:
    """The schema of a dataclass's table: its fields and defaults, each field of the type
    ``bounds`` (default: the class's ``table_bounds``) gives it or else of the type (bounds
    included, as ``Annotated`` types such as ``schema.Width``) the dataclass declares; the
    class's ``table_rules`` check relations between fields. Unknown keys are refused; ``lax``
    lets text stand for numbers."""
    if bounds is None:
        bounds = getattr(config_class, "table_bounds", _NO_BOUNDS)
    key = (config_class, id(bounds), lax)  # the bounds are this module's constants
    if key not in _TABLE_MODELS:
        _TABLE_MODELS[key] = _build_table_model(config_class, bounds, lax)
    return _TABLE_MODELS[key]


def _build_table_model(config_class: type, bounds: Mapping[str, Any],
                       lax: bool) -> type[BaseModel]:
    hints = typing.get_type_hints(config_class, include_extras=True)
    chosen = dict(bounds)
    fields = {}
    for item in dataclasses.fields(config_class):
        default = item.default if item.default is not dataclasses.MISSING else (
            item.default_factory() if item.default_factory is not dataclasses.MISSING else ...)
        fields[item.name] = (chosen.get(item.name, hints[item.name]), default)
    rules = getattr(config_class, "table_rules", ())
    validators = {f"rule_{index}": model_validator(mode="after")(_rule(rule))
                  for index, rule in enumerate(rules)}
    return create_model(f"{config_class.__name__}Table", __config__=LAX if lax else STRICT,
                        __validators__=validators, **fields)


def _rule(rule: Any) -> Any:
    def check(self: BaseModel) -> BaseModel:
        rule(self)
        return self

    return check


class Settings:
    """A frozen dataclass of settings that a table holds (a preset's [train], [eval] or
    [dataset], a manifest's config), checked against that table's schema whenever one is made,
    read from a file or built in code: ``table_bounds`` say what each field may hold (fields
    they leave out keep their declared type, strictly), ``table_rules`` relate fields. Made
    once per run, unit or evaluation, never per step or episode, so the check costs nothing
    that counts."""

    table_bounds: ClassVar[Mapping[str, Any]] = _NO_BOUNDS
    table_rules: ClassVar[tuple[Callable[[Any], None], ...]] = ()
    label: ClassVar[str] = "settings"
    """how a one-line error names settings built in code"""

    def __post_init__(self) -> None:
        validated(self.table(), self.to_dict(), self.label)

    @classmethod
    def table(cls) -> type[BaseModel]:
        """The schema of the table these settings are read from."""
        return table_model(cls)

    def to_dict(self) -> dict[str, Any]:
        """The settings as their table holds them."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Any, what: str | None = None, at: str = "") -> Self:
        """Settings from a table, checked as the file holds it: one line naming ``what`` (the
        file; default: ``label``) and the key path below ``at`` when it is not allowed."""
        validated(cls.table(), values, what or cls.label, at)
        return cls(**cls._from_tables(dict(values)))

    @classmethod
    def _from_tables(cls, values: dict[str, Any]) -> dict[str, Any]:
        """A checked table's values as the fields hold them (its lists and tables as
        tuples, for a subclass that has some)."""
        return values


def agent_config_model(config_class: type, lax: bool = False) -> type[BaseModel]:
    """The schema of an agent's Config dataclass. Its field types carry its bounds
    (``hidden_dim: schema.Width``): the dataclass is the one place that says what an agent
    accepts, plugins' agents included."""
    return table_model(config_class, lax=lax)


def preset_model(tables: tuple[tuple[str, type[BaseModel]], ...]) -> type[BaseModel]:
    """A preset (presets.toml, or a suite's [presets.NAME]) whose dataset, train, eval and
    analysis tables are ``tables`` (the environment's)."""
    return _preset_model(tables)


@cache
def _preset_model(tables: tuple[tuple[str, type[BaseModel]], ...]) -> type[BaseModel]:
    nested = {name: (model, Field(default_factory=model)) for name, model in tables}
    return create_model("PresetTable", __config__=STRICT, description=(Text, ""),
                        observation=(Literal[OBSERVATIONS], ...), device=(Device, "cpu"),
                        imitation_samples=(Samples, 1024), **nested)


# --- suites -------------------------------------------------------------------------------
Figure = NonNegative | dict[Name, NonNegative]


class ReferenceResult(Table):
    """A [[reference_results]] entry: a figure cited from the literature, never reproduced."""

    label: Text
    citation: Text
    row: Text | None = None
    reproduced: bool = False
    success_rate: Figure | None = None
    episode_length: Figure | None = None


def each_once(items: list) -> list:
    """``items`` unless one is given more than once (ValueError naming the repeats): a repeat
    would run once but be counted twice. Suite files' lists and comma-separated flags alike."""
    repeated = sorted({repr(item) for item in items if items.count(item) > 1})
    if repeated:
        raise ValueError(f"{', '.join(repeated)[:80]} given more than once; name each once")
    return items


NameList = Annotated[list[Name], Field(min_length=1, max_length=1000), AfterValidator(each_once)]
SeedList = Annotated[list[Seed], Field(min_length=1, max_length=1000),
                     AfterValidator(each_once)]
"""training seeds: a suite file's `seeds`, a study's --seeds"""


class SuiteTable(Table):
    """A suite file. [agent_config.AGENT] tables are checked by the agent's own config schema
    (agent_config_model) and [presets.NAME] tables by the environment's preset table."""

    name: PlainName | None = None
    """defaults to the file's stem"""
    description: Text = ""
    agents: NameList
    protocols: NameList
    seeds: SeedList = [0]
    preset: PlainName = "cpu"
    agent_config: Annotated[dict[Name, dict[str, Any]],
                            Allowed("a table of [agent_config.AGENT] tables")] = {}
    observation: Literal[OBSERVATIONS] | None = None
    environment: EnvironmentName = DEFAULT_ENVIRONMENT
    presets: Annotated[dict[PlainName, dict[str, Any]],
                       Allowed("a table of [presets.NAME] tables")] = {}
    reference_results: Annotated[list[ReferenceResult], Field(max_length=1000),
                                 Allowed("an array of tables ([[reference_results]])")] = []


# --- files of the harness's own making, read back ------------------------------------------
class CheckpointExtra(Table):
    """The metadata a checkpoint keeps beside its weights (agents.save_checkpoint's extra)."""

    step: integer(0, limits.MAX_TRAIN_STEPS, "MAX_TRAIN_STEPS") = 0
    # Validation during training (benchmark.validation): the last checkpoint carries the best
    # score so far and its step, a best.pt its own score.
    best_validation: number(ge=0, le=1) | None = None
    best_step: integer(0, limits.MAX_TRAIN_STEPS, "MAX_TRAIN_STEPS") | None = None
    validation_success: number(ge=0, le=1) | None = None


class UnitTrainRecord(Table):
    """The params train.steps and train.acceleration of a unit run."""

    model_config = LAX
    steps: integer(0, limits.MAX_TRAIN_STEPS, "MAX_TRAIN_STEPS") = 0
    acceleration: Literal[ACCELERATIONS] = "plain"
    """runs from before it was logged trained plain"""


class UnitRecord(Table):
    """What ``bench eval`` and ``bench analyze`` read of a unit run besides its [dataset] and
    [eval] params (their own tables check those): the tags agent, seed and environment and the
    params train.*, protocols and observation, as MLflow keeps them (text), so that a store
    edited by hand is refused in one line naming the key as MLflow shows it, rather than
    failing deep inside the evaluation."""

    model_config = LAX  # MLflow keeps every tag and param as text: "3" is the seed 3
    agent: Name
    seed: Seed = 0
    environment: EnvironmentName = DEFAULT_ENVIRONMENT
    train: UnitTrainRecord = UnitTrainRecord()
    protocols: Annotated[list[Name], Field(max_length=1000)] = []
    observation: Literal[OBSERVATIONS] = "image"
    """the environment checks that it has it, and bench eval that the weights were trained on
    its frames"""


@cache
def checkpoint_model(steps: int | None = None) -> type[BaseModel]:
    """CheckpointExtra, its step at most ``steps`` (a run's preset's) when given."""
    if steps is None:
        return CheckpointExtra
    step = Annotated[int, Field(ge=0, le=steps), Allowed(f"an integer in 0..{steps}, the "
                                                         "preset's steps")]
    return create_model("PresetCheckpointExtra", __base__=CheckpointExtra, step=(step, 0))


Sha256 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$"), Allowed("a sha256 (64 hex digits)")]


class Manifest(Table):
    """A dataset folder's manifest.json (CraftWorld's and navigation's). ``files`` may name only
    the dataset's own data files (storage.check_files checks which, and their checksums)."""

    format_version: int
    """checked by the dataset's own reader, which knows the formats it reads"""
    environment: EnvironmentName | None = None
    """absent in CraftWorld's manifests"""
    env_version: Annotated[str, Field(max_length=100)]
    config: dict[str, Any]
    """checked by the environment's dataset table (CraftDatasetTable, NavDatasetTable)"""
    config_hash: Annotated[str, Field(pattern=r"^[0-9a-f]{16}$")]
    files: Annotated[dict[Annotated[str, Field(max_length=100)], Sha256], Field(max_length=16)]
    seed: Seed
    counts: dict[str, Any]
    """checked against the data files by the dataset's reader"""


class MapYaml(Table):
    """A ROS map_server map YAML (map_server's defaults where a key is left out)."""

    image: Annotated[str, Field(min_length=1, max_length=4096)]
    resolution: number(gt=0, le=1000)
    origin: tuple[number(ge=-1e9, le=1e9), number(ge=-1e9, le=1e9),
                  number(ge=-1e9, le=1e9)] = (0.0, 0.0, 0.0)
    negate: Literal[0, 1] | bool = 0
    occupied_thresh: number(ge=0, le=1) = 0.65
    free_thresh: number(ge=0, le=1) = 0.196
    mode: Literal[MAP_MODES] = "trinary"

    @model_validator(mode="before")
    @classmethod
    def _origin_as_tuple(cls, values: Any) -> Any:
        """YAML gives a list where the model keeps a tuple (strict mode takes tuples only)."""
        if isinstance(values, dict) and isinstance(values.get("origin"), list):
            return {**values, "origin": tuple(values["origin"])}
        return values

    @model_validator(mode="after")
    def _thresholds_in_order(self) -> "MapYaml":
        if not self.free_thresh <= self.occupied_thresh:
            raise ValueError(f"thresholds must satisfy 0 <= free_thresh ({self.free_thresh}) "
                             f"<= occupied_thresh ({self.occupied_thresh}) <= 1")
        return self


# --- reading ------------------------------------------------------------------------------
def validated(model: type[BaseModel], values: Any, what: str, at: str = "") -> BaseModel:
    """``values`` checked against ``model``; the first violation is one BenchError line that
    names ``what`` (the file), the key path (below ``at``, where the values sit in the file),
    the bad value and what is allowed."""
    try:
        return model.model_validate(values)
    except ValidationError as error:
        raise refusal(error, model, what, at) from None


def refusal(error: ValidationError, model: type[BaseModel], what: str,
            at: str = "") -> BenchError:
    """The first error of ``error`` as one line."""
    first = error.errors(include_url=False)[0]
    loc = tuple(first["loc"])
    path, annotation, metadata, parent = _walk(model, loc)
    path = ".".join(part for part in (at, path) if part).replace(".[", "[")
    value = _shown(first.get("input"))
    kind = first["type"]
    if kind == "extra_forbidden":
        allowed = ", ".join(parent.model_fields) if parent else "none"
        table, _, key = path.rpartition(".")
        return BenchError(f"{what}: {table + ': ' if table else ''}unknown key {key!r:.80}; "
                          f"allowed: {allowed}")
    if kind == "missing" and loc and isinstance(loc[-1], int):  # a list of too few items
        path, annotation, metadata, _ = _walk(model, loc[:-1])
        path = ".".join(part for part in (at, path) if part)
        return BenchError(f"{what}: {path} has too few items; allowed: "
                          f"{_describe(annotation, metadata)}")
    if kind == "missing":
        return BenchError(f"{what}: missing key {path!r}; it must be "
                          f"{_describe(annotation, metadata)}")
    if kind == "value_error":  # a rule of the schema's own (a validator's message)
        message = str(first.get("ctx", {}).get("error", first["msg"]))
        return BenchError(f"{what}: {path + ': ' if path else ''}{message}")
    if kind in ("model_type", "model_attributes_type", "dict_type") and not loc:
        return BenchError(f"{what}{': ' + path if path else ''} must be a table of keys and "
                          f"values (a TOML table, a YAML mapping, a JSON object), got {value}")
    return BenchError(f"{what}: {path} = {value}; allowed: {_describe(annotation, metadata)}")


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _walk(model: type[BaseModel], loc: tuple) -> tuple[str, Any, list, type[BaseModel] | None]:
    """(the key path as written in a file, the annotation and constraints found there, the
    model holding the last key) of an error location."""
    parts: list[str] = []
    current: Any = model
    metadata: list = []
    parent: type[BaseModel] | None = None
    for index, part in enumerate(loc):
        current, extra = _unwrap(current)
        metadata = extra
        if _is_model(current):
            parent = current
            field = current.model_fields.get(part) if isinstance(part, str) else None
            parts.append(str(part))
            if field is None:
                return ".".join(parts), None, [], parent
            current, metadata = field.annotation, list(field.metadata)
            continue
        origin = typing.get_origin(current)
        if origin in (Union, types.UnionType):
            break  # the union as a whole is described; its member tags are not keys
        args = typing.get_args(current)
        if origin is dict:
            parts.append(str(part))
            if loc[index + 1:index + 2] == ("[key]",):  # the key itself is wrong
                current = args[0]
                break
            current = args[1]
        elif origin in (list, tuple) and isinstance(part, int):
            parts[-1:] = [f"{parts[-1] if parts else ''}[{part}]"]
            current = args[0] if origin is list or len(args) <= part else args[part]
        else:
            parts.extend(str(rest) for rest in loc[index:])
            break
    current, extra = _unwrap(current)
    return ".".join(parts), current, metadata + extra, parent


def _unwrap(annotation: Any) -> tuple[Any, list]:
    """An Annotated type's base and its constraints (FieldInfo metadata included)."""
    metadata: list = []
    while typing.get_origin(annotation) is Annotated:
        base, *extras = typing.get_args(annotation)
        for extra in extras:
            metadata.extend(getattr(extra, "metadata", [extra]))
        annotation = base
    return annotation, metadata


def _is_model(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def _describe(annotation: Any, metadata: list) -> str:
    """What a value of ``annotation`` may be, in words (with its bounds and their limit)."""
    annotation, extra = _unwrap(annotation)
    metadata = [*metadata, *extra]
    said = next((item.text for item in metadata if isinstance(item, Allowed)), None)
    if said:
        return said
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (Union, types.UnionType):
        return " or ".join(_describe(arg, metadata if len(args) == 1 else [])
                           for arg in args if arg is not type(None))
    if origin is Literal:
        return "one of " + ", ".join(repr(arg) for arg in args)
    if annotation is bool:
        return "true or false"
    if annotation in (int, float):
        return _numeric(annotation, metadata)
    if annotation is str:
        return f"a string{_length(metadata, 'characters')}"
    if origin is list:
        return f"a list{_length(metadata, 'items')}, each {_describe(args[0], [])}"
    if origin is tuple:
        return f"a list of {len(args)}, each {_describe(args[0], [])}"
    if origin is dict:
        return "a table" + ("" if args[1] is Any else f", each value {_describe(args[1], [])}")
    if _is_model(annotation):
        return f"a table of settings ({', '.join(annotation.model_fields)})"
    return getattr(annotation, "__name__", str(annotation))


def _numeric(kind: type, metadata: list) -> str:
    bounds = {name: getattr(item, name) for item in metadata
              for name in ("ge", "gt", "le", "lt") if getattr(item, name, None) is not None}
    limit = next((item.name for item in metadata if isinstance(item, Limit)), None)
    noun = "an integer" if kind is int else "a finite number"
    low = bounds.get("ge", bounds.get("gt"))
    high = bounds.get("le", bounds.get("lt"))
    if kind is int and "ge" in bounds and "le" in bounds:
        text = f"{noun} in {low}..{high}"
    elif low is not None and high is not None:
        text = (f"{noun} in {'[' if 'ge' in bounds else '('}{_plain(low)}, "
                f"{_plain(high)}{']' if 'le' in bounds else ')'}")
    elif low is not None:
        text = f"{noun} {'>=' if 'ge' in bounds else '>'} {_plain(low)}"
    else:
        text = noun
    return f"{text} (limit {limit})" if limit else text


def _plain(bound: float) -> str:
    return str(int(bound)) if float(bound).is_integer() and math.isfinite(bound) else str(bound)


def _length(metadata: list, unit: str) -> str:
    """A string's or list's length bounds in words (a refusal of a too-long value must say
    how long it may be)."""
    lowest = next((item.min_length for item in metadata
                   if getattr(item, "min_length", None)), None)
    highest = next((item.max_length for item in metadata
                    if getattr(item, "max_length", None) is not None), None)
    if highest is not None:
        return f" of {lowest or 0}..{highest} {unit}"
    return f" of at least {lowest} {unit}" if lowest else ""


@cache
def _adapter(kind: Any) -> TypeAdapter:
    return TypeAdapter(kind, config=STRICT if not _is_model(kind) else None)


# --- command-line values -------------------------------------------------------------------
BootstrapReps = Annotated[int, Field(ge=100, le=limits.MAX_BOOTSTRAP_REPS),
                          Allowed(f"an integer in 100..{limits.MAX_BOOTSTRAP_REPS} (fewer "
                                  "resamples give no 95 % interval; limit MAX_BOOTSTRAP_REPS)")]
"""bootstrap resamples of a report's intervals"""
Trials = integer(1, limits.MAX_TRIALS, "MAX_TRIALS")
"""trials of one study invocation"""
Retries = integer(0, limits.MAX_RETRIES, "MAX_RETRIES")
"""times an engine retries a failed unit or trial"""
TaskMinutes = integer(1, limits.MAX_TASK_MINUTES, "MAX_TASK_MINUTES")
"""the time limit of one engine task, minutes"""
ParallelTasks = integer(1, limits.MAX_PARALLEL_TASKS, "MAX_PARALLEL_TASKS")
"""engine tasks running at once"""


def cores_count(cores: int) -> Any:
    """--workers / --threads: 1 .. the CPU cores this process may use (more never runs faster:
    the extra processes or threads only take turns on the same cores)."""
    return Annotated[int, Field(ge=1, le=cores),
                     Allowed(f"an integer in 1..{cores}, the CPU cores this process may use")]


def flag(name: str, value: Any, kind: Any) -> Any:
    """A command-line value checked against ``kind``, the type (bounds and limit) a file's key
    of the same meaning has, so a flag and a file allow the same and say it alike: one line
    naming the flag, the value and what is allowed. Text (a flag as typed) may stand for a
    number; a value argparse or code made is checked strictly (no bool for an integer)."""
    lax = isinstance(value, str)
    try:
        return TypeAdapter(kind, config=LAX if lax else STRICT).validate_python(value)
    except ValidationError:
        raise BenchError(f"{name} = {_shown(value)}; allowed: {_describe(kind, [])}") from None


def plain_name(value: Any, what: str) -> str:
    """``value`` if it is a PlainName (a suite's, a preset's, an artifact folder's: a name that
    becomes one path component and so never leaves its folder)."""
    try:
        return _adapter(PlainName).validate_python(value)
    except ValidationError:
        raise BenchError(f"{what} {str(value)[:80]!r} is not a plain name; allowed: "
                         f"{_describe(PlainName, []).removeprefix('a plain name: ')}") from None


# --- nesting ------------------------------------------------------------------------------
def nesting_depth(value: Any) -> int:
    """How deeply tables and lists nest in ``value`` (a scalar: 0), without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = (item.values() if isinstance(item, Mapping)
                    else item if isinstance(item, list | tuple) else None)
        if children is None:
            continue
        deepest = max(deepest, depth)
        if depth > limits.MAX_NESTING_DEPTH:
            return depth
        stack.extend((child, depth + 1) for child in children)
    return deepest


def check_nesting(value: Any, what: str) -> Any:
    """``value`` unless its tables and lists nest deeper than MAX_NESTING_DEPTH."""
    if nesting_depth(value) > limits.MAX_NESTING_DEPTH:
        raise BenchError(f"{what} nests tables or lists deeper than "
                         f"{limits.MAX_NESTING_DEPTH} levels (limit MAX_NESTING_DEPTH)")
    return value


# --- sizes of files read whole --------------------------------------------------------------
_SPECIAL_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                  (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def special_kind(path: Path) -> str | None:
    """What ``path`` is, links followed, when it exists and is neither a regular file nor a
    folder: "a FIFO", "a character device", ...; None otherwise. Such a path is never a file
    to read, write or replace: opening a FIFO blocks until someone writes to it, and a rename
    over a device node replaces the node (a store named /dev/null would have become one)."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return None
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return None
    return next((kind for test, kind in _SPECIAL_KINDS if test(mode)), "a special file")


def refuse_special(path: Path, what: str) -> None:
    """One line when ``path`` is a FIFO, a device or a socket (special_kind)."""
    kind = special_kind(path)
    if kind:
        raise BenchError(f"{what} {path} is {kind}; allowed: a regular file or a new name")


def check_readable_file(path: Path, what: str) -> None:
    """One line saying why ``path`` is no file to read, by what it is: absent, a folder, a
    FIFO or device (special_kind), a link that leads nowhere or loops. (A FIFO, a folder and
    a looping link were all said not to exist.)"""
    path = Path(path)
    try:
        if path.is_file():
            return
        kind = special_kind(path) or ("a folder" if path.is_dir() else None)
    except OSError as error:  # a link that loops, a name too long
        raise BenchError(f"{what} {path} cannot be read ({error.strerror})") from None
    if kind:
        raise BenchError(f"{what} {path} is {kind}; give a file")
    if path.is_symlink():
        raise BenchError(f"{what} {path} is a link to nothing (or to itself)")
    raise BenchError(f"{what} {path} does not exist")


def read_bytes(path: Path, what: str, limit: int, limit_name: str) -> bytes:
    """The bytes of a file a user hands in, refused beyond ``limit`` (limits.``limit_name``)
    from its size before a byte is read, and read no further than the limit, so a file that
    grows meanwhile is refused too; a FIFO or device is refused unopened. OSError is the
    caller's to word."""
    refuse_special(path, what)
    size = Path(path).stat().st_size
    if size > limit:
        raise BenchError(f"{what} holds {size} bytes; allowed: at most {limit} "
                         f"(limit {limit_name})")
    with Path(path).open("rb") as stream:
        data = stream.read(limit + 1)
    if len(data) > limit:
        raise BenchError(f"{what} grew past {limit} bytes while it was read "
                         f"(limit {limit_name})")
    return data


def read_text(path: Path, what: str) -> str:
    """The text of a file a user hands in (a suite file, a map YAML), within
    MAX_TEXT_FILE_BYTES (``read_bytes``): it is read whole and parsed, and a parser holds
    several times the file. Decoded as Path.read_text decodes (the locale's encoding,
    universal newlines). OSError and UnicodeDecodeError are the caller's to word."""
    data = read_bytes(path, what, limits.MAX_TEXT_FILE_BYTES, "MAX_TEXT_FILE_BYTES")
    return io.TextIOWrapper(io.BytesIO(data)).read()
