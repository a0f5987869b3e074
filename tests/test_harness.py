"""The harness end to end: `bench run` tracked in a real MLflow store, rerun and --force,
exact resume, every registered agent, evaluation determinism and caps, failure states and the
Wilson interval.

Everything is real: an SQLite MLflow store in a tmp folder, the smoke dataset, real training.
The one patch is a fault injected into a real run (benchmark.craftworld.harness.run_protocol
raising).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
import shutil
from dataclasses import dataclass, replace
from itertools import product
from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
import pytest
import torch
from mlflow.tracking import MlflowClient

import benchmark
from benchmark import cli, schema
from benchmark.agents import (
    agent_config_fields,
    available_agents,
    get_agent,
    load_checkpoint,
    make_config,
)
from benchmark.craftworld import harness as craftworld_harness
from benchmark.craftworld.env import ENV_VERSION
from benchmark.data.batches import BatchSampler, observation_shape
from benchmark.data.dataset import CraftDataset
from benchmark.errors import BenchError
from benchmark.protocols import (
    STEP_CAPS,
    EvalSettings,
    get_protocol,
    run_protocol,
    wilson_interval,
)
from benchmark.suites import load_preset, load_suite
from benchmark.tracking import UNIT_KEY_TAG
from benchmark.training import TrainSettings, learning_rate_factor, train

pytestmark = pytest.mark.usefixtures("torch_one_thread", "isolated_mlflow")

EXPERIMENT = "skill-bench/sota"
EPISODE_COLUMNS = ("protocol", "success", "success_inclusion", "success_ordered", "length",
                   "step_cap")


def run_args(uri: str, work: Path, *extra: str) -> list[str]:
    return ["run", "--suite", "sota", "--preset", "smoke", "--tracking-uri", uri,
            "--work-dir", str(work), "--no-progress", *extra]


def search(uri: str, experiment: str = EXPERIMENT) -> pd.DataFrame:
    mlflow.set_tracking_uri(uri)
    return mlflow.search_runs(experiment_names=[experiment])


def split_runs(runs: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(parents, children) of a search_runs table."""
    kind = runs.get("tags.skill_bench.kind", pd.Series(index=runs.index, dtype=object))
    parents = runs[kind == "suite"]
    children = runs[runs["tags.mlflow.parentRunId"].notna()]
    return parents, children


def new_agent(name: str = "cpv-full", observation: str = "symbolic", seed: int = 0, **overrides):
    return get_agent(name)(make_config(name, overrides), observation_shape(observation), "cpu",
                           seed)


def tensors(value, path: str = ""):
    """(path, leaf) pairs of a nested state dict: tensors and plain values."""
    if isinstance(value, dict):
        for key in sorted(value, key=str):
            yield from tensors(value[key], f"{path}/{key}")
    elif isinstance(value, list | tuple):
        for index, item in enumerate(value):
            yield from tensors(item, f"{path}[{index}]")
    else:
        yield path, value


def assert_same_state(left: dict, right: dict) -> None:
    left_items, right_items = dict(tensors(left)), dict(tensors(right))
    assert left_items.keys() == right_items.keys()
    for key, value in left_items.items():
        other = right_items[key]
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, other), f"{key} differs"
        else:
            assert value == other, f"{key} differs: {value!r} != {other!r}"


def model_tensors_equal(a, b) -> bool:
    sa, sb = a.model.state_dict(), b.model.state_dict()
    return all(torch.equal(sa[key], sb[key]) for key in sa)


@pytest.fixture(scope="module")
def dataset(smoke_dataset) -> CraftDataset:
    return CraftDataset.load(smoke_dataset)


@pytest.fixture(scope="module")
def trained_agent(dataset, tmp_path_factory, torch_one_thread):
    """CPV-full after 20 smoke steps (symbolic observations)."""
    agent = new_agent()
    sampler = BatchSampler(dataset, "train", "symbolic")
    settings = TrainSettings(steps=20, batch_size=32, checkpoint_every=20, log_every=20)
    train(agent, sampler, settings, tmp_path_factory.mktemp("trained") / "agent.pt",
          progress=False)
    return agent


@dataclass
class SotaRun:
    root: Path
    db: Path
    uri: str
    work: Path
    code: int
    stdout: str


@pytest.fixture(scope="module")
def sota_run(tmp_path_factory, migrated_store, smoke_dataset, torch_one_thread) -> SotaRun:
    """`bench run --suite sota --preset smoke`, once for the module (3 agents x 3 seeds)."""
    root = tmp_path_factory.mktemp("sota")
    db = root / "mlflow.db"
    shutil.copyfile(migrated_store, db)
    work = root / "work"
    shutil.copytree(smoke_dataset, work / "data" / smoke_dataset.name)
    uri = f"sqlite:///{db}"
    stdout = io.StringIO()
    with pytest.MonkeyPatch.context() as patch, contextlib.redirect_stdout(stdout):
        patch.chdir(root)
        patch.setenv("COLUMNS", "200")  # a summary wide enough for whole agent names
        code = cli.main(run_args(uri, work))
    yield SotaRun(root, db, uri, work, code, stdout.getvalue())
    mlflow.set_tracking_uri(None)


def summary_seeds(out: str) -> dict[str, int]:
    """Seeds per agent column of the printed summary (its 'seeds x episodes' row)."""
    lines = out.splitlines()
    header = next(line for line in lines if line.startswith("protocol "))
    row = next(line for line in lines if line.startswith("seeds x episodes"))
    agents = header.split()[1:]
    seeds = re.findall(r"(\d+) x \d+", row)
    assert len(agents) == len(seeds), out
    return dict(zip(agents, map(int, seeds), strict=True))


# 1. `bench run` end to end ----------------------------------------------------------------------
@pytest.mark.slow
def test_sota_smoke_run_is_tracked(sota_run):
    assert sota_run.code == 0
    suite, preset = load_suite("sota"), load_preset("smoke")
    assert "sota / smoke" in sota_run.stdout
    assert summary_seeds(sota_run.stdout) == dict.fromkeys(suite.agents, len(suite.seeds))
    eval_settings = EvalSettings.from_mapping(preset.eval)
    runs = search(sota_run.uri)
    parents, children = split_runs(runs)

    assert len(parents) == 1
    parent = parents.iloc[0]
    assert parent["status"] == "FINISHED"
    assert parent["params.dataset.reused"] == "true"  # the cached smoke dataset was used
    units = len(suite.agents) * len(suite.seeds)
    assert len(children) == units  # agents x seeds
    assert len(runs) == units + 1
    assert set(children["status"]) == {"FINISHED"}
    assert set(children["tags.mlflow.parentRunId"]) == {parent["run_id"]}
    pairs = set(zip(children["tags.agent"], children["tags.seed"], strict=True))
    assert pairs == {(a, str(s)) for a, s in product(suite.agents, suite.seeds)}
    assert children[f"tags.{UNIT_KEY_TAG}"].nunique() == units
    assert set(children["tags.suite"]) == {"sota"}
    assert set(children["tags.preset"]) == {"smoke"}
    assert set(children["tags.env_version"]) == {ENV_VERSION}
    assert set(children["tags.package_version"]) == {benchmark.__version__}
    assert children["tags.git_commit"].str.len().min() > 0

    client = MlflowClient(tracking_uri=sota_run.uri)
    for _, child in children.iterrows():
        agent, seed = child["tags.agent"], int(child["tags.seed"])
        config = make_config(agent)
        assert "learning_rate" in {name for name, _, _ in agent_config_fields(agent)}
        for field_name, _, _ in agent_config_fields(agent):
            value = getattr(config, field_name)
            text = child[f"params.agent.{field_name}"]
            assert (text if isinstance(value, str) else json.loads(text)) == value, field_name
        assert child["params.train.steps"] == str(preset.train["steps"])
        assert float(child["params.eval.episodes_scale"]) == preset.eval["episodes_scale"]
        assert child["params.data.num_samples"] == str(preset.dataset["num_samples"])
        assert child["params.observation"] == preset.observation
        for metric in ("eval/imitation_accuracy", "losses/total",
                       "throughput/samples_per_second"):
            assert np.isfinite(child[f"metrics.{metric}"]), metric
        assert 0.0 <= child["metrics.eval/imitation_accuracy"] <= 1.0
        assert child["metrics.throughput/samples_per_second"] > 0

        names = {item.path for item in client.list_artifacts(child["run_id"])}
        assert {"config.json", "episodes.csv", "checkpoint.pt"} <= names
        folder = Path(client.download_artifacts(child["run_id"], "", str(sota_run.root / "dl"
                                                                         / child["run_id"])))
        config = json.loads((folder / "config.json").read_text())
        assert config["train.steps"] == preset.train["steps"]
        assert config["agent.learning_rate"] == make_config(agent).learning_rate
        episodes = pd.read_csv(folder / "episodes.csv", dtype={"protocol": str})
        assert set(EPISODE_COLUMNS) <= set(episodes.columns)
        assert set(episodes["protocol"]) == set(suite.protocols)
        assert set(episodes["seed"]) == {seed}
        for name in suite.protocols:
            protocol = get_protocol(name)
            rows = episodes[episodes["protocol"] == name]
            assert len(rows) == eval_settings.episodes(protocol)
            cap = eval_settings.cap(protocol.total_skills)  # the preset's caps, recorded
            assert cap < STEP_CAPS[protocol.total_skills]
            assert set(rows["step_cap"]) == {cap}
            assert rows["length"].between(1, cap).all()
            prefix = f"metrics.eval/{protocol.slug}"
            rate, low, high = (child[f"{prefix}/{key}"]
                               for key in ("success_rate", "success_low", "success_high"))
            assert 0.0 <= low <= rate <= high <= 1.0
            assert rate == pytest.approx(rows["success"].mean())
            assert child[f"{prefix}/episodes"] == len(rows)
        # The 1,1 protocol is logged under the comma-free slug.
        assert "metrics.eval/1_1/success_rate" in child.index
        assert "metrics.eval/4-skills/success_rate" in child.index
    assert not any("," in column for column in runs.columns if column.startswith("metrics."))

    # The logged checkpoint loads into a fresh agent of the same config.
    first = children.iloc[0]
    checkpoint = sota_run.root / "dl" / first["run_id"] / "checkpoint.pt"
    load_checkpoint(new_agent(first["tags.agent"], seed=int(first["tags.seed"])), checkpoint)


# 2. Reruns skip FINISHED units; --force reruns them ------------------------------------------
@dataclass
class Reruns:
    before: pd.DataFrame
    """the runs of the sota store before the reruns"""
    counts: dict[str, int]
    """number of runs after each rerun"""
    outputs: dict[str, str]
    """stdout of each rerun"""
    after: pd.DataFrame


@pytest.fixture(scope="module")
def reruns(sota_run, tmp_path_factory, torch_one_thread) -> Reruns:
    """On a copy of the sota store and work dir: the identical command again, the cpv-full /
    seed 0 subset again, then that subset with --force."""
    root = tmp_path_factory.mktemp("reruns")
    db = root / "mlflow.db"
    shutil.copyfile(sota_run.db, db)
    uri = f"sqlite:///{db}"
    work = root / "work"
    shutil.copytree(sota_run.work, work)
    before = search(uri)
    subset = ("--seeds", "0", "--agents", "cpv-full")
    counts, outputs = {}, {}
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        patch.setenv("COLUMNS", "200")
        for name, extra in (("identical", ()), ("subset", subset),
                            ("force", (*subset, "--force"))):
            stdout = io.StringIO()
            with contextlib.redirect_stdout(stdout):
                assert cli.main(run_args(uri, work, *extra)) == 0, name
            outputs[name] = stdout.getvalue()
            counts[name] = len(search(uri))
    after = search(uri)
    yield Reruns(before, counts, outputs, after)
    mlflow.set_tracking_uri(None)


@pytest.mark.slow
def test_rerun_skips_finished_units(reruns):
    assert reruns.counts["identical"] == reruns.counts["subset"] == len(reruns.before)
    for name in ("identical", "subset"):
        out = reruns.outputs[name]
        assert "sota / smoke" in out  # the summary is still printed, read back from the store
        seeds = summary_seeds(out)
        assert (seeds["cpv-naive"], seeds["cpv-full"]) == (3, 3), out


@pytest.mark.slow
def test_force_reruns_the_unit(reruns):
    assert reruns.counts["force"] == len(reruns.before) + 2
    new = reruns.after[~reruns.after["run_id"].isin(set(reruns.before["run_id"]))]
    parents, children = split_runs(new)
    assert len(parents) == 1 and len(children) == 1
    assert parents.iloc[0]["status"] == "FINISHED"
    child = children.iloc[0]
    assert child["status"] == "FINISHED"
    assert child["tags.mlflow.parentRunId"] == parents.iloc[0]["run_id"]
    assert (child["tags.agent"], child["tags.seed"]) == ("cpv-full", "0")
    before = reruns.before
    original = before[(before["tags.agent"] == "cpv-full") & (before["tags.seed"] == "0")]
    assert len(original) == 1
    original = original.iloc[0]
    assert child[f"tags.{UNIT_KEY_TAG}"] == original[f"tags.{UNIT_KEY_TAG}"]
    # A unit is a pure function of its config: the rerun evaluates to the same numbers.
    evaluation = [c for c in before.columns if c.startswith("metrics.eval/")]
    assert evaluation
    for column in evaluation:
        assert child[column] == pytest.approx(original[column], nan_ok=True), column


@pytest.mark.slow
def test_forced_rerun_records_training(reruns):
    """A forced rerun is a complete record of the unit, its training included."""
    new = reruns.after[~reruns.after["run_id"].isin(set(reruns.before["run_id"]))]
    _, children = split_runs(new)
    child = children.iloc[0]
    for metric in ("losses/total", "throughput/samples_per_second"):
        assert f"metrics.{metric}" in child.index and np.isfinite(child[f"metrics.{metric}"]), (
            metric)


@pytest.mark.slow
def test_summary_after_force_counts_each_seed_once(reruns):
    """The summary is a mean over seeds: the forced rerun replaces seed 0, it is no 4th seed."""
    out = reruns.outputs["force"]
    seeds = summary_seeds(out)
    assert (seeds["cpv-naive"], seeds["cpv-full"]) == (3, 3), out


# 3. Exact resume ----------------------------------------------------------------------------------
def test_a_warm_up_rises_linearly_to_the_schedule_and_then_leaves_it_alone():
    constant = [learning_rate_factor("constant", step, 10, 4) for step in range(10)]
    assert constant == [0.25, 0.5, 0.75, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    cosine = [learning_rate_factor("cosine", step, 10) for step in range(10)]
    warmed = [learning_rate_factor("cosine", step, 10, 4) for step in range(10)]
    expected = [rate * warm for rate, warm in zip(cosine, constant, strict=True)]
    assert warmed == pytest.approx(expected)
    assert warmed[4:] == cosine[4:]
    assert [learning_rate_factor("constant", step, 10, 0) for step in range(10)] == [1.0] * 10


# A warm-up of 15 steps is still rising when the first call stops at step 10.
@pytest.mark.parametrize("schedule, warmup", [*((name, 0) for name in schema.LR_SCHEDULES),
                                               ("constant", 15)])
@pytest.mark.slow
def test_interrupted_training_resumes_exactly(schedule, warmup, dataset, tmp_path):
    sampler = BatchSampler(dataset, "train", "symbolic")
    settings = TrainSettings(steps=20, batch_size=32, checkpoint_every=5, log_every=5, seed=3,
                             lr_schedule=schedule, warmup_steps=warmup)

    whole_log: list[tuple[int, float]] = []
    whole = new_agent(seed=3)
    train(whole, sampler, settings, tmp_path / "whole.pt", progress=False,
          log=lambda metrics, step: whole_log.append((step, metrics["losses/total"])))

    checkpoint = tmp_path / "resumed.pt"
    half = new_agent(seed=3)
    train(half, sampler, settings, checkpoint, progress=False, stop_after=10)
    assert load_checkpoint(new_agent(seed=3), checkpoint)["step"] == 10
    assert not model_tensors_equal(half, whole)  # the first call really stopped early
    assert not model_tensors_equal(new_agent(seed=3), half)  # and really trained

    resumed_log: list[tuple[int, float]] = []
    resumed = new_agent(seed=3)
    train(resumed, sampler, settings, checkpoint, progress=False,
          log=lambda metrics, step: resumed_log.append((step, metrics["losses/total"])))
    assert [step for step, _ in resumed_log] == [15, 20]
    assert resumed_log == whole_log[-2:]
    assert_same_state(resumed.state_dict(), whole.state_dict())
    assert load_checkpoint(new_agent(seed=3), checkpoint)["step"] == 20
    if warmup:  # and the warm-up reached the optimiser: without it the run ends elsewhere
        cold = new_agent(seed=3)
        train(cold, sampler, replace(settings, warmup_steps=0),
              tmp_path / "cold.pt", progress=False)
        assert not model_tensors_equal(cold, whole)

    settings_eval = EvalSettings(episodes_scale=0.1, greedy=False, seed=5)
    for name in ("4-skills", "2,2"):
        expected = run_protocol(whole, dataset, get_protocol(name), settings_eval, "symbolic")
        got = run_protocol(resumed, dataset, get_protocol(name), settings_eval, "symbolic")
        pd.testing.assert_frame_equal(got, expected)


@pytest.mark.parametrize("name", available_agents())
def test_bfloat16_training_is_seeded_and_really_bfloat16(name, dataset, tmp_path):
    """precision="bfloat16" runs any agent's step under autocast: the same seed gives the same
    losses, and they differ from float32's (so the autocast really is on)."""
    sampler = BatchSampler(dataset, "train", "symbolic", partners=get_agent(name).needs_partners)

    def losses(precision: str, run: int) -> list[float]:
        logged: list[float] = []
        settings = TrainSettings(steps=2, batch_size=16, checkpoint_every=2, log_every=1,
                                 precision=precision)
        train(new_agent(name), sampler, settings, tmp_path / f"{precision}-{run}.pt",
              progress=False, log=lambda metrics, _: logged.append(metrics["losses/total"]))
        return logged

    first = losses("bfloat16", 0)
    assert len(first) == 2 and all(math.isfinite(value) for value in first)
    assert first == losses("bfloat16", 1)
    assert first != losses("float32", 0)


# 4. Every registered agent, both observations -------------------------------------------------
@pytest.mark.parametrize("observation", ["image", "symbolic"])
@pytest.mark.parametrize("name", available_agents())
def test_every_agent_trains_and_evaluates(name, observation, dataset, tmp_path):
    agent = new_agent(name, observation)
    initial = {k: v.clone() for k, v in agent.model.state_dict().items()}
    sampler = BatchSampler(dataset, "train", observation,
                           partners=get_agent(name).needs_partners)
    logged: list[tuple[int, dict]] = []
    train(agent, sampler, TrainSettings(steps=3, batch_size=16, checkpoint_every=3, log_every=1),
          tmp_path / "agent.pt", progress=False,
          log=lambda metrics, step: logged.append((step, metrics)))
    assert [step for step, _ in logged] == [1, 2, 3]
    for _, metrics in logged:
        assert all(isinstance(v, float) and math.isfinite(v) for v in metrics.values())
        assert "losses/total" in metrics
    after = agent.model.state_dict()
    assert any(not torch.equal(initial[k], after[k]) for k in initial)

    protocol = get_protocol("1,1")
    settings = EvalSettings(episodes_scale=0.1)
    table = run_protocol(agent, dataset, protocol, settings, observation)
    assert len(table) == settings.episodes(protocol) == 2
    assert set(EPISODE_COLUMNS) <= set(table.columns)
    assert (table["protocol"] == "1,1").all()
    assert list(table["episode"]) == [0, 1]
    assert (table["step_cap"] == 90).all()
    assert table["length"].between(1, 90).all()
    assert table["success"].dtype == bool
    assert (table["success"] == table["success_inclusion"]).all()
    assert all(len(skills.split()) == 2 for skills in table["skills"])
    # Progress by each criterion: complete exactly where that criterion succeeded, and the
    # missed events are the ones not matched.
    assert (table["skills_total"] == 2).all() and table["skills_done"].between(0, 2).all()
    assert ((table["skills_done"] == 2) == table["success_ordered"]).all()
    assert (table["events_required"] > 0).all()
    assert table["events_matched"].between(0, table["events_required"]).all()
    assert ((table["events_matched"] == table["events_required"])
            == table["success_inclusion"]).all()
    missed = table["events_missed"].fillna("").str.split().str.len()
    assert (missed == table["events_required"] - table["events_matched"]).all()
    available = len(dataset.test_references[1].initial)
    for refs in table["references"]:
        parts = [int(r) for r in refs.split(",")]
        assert len(parts) == 2 and all(0 <= r < available for r in parts)


# 5. Evaluation determinism, greedy actions, step caps -----------------------------------------
def test_evaluation_is_deterministic(trained_agent, dataset):
    for greedy in (False, True):
        settings = EvalSettings(episodes_scale=0.1, greedy=greedy, seed=11)
        for name in ("1,1", "2,2"):
            first = run_protocol(trained_agent, dataset, get_protocol(name), settings,
                                 "symbolic")
            second = run_protocol(trained_agent, dataset, get_protocol(name), settings,
                                  "symbolic")
            pd.testing.assert_frame_equal(first, second)
            assert len(first) == settings.episodes(get_protocol(name))
            assert first["length"].between(1, settings.cap(get_protocol(name).total_skills)).all()
    # The seed matters: four seeds do not all give the same episodes.
    tables = [run_protocol(trained_agent, dataset, get_protocol("2,2"),
                           EvalSettings(episodes_scale=0.1, seed=seed), "symbolic")
              for seed in range(4)]
    assert any(not tables[0].equals(table) for table in tables[1:])


def test_step_caps_are_recorded_and_honoured(trained_agent, dataset):
    default = EvalSettings(episodes_scale=0.1, seed=2)
    for name in ("1,1", "2,2", "4-skills"):
        protocol = get_protocol(name)
        table = run_protocol(trained_agent, dataset, protocol, default, "symbolic")
        assert (table["step_cap"] == STEP_CAPS[protocol.total_skills]).all()
        assert (table["step_cap"] == default.cap(protocol.total_skills)).all()
        assert (table["success"] | (table["length"] == table["step_cap"])).all()

    custom = EvalSettings(episodes_scale=0.1, seed=2, step_caps=((2, 6), (4, 9)))
    for name, cap in (("1,1", 6), ("2,2", 9)):
        protocol = get_protocol(name)
        capped = run_protocol(trained_agent, dataset, protocol, custom, "symbolic")
        full = run_protocol(trained_agent, dataset, protocol, default, "symbolic")
        assert (capped["step_cap"] == cap).all()
        assert (capped["length"] <= cap).all()
        assert (capped["success"] | (capped["length"] == cap)).all()
        # The same rollouts, cut at the cap: success only where the full run succeeded in time.
        expected = full["success"] & (full["length"] <= cap)
        assert list(capped["success"]) == list(expected)
    with pytest.raises(BenchError, match="8 skills"):
        run_protocol(trained_agent, dataset, get_protocol("4,4"), custom, "symbolic")


# 6. Failures end runs as FAILED or KILLED, never RUNNING ---------------------------------------
@pytest.mark.parametrize("fault, status", [(RuntimeError, "FAILED"),
                                           (KeyboardInterrupt, "KILLED")])
@pytest.mark.slow
def test_fault_marks_runs(fault, status, tmp_path, tracking_uri, work_dir, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)

    def broken(*args, **kwargs):
        raise fault("injected fault")

    monkeypatch.setattr(craftworld_harness, "run_protocol", broken)
    args = run_args(tracking_uri, work_dir, "--seeds", "0", "--agents", "cpv-full")
    if fault is KeyboardInterrupt:
        assert cli.main(args) == 130
        assert "interrupted" in capsys.readouterr().err
    else:
        try:
            code = cli.main(args)
        except RuntimeError as error:  # an internal fault may surface as a traceback
            assert "injected fault" in str(error)
        else:
            assert code not in (0, None)
    runs = search(tracking_uri)
    parents, children = split_runs(runs)
    assert len(parents) == 1 and len(children) == 1
    assert children.iloc[0]["status"] == status
    assert parents.iloc[0]["status"] == status
    assert "RUNNING" not in set(runs["status"])

    # A failed or killed unit is not done: the next run does it again and finishes.
    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)
    assert cli.main(args) == 0
    runs = search(tracking_uri)
    _, children = split_runs(runs)
    assert sorted(children["status"]) == sorted([status, "FINISHED"])
    assert "RUNNING" not in set(runs["status"])


# 7. Wilson score interval -------------------------------------------------------------------------
def wilson_closed_form(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    p = successes / trials
    centre = (successes + z * z / 2) / (trials + z * z)
    half = z / (trials + z * z) * math.sqrt(trials * p * (1 - p) + z * z / 4)
    return centre - half, centre + half


@pytest.mark.parametrize("successes, trials, known", [
    (0, 10, (0.0, 0.2775)),
    (10, 10, (0.7225, 1.0)),
    (5, 10, (0.2366, 0.7634)),
    (1, 20, (0.0089, 0.2361)),
    (50, 100, (0.4038, 0.5962)),
])
def test_wilson_interval(successes, trials, known):
    low, high = wilson_interval(successes, trials)
    expected_low, expected_high = wilson_closed_form(successes, trials)
    assert low == pytest.approx(max(0.0, expected_low), abs=1e-9)
    assert high == pytest.approx(min(1.0, expected_high), abs=1e-9)
    assert (low, high) == pytest.approx(known, abs=1e-4)
    assert 0.0 <= low <= high <= 1.0


def test_wilson_interval_contains_the_observed_rate():
    """success_low <= success_rate <= success_high must hold for every count, the extremes
    included (all episodes failed: low is 0; all succeeded: high is 1)."""
    outside = [(x, n, wilson_interval(x, n)) for n in range(1, 81) for x in range(n + 1)
               if not wilson_interval(x, n)[0] <= x / n <= wilson_interval(x, n)[1]]
    assert outside == []


def test_wilson_interval_without_trials():
    assert all(math.isnan(x) for x in wilson_interval(0, 0))
