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
from collections.abc import Callable
from pathlib import Path

from benchmark import schema
from benchmark.errors import BenchError

MAX_LISTED = 1000
"""items of a comma-separated flag (a suite file's lists have the same limit)"""


def csv_items(text: str) -> list[str]:
    """The stripped, non-empty items of a comma-separated list ("" gives [])."""
    return [item.strip() for item in text.split(",") if item.strip()]


def _listed(items: list, what: str, text: str) -> list:
    """``items`` unless there are none, too many, or one is given twice (a repeat would run
    once but be counted twice)."""
    if not items:
        raise argparse.ArgumentTypeError(f"must name at least one{what}, got {text!r}")
    if len(items) > MAX_LISTED:
        raise argparse.ArgumentTypeError(f"names {len(items)} items; allowed: at most "
                                         f"{MAX_LISTED}")
    try:
        return schema.each_once(items)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def named_csv(text: str) -> list[str]:
    """A comma-separated list that names something: empty is refused, not read as "all"."""
    return _listed(csv_items(text), "", text)


def _kind_csv(text: str, name: str, kind: object) -> list:
    """Comma-separated values of schema type ``kind``: at least one, each checked as a file's
    key of the same meaning (schema.flag)."""
    parse = of_kind(name, kind)
    return _listed([parse(item) for item in csv_items(text)], f" {name}", text)


def int_csv(text: str) -> list[int]:
    """Comma-separated seeds: at least one, each a seed as a suite file's (schema.Seed)."""
    return _kind_csv(text, "seed", schema.Seed)


def batch_size_csv(text: str) -> list[int]:
    """Comma-separated batch sizes: at least one, each a preset's (schema.BatchSize)."""
    return _kind_csv(text, "batch size", schema.BatchSize)


def of_kind(name: str, kind: object) -> Callable[[str], object]:
    """An argparse type: the text checked as ``kind``, the schema type that a file's key of the
    same meaning has (schema.flag), so that a flag allows what a file allows."""
    def parse(text: str) -> object:
        try:
            return schema.flag(name, text, kind)
        except BenchError as error:
            raise argparse.ArgumentTypeError(str(error)) from None

    return parse


seed = of_kind("seed", schema.Seed)
"""a seed flag (a generation, bootstrap or sampler seed): 0..MAX_SEED, as a suite's seeds"""


def unwritable(path: Path, folder: bool) -> str | None:
    """Why nothing can be written at ``path`` as a folder (``folder``) or a file, from what
    already exists there; None when it can. Checked before any work, so that a long run
    does not end in IsADirectoryError, or after half of its output was logged."""
    kind = schema.special_kind(path)
    if kind:
        return f"it is {kind}; give a {'folder' if folder else 'regular file'} or a new name"
    try:
        if path.exists() and path.is_dir() != folder:
            found, wanted = ("file", "folder") if folder else ("folder", "file")
            return f"it is a {found}; give a {wanted}"
        blocking = next((parent for parent in path.parents if parent.exists()), None)
    except OSError as error:
        return error.strerror or str(error)
    if blocking is not None and not blocking.is_dir():
        return f"{blocking} is a file, so nothing can be made inside it"
    return None


def _writable(kind: str, folder: bool, suffix: str | None = None) -> Callable[[str], Path]:
    def parse(text: str) -> Path:
        path = Path(non_empty(text))
        reason = unwritable(path, folder)
        if reason:
            raise argparse.ArgumentTypeError(f"{kind} {text!r:.80} cannot be written: {reason}")
        if suffix is not None and path.suffix.lower() != suffix:
            raise argparse.ArgumentTypeError(
                f"{kind} {path.name!r:.80} does not end in {suffix}: the file written is "
                f"{suffix[1:].upper()}")  # the name, not the path: a long one would cut it
        return path

    return parse


output_folder = _writable("folder", folder=True)
"""a folder the command writes into (made if absent)"""
output_file = _writable("file", folder=False)
"""a file the command writes (its folder made if absent)"""
output_png = _writable("picture", folder=False, suffix=".png")
"""a PNG picture the command writes (its folder made if absent)"""


def non_empty(text: str) -> str:
    """A value that must say something: an empty one would silently mean the default."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"must not be empty, got {text!r}")
    return text


def show_progress(args: argparse.Namespace) -> bool:
    """Progress bars unless ``--no-progress``, and only on a terminal: a bar redraws itself with
    carriage returns, so a file or a pipe would keep every frame."""
    return not args.no_progress and sys.stderr.isatty()
