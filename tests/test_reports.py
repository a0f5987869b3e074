"""`bench report`: tables rebuilt from a real smoke suite in a real SQLite MLflow store (one
cell per agent and protocol, intervals around their estimates, the paper's figures beside,
every output file, a report run in MLflow), a golden Markdown layout from fixed episodes, the
data-driven navigation table, and bad input refused with nothing written."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from benchmark import cli
from benchmark.data.dataset import DatasetConfig
from benchmark.runner import plan_units, run_suite
from benchmark.suites import load_preset, load_suite
from benchmark.tracking import UNIT_KEY_TAG, Tracker
from reports.report import make_report, rerun_command
from reports.store import SuiteResults, load_results
from reports.tables import (
    aggregates_frame,
    build_report,
    cells_frame,
    spec_for,
    to_latex,
    to_markdown,
)

pytestmark = pytest.mark.usefixtures("torch_one_thread", "isolated_mlflow")

GOLDEN = Path(__file__).parent / "golden" / "report-sota.md"
SOTA_PROTOCOLS = ("4-skills", "8-skills", "16-skills", "1,1", "2,2", "4,4")


@pytest.fixture(scope="module")
def smoke_store(tmp_path_factory, migrated_store, smoke_dataset, torch_one_thread) -> str:
    """The sota suite's CPV agents at the smoke preset with two seeds, in a store of its own."""
    folder = tmp_path_factory.mktemp("report-store")
    shutil.copyfile(migrated_store, folder / "mlflow.db")
    shutil.copytree(smoke_dataset, folder / "work" / "data" / smoke_dataset.name)
    uri = f"sqlite:///{folder / 'mlflow.db'}"
    # The CPV agents only: SKILL's training and analysis would double the time; the report
    # holds whatever agents the store has.
    run_suite(load_suite("sota"), load_preset("smoke"), uri, agents=["cpv-naive", "cpv-full"],
              seeds=[0, 1], work_dir=folder / "work", progress=False)
    return uri


@pytest.mark.slow
def test_report_from_a_smoke_suite(smoke_store, tmp_path):
    out = tmp_path / "out"
    report, written, run_id = make_report("sota", out, smoke_store, reps=300, progress=False)
    assert set(report.cells) == {(a, p) for a in ("cpv-naive", "cpv-full")
                                 for p in SOTA_PROTOCOLS}
    for cell in report.cells.values():
        assert cell.seeds == 2 and cell.episodes >= 2
        assert cell.success.contains(cell.success.estimate)
        if not np.isnan(cell.length.estimate):
            assert cell.length.contains(cell.length.estimate)
    names = {path.name for path in written}
    assert {"report.md", "table.tex", "cells.csv", "aggregates.csv", "success-vs-skills.png",
            "episode-length.png", "training-curves.png"} <= names
    assert "separation-curves.png" not in names  # no SKILL run: no split to draw
    assert "episode-progress.png" in names  # the episodes recorded how far they got
    markdown = (out / "report.md").read_text()
    assert "| paper: CPV-FULL | - | 71.8 / 83.3 | 37.3 / 142.8 |" in markdown
    assert "(2 seeds, " in markdown
    assert "## How far the failed episodes got" in markdown
    # The store holds two of sota's agents and seeds: the command says so, to rerun this table.
    assert ("- command: bench run --suite sota --preset smoke --agents cpv-naive,cpv-full "
            "--seeds 0,1\n") in markdown
    cells = pd.read_csv(out / "cells.csv")
    assert len(cells) == 12
    full = cells[(cells["agent"] == "cpv-full") & (cells["protocol"] == "2,2")].iloc[0]
    assert full["paper_success_percent"] == 58.0 and full["paper_length"] == 270.2
    logged = MlflowClient(smoke_store).get_run(run_id)
    assert logged.data.tags["skill_bench.kind"] == "report"
    artifacts = {item.path for item in MlflowClient(smoke_store).list_artifacts(run_id)}
    assert names <= artifacts


def _runs_of(suite, observations: list[str], device: str = "cpu",
             map_set: str = "") -> SuiteResults:
    """Results holding one run per agent and seed of ``suite``, with the given observations."""
    units = [(agent, seed) for agent in suite.agents for seed in suite.seeds]
    table = pd.DataFrame({"agent": [agent for agent, _ in units],
                          "seed": [seed for _, seed in units],
                          "observation": (observations * len(units))[:len(units)],
                          "device": device, "map_set": map_set})
    return SuiteResults(suite.name, "smoke", [], pd.DataFrame(), table, [])


def test_the_rerun_command_names_the_overrides_the_runs_used():
    sota = load_suite("sota")
    # The suite's own agents, seeds, observation and device: no flag to add.
    assert rerun_command(_runs_of(sota, ["symbolic"]), sota) == \
        "bench run --suite sota --preset smoke"
    assert rerun_command(_runs_of(sota, ["image"], "cuda:0"), sota) == \
        "bench run --suite sota --preset smoke --observation image --device cuda:0"
    # Runs that used both observations are not one command: no flag claims one of them.
    assert "--observation" not in rerun_command(_runs_of(sota, ["image", "symbolic"]), sota)
    # A suite known only from its runs: every value is spelled out.
    assert rerun_command(_runs_of(sota, ["symbolic"]), None) == (
        "bench run --suite sota --preset smoke --agents "
        f"{','.join(sota.agents)} --seeds {','.join(map(str, sota.seeds))} "
        "--observation symbolic --device cpu")


def test_the_rerun_command_names_a_map_set_other_than_the_presets():
    nav = load_suite("nav")
    image = nav.observation or "image"
    assert "--map-set" not in rerun_command(_runs_of(nav, [image], map_set=".bench/maps"), nav)
    assert rerun_command(_runs_of(nav, [image], map_set="/data/other maps"), nav).endswith(
        " --map-set '/data/other maps'")  # quoted: the line runs as it reads


@pytest.mark.slow
def test_report_command_line(smoke_store, tmp_path, capsys):
    out = tmp_path / "cli-out"
    code = cli.main(["report", "--suite", "sota", "--tracking-uri", smoke_store, "--out",
                     str(out), "--reps", "200", "--no-mlflow", "--no-progress"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "# Table III: suite sota (preset smoke)" in printed and "paper: SKILL" in printed
    assert (out / "report.md").is_file()


@pytest.mark.slow
def test_a_new_report_replaces_the_old_one_whole(smoke_store, tmp_path):
    """A figure the new report does not draw (no SKILL run: no split) goes with the old report;
    a file of the user's stays; no scratch is left in the folder."""
    out = tmp_path / "out"
    out.mkdir()
    for name in ("separation-curves.png", "report.md", "notes.txt"):
        (out / name).write_text("from an older report")
    _, written, _ = make_report("sota", out, smoke_store, reps=200, log_run=False,
                                progress=False)
    assert sorted(out.iterdir()) == sorted([*written, out / "notes.txt"])
    assert "separation-curves.png" not in {path.name for path in written}
    assert (out / "notes.txt").read_text() == "from an older report"
    assert (out / "report.md").read_text().startswith("# Table III")


@pytest.mark.slow
def test_a_report_run_left_running_by_a_killed_report_is_failed_by_the_next(smoke_store,
                                                                            tmp_path):
    from benchmark.claims import HEARTBEAT_TAG, OWNER_TAG, machine
    from benchmark.tracking.layout import report_experiment_name

    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    tracker = Tracker(smoke_store)
    experiment = tracker.experiment(report_experiment_name("sota"))
    orphan = MlflowClient(smoke_store).create_run(experiment, tags={
        OWNER_TAG: f"{machine()}/{ended.pid}/1", HEARTBEAT_TAG: "0"}).info.run_id
    _, _, run_id = make_report("sota", tmp_path / "out", smoke_store, reps=200, progress=False)
    client = MlflowClient(smoke_store)
    assert client.get_run(orphan).info.status == "FAILED"
    assert client.get_run(run_id).info.status == "FINISHED"


@pytest.mark.slow
def test_a_folder_where_a_report_file_goes_is_refused_before_work(smoke_store, tmp_path,
                                                                   capsys):
    out = tmp_path / "out"
    (out / "success.png").mkdir(parents=True)
    before = len(MlflowClient(smoke_store).search_runs(
        [e.experiment_id for e in MlflowClient(smoke_store).search_experiments()]))
    code = cli.main(["report", "--suite", "sota", "--tracking-uri", smoke_store, "--out",
                     str(out), "--no-progress"])
    error = capsys.readouterr().err
    assert code == 2 and error.count("\n") == 1
    assert error == (f"error: cannot write {out / 'success.png'}: a folder of that name is in "
                     "the way\n")
    assert [path.name for path in out.iterdir()] == ["success.png"]
    assert len(MlflowClient(smoke_store).search_runs(
        [e.experiment_id for e in MlflowClient(smoke_store).search_experiments()])) == before


@pytest.mark.parametrize("case", ["no runs", "no store", "bad preset", "few reps"])
@pytest.mark.slow
def test_bad_report_input_is_one_line_and_writes_nothing(case, smoke_store, tmp_path, capsys):
    uri = {"no store": f"sqlite:///{tmp_path / 'absent.db'}"}.get(case, smoke_store)
    suite = "nav" if case == "no runs" else "sota"
    extra = {"bad preset": ["--preset", "paper"], "few reps": ["--reps", "5"]}.get(case, [])
    before = len(MlflowClient(smoke_store).search_experiments())
    out = tmp_path / "out"
    code = cli.main(["report", "--suite", suite, "--tracking-uri", uri, "--out", str(out),
                     "--no-progress", *extra])
    error = capsys.readouterr().err
    assert code == 2 and error.startswith("error: ") and error.count("\n") == 1
    assert not out.exists() and not (tmp_path / "absent.db").exists()
    assert len(MlflowClient(smoke_store).search_experiments()) == before


@pytest.mark.slow
def test_a_store_edited_by_hand_is_refused_in_one_line(tracking_uri, work_dir, tmp_path,
                                                       capsys):
    """What a report reads from runs goes through the schema: an emptied or binary
    episodes.csv and a seed tag that is no seed are one line naming the run, not a traceback."""
    run_suite(load_suite("sota"), load_preset("smoke"), tracking_uri, agents=["cpv-naive"],
              seeds=[0], work_dir=work_dir, progress=False)
    capsys.readouterr()
    store = Path(tracking_uri[len("sqlite:///"):])
    (episodes,) = (store.parent / "mlartifacts").rglob("episodes.csv")
    unit = episodes.parent.parent.name
    args = ["report", "--suite", "sota", "--tracking-uri", tracking_uri, "--out",
            str(tmp_path / "out"), "--no-mlflow", "--no-progress"]
    for damage in (b"", b"\xff\xfe\x00garbage"):
        episodes.write_bytes(damage)
        assert cli.main(args) == 2
        error = capsys.readouterr().err
        assert error.startswith(f"error: run {unit}: episodes.csv is not a readable table")
        assert error.count("\n") == 1
    MlflowClient(tracking_uri).set_tag(unit, "seed", "abc")
    assert cli.main(args) == 2
    assert capsys.readouterr().err.startswith(f"error: run {unit}: tag seed = 'abc'; allowed:")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("change", ["agent config", "preset", "suite without a file"])
@pytest.mark.slow
def test_report_holds_only_the_current_config(change, tracking_uri, work_dir):
    """Two smoke runs of one suite with different configs in one store: seeds 0 and 1 at the
    old config, then seed 0 at the new one. The report holds seed 0 of the new config only,
    not the old config's seed 1 beside it."""
    suite, preset = load_suite("sota"), load_preset("smoke")
    old_suite, old_preset = suite, preset
    if change == "agent config":
        old_suite = dataclasses.replace(suite, agent_config={"cpv-naive": {"hidden_dim": 32}})
    elif change == "preset":
        old_preset = dataclasses.replace(preset, train={**preset.train, "steps": 10})
    else:  # no suite file to compute keys from: the newest suite run's units are current
        suite = dataclasses.replace(suite, name="custom")
        old_suite = dataclasses.replace(suite, agent_config={"cpv-naive": {"hidden_dim": 32}})
    run_suite(old_suite, old_preset, tracking_uri, agents=["cpv-naive"], seeds=[0, 1],
              work_dir=work_dir, progress=False)
    run_suite(suite, preset, tracking_uri, agents=["cpv-naive"], seeds=[0], work_dir=work_dir,
              progress=False)
    results = load_results(Tracker(tracking_uri), suite.name, progress=False)
    assert list(results.runs_table["seed"]) == [0]
    assert set(results.episodes["seed"]) == {0}
    (unit,) = plan_units(suite, ["cpv-naive"], [0])
    current = unit.key(suite, preset, DatasetConfig(**preset.dataset).digest())
    assert [run.data.tags[UNIT_KEY_TAG] for run in results.runs] == [current]
    assert len(results.parents) == 1


def synthetic(agents: list[str], protocols: list[str], seeds: int = 3, episodes: int = 10,
              seed: int = 0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Fixed episodes and runs: success rates spread over agents and protocols."""
    rng = np.random.default_rng(seed)
    rows, runs = [], []
    for a, agent in enumerate(agents):
        for s in range(seeds):
            runs.append({"agent": agent, "seed": s, "imitation_accuracy": 0.6 + 0.05 * a
                         + 0.01 * s, "train_seconds": 100.0 + a, "eval_seconds": 10.0,
                         "samples_per_second": 3000.0})
            for p, protocol in enumerate(protocols):
                success = rng.random(episodes) < 0.9 - 0.12 * p + 0.05 * a
                for e in range(episodes):
                    rows.append({"agent": agent, "seed": s, "protocol": protocol,
                                 "episode": e, "success": bool(success[e]),
                                 "length": int(rng.integers(10, 90 * (p + 1)))})
    return pd.DataFrame(rows), pd.DataFrame(runs)


def golden_report():
    episodes, runs = synthetic(["cpv-naive", "cpv-full"], list(SOTA_PROTOCOLS))
    report = build_report(spec_for("sota"), "cpu", episodes, runs, reps=500, seed=0)
    report.provenance = {"command": "bench run --suite sota --preset cpu", "commit": "abc1234"}
    report.figures = ["success-vs-skills.png", "episode-length.png"]
    return report


def test_markdown_layout_is_pinned():
    markdown = to_markdown(golden_report())
    if os.environ.get("UPDATE_GOLDEN"):
        GOLDEN.write_text(markdown)
    assert markdown == GOLDEN.read_text()


def test_intervals_contain_estimates_and_latex_escapes():
    report = golden_report()
    for cell in report.cells.values():
        assert cell.success.low <= cell.success.estimate <= cell.success.high
        assert cell.length.low <= cell.length.estimate <= cell.length.high
        assert (cell.seeds, cell.episodes) == (3, 30)
    latex = to_latex(report)
    assert r"\begin{tabular}{llllllll}" in latex and r"\%" in latex and "NAÏVE" in latex


def test_ablation_puts_table_one_beside_the_composed_protocol():
    agents = ["cpv-full", "skill-no-ot", "skill", "skill-fs", "skill-fs-dl"]
    episodes, runs = synthetic(agents, ["1,1", "4-skills"], seeds=2)
    report = build_report(spec_for("ablation"), "cpu", episodes, runs, reps=200)
    cells = cells_frame(report).set_index(["agent", "protocol"])
    assert cells.loc[("skill-fs-dl", "1,1"), "paper_success_percent"] == 94.0
    assert pd.isna(cells.loc[("skill-fs-dl", "4-skills"), "paper_success_percent"])
    assert "| paper: SKILL+FS+DL | 70.62 | - | 94.0 / 17.88 |" in to_markdown(report)


def test_disentanglement_table_lists_the_runs_that_ran_the_analysis():
    agents = ["cpv-full", "skill", "skill-fs"]
    episodes, runs = synthetic(agents, ["1,1"], seeds=3)
    skill_runs = runs["agent"] != "cpv-full"
    runs["probe_skill"] = np.where(skill_runs, 0.9 + 0.05 * runs["seed"], np.nan)
    runs["probe_knowledge"] = np.where(skill_runs, 0.5, np.nan)
    runs["probe_chance"] = np.where(skill_runs, 0.2, np.nan)
    runs["reconstruction_ratio"] = np.where(skill_runs, 1.5 + runs["seed"], np.nan)
    report = build_report(spec_for("ablation"), "cpu", episodes, runs, reps=200)
    assert not report.summaries["cpv-full"].analysis
    ratio = report.summaries["skill"].analysis["reconstruction_ratio"]
    assert ratio.estimate == pytest.approx(2.5) and ratio.low <= 2.5 <= ratio.high
    markdown = to_markdown(report)
    section = markdown.split("## Disentanglement")[1].split("##")[0]
    assert "| skill | 3 | 95.0 [" in section and "| 50.0 [50.0, 50.0] | 20.0 [20.0, 20.0] |" in (
        section)
    assert "cpv-full" not in section
    assert "| paper (section IV-B) | - | 99.2 | 12.7 | - | about 300 | - |" in section
    assert "probe unstandardised" not in section  # runs that logged none of it: no table
    runs["ratio_ceiling"] = np.where(skill_runs, 2.9, np.nan)
    runs["probe_knowledge_unstandardised"] = np.where(skill_runs, 0.25, np.nan)
    runs["distance_knowledge_part_to_knowledge_partner"] = np.where(
        runs["agent"] == "skill-fs", 0.3, np.nan)
    section = to_markdown(build_report(spec_for("ablation"), "cpu", episodes, runs, reps=200)
                          ).split("## Disentanglement")[1].split("##")[0]
    assert "| 2.90 [2.90, 2.90] |" in section  # the ceiling beside the ratio
    assert ("| agent | probe unstandardised, skill part % | probe unstandardised, knowledge "
            "part % | skill part to skill partner | skill part to knowledge partner | "
            "knowledge part to skill partner | knowledge part to knowledge partner |") in section
    assert "| skill | - | 25.0 [25.0, 25.0] | - | - | - | - |" in section
    assert "| skill-fs | - | 25.0 [25.0, 25.0] | - | - | - | 0.30 [0.30, 0.30] |" in section
    frame = aggregates_frame(report).set_index("agent")
    assert frame.loc["skill", "reconstruction_ratio"] == pytest.approx(2.5)
    assert pd.isna(frame.loc["cpv-full"].get("reconstruction_ratio", np.nan))
    # Without analysis metrics (CPV-only suites, the golden report) there is no section.
    assert "## Disentanglement" not in to_markdown(golden_report())


def test_navigation_table_is_data_driven():
    # The navigation suite is not built yet: whatever protocols its runs hold are reported,
    # the paper's Table II beside the first.
    agents = ["skill-fs", "skill-fs-dl", "skill-fs-kl", "skill-fs-sl"]
    episodes, runs = synthetic(agents, ["nav-maze", "nav-open"], seeds=2)
    report = build_report(spec_for("nav"), "cpu", episodes, runs, reps=200)
    assert report.protocols == ["nav-maze", "nav-open"]
    markdown = to_markdown(report)
    assert "| paper: SKILL+FS+KL | - | 98.0 / 13.31 | - |" in markdown
    assert "previous SOTA (Bian et al. 2021) (cited, not reproduced) | - | 94.6 / - | - |" in (
        markdown)
    assert len(report.cells) == 8


def test_table_two_is_the_nav_suite_reference_results():
    """One copy of the paper's Table II: the nav suite file's figures, which runs also log."""
    from reports.paper import TABLE_II

    cited = {entry.get("row"): entry for entry in load_suite("nav").reference_results}
    per_agent = next(e for e in cited.values() if isinstance(e["success_rate"], dict))
    for agent, rate in per_agent["success_rate"].items():
        row = TABLE_II.row_for(agent)
        assert row.success["*"] == pytest.approx(100 * rate)
        assert row.length["*"] == per_agent["episode_length"][agent]
    sota = next(row for row in TABLE_II.rows if row.agent is None)
    assert sota.success["*"] == 94.6 and sota.note == "cited, not reproduced"
