"""The `bench` console command's first code. It takes SIGINT and SIGTERM before Python imports
the ``benchmark`` package (0.3-0.5 s here: gymnasium, and the environments the package
registers), so that a signal in that time ends the command in one line, as a later one does.
Before, Ctrl-C there printed a KeyboardInterrupt traceback and SIGTERM killed the process
without a word. It lives outside the package because importing any module of the package runs
the package's ``__init__`` first. (``python -m benchmark.cli`` starts inside the package and
keeps that first half second.)"""

from __future__ import annotations

import signal
import sys


def _terminated(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)  # the import unwinds; benchmark.cli sets its own handler


def run() -> int:
    """``benchmark.cli.run``, once imported; 130 or 143 with one line if a signal stops the
    import."""
    signal.signal(signal.SIGTERM, _terminated)
    try:
        from benchmark.cli import run as bench
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except SystemExit as ended:  # only _terminated raises it here: importing has no exit
        print("terminated (SIGTERM)", file=sys.stderr)
        return int(ended.code or 143)
    return bench()
