"""A study journal stays readable when a write to it fails: a full disk (here a file-size limit,
which fails a write part-way as a full disk does) or a killed writer must not leave half a
record for Optuna's next append to land on."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import optuna

from studies.storage import open_storage

REPO_ROOT = Path(__file__).resolve().parents[1]

# A child process under a file-size limit just past the journal's end: its append is cut
# part-way (EFBIG; Python ignores SIGXFSZ), as a full disk cuts it (ENOSPC).
APPEND_PAST_THE_LIMIT = """
import errno, resource, sys
import optuna
from studies.storage import open_storage

journal = sys.argv[1]
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[2]), resource.RLIM_INFINITY))
try:
    optuna.create_study(study_name="s", storage=open_storage(journal),
                        load_if_exists=True).ask()
except OSError as error:
    sys.exit(0 if error.errno == errno.EFBIG and error.filename == journal else 1)
sys.exit(2)
"""


def _append_past(journal: Path, limit: int) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", APPEND_PAST_THE_LIMIT, str(journal), str(limit)],
                          cwd=REPO_ROOT, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
                          capture_output=True, text=True, timeout=120)


def _study(journal: Path) -> optuna.Study:
    return optuna.create_study(study_name="s", storage=open_storage(str(journal)),
                               load_if_exists=True)


def test_a_write_cut_part_way_is_cut_back_off(tmp_path):
    journal = tmp_path / "study.log"
    study = _study(journal)
    study.tell(study.ask(), 1.0)
    before = journal.read_bytes()
    cut = _append_past(journal, len(before) + 40)
    assert cut.returncode == 0, cut.stderr[-2000:]  # the append failed, as on a full disk
    assert journal.read_bytes() == before
    resumed = _study(journal)
    resumed.tell(resumed.ask(), 2.0)
    assert [trial.value for trial in _study(journal).trials] == [1.0, 2.0]


def test_half_a_record_left_by_a_killed_writer_is_cut_before_the_next_append(tmp_path):
    """Plain Optuna appended its next record onto the half one: the journal then failed to
    read (a JSONDecodeError) and was refused by every later run."""
    journal = tmp_path / "study.log"
    study = _study(journal)
    study.tell(study.ask(), 1.0)
    with journal.open("ab") as file:
        file.write(b'{"op_code":5,"worker_id":"w","study_id":0,"use')
    resumed = _study(journal)
    resumed.tell(resumed.ask(), 2.0)
    assert [trial.value for trial in _study(journal).trials] == [1.0, 2.0]
    assert journal.read_bytes().endswith(b"\n") and b'"use{' not in journal.read_bytes()


def test_a_new_journal_whose_first_write_fails_is_not_left_empty(tmp_path):
    journal = tmp_path / "study.log"
    cut = _append_past(journal, 40)
    assert cut.returncode == 0, cut.stderr[-2000:]
    assert list(tmp_path.iterdir()) == []
