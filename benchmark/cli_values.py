"""Parsers of command-line option values, for `bench` and the subcommands other packages add to
it (studies, reports, navigation).

They live low in the house, beside nothing but argparse and the schema (whose types bound the
values as they bound a file's), so that a package registering a subcommand need not import
``benchmark.cli``, which imports that package to register it. Each
raises ``argparse.ArgumentTypeError``: argparse keeps its message (a plain ValueError would be
replaced by argparse's own), and ``bench`` turns it into one line and exit code 2.
"""

from __future__ import annotations

import argparse
import sys

from benchmark import schema
from benchmark.errors import BenchError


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
    """Comma-separated seeds: at least one, each a seed as a suite file's (schema.Seed)."""
    items = csv_items(text)
    if not items:
        raise argparse.ArgumentTypeError(f"must name at least one seed, got {text!r}")
    try:
        return [schema.flag("seed", item, schema.Seed) for item in items]
    except BenchError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def non_empty(text: str) -> str:
    """A value that must say something: an empty one would silently mean the default."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"must not be empty, got {text!r}")
    return text


def show_progress(args: argparse.Namespace) -> bool:
    """Progress bars unless ``--no-progress``, and only on a terminal: a bar redraws itself with
    carriage returns, so a file or a pipe would keep every frame."""
    return not args.no_progress and sys.stderr.isatty()
