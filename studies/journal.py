"""An Optuna journal file whose appends are whole records (see ``WholeRecordsJournal``)."""

from __future__ import annotations

import json
import os
from typing import Any, BinaryIO

from optuna.storages.journal import JournalFileBackend, JournalFileSymlinkLock

from benchmark.storage import failed_writes_named


class WholeRecordsJournal(JournalFileBackend):
    """Optuna's journal file, appended to whole or not at all. Optuna writes its records
    straight onto the file's end: a write that a full disk cut left half a record there, and
    Optuna's next append went onto that half, so the journal never read again (seen: a
    JSONDecodeError, then every later run refused the file). Here a failed write is cut back
    off, and a tail that a killed writer left is cut before the next append. Both happen
    under Optuna's own lock, so no other writer is mid-record; readers skip a tail without
    its newline, so no one has read what is cut. A journal this object made (Optuna makes
    the file as it opens it) whose first append fails is removed, not left empty."""

    def __init__(self, file_path: str) -> None:
        self._append_lock = JournalFileSymlinkLock(file_path)
        self._journal_path = file_path
        self._made_here = not os.path.exists(file_path)
        super().__init__(file_path, lock_obj=self._append_lock)

    def append_logs(self, logs: list[dict[str, Any]]) -> None:
        records = "".join(json.dumps(log, separators=(",", ":")) + "\n" for log in logs)
        self._append_lock.acquire()
        try:
            # Unbuffered: a buffered file retries its held bytes on every later call
            # (truncate, close), and so could never cut a failed write back off.
            with open(self._journal_path, "r+b", buffering=0) as journal:
                whole = _end_of_whole_records(journal)
                journal.truncate(whole)
                try:
                    with failed_writes_named(self._journal_path):
                        _write_all(journal, whole, records.encode("utf-8"))
                        os.fsync(journal.fileno())
                except OSError:
                    journal.truncate(whole)
                    if self._made_here and whole == 0:
                        os.unlink(self._journal_path)
                    raise
        finally:
            self._append_lock.release()


def _write_all(journal: BinaryIO, at: int, data: bytes) -> None:
    """``data`` written at offset ``at``; a raw write may take only part of it."""
    journal.seek(at)
    view = memoryview(data)
    while view:
        view = view[journal.write(view):]


def _end_of_whole_records(journal: BinaryIO, chunk: int = 1 << 16) -> int:
    """The offset just past the journal's last newline (0 if it has none)."""
    end = journal.seek(0, os.SEEK_END)
    position = end
    while position > 0:
        start = max(0, position - chunk)
        journal.seek(start)
        newline = journal.read(position - start).rfind(b"\n")
        if newline >= 0:
            return start + newline + 1
        position = start
    return 0
