"""benchmark/storage: scratch names of dead writers are removed, names and manifest entries stay
inside their folder, signals wait for a write to end."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from benchmark.claims import machine
from benchmark.errors import BenchError
from benchmark.signals import signals_deferred
from benchmark.storage import (
    building,
    check_files,
    confined_name,
    create_once,
    place_files,
    scratch_directory,
    sha256,
    write_whole,
)


def dead_pid() -> int:
    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    return ended.pid


def test_a_scratch_directory_of_a_dead_process_goes_at_the_next_one(tmp_path):
    left = tmp_path / f".skill-bench.tmp~{machine()}~{dead_pid()}~abc"
    mine = tmp_path / f".skill-bench.tmp~{machine()}~{os.getpid()}~def"
    left.mkdir()
    mine.mkdir()
    (left / "checkpoint.pt").write_bytes(b"x" * 100)
    with scratch_directory(tmp_path) as scratch:
        assert scratch.is_dir() and not left.exists() and mine.exists()
    assert sorted(tmp_path.iterdir()) == [mine]


def test_create_once_makes_a_file_once_and_cleans_up_a_failure(tmp_path):
    target = tmp_path / "store.db"
    calls = []
    assert create_once(target, lambda scratch: calls.append(scratch.write_text("made")))
    assert not create_once(target, lambda scratch: calls.append(1))
    assert target.read_text() == "made" and len(calls) == 1

    def fails(scratch: Path) -> None:
        scratch.write_text("half")
        raise RuntimeError("killed half way")

    other = tmp_path / "other.db"
    with pytest.raises(RuntimeError):
        create_once(other, fails)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store.db"]


@pytest.mark.parametrize("name", ["../x", "/etc", "a/b", "..", ".hidden", "", "a" * 101, 3])
def test_names_that_would_leave_their_folder_are_refused(name):
    with pytest.raises(BenchError, match="not a plain name"):
        confined_name(name, "suite name")


def test_names_of_the_built_in_suites_are_plain():
    for name in ("sota", "learning-check", "nav", "ablation", "v1.2_x"):
        assert confined_name(name, "suite name") == name


def test_manifest_entries_are_the_folders_own_files_and_no_checksum_is_shown(tmp_path):
    outside = tmp_path / "secret.txt"
    outside.write_text("secret")
    folder = tmp_path / "data"
    folder.mkdir()
    (folder / "a.npz").write_text("a")
    good = {"a.npz": sha256(folder / "a.npz")}
    check_files(folder, good, ("a.npz",))
    with pytest.raises(BenchError, match="unexpected file entry") as refused:
        check_files(folder, {**good, "../secret.txt": sha256(outside)}, ("a.npz",))
    assert sha256(outside) not in str(refused.value)
    (folder / "a.npz").unlink()
    (folder / "a.npz").symlink_to(outside)
    with pytest.raises(BenchError, match="not a plain file"):
        check_files(folder, {"a.npz": sha256(outside)}, ("a.npz",))
    with pytest.raises(BenchError, match="does not match") as refused:
        (folder / "a.npz").unlink()
        (folder / "a.npz").write_text("b")
        check_files(folder, good, ("a.npz",))
    assert good["a.npz"] not in str(refused.value)


def test_a_signal_during_a_deferred_block_arrives_after_it():
    order = []
    with pytest.raises(KeyboardInterrupt), signals_deferred():
        os.kill(os.getpid(), signal.SIGINT)
        order.append("the block ran to its end")
    assert order == ["the block ran to its end"]


def test_no_temporary_folder_outlives_a_kill_unswept():
    """Every scratch folder of the packages is storage.scratch_directory's, whose name says
    whose it is, so the next start removes one a SIGKILL left; tempfile.TemporaryDirectory and
    mkdtemp would leave theirs in the system's temporary folder for ever. (A reading of the
    sources, so that a new one cannot slip by; storage.py itself makes the scratch names.)"""
    root = Path(__file__).resolve().parents[1]
    offenders = []
    for package in ("benchmark", "baselines", "skill", "studies", "reports"):
        for path in sorted((root / package).rglob("*.py")):
            if path.name == "storage.py":
                continue
            for number, line in enumerate(path.read_text().splitlines(), 1):
                if "TemporaryDirectory(" in line or "mkdtemp(" in line:
                    offenders.append(f"{path.relative_to(root)}:{number}")
    assert offenders == []


@pytest.mark.parametrize("write", ["checkpoint", "create_once", "building"])
def test_an_interrupt_just_after_the_scratch_is_made_leaves_none(write, tmp_path, monkeypatch):
    """Ctrl-C handled between the scratch's creation and the line that names it (the moment a
    SIGTERM test hit in CI: it signals as the scratch appears): the write's cleanup still
    finds it, by this process's prefix."""
    import tempfile

    from benchmark import storage
    from benchmark.agents import get_agent, make_config, save_checkpoint
    from benchmark.storage import building, create_once

    def interrupted_after(make):
        def making(*args, **kwargs):
            make(*args, **kwargs)
            assert list(tmp_path.glob(".*.tmp~*")), "the scratch exists when the interrupt comes"
            raise KeyboardInterrupt
        return making

    monkeypatch.setattr(storage.tempfile, "mkstemp", interrupted_after(tempfile.mkstemp))
    monkeypatch.setattr(storage.tempfile, "mkdtemp", interrupted_after(tempfile.mkdtemp))
    with pytest.raises(KeyboardInterrupt):
        if write == "checkpoint":
            agent = get_agent("cpv-full")(make_config("cpv-full", {"embedding_dim": 8,
                                                                   "hidden_dim": 8}),
                                          (9, 11, 10), seed=0)
            save_checkpoint(agent, tmp_path / "agent.pt")
        elif write == "create_once":
            create_once(tmp_path / "store.db", lambda scratch: scratch.write_text("x"))
        else:
            with building(tmp_path / "data"):
                pass
    assert sorted(path.name for path in tmp_path.iterdir()) == []


@pytest.mark.parametrize("write", ["write_whole", "place_files", "building"])
def test_a_failed_write_removes_the_folders_it_made_and_no_others(write, tmp_path):
    """A refused or interrupted write leaves no empty folder behind; a folder that was there
    before, or that another writer filled meanwhile, stays."""
    source = tmp_path / "source.txt"
    source.write_text("x")
    kept = tmp_path / "kept"
    kept.mkdir()

    def fail_in(folder: Path) -> None:
        with pytest.raises((RuntimeError, FileNotFoundError)):
            if write == "write_whole":
                write_whole(folder / "out.json", lambda scratch: (_ for _ in ()).throw(
                    RuntimeError("refused")))
            elif write == "place_files":
                place_files([source, tmp_path / "absent.txt"], folder)
            else:
                with building(folder / "data"):
                    raise RuntimeError("refused")

    fail_in(kept / "work" / "deeper")
    assert sorted(path.name for path in tmp_path.iterdir()) == ["kept", "source.txt"]
    assert list(kept.iterdir()) == []
    if write == "place_files":
        return  # its failure comes from the missing file, after the folders are made

    def filled_meanwhile(scratch: Path) -> None:
        (kept / "work" / "theirs.txt").write_text("someone else's")
        raise RuntimeError("refused")

    with pytest.raises(RuntimeError):
        write_whole(kept / "work" / "deeper" / "out.json", filled_meanwhile)
    assert sorted(path.name for path in (kept / "work").iterdir()) == ["theirs.txt"]


def test_a_folder_another_process_made_meanwhile_is_not_removed(tmp_path, monkeypatch):
    """Another writer makes the folder between this call's look and its mkdir: the folder is
    not this call's, and this call's failure leaves it."""
    theirs = tmp_path / "work" / "data"
    real_is_dir = Path.is_dir

    def made_by_another_just_after_the_look(path: Path) -> bool:
        found = real_is_dir(path)
        if path == theirs and not found:
            theirs.mkdir(parents=True)  # the other process, an instant later
        return found

    monkeypatch.setattr(Path, "is_dir", made_by_another_just_after_the_look)
    with pytest.raises(RuntimeError):
        write_whole(theirs / "out.json", lambda scratch: (_ for _ in ()).throw(
            RuntimeError("refused")))
    monkeypatch.undo()
    assert theirs.is_dir()  # and work/, which this call made, stays: it holds theirs


def test_a_built_folder_has_the_mode_a_plain_mkdir_gives(tmp_path):
    """Not mkdtemp's 0700: a dataset is for every user the umask lets read it."""
    with building(tmp_path / "data") as scratch:
        (scratch / "manifest.json").write_text("{}")
    mask = os.umask(0o022)
    os.umask(mask)
    assert (tmp_path / "data").stat().st_mode & 0o777 == 0o777 & ~mask


# --- files written where the user said ----------------------------------------------------------
def test_write_whole_replaces_a_file_and_leaves_no_scratch(tmp_path):
    target = tmp_path / "out" / "perf.json"
    write_whole(target, lambda scratch: scratch.write_text("old"))
    write_whole(target, lambda scratch: scratch.write_text("new"))
    assert target.read_text() == "new" and sorted(target.parent.iterdir()) == [target]
    mask = os.umask(0o022)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask  # as a plain open() makes it

    def fails(scratch: Path) -> None:
        scratch.write_text("ha")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_whole(target, fails)
    assert target.read_text() == "new" and sorted(target.parent.iterdir()) == [target]


def test_write_whole_keeps_the_suffix_and_sweeps_a_dead_writers_scratch(tmp_path):
    target = tmp_path / "plan[1].png"  # a glob character in the name
    left = tmp_path / f".{target.name}.tmp~{machine()}~{dead_pid()}~abc.png"
    left.write_bytes(b"half a picture")
    seen = []
    write_whole(target, lambda scratch: seen.append(scratch.suffix) or scratch.write_text("x"))
    assert seen == [".png"] and sorted(tmp_path.iterdir()) == [target]


def _fill(folder: Path, files: dict[str, str]) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (folder / name).write_text(text)
    return [folder / name for name in files]


def test_placed_files_replace_the_old_set_and_leave_foreign_files(tmp_path):
    out = tmp_path / "out"
    _fill(out, {"report.md": "old", "separation.png": "old", "notes.txt": "mine"})
    new = _fill(tmp_path / "new", {"report.md": "new", "cells.csv": "new"})
    placed = place_files(new, out, ("report.md", "cells.csv", "separation.png"))
    assert placed == [out / "report.md", out / "cells.csv"]
    assert {path.name: path.read_text() for path in out.iterdir()} == {
        "report.md": "new", "cells.csv": "new", "notes.txt": "mine"}


def test_a_placement_that_fails_leaves_the_folder_as_it_was(tmp_path):
    out = tmp_path / "out"
    _fill(out, {"report.md": "old", "cells.csv": "old"})
    new = _fill(tmp_path / "new", {"report.md": "new"})
    with pytest.raises(FileNotFoundError):
        place_files([*new, tmp_path / "new" / "absent.csv"], out, ("cells.csv",))
    assert {path.name: path.read_text() for path in out.iterdir()} == {
        "report.md": "old", "cells.csv": "old"}
    (out / "table.tex").mkdir()
    with pytest.raises(BenchError, match=r"table.tex: a folder of that name is in the way"):
        place_files(new, out, ("table.tex",))
    assert (out / "report.md").read_text() == "old"


_PLACING_CHILD = """
import os, sys, time
from pathlib import Path
from benchmark import storage
moment = sys.argv[1]
copy, replace = storage.shutil.copyfile, storage.os.replace
def paused(real, wanted):
    def call(*args):
        real(*args)
        if moment == wanted:
            print("paused", flush=True)
            time.sleep(float(sys.argv[2]))
    return call
storage.shutil.copyfile = paused(copy, "staging")
storage.os.replace = paused(replace, "placing")
new = sorted(Path("new").iterdir())
storage.place_files(new, Path("out"), ("a.csv", "b.csv", "c.csv"))
"""


@pytest.mark.parametrize(("moment", "signum", "expected"), [
    ("staging", signal.SIGKILL, "old"),   # killed while copying: the old set, untouched
    ("placing", signal.SIGTERM, "new"),   # SIGTERM between renames: held until all are in
    ("placing", signal.SIGINT, "new"),
])
def test_a_kill_during_placement_leaves_one_whole_set(moment, signum, expected, tmp_path):
    _fill(tmp_path / "out", {"a.csv": "old", "b.csv": "old", "c.csv": "old"})
    _fill(tmp_path / "new", {"a.csv": "new", "b.csv": "new", "c.csv": "new"})
    root = Path(__file__).resolve().parents[1]
    child = subprocess.Popen([sys.executable, "-c", _PLACING_CHILD, moment, "1"],
                             cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                             text=True, env={**os.environ, "PYTHONPATH": str(root)})
    assert child.stdout.readline() == "paused\n"
    child.send_signal(signum)
    assert child.wait(timeout=30) != 0
    out = tmp_path / "out"
    if signum == signal.SIGKILL:  # its scratch stays until the next placement sweeps it
        place_files([], out)
    assert {path.name: path.read_text() for path in out.iterdir()} == dict.fromkeys(
        ("a.csv", "b.csv", "c.csv"), expected)
