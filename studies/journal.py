"""An Optuna journal file whose appends are whole records (see ``WholeRecordsJournal``)."""

from __future__ import annotations

import contextlib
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
    under Optuna's own lock, so no other writer is mid-record, and only while nothing follows
    the cut; readers skip a tail without its newline, so no one has read what is cut. A
    journal this object made (Optuna makes the file as it opens it) whose first append fails
    is removed, not left empty."""

    def __init__(self, file_path: str) -> None:
        self._append_lock = JournalFileSymlinkLock(file_path)
        self._journal_path = file_path
        self._made_here = not os.path.exists(file_path)
        super().__init__(file_path, lock_obj=self._append_lock)

    def append_logs(self, logs: list[dict[str, Any]]) -> None:
        records = "".join(json.dumps(log, separators=(",", ":")) + "\n" for log in logs)
        self._append_lock.acquire()
        try:
            self._append_whole(records.encode("utf-8"))
        except BaseException:
            # Releasing renames the lock, which a full disk can refuse as well; Optuna's
            # RuntimeError would then hide the error on its way. The lock is left to
            # Optuna's grace period instead.
            with contextlib.suppress(Exception):
                self._append_lock.release()
            raise
        self._append_lock.release()

    def _append_whole(self, records: bytes) -> None:
        # Unbuffered (a buffered file retries its held bytes on every later call, truncate
        # and close included) and appending (a writer whose lock Optuna's grace period broke
        # still writes at the end, not over another's records).
        with open(self._journal_path, "a+b", buffering=0) as journal:
            whole = _end_of_whole_records(journal)
            if whole != journal.seek(0, os.SEEK_END):
                journal.truncate(whole)
            written = 0
            try:
                with failed_writes_named(self._journal_path):
                    while written < len(records):
                        written += journal.write(memoryview(records)[written:])
            except OSError:
                if os.fstat(journal.fileno()).st_size == whole + written:  # nothing after it
                    journal.truncate(whole)
                    if self._made_here and whole == 0:
                        os.unlink(self._journal_path)
                raise
            # A sync that fails after the record was written whole leaves it: a reader may
            # have read it already.
            with failed_writes_named(self._journal_path):
                os.fsync(journal.fileno())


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
