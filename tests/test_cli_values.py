"""The command-line value parsers shared by `bench` and its subcommands (benchmark.cli_values)."""

from __future__ import annotations

import argparse
import re

import pytest

from benchmark.cli_values import csv_items, int_csv, named_csv, non_empty
from benchmark.machine import usable_cores


def test_lists_are_stripped_and_empty_items_dropped():
    assert csv_items(" a, b ,,c ") == ["a", "b", "c"]
    assert csv_items("") == []
    assert named_csv("cpv-full, skill") == ["cpv-full", "skill"]
    assert int_csv("0, 1,2") == [0, 1, 2]
    assert non_empty(" x ") == " x "


SEEDS = "0..9223372036854775807 (limit MAX_SEED)"
"""what a seed may be, on the command line as in a suite file (schema.Seed)"""


@pytest.mark.parametrize("parser, text, message", [
    (named_csv, " , ", "must name at least one, got ' , '"),
    (int_csv, "", "must name at least one seed, got ''"),
    (int_csv, "0,one", "seed = 'one'; allowed: an integer in " + SEEDS),
    (int_csv, "1,-2", "seed = '-2'; allowed: an integer in " + SEEDS),
    (int_csv, str(2**64), f"seed = '{2**64}'; allowed: an integer in " + SEEDS),
    (non_empty, "  ", "must not be empty, got '  '"),
])
def test_bad_values_name_themselves(parser, text, message):
    with pytest.raises(argparse.ArgumentTypeError, match=f"^{re.escape(message)}$"):
        parser(text)


@pytest.mark.parametrize("argv, fragment", [
    (["run", "--suite", "sota", "--seeds", "0,x"], "--seeds: seed = 'x'; allowed: an integer"),
    (["study", "epsilon", "--seeds", " , "], "--seeds: must name at least one seed"),
    (["study", "epsilon", "--seeds", ""], "--seeds: must not be empty, got ['']"),
])
def test_bench_and_its_subcommands_refuse_them_in_one_line(argv, fragment, capsys):
    from benchmark.cli import main

    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and fragment in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv, message", [
    (["analyze", "disentanglement", "--run", "r", "--demonstrations", "5"],
     "--demonstrations = 5; allowed: an integer in 10..10000000 (limit MAX_DATASET_SAMPLES)"),
    (["analyze", "disentanglement", "--run", "r", "--held-out", "0"],
     "--held-out = 0; allowed: an integer in 1..10000000 (limit MAX_DATASET_SAMPLES)"),
    (["analyze", "disentanglement", "--run", "r", "--demonstrations", "500", "--held-out",
      "500"], "bench analyze --demonstrations/--held-out: held_out 500 must be below "
     "demonstrations 500 (the rest train the probes)"),
    (["data", "make", "--workers", "0"], f"--workers = 0; allowed: an integer in "
     f"1..{usable_cores()}, the CPU cores this process may use"),
    (["report", "--suite", "sota", "--reps", "99"],
     "--reps = 99; allowed: an integer in 100..100000 (fewer resamples give no 95 % interval; "
     "limit MAX_BOOTSTRAP_REPS)"),
])
def test_flags_are_bounded_by_the_schema_before_anything_is_made(argv, message, capsys,
                                                                 tmp_path, monkeypatch):
    """Each flag's bound and message come from the schema's type of the key a file would
    hold (or its own, where no file holds one), checked before any store or folder exists."""
    from benchmark.cli import main

    monkeypatch.chdir(tmp_path)
    code = main(argv)
    assert (code, capsys.readouterr().err) == (2, f"error: {message}\n")
    assert list(tmp_path.iterdir()) == []


def test_a_sqlite_store_under_home_is_one_place(monkeypatch, tmp_path):
    """'~' in a SQLite URI is expanded once, where the URI is resolved, so the database and
    its artifacts (a folder beside it) land in the same home folder, not in a literal ./~/."""
    from benchmark.tracking.store import resolve_tracking_uri

    monkeypatch.setenv("HOME", str(tmp_path))
    assert resolve_tracking_uri("sqlite:///~/runs.db") == f"sqlite:///{tmp_path}/runs.db"
    assert resolve_tracking_uri("sqlite:///plain.db") == "sqlite:///plain.db"
