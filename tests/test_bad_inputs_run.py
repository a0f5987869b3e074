"""Bad input to `bench run` (issue 16 and issue 18 item 5): empty values, workers and threads
outside 1 .. the usable cores, an unknown precision, a GPU that is not there. Each is one
`error:` line on stderr, exit code 2, no traceback, and the folder (store included) is byte
for byte what it was: nothing is created, not even an empty store.

An empty value never means "the default": `--preset ''` used to start the hour-long cpu preset.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from mlflow.tracking import MlflowClient

from benchmark import cli
from benchmark.machine import usable_cores

pytestmark = pytest.mark.usefixtures("isolated_mlflow", "torch_one_thread")

SUITE = 'name = "mine"\nagents = ["cpv-full"]\nprotocols = ["1,1"]\nseeds = [0]\n'
TINY = SUITE + ('preset = "tiny"\n[presets.tiny]\nobservation = "symbolic"\n'
                "[presets.tiny.train]\nsteps = 2\n")
CORES = usable_cores()


def run_command(root: Path, uri: str, work: Path, **changes: str) -> list[str]:
    """A valid smoke command with some flags' values changed (``suite_file``: the suite text
    written to a file, run at its own preset ``tiny``)."""
    flags = {"--suite": "sota", "--preset": "smoke", "--agents": "cpv-full", "--seeds": "0",
             "--tracking-uri": uri, "--work-dir": str(work)}
    for name, value in changes.items():
        flag = "--" + name.replace("_", "-")
        if flag == "--suite-file":
            path = root / "inputs" / "suite.toml"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(value)
            flags["--suite"] = str(path)
            flags["--preset"] = "tiny"
        elif value is None:
            flags.pop(flag, None)
        else:
            flags[flag] = value
    command = ["run", "--no-progress"]
    for flag, value in flags.items():
        command += [f"{flag}={value}"]  # `=`: an empty or negative value stays a value
    return command


Case = tuple[dict[str, str | None], tuple[str, ...]]
CASES: dict[str, Case] = {
    # empty values: refused, not read as the default or as "everything"
    "empty-preset": ({"preset": ""}, ("--preset", "must not be empty")),
    "blank-preset": ({"preset": "  "}, ("--preset", "must not be empty")),
    "empty-suite": ({"suite": ""}, ("--suite", "must not be empty")),
    "empty-seeds": ({"seeds": ""}, ("--seeds: must not be empty",)),
    "only-commas-seeds": ({"seeds": ", ,"}, ("--seeds", "at least one seed")),
    "empty-agents": ({"agents": ""}, ("--agents: must not be empty",)),
    "only-commas-agents": ({"agents": ","}, ("--agents", "at least one")),
    "empty-tracking-uri": ({"tracking_uri": ""}, ("--tracking-uri", "must not be empty")),
    "empty-work-dir": ({"work_dir": ""}, ("--work-dir", "must not be empty")),
    "empty-device": ({"device": ""}, ("--device", "must not be empty")),
    "empty-observation": ({"observation": ""}, ("--observation", "must not be empty")),
    # workers and threads: 1 .. the cores this process may use
    "workers-zero": ({"workers": "0"}, ("--workers = 0; allowed: an integer in 1..",)),
    "workers-negative": ({"workers": "-2"}, ("--workers = -2; allowed: an integer in 1..",)),
    "workers-above-cores": ({"workers": str(CORES + 1)},
                            (f"--workers = {CORES + 1}; allowed: an integer in 1..{CORES}, "
                             "the CPU cores this process may use",)),
    "workers-absurd": ({"workers": "100000"}, ("--workers = 100000; allowed",)),
    "workers-empty": ({"workers": ""}, ("--workers: must not be empty",)),
    "threads-zero": ({"threads": "0"}, ("--threads = 0; allowed: an integer in 1..",)),
    "threads-negative": ({"threads": "-1"}, ("--threads = -1; allowed: an integer in 1..",)),
    "threads-above-cores": ({"threads": str(CORES + 1)},
                            (f"--threads = {CORES + 1}; allowed: an integer in 1..{CORES}",)),
    "threads-not-a-number": ({"threads": "many"}, ("--threads", "'many'")),
    # precision
    "precision-float16": ({"suite_file": TINY + 'precision = "float16"\n'},
                          ("train.precision = 'float16'", "'auto', 'float32', 'bfloat16'")),
    "precision-empty": ({"suite_file": TINY + 'precision = ""\n'},
                        ("train.precision = ''", "'auto'")),
    "precision-upper-case": ({"suite_file": TINY + 'precision = "AUTO"\n'},
                             ("train.precision = 'AUTO'",)),
}
if not torch.cuda.is_available():
    CASES["device-cuda-without-gpu"] = ({"device": "cuda"}, ("'cuda'", "no CUDA GPU",
                                                             "--device cpu"))
    CASES["device-cuda-index-without-gpu"] = ({"device": "cuda:0"}, ("'cuda:0'", "no CUDA GPU"))
    CASES["paper-preset-without-gpu"] = ({"preset": "paper"}, ("'cuda'", "no CUDA GPU"))


def snapshot(root: Path, uri: str) -> tuple[dict[str, tuple[int, str]], list[tuple]]:
    """Every file under ``root`` (size, sha256) and every run of the store (id, status)."""
    files = {str(path.relative_to(root)): (path.stat().st_size,
                                           hashlib.sha256(path.read_bytes()).hexdigest())
             for path in sorted(root.rglob("*")) if path.is_file()}
    client = MlflowClient(tracking_uri=uri)
    experiments = [e.experiment_id for e in client.search_experiments()]
    runs = client.search_runs(experiments) if experiments else []
    return files, sorted((run.info.run_id, run.info.status) for run in runs)


@pytest.mark.parametrize("case", list(CASES))
def test_bad_run_input_is_one_line_and_changes_nothing(case, tmp_path, tracking_uri, work_dir,
                                                       monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # a stray ./mlflow.db or ./.bench would show in the snapshot
    changes, named = CASES[case]
    args = run_command(tmp_path, tracking_uri, work_dir, **changes)
    before = snapshot(tmp_path, tracking_uri)
    capsys.readouterr()
    code = cli.main(args)  # an uncaught exception (a traceback) fails the test here
    out, err = capsys.readouterr()
    assert code == 2, (code, err)
    assert out == ""
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for words in named:
        assert words in lines[0], (words, lines[0])
    assert snapshot(tmp_path, tracking_uri) == before


@pytest.mark.slow
def test_the_valid_command_of_the_corpus_runs(tmp_path, tracking_uri, work_dir, monkeypatch):
    """The corpus's base command is valid: each case is refused for its one change."""
    monkeypatch.chdir(tmp_path)
    assert cli.main(run_command(tmp_path, tracking_uri, work_dir, workers="1",
                                threads="1")) == 0


def test_the_corpus_covers_each_class():
    kinds: dict[str, Callable[[str], bool]] = {
        "empty": lambda name: name.startswith(("empty", "blank", "only")),
        "workers": lambda name: name.startswith("workers"),
        "threads": lambda name: name.startswith("threads"),
        "precision": lambda name: name.startswith("precision"),
    }
    for kind, belongs in kinds.items():
        assert sum(map(belongs, CASES)) >= 3, kind
