"""The evaluation every environment shares: protocols looked up by name or metric slug, the eval
settings that each environment extends with its own, the success summary with its 95 % Wilson
interval, the choice of actions, and imitation accuracy on a held-out split.

An environment's protocols module (benchmark/protocols.py for CraftWorld,
benchmark/navigation/protocols.py) subclasses ``EvalProtocol`` and ``EpisodeSettings`` with what
really differs (how a protocol composes its episodes, its step caps, its world source) and
summarises with ``summarise`` plus its own columns.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Self, TypeVar

import numpy as np
import pandas as pd
import torch

from benchmark import schema
from benchmark.errors import BenchError

if TYPE_CHECKING:
    from benchmark.agents import Agent
    from benchmark.sampling import SplitSampler


def slug(name: str) -> str:
    """A protocol name (of any environment) as MLflow accepts it in metric keys: '1,1' -> '1_1'."""
    return name.replace(",", "_")


@dataclass(frozen=True)
class EvalProtocol:
    """One evaluation protocol: a name and the reference's episode count; an environment adds
    what its episodes are made of."""

    name: str
    episodes: int
    """the reference's episode count (EpisodeSettings scales it)"""

    @property
    def slug(self) -> str:
        """The name as MLflow accepts it in metric keys (no commas): '1,1' -> '1_1'."""
        return slug(self.name)


ProtocolT = TypeVar("ProtocolT", bound=EvalProtocol)


def lookup_protocol(protocols: Mapping[str, ProtocolT], name: str, what: str) -> ProtocolT:
    """A protocol of ``protocols`` by name ('4-skills', '1,1') or by metric slug ('1_1');
    ``what`` names the kind in the error ('protocol', 'navigation protocol')."""
    name = {p.slug: p.name for p in protocols.values()}.get(name, name)
    if name not in protocols:
        raise BenchError(f"unknown {what} {name!r}; allowed: {', '.join(protocols)}")
    return protocols[name]


@dataclass(frozen=True)
class EpisodeSettings(schema.Settings):
    """How an environment's episodes are run, recorded with every result: the fields every
    environment has. A subclass adds its own fields (all with defaults) and their bounds
    (``table_bounds``: benchmark.schema's table of that environment's [eval]), names its
    protocol table and may convert its own TOML tables in ``_from_tables``."""

    episodes_scale: float = 1.0
    """multiplies the reference's episode counts (at least 1 episode each)"""
    greedy: bool = False
    """argmax actions instead of sampling from the softmax (the references sample)"""
    episode_counts: tuple[tuple[str, int], ...] = ()
    """(protocol, episodes) pairs that replace the scaled reference counts"""
    seed: int = 0

    table_bounds: ClassVar[Mapping[str, Any]] = schema.EPISODES
    label: ClassVar[str] = "eval settings"
    """how a one-line error names these settings"""
    protocols: ClassVar[Mapping[str, EvalProtocol]] = {}
    """the environment's protocol table (names in episode_counts must be in it)"""
    protocol_kind: ClassVar[str] = "protocol"

    def episodes(self, protocol: EvalProtocol) -> int:
        fixed = dict(self.episode_counts)
        if protocol.name in fixed:
            return int(fixed[protocol.name])
        return max(1, round(protocol.episodes * self.episodes_scale))

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> Self:
        """From a preset's [eval] table (schema.Settings.from_dict, named as the harnesses
        call it)."""
        return cls.from_dict(values)

    @classmethod
    def _from_tables(cls, values: dict[str, Any]) -> dict[str, Any]:
        """The counts table as (protocol, episodes) pairs, each protocol looked up in the
        environment's registry (the schema knows no environment's protocols)."""
        if "episode_counts" in values:
            for name in values["episode_counts"]:
                lookup_protocol(cls.protocols, name, cls.protocol_kind)
            values["episode_counts"] = tuple(values["episode_counts"].items())
        return values

    def to_dict(self) -> dict[str, Any]:
        values = asdict(self)
        values["episode_counts"] = dict(self.episode_counts)
        return values


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if trials == 0:
        return (math.nan, math.nan)
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    # At 0 or n successes the bound is exactly 0 or 1; rounding would put it off by 1e-16.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return (low, high)


SummaryColumns = Callable[[pd.DataFrame, pd.DataFrame], dict[str, float]]
"""(all episodes, the successful ones) -> an environment's own summary columns"""


def summarise(episodes: pd.DataFrame, extra: SummaryColumns | None = None) -> dict[str, float]:
    """One protocol's episodes (a ``success`` and a ``length`` column) summarised: the success
    rate with its 95 % Wilson interval, the mean length over successes, the episode count, and
    ``extra``'s columns."""
    trials = len(episodes)
    successes = int(episodes["success"].sum())
    low, high = wilson_interval(successes, trials)
    won = episodes[episodes["success"]]
    return {
        "success_rate": successes / trials if trials else math.nan,
        "success_low": low,
        "success_high": high,
        **(extra(episodes, won) if extra else {}),
        "episode_length": float(won["length"].mean()) if len(won) else math.nan,
        "episodes": trials,
    }


def choose(logits: torch.Tensor, greedy: bool, generator: torch.Generator) -> np.ndarray:
    """One action per row of ``logits``: the argmax, or sampled from the softmax."""
    if greedy:
        return logits.argmax(dim=1).cpu().numpy()
    probabilities = torch.softmax(logits.float().cpu(), dim=1)
    return torch.multinomial(probabilities, 1, generator=generator)[:, 0].numpy()


@torch.no_grad()
def imitation_accuracy(agent: Agent, sampler: SplitSampler, samples: int = 2048,
                       seed: int = 0, batch_size: int = 512) -> float:
    """Share of held-out expert actions that the policy's argmax reproduces (any environment's
    sampler: the batch keys are the same)."""
    rng = np.random.default_rng([seed, 7])
    agent.seed_acting(seed)
    if samples < 1 or len(sampler) == 0:
        raise BenchError(f"imitation accuracy needs held-out samples (asked {samples}, "
                         f"split holds {len(sampler)})")
    correct = 0
    for start in range(0, samples, batch_size):
        batch = sampler.batch(rng, min(batch_size, samples - start))
        task = agent.encode_task(batch["ref_start"], batch["ref_end"])
        logits = agent.action_logits(task, batch["start"], batch["current"])
        correct += int((logits.argmax(dim=1) == batch["action"]).sum())
    return correct / samples


__all__ = ["EpisodeSettings", "EvalProtocol", "choose", "imitation_accuracy", "lookup_protocol",
           "slug", "summarise", "wilson_interval"]
