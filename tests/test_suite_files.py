"""Suite files with values of the wrong type: a one-line BenchError naming the key and what is
allowed, never a ValueError or TypeError traceback from deep in the loader."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from benchmark.errors import BenchError
from benchmark.suites import load_suite, preset_for

HEAD = 'name = "typed"\nagents = ["cpv-naive"]\nprotocols = ["4-skills"]\n'
PRESET = '[presets.smoke]\nobservation = "symbolic"\n'


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "suite.toml"
    path.write_text(HEAD + text)
    return path


@pytest.mark.parametrize("text, fragment", [
    ('presets = "x"\n', r"presets = 'x'; allowed: a table of \[presets.NAME\] tables"),
    ("presets = 3\n", r"presets = 3; allowed: a table of \[presets.NAME\] tables"),
    ("[presets]\nsmoke = 3\n", "presets.smoke = 3; allowed: a table"),
    ("reference_results = 3\n", r"reference_results = 3; allowed: an array of tables"),
    ('reference_results = ["x"]\n', r"reference_results\[0\] = 'x'; allowed: a table"),
    ("agent_config = 3\n", r"agent_config = 3; allowed: a table of \[agent_config.AGENT\]"),
    ('[agent_config]\ncpv-naive = "fast"\n', "agent_config.cpv-naive = 'fast'; allowed: a table"),
    ("[agent_config.cpv-naive]\nhidden_dim = 1_000_000\n",
     "agent_config.cpv-naive.hidden_dim = 1000000; allowed: an integer in 1..8192 "
     r"\(limit MAX_NETWORK_WIDTH\)"),
    ("[agent_config.skill]\nlatent_dim = 1\n", "agent_config.skill: skill_ratio 0.5 with "
     "latent_dim 1 leaves a part empty"),
])
def test_wrong_types_in_a_suite_file_are_one_line_errors(tmp_path, text, fragment):
    with pytest.raises(BenchError, match=fragment) as caught:
        load_suite(str(write(tmp_path, text)))
    assert "\n" not in str(caught.value) and "suite.toml" in str(caught.value)


@pytest.mark.parametrize("text, fragment", [
    ("dataset = 3\n", r"dataset = 3; allowed: a table of settings \(num_samples"),
    ('train = "fast"\n', r"train = 'fast'; allowed: a table of settings \(steps"),
    ("eval = [1]\n", r"eval = \[1\]; allowed: a table of settings \(episodes_scale"),
    ("analysis = 2\n", r"analysis = 2; allowed: a table of settings \(demonstrations"),
    ('imitation_samples = "many"\n', "imitation_samples = 'many'; allowed: an integer in "
     r"1..10000000 \(limit MAX_DATASET_SAMPLES\)"),
    ("imitation_samples = 0\n", "imitation_samples = 0; allowed: an integer in 1..10000000"),
    ("device = 1\n", "device = 1; allowed: cpu, cuda or cuda:N"),
    ('device = "tpu"\n', "device = 'tpu'; allowed: cpu, cuda or cuda:N"),
])
def test_wrong_types_in_a_suite_preset_are_one_line_errors(tmp_path, text, fragment):
    """A suite's own presets are checked as the suite is loaded, not when a run picks one."""
    with pytest.raises(BenchError, match=f"suite.toml: presets.smoke.{fragment}") as caught:
        load_suite(str(write(tmp_path, PRESET + text)))
    assert "\n" not in str(caught.value)


def test_well_typed_tables_still_load(tmp_path):
    suite = load_suite(str(write(tmp_path, (
        "[[reference_results]]\nlabel = \"cited\"\ncitation = \"a paper\"\nsuccess_rate = 0.5\n"
        "[agent_config.cpv-naive]\nhidden_dim = 32\n" + PRESET + "imitation_samples = 8\n"
        "[presets.smoke.train]\nsteps = 3\n"))))
    assert suite.reference_results == ({"label": "cited", "citation": "a paper",
                                        "success_rate": 0.5},)
    assert suite.agent_config == {"cpv-naive": {"hidden_dim": 32}}
    preset = preset_for(suite, "smoke")
    assert preset.imitation_samples == 8 and preset.train == {"steps": 3}


def test_every_built_in_suite_and_preset_validates():
    """The schema refuses none of the files the harness ships (a suite's own presets are
    checked as it loads; presets.toml's against every CraftWorld suite)."""
    from benchmark.suites import builtin_presets, builtin_suites

    checked = 0
    for name in builtin_suites():
        suite = load_suite(name)
        for preset in suite.presets or builtin_presets():
            assert preset_for(suite, preset).name == preset
            checked += 1
    assert checked >= 3 * 4 + 3  # three CraftWorld suites x presets.toml, nav x its own


def test_the_schema_bounds_name_only_real_fields():
    """Each bounds table of benchmark.schema names fields of the dataclass it describes (a
    renamed field would otherwise lose its bounds silently), and the dataclass's defaults are
    themselves allowed."""
    from benchmark import schema
    from benchmark.data.dataset import DatasetConfig
    from benchmark.navigation.data import NavDatasetConfig
    from benchmark.navigation.protocols import NavEvalSettings
    from benchmark.protocols import EvalSettings
    from benchmark.training import TrainSettings
    from skill.analysis import AnalysisSettings

    pairs = [(TrainSettings, schema.TRAIN), (DatasetConfig, schema.CRAFT_DATASET),
             (NavDatasetConfig, schema.NAV_DATASET), (EvalSettings, schema.CRAFT_EVAL),
             (NavEvalSettings, schema.NAV_EVAL), (AnalysisSettings, schema.ANALYSIS)]
    for settings, bounds in pairs:
        fields = {item.name for item in dataclasses.fields(settings)}
        assert set(bounds) <= fields, (settings.__name__, set(bounds) - fields)
        defaults = settings().to_dict() if hasattr(settings, "to_dict") else vars(settings())
        schema.validated(schema.table_model(settings, bounds), defaults, settings.__name__)
