"""The terminal: the summary table (Wilson intervals, suite order, 80 columns, next commands),
the suite-level progress line, help text on every option of every subcommand, and --map-set."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from benchmark import cli
from benchmark.runner import Unit, finished_line, progress_line
from reports.console import next_commands, summary_text

AGENTS = ["cpv-naive", "cpv-full", "skill", "skill-fs-dl", "cpv-additive"]
PROTOCOLS = ["4-skills", "8-skills", "16-skills", "1,1", "2,2", "4,4"]


def _summary(successes: int = 0, episodes: int = 3) -> pd.DataFrame:
    """Newest-first rows, as the store gives them: the reverse of the suite's order."""
    rows = [{"agent": agent, "seed": seed, "protocol": protocol,
             "success_rate": successes / episodes, "episode_length": float("nan"),
             "imitation_accuracy": 0.5, "episodes": episodes}
            for agent in reversed(AGENTS) for seed in (2, 1, 0) for protocol in
            reversed(PROTOCOLS)]
    return pd.DataFrame(rows)


def test_summary_fits_80_columns_in_suite_order_with_intervals():
    text = summary_text(_summary(), "sota / smoke", AGENTS, PROTOCOLS)
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= 80
    headers = [line.split() for line in lines if line.startswith("protocol")]
    assert [name for header in headers for name in header[1:]] == AGENTS  # none cut short
    rows = [line.split()[0] for line in lines if line.split() and line.split()[0] in PROTOCOLS]
    assert rows[:6] == PROTOCOLS
    # 0 successes of 9 episodes (3 seeds x 3) is not "0.0 [0.0, 0.0]": Wilson reaches 30 %.
    assert "0 [0-30]" in text and "Wilson" in text
    assert "3 x 3" in text  # seeds x episodes per seed


def test_next_commands_name_the_store_when_it_is_not_the_default():
    assert next_commands("sota", "smoke", None)[0].startswith(
        "bench report --suite sota --preset smoke   #")
    uri = "sqlite:////tmp/x/mlflow.db"
    assert all(f"--tracking-uri {uri}" in line for line in next_commands("sota", "smoke", uri))


def test_progress_line_gives_unit_elapsed_and_eta():
    unit = Unit("skill", 1, {})
    assert progress_line(0, 6, unit, 0.0) == "unit 1/6: skill seed 1; elapsed 0:00:00, ETA unknown"
    assert progress_line(2, 6, unit, 120.0) == ("unit 3/6: skill seed 1; elapsed 0:02:00, "
                                                "ETA 0:04:00")


def test_finished_line_counts_the_units_done_over_all_workers():
    unit = Unit("cpv-full", 2, {})
    assert finished_line(3, 12, unit, 801.4, 1800.0) == (
        "unit 3/12: cpv-full seed 2 finished in 0:13:21; elapsed 0:30:00, ETA 1:30:00")
    assert finished_line(12, 12, unit, 60.0, 6000.0).endswith("ETA 0:00:00")


def _options(parser: argparse.ArgumentParser, path: list[str]):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _options(sub, [*path, name])
        elif not isinstance(action, argparse._HelpAction):
            yield " ".join(path), action


def test_every_option_of_every_subcommand_has_help():
    missing = [f"{where} {action.option_strings or action.dest}"
               for where, action in _options(cli._build_parser(), ["bench"])
               if not action.help]
    assert missing == []


def test_preset_help_lists_the_real_presets(capsys):
    with pytest.raises(SystemExit):
        cli._build_parser().parse_args(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "cpu, paper, prototype, smoke" in out


@pytest.mark.parametrize(("suite", "fragment"), [
    ("sota", "--map-set is for navigation suites"),
    ("nav", "no such folder"),
])
def test_map_set_is_checked_before_anything_runs(suite, fragment, tmp_path, capsys):
    code = cli.main(["run", "--suite", suite, "--preset", "smoke", "--map-set",
                     str(tmp_path / "none"), "--tracking-uri",
                     f"sqlite:///{tmp_path / 'mlflow.db'}"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and fragment in err
    assert not (tmp_path / "mlflow.db").exists()


def test_map_set_of_the_default_folder_keeps_the_preset(tmp_path, monkeypatch):
    from benchmark.suites import load_suite, preset_for

    monkeypatch.chdir(tmp_path)
    (tmp_path / ".bench" / "maps").mkdir(parents=True)
    (tmp_path / "other").mkdir()
    suite = load_suite("nav")
    preset = preset_for(suite, "smoke")
    assert cli._with_map_set(suite, preset, Path(".bench/maps")) is preset
    chosen = cli._with_map_set(suite, preset, Path("other"))
    assert chosen.eval["map_set"] == "other" and chosen.train == preset.train


def test_suites_lists_the_protocols_of_both_environments(capsys):
    assert cli.main(["suites"]) == 0
    out = capsys.readouterr().out
    assert "protocols (craftworld): 1-skills, 2-skills, 4-skills" in out
    assert "protocols (navigation): procedural, real-maps" in out


BROKEN_PIPE_TO_A_WORKER = """
import sys
from benchmark import cli


def a_worker_gone(_args):
    raise BrokenPipeError(32, "Broken pipe")


cli.COMMANDS["agents"] = a_worker_gone
sys.argv = ["bench", "agents"]
sys.exit(cli.run())
"""


def test_a_reader_that_closes_the_output_stops_bench_quietly():
    """`bench agents | head -1`: once the reader has gone there is no one to tell, so bench
    exits 141 (a shell's code for SIGPIPE) with nothing on stderr, as other commands in a
    pipe do (it said "error: Broken pipe"). A broken pipe that is not the output is still one
    error line."""
    env = {**os.environ, "MLFLOW_DISABLE_TELEMETRY": "true",
           "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    env.pop("PYTHONUNBUFFERED", None)  # buffered, as a pipe is: the write comes at the end
    process = subprocess.Popen([sys.executable, "-m", "benchmark.cli", "agents"], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    process.stdout.close()  # the reader leaves before bench writes
    err = process.stderr.read()
    assert (process.wait(timeout=120), err) == (141, "")
    elsewhere = subprocess.run([sys.executable, "-c", BROKEN_PIPE_TO_A_WORKER], env=env,
                               capture_output=True, text=True, timeout=120)
    assert (elsewhere.returncode, elsewhere.stderr) == (1, "error: Broken pipe\n")
