"""`bench eval`: a tracked unit evaluated again from its checkpoint, logged as a child run.

Real parts: `bench run` of a smoke unit (CraftWorld and navigation) into an SQLite MLflow store
in a tmp folder, the run's own checkpoint artifact, the protocols; no mocks.
"""

from __future__ import annotations

import shutil
import sqlite3
import tempfile
from dataclasses import dataclass
from pathlib import Path

import mlflow
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from benchmark import cli
from benchmark.claims import OWNER_TAG, machine
from benchmark.errors import BenchError
from benchmark.evaluate import EVAL_KIND, EVALUATED_RUN_TAG, EpisodeRequest, SettingOverrides
from benchmark.tracking import UNIT_KEY_TAG
from tests.script_loader import load_script

pytestmark = pytest.mark.usefixtures("torch_one_thread", "isolated_mlflow")

EPISODE_COLUMNS = ["protocol", "episode", "success", "length"]


@dataclass
class Unit:
    uri: str
    work: Path
    run_id: str
    experiment_id: str

    @property
    def client(self) -> MlflowClient:
        return MlflowClient(self.uri)

    def runs(self) -> list:
        return self.client.search_runs([self.experiment_id])

    def episodes(self, run_id: str, folder: Path) -> pd.DataFrame:
        path = self.client.download_artifacts(run_id, "episodes.csv", str(folder))
        return pd.read_csv(path, dtype={"protocol": str})


def run_unit(folder: Path, migrated_store: Path, suite: str, source_data: Path | None,
             *extra: str) -> Unit:
    folder.mkdir(parents=True, exist_ok=True)
    store = folder / "mlflow.db"
    shutil.copyfile(migrated_store, store)
    uri, work = f"sqlite:///{store}", folder / "work"
    if source_data is not None:
        shutil.copytree(source_data, work / "data" / source_data.name)
    code = cli.main(["run", "--suite", suite, "--preset", "smoke", "--tracking-uri", uri,
                     "--work-dir", str(work), "--no-progress", "--agents", "cpv-full",
                     "--seeds", "0", "--threads", "1", "--workers", "1", *extra])
    assert code == 0
    mlflow.set_tracking_uri(None)
    client = MlflowClient(uri)
    experiment = next(e for e in client.search_experiments()
                      if e.name.startswith("skill-bench/") and not e.name.endswith("reports"))
    run = next(r for r in client.search_runs([experiment.experiment_id])
               if UNIT_KEY_TAG in r.data.tags)
    return Unit(uri, work, run.info.run_id, experiment.experiment_id)


@pytest.fixture(scope="module")
def craft_unit(tmp_path_factory, migrated_store, smoke_dataset, torch_one_thread) -> Unit:
    return run_unit(tmp_path_factory.mktemp("craft-unit"), migrated_store, "sota",
                    smoke_dataset)


NAV_SUITE = """
name = "nav-eval-test"
environment = "navigation"
agents = ["cpv-full"]
protocols = ["procedural"]
seeds = [0]
preset = "smoke"
[presets.smoke]
observation = "image"
device = "cpu"
imitation_samples = 64
[presets.smoke.dataset]
num_samples = 128
num_maps = 8
[presets.smoke.train]
steps = 10
batch_size = 32
checkpoint_every = 10
log_every = 5
[presets.smoke.eval]
episode_counts = { "procedural" = 12 }
"""


@pytest.fixture(scope="module")
def nav_unit(tmp_path_factory, migrated_store, torch_one_thread) -> Unit:
    folder = tmp_path_factory.mktemp("nav-unit")
    suite = folder / "nav-eval-test.toml"
    suite.write_text(NAV_SUITE)
    return run_unit(folder, migrated_store, str(suite), None)


def bench_eval(capsys, unit: Unit, *extra: str) -> tuple[int, str, str]:
    code = cli.main(["eval", unit.run_id, "--tracking-uri", unit.uri, "--work-dir",
                     str(unit.work), "--threads", "1", "--no-progress", *extra])
    out, err = capsys.readouterr()
    mlflow.set_tracking_uri(None)
    return code, out, err


def child_runs(unit: Unit) -> list:
    return [r for r in unit.runs() if r.data.tags.get("skill_bench.kind") == EVAL_KIND]


@pytest.mark.slow
@pytest.mark.parametrize("which", ["craft", "nav"])
def test_eval_repeats_the_units_own_evaluation(which, request, capsys, tmp_path):
    """The same protocols, episode counts and seed as the unit's evaluation give its very
    episodes (successes and lengths) and metrics; the child run names its parent."""
    unit = request.getfixturevalue(f"{which}_unit")
    before = len(child_runs(unit))
    code, out, err = bench_eval(capsys, unit)
    assert code == 0, err
    children = child_runs(unit)
    assert len(children) == before + 1
    child = max(children, key=lambda run: run.info.start_time)
    assert f"logged as run {child.info.run_id}, a child of run {unit.run_id}" in out
    tags, params = child.data.tags, child.data.params
    assert tags["mlflow.parentRunId"] == unit.run_id
    assert tags[EVALUATED_RUN_TAG] == unit.run_id
    assert child.info.experiment_id == unit.experiment_id
    assert UNIT_KEY_TAG not in tags  # reports and reruns count the unit once
    assert params["eval.checkpoint"] == "last (artifact checkpoint.pt)"
    assert params["eval.source_run"] == unit.run_id
    parent = unit.client.get_run(unit.run_id)
    own = {k: v for k, v in parent.data.metrics.items()
           if k.startswith("eval/") and k != "eval/imitation_accuracy"}
    assert own and {k: child.data.metrics[k] for k in own} == own
    for key in (k for k in own if k.endswith("/episodes")):
        slug = key.split("/")[1]
        assert int(params[f"eval.episodes.{slug}"]) == own[key]
    theirs = unit.episodes(unit.run_id, tmp_path / "unit")[EPISODE_COLUMNS]
    mine = unit.episodes(child.info.run_id, tmp_path / "eval")[EPISODE_COLUMNS]
    pd.testing.assert_frame_equal(mine, theirs)


@pytest.mark.slow
def test_eval_on_chosen_protocols_and_counts(craft_unit, capsys):
    code, out, err = bench_eval(capsys, craft_unit, "--protocols", "2-skills", "1,1",
                                "--episodes", "3", "1,1=5")
    assert code == 0, err
    child = max(child_runs(craft_unit), key=lambda run: run.info.start_time)
    metrics, params = child.data.metrics, child.data.params
    assert metrics["eval/2-skills/episodes"] == 3 and metrics["eval/1_1/episodes"] == 5
    assert params["eval.episodes.2-skills"] == "3" and params["eval.episodes.1_1"] == "5"
    assert not any(key.startswith("eval/4-skills/") for key in metrics)
    lines = out.splitlines()
    assert lines[1].startswith("2-skills") and lines[2].startswith("1,1")


@pytest.mark.slow
def test_eval_with_other_settings_logs_and_obeys_them(craft_unit, capsys):
    """--set step_caps.4=3 greedy=true: the child runs 4-skills episodes of at most 3 steps
    with argmax actions, and its params say so; the unit's own settings stay as they were."""
    code, _, err = bench_eval(capsys, craft_unit, "--protocols", "4-skills", "--set",
                              "step_caps.4=3", "greedy=true")
    assert code == 0, err
    child = max(child_runs(craft_unit), key=lambda run: run.info.start_time)
    params = child.data.params
    assert params["eval.step_caps.4"] == "3" and params["eval.greedy"] == "true"
    assert params["eval.step_caps.16"] == craft_unit.client.get_run(
        craft_unit.run_id).data.params["eval.step_caps.16"]
    with tempfile.TemporaryDirectory() as folder:
        episodes = craft_unit.episodes(child.info.run_id, Path(folder))
    assert (episodes["step_cap"] == 3).all() and (episodes["length"] <= 3).all()


def test_setting_overrides_read_toml_values_and_plain_words():
    overrides = SettingOverrides.parse(["step_caps.16=1100", "greedy=true",
                                        "criterion=ordered", "seed = 3"])
    values = overrides.apply({"step_caps": {"16": 550, "4": 160}, "greedy": False})
    assert values == {"step_caps": {"16": 1100, "4": 160}, "greedy": True,
                      "criterion": "ordered", "seed": 3}


@pytest.mark.slow
@pytest.mark.parametrize(("extra", "fragment"), [
    (("--protocols", "5-skills"), "unknown protocol '5-skills'"),
    (("--episodes", "0"), "--episodes = '0'; allowed: an integer in 1..100000 (limit "
                          "MAX_EPISODES)"),
    (("--episodes", "many"), "--episodes = 'many'; allowed: an integer in 1..100000"),
    (("--episodes", "1,1=-4"), "--episodes 1,1 = '-4'; allowed: an integer in 1..100000"),
    (("--episodes", "procedural=3"), "unknown protocol 'procedural'"),
    (("--episodes", "1,1=5", "1,1=6"), "--episodes gives 1,1 twice; give each once"),
    (("--episodes", "5", "6"), "--episodes gives N twice"),
    (("--episodes", "=5"), "--episodes '=5': give N for every protocol or PROTOCOL=N for one"),
    (("--protocols", "1,1", "1,1"), "--protocols names '1,1' more than once; name each once"),
    (("--protocols", "1,1", "--episodes", "4-skills=3"),
     "--episodes names protocol '4-skills', which is not evaluated here"),
    (("--checkpoint", "best"), "has no best.pt artifact"),
    (("--set", "step_caps.16"), "--set 'step_caps.16': give KEY=VALUE"),
    (("--set", ".16=5"), "--set '.16=5': give KEY=VALUE"),
    (("--set", "step_caps.16=0"), "eval settings: step_caps.16 = 0; allowed: an integer in "
                                  "1..100000 (limit MAX_EPISODE_STEPS)"),
    (("--set", "step_caps=5"), "step_caps = 5; allowed: a table"),
    (("--set", "colour=1"), "eval settings: unknown key 'colour'; allowed: episodes_scale"),
    (("--set", "greedy.x=1"), "--set 'greedy.x': 'greedy' is not a table"),
    (("--set", "criterion=fast"), "criterion = 'fast'; allowed: one of 'inclusion', 'ordered'"),
    (("--set", "seed=-1"), "seed = -1; allowed: an integer in 0.."),
    (("--set", "episode_counts.1,1=5"), "give episode counts with --episodes"),
    (("--set", "greedy=true", "greedy=false"), "--set gives 'greedy' twice"),
    (("--set", *[f"step_caps.{n}=9" for n in range(1, 102)]), "--set gives 101 settings; "
                                                               "allowed: at most 100"),
    (("--checkpoint", "nowhere.pt"), "--checkpoint 'nowhere.pt': no such file"),
])
def test_bad_input_is_one_line_and_creates_nothing(craft_unit, capsys, extra, fragment):
    before = {run.info.run_id for run in craft_unit.runs()}
    code, out, err = bench_eval(capsys, craft_unit, *extra)
    assert code == 2, (out, err)
    assert err.startswith("error: ") and err.count("\n") == 1 and fragment in err, err
    assert {run.info.run_id for run in craft_unit.runs()} == before


@pytest.mark.slow
@pytest.mark.parametrize(("table", "key", "value", "fragment"), [
    ("params", "observation", "image", "param observation = 'image' gives frames of shape "
                                       "(3, 33, 30); the weights are for (9, 11, 10)"),
    ("params", "observation", "bogus", "observation = 'bogus'; allowed: one of 'image', "
                                       "'symbolic'"),
    ("params", "train.steps", "x", "train.steps = 'x'; allowed: an integer in 0..10000000"),
    ("params", "train.acceleration", "bogus", "train.acceleration = 'bogus'; allowed: one of"),
    ("params", "protocols", "garbage", "protocols = 'garbage'; allowed: a list of 0..1000"),
    ("tags", "seed", "abc", "seed = 'abc'; allowed: an integer in 0..9223372036854775807"),
    ("tags", "seed", "99999999999999999999", "seed = '99999999999999999999'; allowed:"),
    ("tags", "environment", "mars", "environment: 'mars' is not a registered environment"),
])
def test_a_tampered_run_is_one_line(craft_unit, capsys, tmp_path, table, key, value,
                                    fragment):
    """The store edited by hand: every tag and param that the evaluation reads is checked
    (before, an 'image' observation failed in a convolution and a bad seed or step count in
    int(), each with a traceback, and an unknown observation ran on symbolic frames)."""
    store = tmp_path / "tampered.db"
    shutil.copyfile(craft_unit.uri.removeprefix("sqlite:///"), store)
    with sqlite3.connect(store) as connection:
        edited = connection.execute(f"UPDATE {table} SET value = ? WHERE key = ? AND "
                                    "run_uuid = ?", (value, key, craft_unit.run_id)).rowcount
    assert edited == 1
    tampered = Unit(f"sqlite:///{store}", craft_unit.work, craft_unit.run_id,
                    craft_unit.experiment_id)
    before = len(child_runs(tampered))
    code, _, err = bench_eval(capsys, tampered, "--episodes", "1")
    assert code == 2 and err.count("\n") == 1 and fragment in err, err
    assert len(child_runs(tampered)) == before


@pytest.mark.slow
def test_an_eval_a_kill_left_running_is_failed_by_the_next(craft_unit, capsys, tmp_path):
    store = tmp_path / "killed.db"
    shutil.copyfile(craft_unit.uri.removeprefix("sqlite:///"), store)
    copy = Unit(f"sqlite:///{store}", craft_unit.work, craft_unit.run_id,
                craft_unit.experiment_id)
    killed = copy.client.create_run(copy.experiment_id, tags={
        OWNER_TAG: f"{machine()}/999999999/1", "skill_bench.kind": EVAL_KIND})
    code, _, err = bench_eval(capsys, copy, "--protocols", "1,1", "--episodes", "1")
    assert code == 0, err
    assert copy.client.get_run(killed.info.run_id).info.status == "FAILED"


def test_unknown_run_and_missing_store_are_one_line(tracking_uri, tmp_path, capsys):
    code = cli.main(["eval", "0123456789abcdef", "--tracking-uri", tracking_uri])
    err = capsys.readouterr().err
    assert code == 2 and "no run '0123456789abcdef'" in err and err.count("\n") == 1
    missing = tmp_path / "none" / "mlflow.db"
    missing.parent.mkdir()
    code = cli.main(["eval", "abc", "--tracking-uri", f"sqlite:///{missing}"])
    err = capsys.readouterr().err
    assert code == 2 and "no tracking store at" in err and not missing.exists()
    code = cli.main(["eval", str(tmp_path / "KEY.pt"), "--tracking-uri", tracking_uri])
    err = capsys.readouterr().err
    assert code == 2 and "does not exist" in err


def test_episode_requests_parse():
    request = EpisodeRequest.parse(["10", "1,1=5", "4-skills=7"])
    assert request.every == 10 and request.by_protocol == (("1,1", 5), ("4-skills", 7))
    assert EpisodeRequest.parse(None) == EpisodeRequest()
    with pytest.raises(BenchError, match=r"^--episodes 1,1 = '-2'; allowed: an integer in "
                                         r"1\.\.100000 \(limit MAX_EPISODES\)$"):
        EpisodeRequest.parse(["1,1=-2"])


@pytest.mark.slow
def test_failure_progress_takes_the_progress_of_a_replaying_eval(tmp_path, migrated_store,
                                                                 smoke_dataset, capsys):
    """scripts/failure_progress.py: a unit's progress columns from its newest eval child that
    replayed its episodes; evaluations at other settings are passed over whenever they ran,
    and a unit with no replay is refused."""
    unit = run_unit(tmp_path / "unit", migrated_store, "sota", smoke_dataset)
    script = load_script("failure_progress")
    out = tmp_path / "out"
    arguments = [unit.uri, "--suite", "sota", "--out", str(out)]
    assert script.main(arguments) == 2
    assert "has no finished `bench eval` child" in capsys.readouterr().err
    # An eval of other episode counts does not replay the unit: refused, not mixed in.
    assert bench_eval(capsys, unit, "--episodes", "1")[0] == 0
    assert script.main(arguments) == 2
    assert "its 1 with them did not replay its episodes" in capsys.readouterr().err
    assert bench_eval(capsys, unit)[0] == 0
    assert script.main(arguments) == 0
    capsys.readouterr()
    # This unit's own episodes.csv has the columns too: the table must be what they say.
    own = unit.episodes(unit.run_id, tmp_path / "own")
    four = own[own["protocol"] == "4-skills"]
    failed = four[~four["success"]]
    share = (failed["events_matched"] / failed["events_required"]).mean()
    none = (failed["events_matched"] == 0).mean()
    table = (out / "progress.md").read_text()
    row, header = table.splitlines()[2].split(" | "), table.splitlines()[0].split(" | ")
    assert row[header.index("4-skills")] == f"{100 * share:.1f} / {100 * none:.1f} ({len(failed)})"
    assert (out / "episode-progress.png").stat().st_size > 0
    # A newer eval at other step caps is passed over: the replay's table again.
    assert bench_eval(capsys, unit, "--set", "step_caps.4=50")[0] == 0
    newest = max(child_runs(unit), key=lambda run: run.info.start_time)
    longer = unit.episodes(newest.info.run_id, tmp_path / "longer")
    assert not longer["length"].equals(own["length"])  # a different evaluation, really
    assert script.main(arguments) == 0
    assert (out / "progress.md").read_text() == table


def test_missed_events_are_counted_over_failed_episodes():
    script = load_script("failure_progress")
    episodes = pd.DataFrame({"agent": "a", "success": [False, False, True, False],
                             "events_missed": ["tree-1 sticks+1", "tree-1 tree-1", "", None]})
    table = script.missed_events(episodes).set_index("event")
    # Three failed episodes: two missed a tree, one the sticks, one (None: '') nothing.
    assert table.loc["tree-1", "share"] == pytest.approx(2 / 3)
    assert table.loc["sticks+1", "share"] == pytest.approx(1 / 3)
    assert script.missed_lines(script.missed_events(episodes), ["a"])[2] == \
        "| a (3) | 66.7 | 33.3 |"


@pytest.mark.slow
def test_eval_table_sets_a_unit_beside_its_child_of_other_settings(craft_unit, capsys):
    """scripts/eval_table.py: the unit's success and its matching eval child's, per protocol."""
    code, _, err = bench_eval(capsys, craft_unit, "--protocols", "4-skills", "--set",
                              "step_caps.4=7")
    assert code == 0, err
    child = max(child_runs(craft_unit), key=lambda run: run.info.start_time)
    script = load_script("eval_table")
    assert script.main([craft_unit.uri, "--suite", "sota", "--where",
                        "eval.step_caps.4=7"]) == 0
    out = capsys.readouterr().out
    own = craft_unit.client.get_run(craft_unit.run_id).data.metrics
    theirs = child.data.metrics
    assert out.splitlines()[0] == "| agent (seeds) | 4-skills |"
    expected = (f"{100 * own['eval/4-skills/success_rate']:.1f} -> "
                f"{100 * theirs['eval/4-skills/success_rate']:.1f}")
    assert out.splitlines()[2].startswith(f"| cpv-full (1) | {expected} (")
    assert script.main([craft_unit.uri, "--suite", "sota", "--where",
                        "eval.step_caps.4=8"]) == 2  # no child of that setting
