"""Signals around moments that must not be cut: a write that an exception would leave
half-done, and the start of worker processes, whose bootstrap no handler of theirs covers yet.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.forkserver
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
    """The fork-server context, its server started with SIGINT ignored. A worker forked from
    it keeps the server's SIGINT disposition while it unpickles its arguments, where a Ctrl-C
    to the process group printed a traceback from the worker (a KeyboardInterrupt in
    forkserver's recvfds or SemLock._rebuild, before any handler of its own is set); a worker
    that should answer Ctrl-C sets ``hear_ctrl_c`` first thing. (An ignored disposition, not
    a handler, because only that survives the exec that starts the server.)"""
    context = multiprocessing.get_context("forkserver")
    if preload is not None:  # the modules the server imports if this call starts it
        context.set_forkserver_preload(preload)
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: the server starts as Python starts it
        multiprocessing.forkserver.ensure_running()
        return context
    try:
        multiprocessing.forkserver.ensure_running()  # a no-op once the server runs
    finally:
        signal.signal(signal.SIGINT, previous)
    return context


def hear_ctrl_c() -> None:
    """Ctrl-C raises KeyboardInterrupt in this worker again, as in any Python process."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
