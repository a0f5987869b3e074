"""Which units a suite has and what identifies each: low in the house, so that the runner, the
unit, reports and studies agree on unit keys without importing the orchestrator.

A unit is one (agent, seed) of a suite at a preset; its key is hashed from everything that
decides its result. The environment a suite names is looked up here too (its adapter is what
the unit trains and evaluates in).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from typing import Any

from benchmark.agents import get_agent, key_config, make_config
from benchmark.environments import Environment, get_environment
from benchmark.errors import BenchError
from benchmark.suites import Preset, Suite
from benchmark.training import TrainSettings, key_train


def environment(name: str) -> Environment:
    """The adapter of the environment a suite names (benchmark.environments registers them)."""
    return get_environment(name)


@dataclass(frozen=True)
class Unit:
    agent: str
    seed: int
    config: dict[str, Any]

    def key(self, suite: Suite, preset: Preset, dataset_hash: str) -> str:
        identity = {"agent": self.agent, "seed": self.seed,
                    "config": key_config(self.agent, self.config),
                    "preset": _key_preset(preset), "protocols": list(suite.protocols),
                    "dataset": dataset_hash,
                    # what the environment puts in keys (CraftWorld's stay what they were)
                    **environment(suite.environment).key_fields()}
        return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:20]


def _key_preset(preset: Preset) -> dict[str, Any]:
    """The preset as a unit key holds it: the precision it asks for spelt out (a preset that
    names none asks for the default, 'auto'; before 'auto' existed that meant float32, so
    those stored runs are not taken for today's). The resolved precision is a param and a tag,
    not part of the key: a machine without fast bfloat16 computes the same keys."""
    values = preset.to_dict()
    train = values["train"]
    values["train"] = {**train, "precision": train.get("precision",
                                                       TrainSettings.precision)}
    values["train"] = key_train(values["train"])  # settings that change no result stay out
    return values


def plan_units(suite: Suite, agents: list[str] | None, seeds: list[int] | None) -> list[Unit]:
    """The suite's units: each chosen agent (default: the suite's) at each seed."""
    chosen = agents or list(suite.agents)
    bad_seeds = [seed for seed in seeds or () if seed < 0]
    if bad_seeds:
        raise BenchError(f"seed {bad_seeds[0]} is negative; seeds are non-negative integers")
    units = []
    for name in chosen:
        get_agent(name)  # unknown agent: one-line error before anything starts
        config = make_config(name, suite.agent_config.get(name, {}))
        for seed in seeds or suite.seeds:
            units.append(Unit(name, seed, asdict(config)))
    return units
