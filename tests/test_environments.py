"""The environment registry: every registered environment offers the whole interface the harness
drives, unit keys hold what they held before the registry, and a third environment (the toy
line world of tests/toy_environment.py) is one module plus one registration line: planned,
keyed, trained, evaluated and tracked through the same code path as the built-in ones."""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import inspect
import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

from benchmark.environments import (
    BUILT_IN,
    Environment,
    environment_names,
    get_environment,
    register_environment,
    unregister_environment,
)
from benchmark.errors import BenchError
from benchmark.evaluation import EpisodeSettings
from benchmark.runner import plan_units
from benchmark.suites import (
    Preset,
    Suite,
    builtin_suites,
    load_suite,
    preset_for,
    protocol_lookup,
)
from tests import toy_environment

INTERFACE = [*sorted(name for name, _ in inspect.getmembers(Environment)
                     if not name.startswith("_")), "name", "version"]


@pytest.fixture
def line_world():
    """The toy environment registered in gymnasium and in the harness, for one test."""
    toy_environment.register_gym()
    register_environment("line", toy_environment.Line)  # the one registration line
    yield get_environment("line")
    unregister_environment("line")
    gym.registry.pop(toy_environment.GYM_ID, None)


def test_the_built_in_environments_are_registered_default_first():
    assert environment_names() == ("craftworld", "navigation")


@pytest.mark.parametrize("name", environment_names())
def test_every_environment_offers_the_whole_interface(name):
    env = get_environment(name)
    assert env.name == name
    missing = [member for member in INTERFACE if not hasattr(env, member)]
    assert not missing, f"{name} lacks {missing}"
    assert env.protocols
    for protocol in env.protocols.values():
        assert env.get_protocol(protocol.name) is protocol
        assert env.get_protocol(protocol.slug) is protocol
    assert isinstance(env.eval_settings({}), EpisodeSettings)
    assert set(env.key_fields()) >= {"env"}


def test_an_unknown_environment_is_one_line_naming_the_registered_ones():
    with pytest.raises(BenchError, match="unknown environment 'mars'; allowed: craftworld, "
                                         "navigation"):
        get_environment("mars")


def test_a_taken_or_malformed_name_is_refused():
    with pytest.raises(BenchError, match="already registered"):
        register_environment("navigation", toy_environment.Line)
    with pytest.raises(BenchError, match="lower-case"):
        register_environment("Line World", toy_environment.Line)
    with pytest.raises(BenchError, match="built in"):
        unregister_environment("craftworld")
    assert environment_names() == ("craftworld", "navigation")


def _stored_key(agent: str, seed: int, config: dict, preset: Preset, protocols: list[str],
                digest: str, **environment: str) -> str:
    """A unit key as stored runs were keyed before the registry (runner.Unit.key at 643448f)."""
    keyed_preset = {**preset.to_dict(), "train": {"precision": "auto", **preset.train}}
    identity = {"agent": agent, "seed": seed, "config": config, "preset": keyed_preset,
                "protocols": protocols, "dataset": digest, **environment}
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:20]


def test_unit_keys_hold_what_they_held_before_the_registry():
    """CraftWorld keys name its version only; navigation's name the environment too."""
    from benchmark.agents import key_config
    from benchmark.craftworld.env import ENV_VERSION as CRAFT_VERSION
    from benchmark.navigation.env import ENV_VERSION as NAV_VERSION

    for suite_name, fields in (("sota", {"env": CRAFT_VERSION}),
                               ("nav", {"environment": "navigation", "env": NAV_VERSION})):
        suite = load_suite(suite_name)
        preset = preset_for(suite, "smoke")
        unit = plan_units(suite, ["cpv-full"], [1])[0]
        expected = _stored_key("cpv-full", 1, key_config("cpv-full", unit.config), preset,
                               list(suite.protocols), "d", **fields)
        assert unit.key(suite, preset, "d") == expected


SMOKE = Preset(name="smoke", observation="image", device="cpu", imitation_samples=16,
               dataset={"num_samples": 48}, eval={"episode_counts": {"reach": 3}},
               train={"steps": 4, "batch_size": 8, "checkpoint_every": 4, "log_every": 2})


def line_suite() -> Suite:
    return Suite(name="line", agents=("cpv-full",), protocols=("reach",), seeds=(0, 1),
                 preset="smoke", environment="line")


def test_a_third_environment_is_planned_and_keyed_by_the_harness(line_world):
    assert environment_names() == ("craftworld", "line", "navigation")
    assert protocol_lookup("line")("reach").name == "reach"
    suite = line_suite()
    units = plan_units(suite, None, None)
    assert [(unit.agent, unit.seed) for unit in units] == [("cpv-full", 0), ("cpv-full", 1)]
    digest = line_world.data_config(SMOKE.dataset).digest()
    keys = [unit.key(suite, SMOKE, digest) for unit in units]
    from benchmark.agents import key_config

    assert keys[0] == _stored_key("cpv-full", 0, key_config("cpv-full", units[0].config), SMOKE,
                                  ["reach"], digest, environment="line", env="1")
    assert len(set(keys)) == 2
    with pytest.raises(BenchError, match="unknown line protocol 'far'"):
        protocol_lookup("line")("far")


def smoke_unit(name: str) -> tuple[Suite, Preset]:
    """One unit of environment ``name``: the toy's suite, or a built-in suite of that
    environment cut to CPV-full, seed 0 and its first protocol, at its smoke preset."""
    if name == "line":
        return dataclasses.replace(line_suite(), seeds=(0,)), SMOKE
    suite = next(suite for suite in map(load_suite, builtin_suites())
                 if suite.environment == name)
    suite = dataclasses.replace(suite, agents=("cpv-full",), seeds=(0,),
                                protocols=suite.protocols[:1])
    return suite, preset_for(suite, "smoke")


@pytest.mark.slow
@pytest.mark.parametrize("name", [*BUILT_IN, "line"])
def test_every_environment_runs_a_unit_end_to_end(name, request, tracking_uri, tmp_path):
    """The same code path for every registered environment (and the toy registered here):
    dataset, training, evaluation, imitation accuracy and tracking through run_suite; a rerun
    finds the unit finished and reads the same summary back."""
    from mlflow.tracking import MlflowClient

    from benchmark.runner import run_suite

    if name == "line":
        request.getfixturevalue("line_world")
    suite, preset = smoke_unit(name)
    summary = run_suite(suite, preset, tracking_uri, work_dir=tmp_path, progress=False,
                        workers=1, threads=1)
    assert list(summary["protocol"]) == list(suite.protocols)
    assert summary["episodes"].iloc[0] >= 1
    assert 0.0 <= summary["success_rate"].iloc[0] <= 1.0
    assert 0.0 <= summary["imitation_accuracy"].iloc[0] <= 1.0
    client = MlflowClient(tracking_uri)
    experiment = client.get_experiment_by_name(f"skill-bench/{suite.name}")
    units = [run for run in client.search_runs([experiment.experiment_id])
             if "agent" in run.data.tags]
    assert [(run.info.status, run.data.tags["environment"]) for run in units] == [
        ("FINISHED", name)]
    again = run_suite(suite, preset, tracking_uri, work_dir=tmp_path, progress=False,
                      workers=1, threads=1)
    assert again.equals(summary)


def test_an_environment_is_imported_when_first_asked_for():
    """Loading a suite must not import every environment: the registry names its built-ins."""
    code = ("import sys; from benchmark.environments import get_environment; "
            "before = 'benchmark.navigation.harness' in sys.modules; "
            "get_environment('navigation'); "
            "print(before, 'benchmark.navigation.harness' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True, timeout=120)
    assert result.stdout.split() == ["False", "True"]


def test_a_suite_file_may_name_any_registered_environment(line_world, tmp_path):
    """The schema asks the registry: a suite file naming the line world loads while the line
    is registered and is refused, naming the registered ones, once it is not."""
    path = tmp_path / "line.toml"
    path.write_text('environment = "line"\nagents = ["cpv-full"]\nprotocols = ["reach"]\n')
    assert load_suite(str(path)).environment == "line"
    unregister_environment("line")
    try:
        with pytest.raises(BenchError) as caught:
            load_suite(str(path))
    finally:
        register_environment("line", toy_environment.Line)
    assert str(caught.value) == (f"suite file {path}: environment: 'line' is not a registered "
                                 "environment; allowed: craftworld, navigation")


def test_a_manifest_may_name_any_registered_environment(line_world):
    from benchmark import schema

    manifest = {"format_version": 1, "environment": "line", "env_version": "1", "config": {},
                "config_hash": "0" * 16, "files": {}, "seed": 0, "counts": {}}
    assert schema.validated(schema.Manifest, manifest, "manifest").environment == "line"
    with pytest.raises(BenchError, match="manifest: environment: 'mars' is not a registered "
                                         "environment; allowed: craftworld, line, navigation"):
        schema.validated(schema.Manifest, {**manifest, "environment": "mars"}, "manifest")


def test_a_preset_is_checked_against_its_environments_own_tables(line_world):
    """suites.preset_table asks the registered adapter (preset_tables), so a third environment's
    presets hold its own [dataset] and [eval] keys and no other environment's."""
    from benchmark.suites import load_preset

    tiny = {"observation": "image", "dataset": {"num_samples": 16},
            "eval": {"step_cap": 5, "episode_counts": {"reach": 2}}, "train": {"steps": 2}}
    preset = load_preset("tiny", {"tiny": tiny}, "line")
    assert preset.dataset == {"num_samples": 16} and preset.eval["step_cap"] == 5
    with pytest.raises(BenchError, match="unknown key 'grid_size'"):  # navigation's key
        load_preset("tiny", {"tiny": {**tiny, "dataset": {"grid_size": 8}}}, "line")
    with pytest.raises(BenchError, match="unknown key 'step_cap'"):  # the line's key
        load_preset("tiny", {"tiny": tiny}, "craftworld")


def test_validation_is_scored_by_the_environment(line_world, tmp_path):
    """make_validation asks the adapter's validation_scorer: the line world's refusal comes
    through, where an if-chain of names would have handed it CraftWorld's scorer."""
    from benchmark.training import TrainSettings
    from benchmark.validation import make_validation

    settings = TrainSettings(steps=2, validate_every=1, validation_episodes=2)
    with pytest.raises(BenchError, match="the line world has no validation"):
        make_validation(line_world, None, ("reach",), settings, line_world.eval_settings({}),
                        "image", tmp_path / "unit.pt")


def test_only_an_environment_with_map_sets_takes_a_map_set(line_world, tmp_path):
    from benchmark import cli

    (tmp_path / "maps").mkdir()
    with pytest.raises(BenchError, match="--map-set is for navigation suites; suite 'line' is "
                                         "line"):
        cli._with_map_set(line_suite(), SMOKE, tmp_path / "maps")
    assert get_environment("navigation").with_map_set({"seed": 1}, tmp_path / "maps") == {
        "seed": 1, "map_set": str(tmp_path / "maps")}
    assert get_environment("craftworld").with_map_set({}, tmp_path / "maps") is None


HARNESS_PACKAGES = ("benchmark", "reports", "studies")
ENVIRONMENT_PACKAGES = ("benchmark/craftworld", "benchmark/navigation")


def compares_an_environment_name(node: ast.AST, names: tuple[str, ...]) -> bool:
    """``x == "navigation"``, ``"craftworld" != y``, ``x in ("navigation", ...)``: choosing
    by an environment's name, which the registry's adapters do instead."""
    if not isinstance(node, ast.Compare):
        return False
    for side in (node.left, *node.comparators):
        values = side.elts if isinstance(side, ast.Tuple | ast.List | ast.Set) else [side]
        if any(isinstance(value, ast.Constant) and value.value in names for value in values):
            return True
    return False


def test_the_name_check_finds_what_it_looks_for():
    names = ("craftworld", "navigation")
    found = [compares_an_environment_name(node, names) for source in (
        "env.name == 'navigation'", "'craftworld' != suite.environment",
        "environment in ('navigation', 'x')", "name == 'nav'", "env = 'navigation'")
        for node in ast.walk(ast.parse(source))]
    assert found.count(True) == 3


def test_no_harness_module_chooses_by_environment_name():
    """Suites, runner, units, validation, the CLI, reports and studies ask the registry; only
    an environment's own package may name it."""
    root = Path(__file__).resolve().parent.parent
    choices = []
    for package in HARNESS_PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            relative = path.relative_to(root).as_posix()
            if relative.startswith(ENVIRONMENT_PACKAGES):
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if compares_an_environment_name(node, tuple(BUILT_IN)):
                    choices.append(f"{relative}:{node.lineno} {ast.unparse(node)}")
    assert not choices, "ask the environment's adapter instead:\n" + "\n".join(choices)
