"""The agent interface, the agent registry and checkpoint files.

An agent has two sides that the harness drives separately (as in robomimic):

- training: ``train_step(batch)`` does one optimiser update and returns float metrics named like
  ``losses/total`` or ``metrics/accuracy``;
- acting (batched, no gradient, eval mode): ``encode_task`` turns a reference demonstration into
  a plan vector, and ``action_logits`` scores the 6 actions. The harness composes tasks by summing
  plan vectors and samples actions itself.

Agents register under a name with ``@register_agent("cpv-full")``. Every agent module is declared
in the entry-point group ``skill_bench.agents`` (each entry point names a module whose import
registers its agents): the built-in ``baselines.cpv`` and ``skill.agent`` in this package's
pyproject.toml, other installed packages' agents in theirs.
"""

from __future__ import annotations

import abc
import dataclasses
import importlib.metadata
import os
import typing
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import torch

from benchmark import limits, schema
from benchmark.errors import BenchError
from benchmark.signals import signals_deferred
from benchmark.storage import (
    failed_writes_named,
    folders_made,
    new_scratch_file,
    remove_own_scratch,
)

ENTRY_POINT_GROUP = "skill_bench.agents"
NUM_ACTIONS = 6

AgentType = TypeVar("AgentType", bound="type[Agent]")


class Agent(abc.ABC):
    """One imitation learner: a network, its optimiser and its configuration.

    A subclass sets ``self.model`` (every learnable weight in one ``torch.nn.Module``) and
    ``self.optimizer`` in its ``__init__``; checkpoints are built from those two. It acts on
    ``self.device``: the harness renders the frames it feeds the agent there.
    """

    name: ClassVar[str]
    """The registered name; ``register_agent`` sets it."""
    Config: ClassVar[type]
    """A dataclass of hyperparameters, every field with a default."""
    needs_partners: ClassVar[bool] = False
    """Whether training batches carry the skill and knowledge partners' reconstruction targets
    (``BatchSampler(..., partners=True)``)."""

    model: torch.nn.Module
    optimizer: torch.optim.Optimizer

    def __init__(
        self,
        config: Any,
        observation_shape: tuple[int, int, int],
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        if type(config) is not self.Config:
            raise TypeError(f"{self.name} expects a {self.Config.__name__}, got {type(config)!r}")
        shape = tuple(observation_shape)
        if len(shape) != 3 or not all(isinstance(size, int) and size > 0 for size in shape):
            raise BenchError(
                f"observation_shape must be (channels, height, width) positive ints, got {shape}"
            )
        self.config = config
        self.observation_shape: tuple[int, int, int] = shape  # type: ignore[assignment]
        self.device = torch.device(device)
        self.seed = seed

    # Training side.

    @abc.abstractmethod
    def train_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """One optimiser update on ``batch``; returns its losses and metrics as floats."""

    # Acting side.

    @abc.abstractmethod
    def encode_task(self, ref_start: torch.Tensor, ref_end: torch.Tensor) -> torch.Tensor:
        """Plan vectors (B, D) of reference demonstrations given by their first and last frames."""

    @abc.abstractmethod
    def action_logits(
        self, task: torch.Tensor, start: torch.Tensor, current: torch.Tensor
    ) -> torch.Tensor:
        """Action logits (B, 6) for plan vectors ``task`` at episodes' first and current frames."""

    def seed_acting(self, seed: int) -> None:  # noqa: B027 (a hook: most agents act greedily)
        """Reset any randomness of the acting side (a protocol calls this before its rollouts)."""

    # Capabilities: what the harness and the analyses may ask of any agent, so that they never
    # reach inside one (its model, its config or a method only some agents have).

    def train_mode(self) -> None:
        """Networks in training mode (dropout and normalisation layers train), before updates."""
        self.model.train()

    def eval_mode(self) -> None:
        """Networks in evaluation mode, before acting, validation or analysis."""
        self.model.eval()

    def scale_learning_rate(self, factor: float) -> None:
        """Every optimiser group's rate at ``factor`` times the agent's configured rate (a
        learning-rate schedule's step). The configured rate is kept as the group's
        ``initial_lr``, so a factor never compounds on the previous one."""
        for group in self.optimizer.param_groups:
            group.setdefault("initial_lr", group["lr"])
            group["lr"] = group["initial_lr"] * factor

    def use_memory_format(self, memory_format: torch.memory_format) -> None:
        """Every weight laid out in ``memory_format``, in place: the values and the optimiser's
        tensors stay the same, only their order in memory changes (an acceleration's)."""
        # Module.to converts each parameter's data in place: the optimiser keeps its tensors.
        self.model.to(memory_format=memory_format)

    def fresh_copy(self, seed: int) -> Agent:
        """An untrained agent of the same kind, config, observation shape and device, built
        with ``seed`` (to load other weights into, e.g. the best validated ones)."""
        return type(self)(self.config, self.observation_shape, self.device, seed)

    @property
    def can_embed(self) -> bool:
        """Whether ``embed`` is implemented: True for agents that override it."""
        return type(self).embed is not Agent.embed

    def embed(self, first: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """Latent vectors (B, D) of demonstrations given by their first and last frames, for
        analyses; an agent without such a latent (``can_embed`` False) refuses."""
        raise BenchError(f"agent {self.name} has no latent to embed")

    def latent_parts(self) -> tuple[int, int] | None:
        """(skill size, knowledge size) when ``embed``'s latent is split in those two parts, in
        that order; None when it is not split."""
        return None

    def reconstruction_empty_weight(self) -> float:
        """The weight of empty (zero) pixels against filled ones in the agent's frame
        reconstruction losses, for analyses whose decoders rebuild frames from ``embed``'s
        latent as the agent's own do; 1.0 (every pixel alike) for an agent without decoders."""
        return 1.0

    def analyse(self, observation: str, settings: Mapping[str, Any]) -> (
            tuple[dict[str, float], dict[str, Any]] | None):
        """An agent's own analysis after evaluation: (metrics, {file name: matplotlib figure}),
        or None when it has none (SKILL runs its disentanglement analysis here)."""
        return None

    # Checkpoints.

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: weights, optimiser state, config and agent name.

        Only tensors and plain Python values, so that ``torch.load(weights_only=True)`` reads it.
        """
        return {
            "agent": self.name,
            "config": dataclasses.asdict(self.config),
            "observation_shape": list(self.observation_shape),
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore ``state_dict()`` output; refuses one from another agent, config or shape."""
        expected = ("agent", "config", "observation_shape", "model", "optimizer")
        if not isinstance(state, Mapping) or any(key not in state for key in expected):
            raise BenchError(f"not an agent checkpoint: expected the keys {', '.join(expected)}")
        if state["agent"] != self.name:
            raise BenchError(f"checkpoint is for agent {state['agent']!r}, not {self.name!r}")
        own_config = dataclasses.asdict(self.config)
        # A checkpoint written before a later field existed ran that field's default (the old
        # behaviour): it is the same config as an agent still at that default.
        saved_config = {**later_field_defaults(type(self.config)), **dict(state["config"])}
        differing = sorted(
            key
            for key in own_config.keys() | saved_config.keys()
            if own_config.get(key, "<missing>") != saved_config.get(key, "<missing>")
        )
        if differing:
            details = ", ".join(
                f"{key} (checkpoint {saved_config.get(key, '<missing>')!r}, "
                f"agent {own_config.get(key, '<missing>')!r})"
                for key in differing
            )
            raise BenchError(f"checkpoint config of {self.name} differs in {details}")
        if tuple(state["observation_shape"]) != self.observation_shape:
            raise BenchError(
                f"checkpoint is for observations of shape {tuple(state['observation_shape'])}, "
                f"not {self.observation_shape}"
            )
        try:
            self.model.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
        except (RuntimeError, ValueError, KeyError, TypeError, AttributeError,
                IndexError) as error:  # a hostile state: any structure a load trips over
            raise BenchError(
                f"checkpoint weights do not fit {self.name}: {_first_line(error)}"
            ) from error


def save_checkpoint(
    agent: Agent, path: str | os.PathLike[str], extra: Mapping[str, Any] | None = None
) -> None:
    """Write ``agent.state_dict()`` to ``path`` atomically: readers see the old or the new file.

    ``extra`` (plain values, e.g. the training step) is stored beside it; ``load_checkpoint``
    returns it.
    """
    path = Path(path)
    with folders_made(path.parent):  # a failed first write leaves no empty folder
        _save_through_scratch({**agent.state_dict(), "extra": dict(extra or {})}, path)


def _save_through_scratch(state: dict[str, Any], path: Path) -> None:
    # The scratch name says who writes it: one left by a writer killed with SIGKILL is removed
    # by the next write (or run). Ctrl-C and SIGTERM wait for the write to end: an exception
    # inside torch.save leaves its zip writer broken and replaces the interrupt with its error.
    # A signal can also land between the scratch's creation and its name reaching `temporary`:
    # the cleanup removes this process's scratch of `path` by its prefix, not by that name.
    try:
        temporary = new_scratch_file(path, suffix=".tmp")
        with failed_writes_named(path), signals_deferred(), open(temporary, "wb") as file:
            torch.save(state, file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        remove_own_scratch(path)
        raise


def load_checkpoint(agent: Agent, path: str | os.PathLike[str]) -> dict[str, Any]:
    """Restore ``agent`` from a ``save_checkpoint`` file (onto its device); returns the extra."""
    return restore_checkpoint(agent, read_checkpoint(path, agent.device), path)


def restore_checkpoint(agent: Agent, state: Mapping[str, Any],
                       path: str | os.PathLike[str]) -> dict[str, Any]:
    """Restore ``agent`` from the ``read_checkpoint`` state of file ``path`` (for a caller that
    read it to build the agent: the file is read and checked once); returns the extra."""
    agent.load_state_dict(state)
    return checkpoint_extra(state.get("extra", {}), path)


def read_checkpoint(path: str | os.PathLike[str], device: torch.device | str = "cpu"
                    ) -> dict[str, Any]:
    """A ``save_checkpoint`` file's state, read with ``weights_only`` and checked whole before
    anything is built from it (checked_state): every checkpoint, from a work folder, a run or
    a user, is read through here."""
    path = Path(path)
    if not path.is_file():
        raise BenchError(f"no checkpoint file at {path}")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as error:
        raise BenchError(f"cannot read checkpoint {path}: {_first_line(error)}") from error
    return checked_state(state, path)


_STATE_KINDS = {"agent": str, "config": Mapping, "observation_shape": list | tuple,
                "model": Mapping, "optimizer": Mapping}


def checked_state(state: Any, path: str | os.PathLike[str]) -> dict[str, Any]:
    """``state`` if it has a checkpoint's shape: its keys of their kinds, an observation shape
    of 3 sizes within the limits, tensors for weights, and no NaN or infinite value anywhere
    (such weights trained on would only crash the rollouts' sampling)."""
    where = f"checkpoint {path}"
    if not isinstance(state, Mapping) or any(key not in state for key in _STATE_KINDS):
        raise BenchError(f"{where} is not an agent checkpoint: expected the keys "
                         f"{', '.join(_STATE_KINDS)}")
    for key, kind in _STATE_KINDS.items():
        if not isinstance(state[key], kind):
            raise BenchError(f"{where}: {key} is a {type(state[key]).__name__}, not a "
                             f"checkpoint's {key}")
    _check_observation_shape(state["observation_shape"], where)
    if not all(isinstance(value, torch.Tensor) for value in state["model"].values()):
        raise BenchError(f"{where}: model holds values that are not tensors")
    tensors = [*_tensors(state["model"]), *_tensors(state["optimizer"])]
    if not all(bool(torch.isfinite(tensor).all()) for tensor in tensors
               if tensor.is_floating_point()):
        raise BenchError(f"{where}: its weights or optimiser state hold NaN or infinite values")
    return dict(state)


def _check_observation_shape(shape: Any, where: str) -> None:
    sizes = list(shape)
    bounds = (limits.MAX_OBSERVATION_CHANNELS, limits.MAX_GRID_CELLS, limits.MAX_GRID_CELLS)
    if len(sizes) != 3 or not all(type(size) is int and 1 <= size <= bound
                                  for size, bound in zip(sizes, bounds, strict=True)):
        raise BenchError(f"{where}: observation_shape {sizes!r:.80}; allowed: channels, height, "
                         f"width, integers of at most {bounds[0]} channels and {bounds[1]} a "
                         "side (limits MAX_OBSERVATION_CHANNELS, MAX_GRID_CELLS)")


def _tensors(value: Any, depth: int = 0) -> list[torch.Tensor]:
    """Every tensor in a nest of mappings and lists (an optimiser state), to a bounded depth."""
    if isinstance(value, torch.Tensor):
        return [value]
    if depth > limits.MAX_NESTING_DEPTH:
        return []
    items = value.values() if isinstance(value, Mapping) else (
        value if isinstance(value, list | tuple) else ())
    return [tensor for item in items for tensor in _tensors(item, depth + 1)]


def checkpoint_extra(extra: Any, path: str | os.PathLike[str],
                     steps: int | None = None) -> dict[str, Any]:
    """A checkpoint's metadata (its training step ...), checked against
    schema.checkpoint_model: where a run's preset is known, the step is at most its ``steps``
    (the unit key holds the preset, so it could not have written a later one)."""
    model = schema.checkpoint_model(steps)
    checked = schema.validated(model, extra, f"checkpoint {path}", "extra")
    return checked.model_dump(exclude_unset=True)


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else repr(error)


# Registry.

_REGISTRY: dict[str, type[Agent]] = {}
_discovered = False


def register_agent(name: str) -> Callable[[AgentType], AgentType]:
    """Class decorator: register an ``Agent`` subclass under ``name`` (and set its ``name``)."""

    def decorate(cls: AgentType) -> AgentType:
        if not (isinstance(cls, type) and issubclass(cls, Agent)):
            raise TypeError(f"register_agent({name!r}) decorates Agent subclasses, got {cls!r}")
        if not dataclasses.is_dataclass(getattr(cls, "Config", None)):
            raise TypeError(f"agent {name!r} needs a dataclass Config")
        if name in _REGISTRY:
            raise ValueError(f"agent {name!r} is already registered by {_REGISTRY[name]!r}")
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return decorate


BUILT_IN_DISTRIBUTION = "skill-bench"
"""The distribution whose entry points declare the built-in agents (in its pyproject.toml)."""


def _discover_agents() -> None:
    """Import every module declared under the entry-point group, once.

    The built-in agents are declared there by this package itself, so the registry never names
    the packages that import it; a broken built-in module raises, a broken plugin only warns.
    """
    global _discovered
    if _discovered:
        return
    # Set first, so that a plugin asking for the registry while it is imported does not recurse.
    _discovered = True
    try:
        declared = list(importlib.metadata.entry_points(group=ENTRY_POINT_GROUP))
        built_in = [entry_point for entry_point in declared if _is_built_in(entry_point)]
        if not built_in:
            raise BenchError(
                f"no built-in agents are declared under the entry-point group {ENTRY_POINT_GROUP}:"
                " install the package (pip install -e .) so that its entry points exist"
            )
        for entry_point in built_in:
            entry_point.load()
    except BaseException:
        _discovered = False
        raise
    for entry_point in declared:
        if entry_point in built_in:
            continue
        try:
            entry_point.load()
        except Exception as error:
            warnings.warn(
                f"skipping agent plugin {entry_point.name!r} ({entry_point.value}): {error!r}",
                RuntimeWarning,
                stacklevel=3,
            )


def _is_built_in(entry_point: importlib.metadata.EntryPoint) -> bool:
    distribution = entry_point.dist
    name = distribution.name if distribution is not None else ""
    return name.lower().replace("_", "-") == BUILT_IN_DISTRIBUTION


def available_agents() -> list[str]:
    """The registered agent names, sorted."""
    _discover_agents()
    return sorted(_REGISTRY)


def get_agent(name: str) -> type[Agent]:
    """The agent class registered under ``name``."""
    _discover_agents()
    if name not in _REGISTRY:
        raise BenchError(f"unknown agent {name!r}; allowed: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def _config_types(config_class: type) -> dict[str, Any]:
    """Field name -> resolved type (the modules use ``from __future__ import annotations``); a
    field of a few allowed values (``Literal``) has the type of those values."""
    hints = typing.get_type_hints(config_class)
    types = {field.name: hints.get(field.name, field.type)
             for field in dataclasses.fields(config_class)}
    return {name: type(typing.get_args(kind)[0]) if typing.get_origin(kind) is typing.Literal
            else kind for name, kind in types.items()}


def _field_default(field: dataclasses.Field[Any]) -> Any:
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return dataclasses.MISSING


def agent_config_fields(name: str) -> list[tuple[str, str, Any]]:
    """(field name, type name, default) for each hyperparameter of agent ``name``."""
    config_class = get_agent(name).Config
    types = _config_types(config_class)
    return [
        (
            field.name,
            getattr(types[field.name], "__name__", str(types[field.name])),
            _field_default(field),
        )
        for field in dataclasses.fields(config_class)
    ]


LATER_FIELD = "added_after_runs_were_stored"
"""Config field metadata for a field added after runs were stored (``field(metadata=
{LATER_FIELD: True})``): at its default, which keeps the old behaviour, it stays out of the
unit key, so stored runs still count as the same config and are skipped and reported."""


def later_field_defaults(config_class: type) -> dict[str, Any]:
    """The defaults of ``config_class``'s LATER_FIELDs, by name."""
    return {field.name: _field_default(field) for field in dataclasses.fields(config_class)
            if field.metadata.get(LATER_FIELD)}


def key_config(name: str, values: Mapping[str, Any]) -> dict[str, Any]:
    """The config values that identify a unit of agent ``name``: every field but the later
    ones left at their defaults."""
    later_defaults = later_field_defaults(get_agent(name).Config)
    return {key: value for key, value in values.items()
            if key not in later_defaults or value != later_defaults[key]}


def make_config(name: str, overrides: Mapping[str, Any] | None = None,
                what: str | None = None, at: str = "", from_text: bool = False) -> Any:
    """Agent ``name``'s Config with ``overrides`` applied, checked against the schema its
    dataclass declares (schema.agent_config_model: known fields only, each of its type and
    within its bounds). ``what`` and ``at`` name where the values came from (a suite file and
    its table); ``from_text``: the values may be text standing for numbers and booleans
    ("3", "false")."""
    config_class = get_agent(name).Config
    what = what or f"{name} config"
    model = schema.agent_config_model(config_class, lax=from_text)
    checked = schema.validated(model, dict(overrides or {}), what, at)
    values = {key: getattr(checked, key) for key in dict(overrides or {})}
    try:
        return config_class(**values)
    except BenchError as error:  # a rule between fields (the dataclass's __post_init__)
        raise BenchError(f"{what}: {at + ': ' if at else ''}{error}") from None
