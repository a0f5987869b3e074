"""What a user sees of a fresh suite in MLflow: the experiment is a "Model training" one with a
description and tags, the suite run carries aggregate metrics, the summary and (after `bench
report`) the report, child runs carry their dataset, source and commit, and the link `bench ui`
prints opens the runs table in a real (headless Chromium) browser."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from benchmark.runner import git_commit, run_suite
from benchmark.suites import load_preset, load_suite
from benchmark.tracking import Tracker
from benchmark.tracking.records import (
    EXPERIMENT_KIND_TAG,
    MODEL_TRAINING,
    NOTE_TAG,
    REPORT_RUN_TAG,
    SUMMARY_ARTIFACT,
)
from tests.test_ui import first_line, free_port, start_ui, wait_for

# Every test reads one smoke-suite run (and one opens a browser): `make check` runs them.
pytestmark = [pytest.mark.usefixtures("torch_one_thread", "isolated_mlflow"), pytest.mark.slow]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# What Chromium needs here: no sandbox as root, and no background connections, which this
# machine's closed network refuses many at a time.
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--hide-scrollbars"]
SCREENSHOT = Path(os.environ.get("BENCH_UI_SCREENSHOT",
                                Path(tempfile.gettempdir()) / "bench-ui-runs-table.png"))


@pytest.fixture(scope="module")
def smoke_store(tmp_path_factory, migrated_store, smoke_dataset):
    """A fresh store with one smoke suite run of two units."""
    folder = tmp_path_factory.mktemp("view")
    shutil.copyfile(migrated_store, folder / "mlflow.db")
    uri = f"sqlite:///{folder / 'mlflow.db'}"
    work = folder / ".bench"
    shutil.copytree(smoke_dataset, work / "data" / smoke_dataset.name)
    run_suite(load_suite("sota"), load_preset("smoke"), uri, agents=["cpv-naive"],
              seeds=[0, 1], work_dir=work, progress=False)
    return uri, folder


def _suite_runs(uri: str):
    tracker = Tracker(uri)
    experiment = tracker.client.get_experiment_by_name("skill-bench/sota")
    runs = tracker.finished_runs(experiment.experiment_id)
    parent = next(r for r in runs if r.data.tags.get("skill_bench.kind") == "suite")
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    return tracker, experiment, parent, children


def test_experiment_opens_as_model_training_with_description_and_tags(smoke_store):
    _, experiment, _, _ = _suite_runs(smoke_store[0])
    tags = experiment.tags
    assert tags[EXPERIMENT_KIND_TAG] == MODEL_TRAINING
    assert "sota" in tags[NOTE_TAG] and "bench report --suite sota" in tags[NOTE_TAG]
    assert (tags["suite"], tags["environment"], tags["preset"]) == ("sota", "craftworld",
                                                                     "smoke")


def test_suite_run_carries_aggregates_and_summary(smoke_store):
    tracker, _, parent, children = _suite_runs(smoke_store[0])
    metrics = parent.data.metrics
    seeds = [c.data.metrics["eval/4-skills/success_rate"] for c in children]
    assert len(children) == 2
    assert metrics["mean/cpv-naive/4-skills/success_rate"] == pytest.approx(sum(seeds) / 2)
    assert "mean/cpv-naive/imitation_accuracy" in metrics
    assert parent.data.params["agents"] == '["cpv-naive"]'  # each name once
    files = {f.path for f in tracker.client.list_artifacts(parent.info.run_id)}
    assert SUMMARY_ARTIFACT in files


def test_child_runs_carry_dataset_source_and_commit(smoke_store):
    tracker, _, _, children = _suite_runs(smoke_store[0])
    for child in children:
        tags = child.data.tags
        # The commit of the checkout that ran it (others may commit while this module runs).
        assert tags["mlflow.source.git.commit"] == tags["git_commit"]
        assert len(git_commit()) == 40 and len(tags["git_commit"]) == 40
        assert tags["mlflow.source.name"] == "bench run"
        inputs = tracker.client.get_run(child.info.run_id).inputs.dataset_inputs
        assert len(inputs) == 1
        dataset = inputs[0].dataset
        assert dataset.source_type == "local" and dataset.digest
        assert inputs[0].tags[0].value == "train"


def test_report_is_linked_from_the_suite_run(smoke_store, tmp_path):
    from reports.report import make_report

    uri = smoke_store[0]
    _, _, run_id = make_report("sota", tmp_path / "out", uri, "smoke", 200, 0, True, False)
    tracker, _, parent, _ = _suite_runs(uri)
    assert parent.data.tags[REPORT_RUN_TAG] == run_id
    files = {f.path for f in tracker.client.list_artifacts(parent.info.run_id, "report")}
    assert "report/report.md" in files
    report_run = tracker.client.get_run(run_id)
    assert report_run.data.tags["skill_bench.suite_runs"] == parent.info.run_id


def _chromium(args: list[str], timeout: float) -> str | None:
    """Chromium's stdout, or None when it has not ended within ``timeout`` seconds (then it is
    killed with its renderer and helper processes, which would otherwise load the machine)."""
    process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                               text=True, start_new_session=True)
    try:
        return process.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired:
        return None
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()


def _rendered_page(url: str, seconds: int = 25) -> tuple[str, bool]:
    """The page's DOM after Chromium has run its scripts for ``seconds`` (virtual time), and
    whether a screenshot of it was written at SCREENSHOT: one Chromium run does both."""
    profile = tempfile.mkdtemp(prefix="chromium-")
    try:
        common = [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                  "--window-size=1920,1080", f"--virtual-time-budget={seconds * 1000}",
                  "--dump-dom", f"--screenshot={SCREENSHOT}"]
        # Chromium's first start on a machine (fonts, profile) has taken over 100 s of wall
        # clock on top of the virtual time (seen on a fresh AMD machine; the next took 3 s).
        # One retry: a screenshot has hung once in CI after the DOM was read.
        for _ in range(2):
            SCREENSHOT.unlink(missing_ok=True)  # a failed try's shot must not count for the next
            dom = _chromium([*common, url], seconds + 300)
            if dom is not None:
                return dom, SCREENSHOT.is_file()
        raise AssertionError(f"Chromium did not render {url} in two tries of {seconds + 300} s")
    finally:
        shutil.rmtree(profile, ignore_errors=True)


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (apt-get install -y "
                    "chromium chromium-driver; .ci/run installs it)")
def test_printed_link_opens_the_runs_table_in_a_browser(smoke_store, tmp_path):
    uri, folder = smoke_store
    port = free_port()
    log = tmp_path / "ui.log"
    process = start_ui(uri, port, log, folder)
    try:
        # A loaded machine starts the server slowly (seen: over 90 s at load 11 on 2 cores).
        wait_for(f"http://127.0.0.1:{port}/api/2.0/mlflow/experiments/search",
                 {"max_results": 1}, process, log, seconds=300)
        link = first_line(log, process).split()[2]
        assert link.endswith("/runs?viewStateShareKey=skill-bench-results")
        time.sleep(1)
        page, screenshot = _rendered_page(link)
    finally:
        process.terminate()
        process.wait(timeout=60)
    assert "sota-smoke" in page  # the suite run's row in the runs table
    assert "Send your first trace" not in page  # not the GenAI page
    assert "shared view state" not in page  # the stored view was found and read
    assert "mean/cpv-naive/4-skills/success_rate" in page  # a key column, shown at once
    assert screenshot, "Chromium read the page but wrote no screenshot"
    assert SCREENSHOT.stat().st_size > 10_000


def test_rerun_says_its_finished_units_were_skipped(smoke_store, capsys):
    summary = run_suite(load_suite("sota"), load_preset("smoke"), smoke_store[0],
                        agents=["cpv-naive"], seeds=[0, 1],
                        work_dir=smoke_store[1] / ".bench", progress=False)
    err = capsys.readouterr().err
    assert "2 of 2 units already finished, skipped (--force runs them again)" in err
    assert "unit 1/" not in err  # nothing left to run
    assert (summary["episodes"] > 0).all()  # the summary's intervals need the counts


def test_finished_units_keep_their_checkpoint_once(smoke_store):
    """The work folder's copy of a finished unit's checkpoint gives way to a pointer to the
    run's checkpoint.pt artifact: one copy of the weights, not two."""
    import torch

    from benchmark.agents import get_agent, load_checkpoint, make_config
    from benchmark.unit import CHECKPOINT_POINTER

    tracker, _, _, children = _suite_runs(smoke_store[0])
    folder = smoke_store[1] / ".bench" / "checkpoints"
    assert list(folder.glob("*.pt")) == []
    pointers = sorted(folder.glob(f"*{CHECKPOINT_POINTER}"))
    named = {path.read_text().split()[-1] for path in pointers}
    assert named == {child.info.run_id for child in children}
    with tempfile.TemporaryDirectory() as scratch:
        path = tracker.client.download_artifacts(children[0].info.run_id, "checkpoint.pt",
                                                 scratch)
        state = torch.load(path, weights_only=True)
        agent = get_agent(state["agent"])(make_config(state["agent"], state["config"]),
                                          tuple(state["observation_shape"]), "cpu")
        load_checkpoint(agent, path)  # the one copy loads


def test_a_full_copy_a_kill_left_beside_a_finished_unit_gives_way_at_the_next_run(
        smoke_store):
    """SIGKILL between the unit's FINISHED and its pointer leaves the work-folder copy of
    the weights; the next `bench run` skips the unit and swaps that copy for the pointer."""
    from benchmark.unit import CHECKPOINT_POINTER

    uri, folder = smoke_store
    checkpoints = folder / ".bench" / "checkpoints"
    pointer = next(path for path in sorted(checkpoints.glob(f"*{CHECKPOINT_POINTER}"))
                   if ".best." not in path.name)
    left = Path(str(pointer).removesuffix(CHECKPOINT_POINTER) + ".pt")
    pointer.unlink()
    left.write_bytes(b"weights a kill left behind")
    run_suite(load_suite("sota"), load_preset("smoke"), uri, agents=["cpv-naive"],
              seeds=[0, 1], work_dir=folder / ".bench", progress=False)
    assert not left.exists() and pointer.is_file()


def test_an_interrupted_unit_keeps_its_checkpoint_and_resumes_from_it(
        smoke_store, monkeypatch):
    """Only a FINISHED unit gives its work-folder checkpoint up: one interrupted mid-training
    keeps it, and the next `bench run` resumes from its step."""
    import benchmark.unit as runner

    real_train = runner.train
    starts = []

    def half_then_ctrl_c(agent, sampler, settings, checkpoint, **kwargs):
        real_train(agent, sampler, settings, checkpoint, stop_after=settings.steps // 2,
                   **kwargs)
        raise KeyboardInterrupt

    def recording(agent, sampler, settings, checkpoint, **kwargs):
        starts.append(runner.checkpoint_step(checkpoint))
        return real_train(agent, sampler, settings, checkpoint, **kwargs)

    uri, folder = smoke_store
    work = folder / ".bench"
    monkeypatch.setattr(runner, "train", half_then_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        run_suite(load_suite("sota"), load_preset("smoke"), uri, agents=["cpv-naive"],
                  seeds=[2], work_dir=work, progress=False)
    kept = [path for path in (work / "checkpoints").glob("*.pt")]
    assert len(kept) == 1 and runner.checkpoint_step(kept[0]) > 0
    monkeypatch.setattr(runner, "train", recording)
    run_suite(load_suite("sota"), load_preset("smoke"), uri, agents=["cpv-naive"], seeds=[2],
              work_dir=work, progress=False)
    assert starts and starts[0] == load_preset("smoke").train["steps"] // 2
    assert not kept[0].exists() and kept[0].with_suffix(runner.CHECKPOINT_POINTER).is_file()
