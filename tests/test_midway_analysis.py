"""`[analysis] every`: SKILL's disentanglement analysis during training, logged at its steps so
that MLflow draws the split's curve, without changing what the unit trains or reports."""

from __future__ import annotations

import shutil
from pathlib import Path

import mlflow
import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from benchmark import cli
from benchmark.agents import get_agent, make_config
from benchmark.data.batches import BatchSampler, observation_shape
from benchmark.data.dataset import CraftDataset
from benchmark.training import MidwayAnalysis, TrainSettings, train
from reports.ui import _experiment_address
from tests.tiny_suites import tiny_suite

pytestmark = pytest.mark.usefixtures("torch_one_thread", "isolated_mlflow")

PROBE = "analysis/probe_accuracy_knowledge"
RATIO = "analysis/reconstruction_ratio_skill_to_knowledge"


def suite_text(every: int | None) -> str:
    """skill-fs, one seed, at the smoke preset's sizes (its dataset), analysed every ``every``
    steps (None: the line left out, as every suite before the option)."""
    line = "" if every is None else f"every = {every}\n"
    return tiny_suite("midway", "skill-fs",
                      "steps = 20\nbatch_size = 32\ncheckpoint_every = 10\nlog_every = 5\n",
                      "[presets.tiny.analysis]\ndemonstrations = 100\nheld_out = 25\n"
                      f"probe_steps = 20\ndecoder_steps = 5\nbatch_size = 32\n{line}")


def run_suite(root: Path, migrated_store: Path, smoke_dataset: Path, every: int | None
              ) -> tuple[MlflowClient, str]:
    """The suite run by `bench run` into a fresh store; (client, the unit's run id)."""
    root.mkdir()
    shutil.copyfile(migrated_store, root / "mlflow.db")
    shutil.copytree(smoke_dataset, root / "work" / "data" / smoke_dataset.name)
    (root / "midway.toml").write_text(suite_text(every))
    uri = f"sqlite:///{root / 'mlflow.db'}"
    code = cli.main(["run", "--suite", str(root / "midway.toml"), "--tracking-uri", uri,
                     "--work-dir", str(root / "work"), "--no-progress", "--workers", "1",
                     "--threads", "1"])
    assert code == 0
    client = MlflowClient(uri)
    runs = mlflow.search_runs(experiment_names=["skill-bench/midway"], output_format="list")
    units = [run for run in runs if run.data.tags.get("agent") == "skill-fs"]
    assert len(units) == 1
    return client, units[0].info.run_id


def history(client: MlflowClient, run_id: str, key: str) -> list[tuple[int, float]]:
    return sorted((point.step, point.value) for point in client.get_metric_history(run_id, key))


@pytest.mark.slow
def test_analysis_every_n_steps_draws_a_curve_and_changes_nothing_else(
        tmp_path, migrated_store, smoke_dataset):
    """every = 10 of 20 steps: the analysis metrics at steps 10 and 20 (the latest value is
    the last step's); losses, evaluation and the last analysis equal those of the same unit
    without the option, which logs its one analysis at step 20."""
    plain_client, plain = run_suite(tmp_path / "plain", migrated_store, smoke_dataset, None)
    mlflow.set_tracking_uri(None)
    client, watched = run_suite(tmp_path / "watched", migrated_store, smoke_dataset, 10)
    for key in (PROBE, RATIO):
        curve = history(client, watched, key)
        assert [step for step, _ in curve] == [10, 20]
        assert history(plain_client, plain, key) == curve[1:]  # the last analysis, equal
        assert client.get_run(watched).data.metrics[key] == curve[-1][1]
    metrics = client.get_run(watched).data.metrics
    plain_metrics = plain_client.get_run(plain).data.metrics
    assert {key for key in plain_metrics if key.startswith("analysis/")} > {PROBE, RATIO}
    for key in plain_metrics:
        expected = history(plain_client, plain, key)
        if key.startswith("analysis/"):  # every analysis metric: the same at the last step
            assert history(client, watched, key)[-1:] == expected, key
        elif key.startswith(("losses/", "eval/", "metrics/")):
            assert history(client, watched, key) == expected, key
    assert metrics["eval/1_1/success_rate"] == plain_metrics["eval/1_1/success_rate"]
    # The figures are the last analysis's only: one disentanglement.png.
    names = [item.path for item in client.list_artifacts(watched)]
    assert names.count("disentanglement.png") == 1
    # bench report draws the curve; it and bench ui take the suite file `bench run` took (its
    # "next:" lines name it so), which stores its runs under the file's own name.
    root = tmp_path / "watched"
    experiment = client.get_experiment_by_name("skill-bench/midway").experiment_id
    address = _experiment_address(f"sqlite:///{root / 'mlflow.db'}", str(root / "midway.toml"),
                                  5000)
    assert f"/experiments/{experiment}/" in address
    out = tmp_path / "report"
    assert cli.main(["report", "--suite", str(root / "midway.toml"), "--preset", "tiny",
                     "--tracking-uri", f"sqlite:///{root / 'mlflow.db'}", "--out", str(out),
                     "--no-progress"]) == 0
    assert (out / "separation-curves.png").is_file()


def test_midway_analysis_runs_at_its_steps_and_leaves_training_alone(smoke_dataset, tmp_path):
    """The hook runs at every multiple of ``every`` before the last step, on a model in eval
    mode that is back in training mode after; it may draw from torch's and numpy's global
    generators (as an analysis does) and the trained weights are the same as without it."""
    dataset = CraftDataset.load(smoke_dataset)
    settings = TrainSettings(steps=12, batch_size=16, checkpoint_every=6, log_every=4, seed=2)
    seen: list[tuple[int, bool]] = []

    def meddle(agent, step: int) -> None:
        seen.append((step, agent.model.training))
        torch.rand(1000), np.random.rand(1000)  # draws, as an analysis does

    weights = []
    for name, analysis in (("plain", None), ("watched", MidwayAnalysis(4, meddle))):
        agent = get_agent("skill-fs")(make_config("skill-fs", {}), observation_shape("symbolic"),
                                      "cpu", 2)
        train(agent, BatchSampler(dataset, "train", "symbolic", partners=True), settings,
              tmp_path / f"{name}.pt", progress=False, analysis=analysis)
        weights.append(agent.model.state_dict())
    assert seen == [(4, False), (8, False)]
    for key, tensor in weights[0].items():
        assert torch.equal(tensor, weights[1][key]), key


@pytest.mark.slow
def test_bench_analyze_repeats_the_units_own_analysis(tmp_path, migrated_store, smoke_dataset):
    """`bench analyze` on a finished unit rebuilds its agent as the unit ran it (channels-last,
    the default acceleration) and logs the unit's own analysis again, to the last bit. (At
    this size a plain rebuild happens to agree too; on a 4,800-step unit at the default
    analysis it rounded the encoder differently and its knowledge probe read 34.2 % against
    the unit's 35.0 %: scripts/probe_spread.py, docs/skill-disentanglement.md.)"""
    from benchmark.analyze import analyse_run, load_run_agent
    from benchmark.tracking import Tracker

    client, run_id = run_suite(tmp_path / "unit", migrated_store, smoke_dataset, None)
    run = client.get_run(run_id)
    assert run.data.params["train.acceleration"] == "channels-last"
    uri = f"sqlite:///{tmp_path / 'unit' / 'mlflow.db'}"
    agent, _ = load_run_agent(Tracker(uri, create=False), run_id)
    assert agent.acceleration.applied == "channels-last"
    settings = {"demonstrations": 100, "held_out": 25, "probe_steps": 20, "decoder_steps": 5,
                "batch_size": 32}
    again = analyse_run(run_id, uri, settings)
    logged = {key: value for key, value in run.data.metrics.items() if key in again}
    assert len(logged) == len(again) > 10
    assert again == logged
