"""Bad values of SKILL's options (gate_scope, training_modes, the partner similarity loss, the
policy's depth) set in a suite file: through `bench run`, one line naming the value and what is
allowed, exit code 2, no traceback, nothing written (the store and the work folder unchanged)."""

from __future__ import annotations

import pytest

from benchmark import cli
from benchmark.agents import make_config
from benchmark.errors import BenchError
from tests.test_bad_inputs import Place, snapshot

pytestmark = pytest.mark.usefixtures("isolated_mlflow", "torch_one_thread")

SUITE = ('name = "mine"\nagents = ["skill-fs"]\nprotocols = ["1,1"]\nseeds = [0]\n'
         "[agent_config.skill-fs]\n")

CASES = {
    "gate-scope-unknown": ('gate_scope = "policy"\n', ("'policy'", "reconstruction", "all")),
    "gate-scope-not-a-string": ("gate_scope = 3\n", ("gate_scope",)),
    "training-modes-unknown": ('training_modes = "figure"\n', ("'figure'", "target", "acting")),
    "similarity-weight-negative": ("similarity_weight = -0.3\n", ("similarity_weight", "-0.3")),
    "similarity-temperature-zero": ("similarity_temperature = 0.0\n",
                                    ("similarity_temperature", "0.0")),
    "similarity-temperature-negative": ("similarity_temperature = -1\n",
                                        ("similarity_temperature", "-1")),
    "similarity-weight-not-a-number": ('similarity_weight = "lots"\n', ("similarity_weight",)),
    "policy-depth-beyond-the-limit": ("policy_hidden_layers = 17\n",
                                      ("policy_hidden_layers = 17", "MAX_POLICY_HIDDEN_LAYERS")),
    "policy-depth-zero": ("policy_hidden_layers = 0\n", ("policy_hidden_layers = 0", "1..16")),
    "policy-depth-a-fraction": ("policy_hidden_layers = 2.5\n", ("policy_hidden_layers = 2.5",)),
    "plan-inputs-unknown": ('plan_inputs = "sum"\n', ("plan_inputs", "'sum'", "stacked",
                                                       "difference")),
}


@pytest.fixture
def place(tmp_path, tracking_uri, work_dir, smoke_dataset, monkeypatch) -> Place:
    monkeypatch.chdir(tmp_path)  # a stray ./mlflow.db or ./.bench would show in the snapshot
    return Place(tmp_path, tracking_uri, work_dir, smoke_dataset)


@pytest.mark.parametrize("case", list(CASES))
def test_bad_skill_option_is_one_line_exit_2_and_changes_nothing(case, place, capsys):
    line, named = CASES[case]
    suite = place.write("suite.toml", SUITE + line)
    args = ["run", "--suite", str(suite), "--preset", "smoke", "--agents", "skill-fs",
            "--seeds", "0", "--tracking-uri", place.uri, "--work-dir", str(place.work),
            "--no-progress", "--threads", "1"]
    before = snapshot(place.root, place.uri)
    capsys.readouterr()
    code = cli.main(args)  # an uncaught exception (a traceback) fails the test here
    out, err = capsys.readouterr()
    assert code == 2, (code, err)
    assert out == "" and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for word in named:
        assert word in lines[0], (word, lines[0])
    assert snapshot(place.root, place.uri) == before


@pytest.mark.parametrize(("overrides", "named"), [
    ({"gate_scope": "both"}, "'both'"), ({"training_modes": "random"}, "'random'"),
    ({"similarity_weight": -1.0}, "-1.0"), ({"similarity_temperature": 0}, "0")])
def test_every_skill_variant_checks_the_new_options(overrides, named):
    for name in ("skill", "skill-fs", "skill-fs-dl"):
        with pytest.raises(BenchError, match=named) as error:
            make_config(name, overrides)
        assert "\n" not in str(error.value)
