"""Every valid setting logs as MLflow params: keys built from settings that name a protocol
('1,1') or anything else MLflow refuses in a key are made valid, and collisions are refused."""

from __future__ import annotations

import dataclasses
import re

import pytest

from benchmark.agents import make_config
from benchmark.errors import BenchError
from benchmark.suites import builtin_presets, builtin_suites, load_preset, load_suite
from benchmark.tracking import Tracker, flatten, key_part


def _suite_params() -> list[tuple[str, dict]]:
    """(label, params) for every built-in suite with each of its presets and for every preset
    of presets.toml: agent configs and every preset table, flattened as runs log them."""
    cases = []
    for suite_name in builtin_suites():
        suite = load_suite(suite_name)
        presets = sorted(suite.presets) or builtin_presets()
        for preset_name in presets:
            preset = load_preset(preset_name, suite.presets or None, suite.environment)
            params = {**flatten("preset", preset.to_dict()), "protocols": list(suite.protocols)}
            for agent in suite.agents:
                config = make_config(agent, suite.agent_config.get(agent, {}))
                params.update(flatten(f"agent.{agent}", dataclasses.asdict(config)))
            cases.append((f"{suite_name}/{preset_name}", params))
    return cases


def _logged(tracking_uri: str, params: dict) -> dict[str, str]:
    tracker = Tracker(tracking_uri)
    experiment_id = tracker.experiment("param-keys")
    run_id = tracker.client.create_run(experiment_id).info.run_id
    tracker.log_params(run_id, params)
    return tracker.client.get_run(run_id).data.params


def test_every_builtin_suite_and_preset_logs_its_params(tracking_uri, isolated_mlflow):
    cases = _suite_params()
    assert len(cases) >= len(builtin_suites())
    for label, params in cases:
        logged = _logged(tracking_uri, params)
        assert set(logged) == set(params), label


def test_a_setting_keyed_by_a_protocol_name_logs(tracking_uri, isolated_mlflow):
    # The valid input that crashed: episode_counts keyed by the protocol's own name.
    params = flatten("eval", {"episode_counts": {"1,1": 20, "4-skills": 5}})
    assert params == {"eval.episode_counts.1_1": 20, "eval.episode_counts.4-skills": 5}
    assert _logged(tracking_uri, params) == {"eval.episode_counts.1_1": "20",
                                             "eval.episode_counts.4-skills": "5"}


def test_key_part_keeps_what_mlflow_accepts():
    assert key_part("a-b_c.d/e f") == "a-b_c.d/e f"
    assert key_part("2,2") == "2_2"
    assert key_part("x:y") == "x_y"  # Windows refuses ':'


def test_two_settings_that_would_share_a_key_are_refused():
    with pytest.raises(BenchError, match=re.escape("'eval.episode_counts.1_1'")):
        flatten("eval", {"episode_counts": {"1,1": 20, "1_1": 30}})
