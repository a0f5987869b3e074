"""The `bench` command line: help and listings, and bad input as exactly one `error:` line on
stderr with exit code 2 (never a traceback), leaving no run behind in the tracking store.

Commands go through benchmark.cli.main, and a few through a real `python -m benchmark.cli`.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from mlflow.tracking import MlflowClient

from benchmark import cli
from benchmark.agents import (
    agent_config_fields,
    available_agents,
    get_agent,
    load_checkpoint,
    make_config,
    save_checkpoint,
)
from benchmark.data.batches import observation_shape
from benchmark.errors import BenchError

pytestmark = pytest.mark.usefixtures("isolated_mlflow")

REPO_ROOT = Path(__file__).resolve().parents[1]
SUBCOMMANDS = ("run", "agents", "suites", "data", "perf")
VALID_SUITE = 'name = "mine"\nagents = ["cpv-full"]\nprotocols = ["1,1"]\nseeds = [0]\n'


def bench(capsys, *args: str) -> tuple[int, str, str]:
    code = cli.main(list(args))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def bench_process(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "MLFLOW_DISABLE_TELEMETRY": "true",
           "OMP_NUM_THREADS": "1"}
    env.pop("MLFLOW_TRACKING_URI", None)
    return subprocess.run([sys.executable, "-m", "benchmark.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=180)


def assert_one_line_error(code: int, out: str, err: str, *named: str) -> str:
    assert code == 2, err
    assert out == ""
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error:"), err
    for value in named:
        assert value in lines[0], (value, lines[0])
    return lines[0]


def runs_in_store(uri: str) -> list:
    client = MlflowClient(tracking_uri=uri)
    ids = [e.experiment_id for e in client.search_experiments()]
    return list(client.search_runs(ids)) if ids else []


def listed_subcommands(help_text: str) -> set[str]:
    return set(re.findall(r"^ {2,6}(\w+) {2,}\S", help_text, flags=re.MULTILINE))


# Help and listings ------------------------------------------------------------------------------
def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code in (0, None)
    out = capsys.readouterr().out
    assert out.startswith("usage: bench")
    assert set(SUBCOMMANDS) <= listed_subcommands(out)


def test_help_in_a_real_process(tmp_path):
    done = bench_process(tmp_path, "--help")
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: bench")
    assert set(SUBCOMMANDS) <= listed_subcommands(done.stdout)
    assert list(tmp_path.iterdir()) == []


def test_agents_lists_agents_and_config_fields(capsys):
    code, out, err = bench(capsys, "agents")
    assert code == 0 and err == ""
    listing: dict[str, list[str]] = {}
    for line in out.splitlines():
        if line and not line.startswith(" "):
            listing[line.strip()] = []
        elif line.strip():
            listing[list(listing)[-1]].append(line.strip())
    assert {"cpv-naive", "cpv-full"} <= set(listing)
    assert set(listing) == set(available_agents())
    assert "learning_rate: float = 0.001" in listing["cpv-full"]
    assert "learning_rate: float = 0.001" in listing["cpv-naive"]
    assert "pair_loss_weight: float = 1.0" in listing["cpv-full"]
    assert "pair_loss_weight: float = 0.0" in listing["cpv-naive"]
    for name, lines in listing.items():
        assert [line.split(":")[0] for line in lines] == [f for f, _, _ in
                                                          agent_config_fields(name)]


def test_suites_lists_builtin_suites_presets_and_protocols(capsys):
    code, out, err = bench(capsys, "suites")
    assert code == 0 and err == ""
    assert re.search(r"^suite sota: agents cpv-naive, cpv-full, skill, cpv-additive; seeds "
                     r"\[0, 1, 2\]", out,
                     flags=re.MULTILINE)
    for preset in ("smoke", "cpu", "paper"):
        assert re.search(rf"^preset {preset}: ", out, flags=re.MULTILINE)
    assert "1,1" in out and "16-skills" in out


# Bad input of `bench run` -----------------------------------------------------------------------
def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


BAD_RUNS = {
    # id: (suite argument or a file to write, extra arguments, words the error names)
    "unknown-suite": ("nope", (), ("'nope'",)),
    "unknown-agent": ("sota", ("--agents", "nope"), ("'nope'",)),
    "unknown-preset": ("sota", ("--preset", "huge"), ("'huge'",)),
    "unknown-device": ("sota", ("--device", "tpu"), ("'tpu'",)),
    "unknown-observation": ("sota", ("--observation", "weird"), ("'weird'",)),
    "bad-seeds": ("sota", ("--seeds", "0,x"), ("--seeds", "seed = 'x'", "MAX_SEED")),
    "bad-threads": ("sota", ("--threads", "0"), ("--threads", "0")),
    "malformed-suite-file": (('name = "mine"\nagents = ["cpv-full"\n', "broken.toml"), (),
                             ("broken.toml",)),
    "suite-file-unknown-key": ((VALID_SUITE + 'colour = "red"\n', "colour.toml"), (),
                               ("'colour'",)),
    "suite-file-unknown-protocol": ((VALID_SUITE.replace('"1,1"', '"3-skills"'), "proto.toml"),
                                    (), ("'3-skills'",)),
    "missing-suite-file": (("", "missing.toml"), (), ("missing.toml",)),
}


@pytest.mark.parametrize("case", list(BAD_RUNS))
def test_bad_run_input_is_one_line_and_starts_nothing(case, tmp_path, tracking_uri, monkeypatch,
                                                      capsys):
    suite, extra, named = BAD_RUNS[case]
    monkeypatch.chdir(tmp_path)
    if isinstance(suite, tuple):
        text, filename = suite
        suite = str(tmp_path / filename)
        if text:
            write(tmp_path / filename, text)
    work = tmp_path / "work"
    code, out, err = bench(capsys, "run", "--suite", suite, "--preset", "smoke",
                           "--tracking-uri", tracking_uri, "--work-dir", str(work),
                           "--no-progress", *extra)
    assert_one_line_error(code, out, err, *named)
    assert not work.exists()  # no dataset built, no checkpoint written
    runs = runs_in_store(tracking_uri)
    assert [r.info.status for r in runs if r.info.status == "RUNNING"] == []
    assert runs == []


@pytest.mark.parametrize("uri", ["ftp://x", "sqlite:////nonexistent/dir/x.db", "mlruns",
                                 "sqlite://"])
def test_bad_tracking_uri_is_one_line_and_creates_no_store(uri, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, out, err = bench(capsys, "run", "--suite", "sota", "--preset", "smoke",
                           "--tracking-uri", uri, "--work-dir", str(tmp_path / "work"),
                           "--seeds", "0", "--agents", "cpv-full", "--no-progress")
    assert_one_line_error(code, out, err, repr(uri))
    assert list(tmp_path.iterdir()) == []  # no store, no dataset, no ./mlflow.db fallback
    assert not Path("/nonexistent").exists()


@pytest.mark.slow
def test_bad_input_in_a_real_process(tmp_path):
    for args, named in ((("run", "--suite", "nope"), "'nope'"),
                        (("run", "--suite", "sota", "--preset", "smoke", "--tracking-uri",
                          "ftp://x", "--no-progress"), "'ftp://x'")):
        done = bench_process(tmp_path, *args)
        assert_one_line_error(done.returncode, done.stdout, done.stderr, named)
    assert list(tmp_path.iterdir()) == []


# Bad input of `bench data` and an unknown command -----------------------------------------------
@pytest.mark.parametrize("extra, named", [
    (("--samples", "0"), ("num_samples = 0", "MAX_DATASET_SAMPLES")),
    (("--max-skills", "17"), ("17",)),
    (("--min-skills", "3", "--max-skills", "2"), ("min_skills 3 > max_skills 2",)),
    (("--style", "weird"), ("'weird'",)),
    (("--workers", "0"), ("--workers = 0; allowed: an integer in 1..", "the CPU cores")),
    (("--samples", "many"), ("'many'",)),
])
def test_bad_data_make_input(extra, named, tmp_path, capsys):
    root = tmp_path / "data"
    code, out, err = bench(capsys, "data", "make", "--root", str(root), *extra)
    assert_one_line_error(code, out, err, *named)
    assert not root.exists()


def test_data_make_draws_no_bar_off_a_terminal(tmp_path, capsys):
    """stderr is not a terminal under capsys: the build says what it made and draws no bar (a
    bar redraws with carriage returns, which a file or pipe would keep)."""
    code, out, err = bench(capsys, "data", "make", "--samples", "64", "--workers", "1",
                           "--root", str(tmp_path / "data"))
    assert code == 0 and out.startswith("built ")
    assert "\r" not in err, err[:300]


@pytest.mark.parametrize("make_folder", [True, False])
def test_data_info_without_manifest(make_folder, tmp_path, capsys):
    folder = tmp_path / "not-a-dataset"
    if make_folder:
        folder.mkdir()
        (folder / "train.npz").write_bytes(b"")
    code, out, err = bench(capsys, "data", "info", str(folder))
    assert_one_line_error(code, out, err, str(folder), "manifest")


@pytest.mark.parametrize("args, named", [
    (("frobnicate",), "'frobnicate'"),
    (("run",), "--suite"),
    (("perf", "gpu"), "'gpu'"),
])
def test_usage_errors_are_one_line(args, named, capsys):
    code, out, err = bench(capsys, *args)
    assert_one_line_error(code, out, err, named)


# Checkpoints of another agent or config ---------------------------------------------------------
def new_agent(name: str, **overrides):
    return get_agent(name)(make_config(name, overrides), observation_shape("symbolic"), "cpu", 0)


def test_checkpoint_of_another_agent_or_config_is_refused(tmp_path):
    source = new_agent("cpv-full")
    with torch.no_grad():
        for parameter in source.model.parameters():
            parameter.add_(1.0)  # distinguishable from any fresh agent's weights
    path = tmp_path / "cpv-full.pt"
    save_checkpoint(source, path, extra={"step": 7})

    same = new_agent("cpv-full")
    assert load_checkpoint(same, path) == {"step": 7}
    assert all(torch.equal(a, b) for a, b in zip(same.model.state_dict().values(),
                                                 source.model.state_dict().values(),
                                                 strict=True))

    for other, named in ((new_agent("cpv-naive"), ("'cpv-full'", "'cpv-naive'")),
                         (new_agent("cpv-full", learning_rate=0.01), ("learning_rate", "0.01"))):
        before = {k: v.clone() for k, v in other.model.state_dict().items()}
        with pytest.raises(BenchError) as info:
            load_checkpoint(other, path)
        message = str(info.value)
        assert "\n" not in message and message.strip() == message
        for value in named:
            assert value in message
        after = other.model.state_dict()
        assert all(torch.equal(before[k], after[k]) for k in before)  # nothing half-loaded
