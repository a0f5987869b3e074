"""Suite files with values of the wrong type: a one-line BenchError naming the key and what is
allowed, never a ValueError or TypeError traceback from deep in the loader."""

from __future__ import annotations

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
    ('presets = "x"\n', "presets must be a table of tables"),
    ("presets = 3\n", "presets must be a table of tables"),
    ("[presets]\nsmoke = 3\n", "presets.smoke must be a table"),
    ("reference_results = 3\n", "reference_results must be an array of tables"),
    ('reference_results = ["x"]\n', "reference_results must be an array of tables"),
    ("agent_config = 3\n", "agent_config must be a table of tables"),
    ('[agent_config]\ncpv-naive = "fast"\n', "agent_config.cpv-naive must be a table"),
])
def test_wrong_types_in_a_suite_file_are_one_line_errors(tmp_path, text, fragment):
    with pytest.raises(BenchError, match=fragment) as caught:
        load_suite(str(write(tmp_path, text)))
    assert "\n" not in str(caught.value) and "suite.toml" in str(caught.value)


@pytest.mark.parametrize("text, fragment", [
    ("dataset = 3\n", "dataset must be a table"),
    ('train = "fast"\n', "train must be a table"),
    ("eval = [1]\n", "eval must be a table"),
    ("analysis = 2\n", "analysis must be a table"),
    ('imitation_samples = "many"\n', "imitation_samples must be a positive integer"),
    ("imitation_samples = 0\n", "imitation_samples must be a positive integer"),
    ("device = 1\n", "device must be a string"),
])
def test_wrong_types_in_a_suite_preset_are_one_line_errors(tmp_path, text, fragment):
    suite = load_suite(str(write(tmp_path, PRESET + text)))
    with pytest.raises(BenchError, match=f"preset smoke: {fragment}") as caught:
        preset_for(suite, "smoke")
    assert "\n" not in str(caught.value)


def test_well_typed_tables_still_load(tmp_path):
    suite = load_suite(str(write(tmp_path, (
        "[[reference_results]]\nlabel = \"cited\"\nsuccess_rate = 0.5\n"
        "[agent_config.cpv-naive]\nhidden_dim = 32\n" + PRESET + "imitation_samples = 8\n"
        "[presets.smoke.train]\nsteps = 3\n"))))
    assert suite.reference_results == ({"label": "cited", "success_rate": 0.5},)
    assert suite.agent_config == {"cpv-naive": {"hidden_dim": 32}}
    preset = preset_for(suite, "smoke")
    assert preset.imitation_samples == 8 and preset.train == {"steps": 3}
