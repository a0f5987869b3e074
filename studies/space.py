"""What a study searches: one numeric field of one agent's Config, over a range."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass

from benchmark.agents import get_agent, make_config
from benchmark.errors import BenchError


@dataclass(frozen=True)
class SearchSpace:
    agent: str
    field: str
    low: float
    high: float
    log: bool = False
    integer: bool = False

    def distribution(self):
        """The Optuna distribution that ``suggest`` draws from (a stored trial's is compared
        with it)."""
        import optuna

        if self.integer:
            return optuna.distributions.IntDistribution(int(self.low), int(self.high),
                                                        log=self.log)
        return optuna.distributions.FloatDistribution(self.low, self.high, log=self.log)

    def suggest(self, trial) -> int | float:
        if self.integer:
            return trial.suggest_int(self.field, int(self.low), int(self.high), log=self.log)
        return trial.suggest_float(self.field, self.low, self.high, log=self.log)


def _field_type(agent: str, field: str) -> type:
    config_class = get_agent(agent).Config
    names = [f.name for f in dataclasses.fields(config_class)]
    if field not in names:
        raise BenchError(f"agent {agent!r} has no config field {field!r}; fields: "
                         f"{', '.join(names)}")
    return typing.get_type_hints(config_class)[field]


def search_space(agent: str, field: str, low: float, high: float,
                 log: bool = False) -> SearchSpace:
    """A checked space: the field exists and is numeric, the range is not empty, a log range is
    positive, and both ends make a valid config (the agent's own checks)."""
    kind = _field_type(agent, field)
    if kind is bool or kind not in (int, float):
        raise BenchError(f"{agent}.{field} is a {getattr(kind, '__name__', kind)} field; a "
                         "study searches int or float fields")
    if not low < high:
        raise BenchError(f"empty range for {agent}.{field}: --low {low} must be below --high "
                         f"{high}")
    if log and low <= 0:
        raise BenchError(f"a log range needs --low > 0, got {low}")
    integer = kind is int
    if integer and (low != int(low) or high != int(high)):
        raise BenchError(f"{agent}.{field} is an int field; --low and --high must be integers")
    for end in (low, high):
        make_config(agent, {field: int(end) if integer else end})
    return SearchSpace(agent, field, low, high, log, integer)
