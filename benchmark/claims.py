"""Who owns a RUNNING run, and whether that owner is still alive.

A process killed with SIGKILL cannot end its MLflow runs: they stay RUNNING for ever. Every run
the harness opens therefore carries its owner (host, process id and the process's start time)
and a heartbeat tag that a background thread refreshes. A RUNNING run is stale when its owner
is gone: on this host, when that process no longer exists (known at once); on another host,
when its heartbeat is older than ``GRACE_SECONDS``. Stale runs are marked FAILED and their unit
runs again, resuming from its checkpoint.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from pathlib import Path

from tqdm import tqdm

from benchmark.signals import signals_deferred

OWNER_TAG = "skill_bench.owner"
HEARTBEAT_TAG = "skill_bench.heartbeat"
STALE_TAG = "skill_bench.stale"
HEARTBEAT_SECONDS = 15.0
# Several missed beats: a worker busy in a long evaluation still beats from its thread, so only
# a dead process (or a cut network) goes this long without one.
GRACE_SECONDS = 120.0


def process_token(pid: int) -> str | None:
    """The start time of process ``pid`` (clock ticks since boot, from /proc), or None when no
    such process exists. A pid reused by a later process gets another token."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return None
    except OSError:
        return _exists(pid)  # no /proc here: liveness without reuse detection
    # The command name (field 2) may hold spaces and parentheses; the fields after it do not.
    fields = text.rsplit(")", 1)[1].split()
    if fields[0] in ("Z", "X"):
        return None  # exited, not yet reaped (an orphan's reaper may be slow or absent)
    return fields[19]  # field 22 of stat: starttime


def _exists(pid: int) -> str | None:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass  # another user's process: it exists
    return ""


def machine() -> str:
    """This machine: its host name and, where Linux tells it, its boot id (two machines named
    alike, or one machine rebooted, are told apart; pids are per boot)."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()[:8]
    except OSError:
        boot = ""
    return f"{socket.gethostname()}@{boot}".replace("/", "_")


def owner() -> str:
    """This process as an owner: machine/pid/start token."""
    pid = os.getpid()
    return f"{machine()}/{pid}/{process_token(pid) or ''}"


def owner_tags() -> dict[str, str]:
    return {OWNER_TAG: owner(), HEARTBEAT_TAG: f"{time.time():.0f}"}


def is_live(tags: Mapping[str, str], now: float | None = None) -> bool:
    """Whether the owner of a RUNNING run with these tags may still be working on it."""
    recorded = tags.get(OWNER_TAG)
    if recorded is None or recorded.count("/") != 2:
        return False  # opened by a harness without owners: nobody can still be beating for it
    host, pid, _ = recorded.split("/")
    if host == machine() and pid.isdigit():
        return not gone_from_this_machine(recorded)
    try:
        beat = float(tags.get(HEARTBEAT_TAG, "0"))
    except ValueError:
        return False
    if not math.isfinite(beat):
        return False  # an edited tag ("inf") must not keep a run live for good
    return (now if now is not None else time.time()) - beat < GRACE_SECONDS


def gone_from_this_machine(recorded: str) -> bool:
    """Whether ``recorded`` (an ``owner()``) names a process of this machine that has ended
    (its pid is free, or reused by a later process). An owner of another machine, or a value
    of another form, cannot be judged from here: False."""
    parts = recorded.split("/")
    if len(parts) != 3 or parts[0] != machine() or not parts[1].isdigit():
        return False
    found = process_token(int(parts[1]))
    return found is None or (found != parts[2] and "" not in (found, parts[2]))


class Heartbeat:
    """A daemon thread that refreshes the heartbeat tag of the runs this process owns.

    ``watch`` is an (pid, token) pair of a process whose death ends this one at once: a worker
    whose `bench run` was killed leaves instead of training on as an orphan."""

    def __init__(self, set_tag: Callable[[str, str, str], None],
                 interval: float = HEARTBEAT_SECONDS,
                 watch: tuple[int, str | None] | None = None) -> None:
        self._set_tag, self._interval, self._watch = set_tag, interval, watch
        self._runs: set[str] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=HEARTBEAT_THREAD, daemon=True)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def add(self, run_id: str) -> None:
        with self._lock:
            self._runs.add(run_id)

    def discard(self, run_id: str) -> None:
        with self._lock:
            self._runs.discard(run_id)

    def _loop(self) -> None:
        # The parent check is cheap and should be prompt; tag writes go out every ``interval``.
        tick = min(self._interval, 1.0) if self._watch is not None else self._interval
        last_beat = time.monotonic()
        while not self._stop.wait(tick):
            if self._watch is not None and process_token(self._watch[0]) != self._watch[1]:
                os._exit(70)  # the parent is gone: its runs are stale now, ours become so too
            if time.monotonic() - last_beat >= self._interval:
                last_beat = time.monotonic()
                self.beat()

    def beat(self) -> None:
        with self._lock:
            runs = list(self._runs)
        for run_id in runs:
            # A missed beat (store busy, network down) is simply tried again at the next one.
            with contextlib.suppress(Exception):
                self._set_tag(run_id, HEARTBEAT_TAG, f"{time.time():.0f}")


HEARTBEAT_THREAD = "heartbeat"


def run_to_the_end(processes: list) -> list:
    """Start and join worker processes; those that failed (a non-zero exit code).

    If the caller unwinds meanwhile (SIGTERM, Ctrl-C), the workers still alive are terminated, so
    that they end their own runs KILLED rather than train on as orphans."""
    try:
        with signals_deferred():  # a parent stopped mid-start leaves a worker half-unpickled
            for process in processes:
                process.start()
        for process in processes:
            process.join()
    finally:
        for process in processes:
            if process.is_alive():
                process.terminate()
                process.join()
    return [process for process in processes if process.exitcode != 0]


def logged(log: str, target: Callable, *args: object) -> None:
    """``target(*args)`` as the body of a worker process. An exception does not print its
    traceback on the terminal the workers share with their parent: the traceback goes to the
    file ``log`` (headed by one line naming the error) and the process exits with code 1. Ctrl-C
    (which reaches every worker) ends it quietly with 130; the parent says "interrupted"."""
    # tqdm's default lock is a multiprocessing semaphore, registered with the resource tracker
    # the workers share with their parent: a worker killed by SIGKILL never unregisters it, and
    # the tracker then warns of a "leaked semaphore" under the parent's one-line error. A
    # worker's bars need no cross-process lock (each writes its own lines).
    tqdm.set_lock(threading.RLock())
    try:
        target(*args)
    except KeyboardInterrupt:
        sys.exit(128 + signal.SIGINT)
    except Exception as error:  # SystemExit (SIGTERM, a lost parent) keeps its own exit code
        first = (str(error).strip().splitlines() or [""])[0]
        try:
            Path(log).parent.mkdir(parents=True, exist_ok=True)
            Path(log).write_text(f"{type(error).__name__}: {first}\n\n{traceback.format_exc()}")
        except OSError:
            traceback.print_exc()  # nowhere to write it: the terminal is better than nothing
        sys.exit(1)


def how_it_ended(exitcode: int) -> str:
    """A worker's exit as words: "exit code 1", "killed by signal SIGKILL"."""
    if exitcode >= 0:
        return f"exit code {exitcode}"
    try:
        return f"killed by signal {signal.Signals(-exitcode).name}"
    except ValueError:
        return f"killed by signal {-exitcode}"


def worker_failures(failed: list, total: int, logs: Mapping[str, Path],
                    opened: Callable[[int], list[str]]) -> str:
    """One line on the failed worker processes of ``total``: each one's name, how it ended, the
    runs it left unfinished (``opened(pid)``) and its error and traceback file (``logs``, by
    process name) when it wrote one."""
    parts = []
    for process in failed:
        text = f"{process.name} ({how_it_ended(process.exitcode)})"
        runs = opened(process.pid)
        text += f" in {', '.join(runs)}" if runs else " before it opened a run"
        log = logs.get(process.name)
        if log is not None and log.is_file():
            with log.open() as file:
                text += f": {file.readline().strip()[:300]}; traceback in {log}"
        parts.append(text)
    return f"{len(failed)} of {total} workers failed: {'; '.join(parts)}"
