"""The command-line value parsers shared by `bench` and its subcommands (benchmark.cli_values)."""

from __future__ import annotations

import argparse
import re

import pytest

from benchmark.cli_values import csv_items, int_csv, named_csv, non_empty


def test_lists_are_stripped_and_empty_items_dropped():
    assert csv_items(" a, b ,,c ") == ["a", "b", "c"]
    assert csv_items("") == []
    assert named_csv("cpv-full, skill") == ["cpv-full", "skill"]
    assert int_csv("0, 1,2") == [0, 1, 2]
    assert non_empty(" x ") == " x "


@pytest.mark.parametrize("parser, text, message", [
    (named_csv, " , ", "must name at least one, got ' , '"),
    (int_csv, "", "must name at least one seed, got ''"),
    (int_csv, "0,one", "must be comma-separated integers, got '0,one'"),
    (int_csv, "1,-2", "seed -2 is outside 0..9223372036854775807 (limit MAX_SEED)"),
    (int_csv, str(2**64), f"seed {2**64} is outside 0..9223372036854775807 (limit MAX_SEED)"),
    (non_empty, "  ", "must not be empty, got '  '"),
])
def test_bad_values_name_themselves(parser, text, message):
    with pytest.raises(argparse.ArgumentTypeError, match=f"^{re.escape(message)}$"):
        parser(text)


@pytest.mark.parametrize("argv, fragment", [
    (["run", "--suite", "sota", "--seeds", "0,x"], "--seeds: must be comma-separated integers"),
    (["study", "epsilon", "--seeds", ""], "--seeds: must name at least one seed"),
])
def test_bench_and_its_subcommands_refuse_them_in_one_line(argv, fragment, capsys):
    from benchmark.cli import main

    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and fragment in err and len(err.strip().splitlines()) == 1
