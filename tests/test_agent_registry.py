"""The built-in agents reach the registry through the package's own entry points.

benchmark.agents names no agent package (that was an import cycle); the modules declared under
``skill_bench.agents`` in pyproject.toml are imported instead. A new agent in a declared module
needs no other line; one in a new module needs its entry point, and this test says which.
"""

from __future__ import annotations

import ast
import importlib.metadata
import tomllib
from pathlib import Path

import pytest
import torch

from benchmark import agents
from benchmark.agents import ENTRY_POINT_GROUP, available_agents, get_agent, make_config
from benchmark.errors import BenchError

ROOT = Path(__file__).resolve().parent.parent
AGENT_PACKAGES = ("baselines", "skill")


def registered_in_source() -> dict[str, str]:
    """Agent name -> module, for every ``@register_agent("name")`` in the agent packages."""
    found = {}
    for package in AGENT_PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            for node in ast.walk(ast.parse(path.read_text())):
                if (isinstance(node, ast.Call) and getattr(node.func, "id", "") == "register_agent"
                        and node.args and isinstance(node.args[0], ast.Constant)):
                    found[node.args[0].value] = module
    return found


def declared_modules() -> dict[str, str]:
    with (ROOT / "pyproject.toml").open("rb") as file:
        project = tomllib.load(file)["project"]
    return project["entry-points"][ENTRY_POINT_GROUP]


def test_every_agent_module_in_the_source_is_declared_as_an_entry_point():
    undeclared = {name: module for name, module in registered_in_source().items()
                  if module not in declared_modules().values()}
    assert not undeclared, (
        f"declare these modules under [project.entry-points.\"{ENTRY_POINT_GROUP}\"] in "
        f"pyproject.toml (then pip install -e .): {undeclared}")


def test_the_installed_entry_points_match_pyproject():
    installed = {entry_point.name: entry_point.value
                 for entry_point in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
                 if agents._is_built_in(entry_point)}
    assert installed == declared_modules(), "pyproject.toml changed: run pip install -e ."


def test_every_agent_in_the_source_is_registered():
    assert set(registered_in_source()) <= set(available_agents())
    assert {"cpv-full", "cpv-naive", "skill"} <= set(registered_in_source())


def test_without_the_built_in_entry_points_the_registry_says_how_to_install(monkeypatch):
    monkeypatch.setattr(agents, "_discovered", False)
    monkeypatch.setattr(agents, "BUILT_IN_DISTRIBUTION", "skill-bench-not-installed")
    with pytest.raises(BenchError, match=r"no built-in agents .*pip install -e \."):
        available_agents()
    assert agents._discovered is False


@pytest.mark.parametrize("name", available_agents())
def test_capabilities_agree_with_what_the_agent_does(name):
    """The harness asks can_embed / latent_parts / device, never the agent's insides."""
    shape = (9, 11, 10)
    agent = get_agent(name)(make_config(name), shape, device="cpu", seed=0)
    frames = torch.rand((4, *shape), generator=torch.Generator().manual_seed(0))
    assert agent.device == torch.device("cpu")
    parts = agent.latent_parts()
    if not agent.can_embed:
        assert parts is None
        with pytest.raises(BenchError, match=f"agent {name} has no latent to embed"):
            agent.embed(frames, frames)
        return
    latent = agent.embed(frames, frames)
    assert latent.shape[0] == 4
    if parts is not None:
        assert all(size > 0 for size in parts) and sum(parts) == latent.shape[1]


def test_the_skill_agents_embed_and_split_their_latent():
    agent = get_agent("skill")(make_config("skill", {"latent_dim": 16, "skill_ratio": 0.25}),
                               (9, 11, 10))
    assert agent.can_embed and agent.latent_parts() == (4, 12)
    assert not get_agent("cpv-full")(make_config("cpv-full"), (9, 11, 10)).can_embed
