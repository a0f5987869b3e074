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


HARNESS_PACKAGES = ("benchmark", "reports", "studies")
AGENT_INSIDES = ("model", "optimizer")
"""attributes of an agent that only the agent itself (and benchmark/agents.py) touches"""
AGENT_NAMES = ("agent", "best", "trained")
"""how the harness names an agent it holds; ``<name>.config`` is reaching inside it"""


def reaches_inside_an_agent(node: ast.AST) -> bool:
    """``x.model`` / ``x.optimizer`` of anything but ``self``, ``agent.config`` and
    ``hasattr(agent, ...)``: what the harness must ask through the Agent interface instead."""
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
        owner = node.value.id
        if node.attr in AGENT_INSIDES and owner != "self":
            return True
        return node.attr == "config" and owner in AGENT_NAMES
    if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "hasattr":
        first = node.args[0] if node.args else None
        return isinstance(first, ast.Name) and first.id in AGENT_NAMES
    return False


def test_the_reach_check_finds_what_it_looks_for():
    found = [reaches_inside_an_agent(node) for source in (
        "agent.model.eval()", "best.optimizer.param_groups", "agent.config.skill_size",
        "hasattr(agent, 'embed')", "self.model.eval()", "dataset.config.seed",
        "agent.eval_mode()", "hasattr(dataset, 'maps')")
        for node in ast.walk(ast.parse(source)) if isinstance(node, ast.Attribute | ast.Call)]
    assert found.count(True) == 4


def test_the_harness_never_reaches_inside_an_agent():
    """Modes, learning rates, memory formats, copies and analysis weights go through Agent's
    methods (train_mode, eval_mode, scale_learning_rate, use_memory_format, fresh_copy,
    reconstruction_empty_weight), so a plugin agent need not look like the built-in ones."""
    reaches = []
    for package in HARNESS_PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if path == ROOT / "benchmark" / "agents.py":
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if reaches_inside_an_agent(node):
                    reaches.append(f"{path.relative_to(ROOT)}:{node.lineno} "
                                   f"{ast.unparse(node)}")
    assert not reaches, "ask the Agent interface instead:\n" + "\n".join(reaches)


@pytest.mark.parametrize("name", available_agents())
def test_the_mode_methods_switch_every_network(name):
    agent = get_agent(name)(make_config(name), (9, 11, 10), device="cpu", seed=0)
    agent.train_mode()
    assert all(module.training for module in agent.model.modules())
    agent.eval_mode()
    assert not any(module.training for module in agent.model.modules())


@pytest.mark.parametrize("name", available_agents())
def test_a_learning_rate_factor_scales_the_configured_rate_and_never_compounds(name):
    agent = get_agent(name)(make_config(name), (9, 11, 10), device="cpu", seed=0)
    configured = [group["lr"] for group in agent.optimizer.param_groups]
    agent.scale_learning_rate(0.5)
    agent.scale_learning_rate(0.25)
    assert [group["lr"] for group in agent.optimizer.param_groups] == [
        rate * 0.25 for rate in configured]
    agent.scale_learning_rate(1.0)
    assert [group["lr"] for group in agent.optimizer.param_groups] == configured


@pytest.mark.parametrize("name", available_agents())
def test_a_fresh_copy_is_the_same_kind_and_config_with_its_own_weights(name):
    agent = get_agent(name)(make_config(name), (9, 11, 10), device="cpu", seed=0)
    copy = agent.fresh_copy(seed=0)
    assert type(copy) is type(agent) and copy is not agent
    assert (copy.config, copy.observation_shape, copy.device) == (
        agent.config, agent.observation_shape, agent.device)
    copy.load_state_dict(agent.state_dict())  # the same shapes: a checkpoint fits both
    first = next(iter(agent.model.parameters()))
    assert first.data_ptr() != next(iter(copy.model.parameters())).data_ptr()


@pytest.mark.parametrize("name", available_agents())
def test_channels_last_weights_keep_their_values_and_the_optimiser_its_tensors(name):
    agent = get_agent(name)(make_config(name), (9, 11, 10), device="cpu", seed=0)
    before = {key: value.clone() for key, value in agent.model.state_dict().items()}
    optimised = {id(p) for group in agent.optimizer.param_groups for p in group["params"]}
    agent.use_memory_format(torch.channels_last)
    images = [p for p in agent.model.parameters() if p.dim() == 4]
    assert all(p.is_contiguous(memory_format=torch.channels_last) for p in images)
    assert {id(p) for p in agent.model.parameters()} <= optimised
    for key, value in agent.model.state_dict().items():
        assert torch.equal(value, before[key]), key


def test_the_reconstruction_weight_is_the_skill_agents_own_and_neutral_without_decoders():
    skill = get_agent("skill")(make_config("skill", {"empty_pixel_weight": 0.3}), (9, 11, 10))
    assert skill.reconstruction_empty_weight() == 0.3
    assert get_agent("cpv-full")(make_config("cpv-full"), (9, 11, 10)
                                 ).reconstruction_empty_weight() == 1.0
