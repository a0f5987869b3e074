"""Signals around moments that must not be cut: a write that an exception would leave
half-done, and the start of worker processes, whose bootstrap no handler of theirs covers yet.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
from collections.abc import Iterator
from multiprocessing.context import BaseContext


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM held back until the block ends, then delivered: a write that an
    exception would leave half-done (torch's zip writer) runs to its end first. (Python-level
    handlers, not a signal mask: a mask is per thread, and a signal taken by another thread
    would still interrupt this one.) Outside the main thread the block simply runs."""
    held = (signal.SIGINT, signal.SIGTERM)
    arrived: list[int] = []
    try:
        previous = {signum: signal.signal(signum, lambda got, _: arrived.append(got))
                    for signum in held}
    except ValueError:  # not the main thread: signals cannot be handled here
        yield
        return
    try:
        yield
    finally:
        for signum, handler in previous.items():
            if handler is not None:  # None: a handler not set from Python, left as it was
                signal.signal(signum, handler)
        for signum in dict.fromkeys(arrived):
            signal.raise_signal(signum)  # now handled as it would have been


def forkserver_context(preload: list[str] | None = None) -> BaseContext:
    """The fork-server context (its server imports ``preload`` if this call's user starts it).
    Its processes are started with signals held (``signals_deferred`` around ``Pool()`` and
    ``Process.start``): a parent interrupted mid-start left the server or a worker half-way
    through the hand-over, which printed a traceback. (Starting the server with SIGINT ignored,
    so that its children would ignore a terminal's Ctrl-C through their own bootstrap too, lost
    a Ctrl-C that came in that instant: the run then went on to exit 0. Not done.)"""
    context = multiprocessing.get_context("forkserver")
    if preload is not None:
        context.set_forkserver_preload(preload)
    return context
