"""Settings dataclasses (schema.Settings) are checked by the same schema as the tables they are
read from, whether a file gave their values or code did: one line naming the settings, the key,
the bad value and what is allowed. None keeps a hand-written check of its own values beside
the schema, and a preset's table is checked by exactly the model its dataclass uses."""

from __future__ import annotations

import pytest

from benchmark import schema
from benchmark.data.dataset import DatasetConfig
from benchmark.errors import BenchError
from benchmark.evaluation import EpisodeSettings
from benchmark.navigation.data import NavDatasetConfig
from benchmark.navigation.grid import GridSettings
from benchmark.navigation.protocols import NavEvalSettings
from benchmark.protocols import EvalSettings
from benchmark.suites import preset_table
from benchmark.training import TrainSettings
from skill.analysis import AnalysisSettings

SETTINGS = (TrainSettings, EvalSettings, NavEvalSettings, DatasetConfig, NavDatasetConfig,
            GridSettings, AnalysisSettings)


@pytest.mark.parametrize("settings, values, words", [
    (TrainSettings, {"steps": 0},
     "train settings: steps = 0; allowed: an integer in 1..10000000 (limit MAX_TRAIN_STEPS)"),
    (TrainSettings, {"lr_schedule": "linear"},
     "train settings: lr_schedule = 'linear'; allowed: one of 'constant', 'cosine'"),
    (TrainSettings, {"acceleration": "fast"},
     "train settings: acceleration = 'fast'; allowed: one of 'plain', 'channels-last'"),
    (TrainSettings, {"batch_size": 2.5}, "train settings: batch_size = 2.5; allowed: an "
     "integer in 1..16384 (limit MAX_BATCH_SIZE)"),
    (TrainSettings, {"steps": 100, "warmup_steps": 100},
     "train settings: warmup_steps 100 must be below steps 100"),
    (TrainSettings, {"warmup_steps": -1}, "train settings: warmup_steps = -1; allowed: an "
     "integer in 0..10000000 (limit MAX_TRAIN_STEPS)"),
    (TrainSettings, {"eval_checkpoint": "best"}, "train settings: eval_checkpoint 'best' "
     "needs validation during training (validate_every > 0)"),
    (EvalSettings, {"episodes_scale": 0.0}, "eval settings: episodes_scale = 0.0; allowed: a "
     "finite number in (0, 100] (limit MAX_EPISODES_SCALE)"),
    (EvalSettings, {"criterion": "loose"},
     "eval settings: criterion = 'loose'; allowed: one of 'inclusion', 'ordered'"),
    (EvalSettings, {"step_caps": ((1, 0),)}, "eval settings: step_caps.1 = 0; allowed: an "
     "integer in 1..100000 (limit MAX_EPISODE_STEPS)"),
    (EvalSettings, {"episode_counts": (("1,1", -5),)}, "eval settings: "
     "episode_counts.1,1 = -5; allowed: an integer in 1..100000 (limit MAX_EPISODES)"),
    (NavEvalSettings, {"step_cap_factor": 0.0}, "navigation eval settings: step_cap_factor "
     "= 0.0; allowed: a finite number in (0, 1000]"),
    (NavEvalSettings, {"step_cap_floor": 0}, "navigation eval settings: step_cap_floor = 0; "
     "allowed: an integer in 1..100000 (limit MAX_EPISODE_STEPS)"),
    (DatasetConfig, {"min_skills": 3, "max_skills": 2}, "dataset config: min_skills 3 > "
     "max_skills 2; allowed: 1 <= min_skills <= max_skills <= 16"),
    (NavDatasetConfig, {"num_maps": 1}, "navigation dataset config: num_maps = 1; allowed: "
     "an integer in 2..1000000 (limit MAX_MAPS)"),
    (NavDatasetConfig, {"cell_size": float("inf")},
     "navigation dataset config: cell_size = inf; allowed: a finite number in (0, 100] "
     "(limit MAX_CELL_METRES)"),
    (NavDatasetConfig, {"seed": 2**63 - 1}, "navigation dataset config: seed = "
     "9223372036854775807; allowed: an integer in 0..9223372036854775806 (limit MAX_SEED)"),
    (GridSettings, {"cell_size": -0.5}, "navigation grid settings: cell_size = -0.5; "
     "allowed: a finite number in (0, 100] (limit MAX_CELL_METRES)"),
    (GridSettings, {"unknown_share": 1.0}, "navigation grid settings: unknown_share = 1.0; "
     "allowed: a finite number in [0, 1)"),
    (GridSettings, {"largest_region": "yes"}, "navigation grid settings: largest_region = "
     "'yes'; allowed: true or false"),
    (AnalysisSettings, {"probe_steps": 0}, "analysis settings: probe_steps = 0; allowed: an "
     "integer in 1..10000000 (limit MAX_TRAIN_STEPS)"),
    (AnalysisSettings, {"demonstrations": 5}, "analysis settings: demonstrations = 5; "
     "allowed: an integer in 10..10000000 (limit MAX_DATASET_SAMPLES)"),
    (AnalysisSettings, {"demonstrations": 100, "held_out": 100}, "analysis settings: held_out "
     "100 must be below demonstrations 100 (the rest train the probes)"),
])
def test_settings_built_in_code_are_refused_in_one_line(settings, values, words):
    with pytest.raises(BenchError) as caught:
        settings(**values)
    assert str(caught.value) == words


@pytest.mark.parametrize("settings", SETTINGS)
def test_no_settings_class_keeps_a_check_of_its_own(settings):
    """The schema is the one check: a __post_init__ of a settings class's own (or of a base
    between it and schema.Settings) would be a hand-written check beside it."""
    assert isinstance(settings(), schema.Settings)
    own = [cls.__name__ for cls in settings.__mro__
           if cls is not schema.Settings and "__post_init__" in vars(cls)]
    assert own == []


@pytest.mark.parametrize("environment, tables", [
    ("craftworld", {"dataset": DatasetConfig, "eval": EvalSettings, "train": TrainSettings,
                    "analysis": AnalysisSettings}),
    ("navigation", {"dataset": NavDatasetConfig, "eval": NavEvalSettings,
                    "train": TrainSettings, "analysis": AnalysisSettings}),
])
def test_a_presets_tables_are_checked_by_their_settings_own_models(environment, tables):
    """A preset's [dataset], [eval] and [train] are validated by the very models its settings
    check themselves with, so a file and code can never disagree on what is allowed."""
    fields = preset_table(environment).model_fields
    for name, settings in tables.items():
        assert fields[name].annotation is settings.table(), (environment, name)


def test_a_presets_train_table_keeps_the_rule_between_its_keys(tmp_path):
    """The rule lives in the [train] table, so a preset asking for the best checkpoint without
    validation is refused as the suite is read, naming the file and the table."""
    from benchmark.suites import load_suite

    path = tmp_path / "suite.toml"
    path.write_text('name = "ruled"\nagents = ["cpv-naive"]\nprotocols = ["4-skills"]\n'
                    '[presets.smoke]\nobservation = "symbolic"\n[presets.smoke.train]\n'
                    'eval_checkpoint = "best"\n')
    with pytest.raises(BenchError, match=r"suite.toml: presets.smoke.train: eval_checkpoint "
                                         r"'best' needs validation during training"):
        load_suite(str(path))


def test_eval_settings_from_a_table_look_their_protocols_up():
    """Counts of a protocol the environment does not have are refused (the registry knows
    them, not the schema); the table's own forms become the fields' pairs."""
    settings = EvalSettings.from_mapping({"episode_counts": {"1,1": 4},
                                          "step_caps": {"2": 70}, "seed": 3})
    assert settings.episode_counts == (("1,1", 4),) and settings.step_caps == ((2, 70),)
    assert EvalSettings.from_dict(settings.to_dict()) == settings
    with pytest.raises(BenchError, match="unknown navigation protocol '1,1'; allowed: "
                                         "procedural, real-maps"):
        NavEvalSettings.from_mapping({"episode_counts": {"1,1": 4}})
    with pytest.raises(BenchError, match=r"eval settings: episode_counts.1,1 = '4'; allowed: "):
        EvalSettings.from_mapping({"episode_counts": {"1,1": "4"}})


def test_an_environments_base_settings_are_checked_too():
    """EpisodeSettings, the base every environment's eval settings extend (a new environment
    may add nothing), checks the fields it holds."""
    assert EpisodeSettings(seed=4).seed == 4
    with pytest.raises(BenchError, match="eval settings: greedy = 1; allowed: true or false"):
        EpisodeSettings(greedy=1)


def test_a_presets_analysis_table_is_read_by_the_analysis_settings():
    """AnalysisSettings.from_mapping (what SKILL's and navigation's analyses get) is the
    schema's from_dict: an unknown key is one line naming it, not a TypeError's words."""
    assert AnalysisSettings.from_mapping({"held_out": 25, "demonstrations": 100}).held_out == 25
    with pytest.raises(BenchError, match="analysis settings: unknown key 'probes'; allowed: "
                                         "demonstrations, held_out, "):
        AnalysisSettings.from_mapping({"probes": 3})
