"""scripts/continue_unit.py: a finished 10-step unit continued to 20 steps ends where a 20-step
unit trained from the start ends (constant learning rate), on real stores; a unit it cannot
continue is a one-line error."""

from __future__ import annotations

import shutil
from pathlib import Path

import mlflow
import pytest
from mlflow.tracking import MlflowClient

from benchmark import cli
from tests.script_loader import load_script
from tests.tiny_suites import tiny_suite

pytestmark = pytest.mark.usefixtures("torch_one_thread", "isolated_mlflow")


def suite_file(folder: Path, steps: int, schedule: str = "constant", more: str = "",
               warmup: int = 0) -> Path:
    """cpv-full, seed 0, at the smoke preset's sizes and ``steps`` steps; ``more``: further
    tables of the suite file."""
    path = folder / f"steps{steps}-{schedule}{len(more)}-{warmup}.toml"
    path.write_text(tiny_suite(f"longer{steps}{schedule}", "cpv-full",
                               f"steps = {steps}\nbatch_size = 32\ncheckpoint_every = 5\n"
                               f'log_every = 5\nlr_schedule = "{schedule}"\n'
                               f"warmup_steps = {warmup}\n", more))
    return path


def bench_run(suite: Path, uri: str, work: Path) -> str:
    """The unit run's id after `bench run` of ``suite``."""
    assert cli.main(["run", "--suite", str(suite), "--tracking-uri", uri, "--work-dir",
                     str(work), "--no-progress", "--workers", "1", "--threads", "1"]) == 0
    mlflow.set_tracking_uri(uri)
    name = "skill-bench/" + suite.read_text().split('"')[1]
    runs = mlflow.search_runs(experiment_names=[name], output_format="list",
                              filter_string="tags.agent = 'cpv-full'")
    mlflow.set_tracking_uri(None)
    assert len(runs) == 1
    return runs[0].info.run_id


def store(root: Path, migrated_store: Path, smoke_dataset: Path) -> tuple[str, Path]:
    root.mkdir()
    shutil.copyfile(migrated_store, root / "mlflow.db")
    shutil.copytree(smoke_dataset, root / "work" / "data" / smoke_dataset.name)
    return f"sqlite:///{root / 'mlflow.db'}", root / "work"


def test_a_continued_unit_ends_where_an_uninterrupted_one_does(tmp_path, migrated_store,
                                                                smoke_dataset, capsys):
    script = load_script("continue_unit")
    short, long = suite_file(tmp_path, 10), suite_file(tmp_path, 20)
    whole_uri, whole_work = store(tmp_path / "whole", migrated_store, smoke_dataset)
    whole = bench_run(long, whole_uri, whole_work)
    uri, work = store(tmp_path / "continued", migrated_store, smoke_dataset)
    first = bench_run(short, uri, work)
    assert script.main(["--tracking-uri", uri, "--run", first, "--suite", str(long), "--seed",
                        "0", "--work-dir", str(work)]) == 0
    continued = bench_run(long, uri, work)
    expected = MlflowClient(whole_uri).get_run(whole).data.metrics
    got = MlflowClient(uri).get_run(continued).data.metrics
    for key, value in expected.items():
        if key.startswith(("losses/", "eval/")):
            assert got[key] == value, key
    # The continued run holds the steps after 10 only; the first run holds the rest.
    steps = [point.step for point in MlflowClient(uri).get_metric_history(continued,
                                                                          "losses/total")]
    assert steps == [15, 20]
    # What it cannot continue: one line, exit 2, no checkpoint written.
    wider = "[agent_config.cpv-full]\nhidden_dim = 48\n"
    capsys.readouterr()
    for args, words in (
            (["--seed", "1", "--suite", str(long)], "is seed 0, not 1"),
            (["--seed", "0", "--suite", str(short)], "nothing to continue"),
            (["--seed", "0", "--suite", str(suite_file(tmp_path, 20, "cosine"))],
             "lr_schedule 'constant'"),
            (["--seed", "0", "--suite", str(suite_file(tmp_path, 20, warmup=5))],
             "warmed up over 0 steps, the suite's preset over 5"),
            (["--seed", "0", "--suite", str(suite_file(tmp_path, 20, more=wider))],
             "differs in hidden_dim")):
        before = sorted((work / "checkpoints").iterdir())
        assert script.main(["--tracking-uri", uri, "--run", first, "--work-dir", str(work),
                            *args]) == 2
        error = capsys.readouterr().err
        assert words in error and error.count("\n") == 1
        assert sorted((work / "checkpoints").iterdir()) == before
