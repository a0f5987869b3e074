"""Parsers of command-line option values, for `bench` and the subcommands other packages add to
it (studies, reports, navigation).

They live low in the house, beside nothing but argparse, so that a package registering a
subcommand need not import ``benchmark.cli``, which imports that package to register it. Each
raises ``argparse.ArgumentTypeError``: argparse keeps its message (a plain ValueError would be
replaced by argparse's own), and ``bench`` turns it into one line and exit code 2.
"""

from __future__ import annotations

import argparse

from benchmark.limits import MAX_SEED


def csv_items(text: str) -> list[str]:
    """The stripped, non-empty items of a comma-separated list ("" gives [])."""
    return [item.strip() for item in text.split(",") if item.strip()]


def named_csv(text: str) -> list[str]:
    """A comma-separated list that names something: empty is refused, not read as "all"."""
    items = csv_items(text)
    if not items:
        raise argparse.ArgumentTypeError(f"must name at least one, got {text!r}")
    return items


def int_csv(text: str) -> list[int]:
    """Comma-separated seeds: at least one, each in 0..limits.MAX_SEED."""
    try:
        values = [int(item) for item in csv_items(text)]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError(f"must name at least one seed, got {text!r}")
    outside = [value for value in values if not 0 <= value <= MAX_SEED]
    if outside:
        raise argparse.ArgumentTypeError(f"seed {outside[0]} is outside 0..{MAX_SEED} "
                                         "(limit MAX_SEED)")
    return values


def non_empty(text: str) -> str:
    """A value that must say something: an empty one would silently mean the default."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"must not be empty, got {text!r}")
    return text
