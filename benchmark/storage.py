"""Files and folders that appear whole or not at all, whatever kills the process writing them.

Everything the harness caches or creates on disk (dataset folders, checkpoints, a fresh SQLite
store) is written under a scratch name beside its target and renamed into place. A scratch name
says who writes it (``.TARGET.tmp~MACHINE~PID~RANDOM``), so that a writer killed with SIGKILL,
which cannot clean up, is recognised by the next one and its scratch removed. Scratch of another
machine (a shared work folder) or of a live process is left alone.

Also here, shared by every environment's datasets: the manifest file and its checksums (names
confined to the dataset folder), and the hashed train/validation split.
"""

from __future__ import annotations

import contextlib
import fcntl
import glob
import hashlib
import json
import os
import shutil
import tempfile
import zipfile
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from benchmark import limits, schema
from benchmark.claims import machine, process_token
from benchmark.errors import DISK_FULL, BenchError, raised_while
from benchmark.signals import signals_deferred

MANIFEST = "manifest.json"
SPLITS = ("train", "validation")
_SCRATCH_MARK = ".tmp~"


# --- names that become paths ---------------------------------------------------------------------


def confined_name(value: object, what: str) -> str:
    """``value`` as a name that becomes one path component (a suite's, a preset's): letters,
    digits and ``._-``, not starting with a dot, so that it never leaves its folder
    (schema.PlainName says what is allowed)."""
    return schema.plain_name(value, what)


def inside(folder: Path, path: Path, what: str) -> Path:
    """``path`` resolved, refused unless it lies inside ``folder``."""
    resolved, root = Path(path).resolve(), Path(folder).resolve()
    if resolved != root and root not in resolved.parents:
        raise BenchError(f"{what} {path} leaves its folder {root}")
    return resolved


def sqlite_tables(path: Path) -> set[str]:
    """The tables of the SQLite file ``path`` (none when it is absent or empty), read without
    changing a byte; BenchError when it is not an SQLite database."""
    import sqlite3

    path = Path(path)
    schema.refuse_special(path, "SQLite database")
    if not path.is_file() or path.stat().st_size == 0:
        return set()
    try:
        with contextlib.closing(sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True,
                                                timeout=20)) as connection:
            return {row[0] for row in connection.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table'")}
    except sqlite3.DatabaseError as error:
        raise BenchError(f"{path} is not an SQLite database ({error}); name a new file or "
                         "a store made by this tool") from None


# --- scratch names and abandoned writers -------------------------------------------------------
def scratch_prefix(target: Path) -> str:
    """The name prefix of this process's scratch files and folders for ``target``."""
    return f".{Path(target).name}{_SCRATCH_MARK}{machine()}~{os.getpid()}~"


def _abandoned(scratch: Path) -> bool:
    """Whether ``scratch`` (a scratch name) belongs to a process of this machine that is gone."""
    parts = scratch.name.rsplit(_SCRATCH_MARK, 1)[-1].split("~")
    if len(parts) < 3:
        return False
    builder, pid = parts[0], parts[1]
    return builder == machine() and pid.isdigit() and process_token(int(pid)) is None


def remove_abandoned(folder: Path, target_name: str = "*") -> int:
    """Remove the scratch files and folders in ``folder`` (of ``target_name``, or of any target)
    whose writer, on this machine, is gone; returns how many."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    removed = 0
    name = target_name if target_name == "*" else glob.escape(target_name)
    for scratch in folder.glob(f".{name}{_SCRATCH_MARK}*~*~*"):
        if _abandoned(scratch):
            _remove_scratch(scratch)
            removed += 1
    return removed


def _remove_scratch(scratch: Path) -> None:
    """Remove one scratch file or folder (a link is removed, not followed)."""
    if scratch.is_dir() and not scratch.is_symlink():
        shutil.rmtree(scratch, ignore_errors=True)
    else:
        scratch.unlink(missing_ok=True)


def remove_own_scratch(target: Path) -> None:
    """Remove every scratch file and folder of ``target`` that this process made. Called on
    the way out of a failed or interrupted write: a signal handled between the scratch's
    creation and the line that names it leaves a scratch that no variable holds yet."""
    target = Path(target)
    for scratch in target.parent.glob(glob.escape(scratch_prefix(target)) + "*"):
        _remove_scratch(scratch)


def new_scratch_file(target: Path, suffix: str = "") -> Path:
    """A new empty scratch file beside ``target`` (abandoned scratch of it removed first)."""
    target = Path(target)
    remove_abandoned(target.parent, target.name)
    handle, name = tempfile.mkstemp(prefix=scratch_prefix(target), suffix=suffix,
                                    dir=target.parent)
    os.close(handle)
    return Path(name)


@contextlib.contextmanager
def failed_writes_named(path: Path | str) -> Iterator[None]:
    """A full disk's error raised while the block writes ``path`` (a file, or the folder it
    writes in) names it where the writer did not: numpy's savez, json, pandas and MLflow's
    artifact copies raise it without a file name, and torch.save wraps it in a RuntimeError
    of its own ("unexpected pos"). One line then says which disk is full. Only a full disk's
    errors are named (the block may do more than write, and another failure without a name
    is not this path's); an error that names its file keeps that name."""
    try:
        yield
    except OSError as error:
        name_if_unnamed(error, path)
        raise
    except RuntimeError as error:
        cause = raised_while(error, OSError)
        if cause is None or cause.errno not in DISK_FULL:
            raise
        full = type(cause)(cause.errno, cause.strerror, cause.filename or str(path))
        raise full from error


def name_if_unnamed(error: OSError, path: Path | str) -> None:
    """Give a full disk's ``error`` the name ``path`` if it has none (see above)."""
    if error.filename is None and error.errno in DISK_FULL:
        error.filename = str(path)


@contextlib.contextmanager
def scratch_directory(folder: Path | None = None) -> Iterator[Path]:
    """A scratch folder (in ``folder``, by default the system's temporary folder) removed as
    the block ends. Unlike tempfile.TemporaryDirectory, one that a SIGKILL left behind (a
    checkpoint on its way to the store, say) is removed by the next call: its name says whose
    it is."""
    folder = Path(folder or tempfile.gettempdir())
    target = folder / "skill-bench"
    remove_abandoned(folder, target.name)
    path = Path(tempfile.mkdtemp(prefix=scratch_prefix(target), dir=folder))
    try:
        with failed_writes_named(path):
            yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _sync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort: not every file system allows it)."""
    with contextlib.suppress(OSError):
        handle = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(handle)
        finally:
            os.close(handle)


# --- a file created once ------------------------------------------------------------------------
@contextlib.contextmanager
def folder_lock(folder: Path) -> Iterator[None]:
    """An exclusive lock on ``folder`` itself (flock on the directory: no lock file is left
    behind, and the kernel releases it when its holder dies, even by SIGKILL)."""
    handle = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX)
        yield
    finally:
        os.close(handle)


def create_once(path: Path, create: Callable[[Path], None],
                exists: Callable[[Path], bool] | None = None) -> bool:
    """Make ``path`` with ``create(scratch)`` unless it exists: the file is made under a scratch
    name and renamed into place, under a lock on its folder, so that a kill at any moment leaves
    no file or a whole one, and processes that start at once agree on one. ``exists`` says
    whether a file there is already made (default: it is not empty). Returns whether this call
    made it."""
    path = Path(path)
    made = exists or (lambda found: found.is_file() and found.stat().st_size > 0)
    if made(path):
        return False
    with folder_lock(path.parent):
        if made(path):
            return False  # another process made it while this one waited
        _write_through_scratch(path, create)
    return True


def write_whole(path: Path, write: Callable[[Path], None]) -> Path:
    """Write the file ``path`` with ``write(scratch)``: the scratch (beside ``path``, with its
    suffix, so that a writer that reads the format from the name still can) is renamed over
    ``path`` once written. A kill at any moment leaves the old file or the new one, never half
    of one; a SIGKILL's scratch is removed by the next write of ``path``. Its folder is made
    if absent. Every file a command writes where its user said goes through here."""
    path = Path(path)
    with folders_made(path.parent):
        _write_through_scratch(path, write)
    return path


def _write_through_scratch(path: Path, write: Callable[[Path], None]) -> None:
    schema.refuse_special(path, "output file")  # a rename would replace the node
    try:
        scratch = new_scratch_file(path, path.suffix)
        os.chmod(scratch, 0o666 & ~_umask())  # as a plain open() would have made it
        with failed_writes_named(path):
            write(scratch)
        os.replace(scratch, path)
    finally:
        # On a failure the scratch and its journal (companions share the prefix); after
        # the rename, a journal that outlived its database, if any.
        remove_own_scratch(path)
    _sync_folder(path.parent)


def check_placeable(folder: Path, names: tuple[str, ...]) -> None:
    """Refuse, in one line, when a folder stands where one of ``names`` would go in ``folder``
    (a rename cannot replace it, nor an unlink remove it): checked before work starts."""
    for name in names:
        path = Path(folder) / name
        if path.is_dir() and not path.is_symlink():
            raise BenchError(f"cannot write {path}: a folder of that name is in the way")
        schema.refuse_special(path, "output file")


def place_files(files: list[Path], folder: Path, owned: tuple[str, ...] = ()) -> list[Path]:
    """Copy ``files`` into ``folder`` as one set: each is first copied beside its place under
    a scratch name (the same file system, so that a rename moves it), then all are renamed in,
    and the files named in ``owned`` that the new set lacks removed, with SIGINT and SIGTERM
    held back. So the folder holds the old set or the new one, not a mixture; only a SIGKILL
    in the microseconds of the renames could split them. Other files in ``folder`` are left
    alone. Returns the placed paths."""
    with folders_made(folder):
        _place(files, Path(folder), owned)
    return [Path(folder) / Path(path).name for path in files]


def _place(files: list[Path], folder: Path, owned: tuple[str, ...]) -> None:
    names = [Path(path).name for path in files]
    check_placeable(folder, (*names, *owned))
    staging = folder / "bench-files"  # the scratch folder's name: .bench-files.tmp~...
    remove_abandoned(folder, staging.name)
    try:
        scratch = Path(tempfile.mkdtemp(prefix=scratch_prefix(staging), dir=folder))
        for path, name in zip(files, names, strict=True):
            shutil.copyfile(path, scratch / name)
        with signals_deferred():
            for name in sorted(set(owned) - set(names)):
                (folder / name).unlink(missing_ok=True)
            for name in names:
                os.replace(scratch / name, folder / name)
            scratch.rmdir()  # inside the block: a held SIGTERM may end the process at its end
    finally:
        remove_own_scratch(staging)
    _sync_folder(folder)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# --- folders built atomically -------------------------------------------------------------------
@contextlib.contextmanager
def building(folder: Path) -> Iterator[Path]:
    """A scratch folder beside ``folder`` for the block to fill; moved into place as the block
    ends, removed if it raises. Abandoned builds of ``folder`` are removed first."""
    folder = Path(folder)
    with folders_made(folder.parent):
        _check_replaceable(folder)  # before the build, not after it
        remove_abandoned(folder.parent, folder.name)
        try:
            scratch = Path(tempfile.mkdtemp(prefix=scratch_prefix(folder), dir=folder.parent))
            os.chmod(scratch, 0o777 & ~_umask())  # mkdtemp's 0700 would stay the dataset's
            with failed_writes_named(folder):
                yield scratch
            replace_folder(scratch, folder)
        except BaseException:
            remove_own_scratch(folder)
            raise
    _sync_folder(folder.parent)


@contextlib.contextmanager
def folders_made(folder: Path) -> Iterator[Path]:
    """``folder`` made with its missing parents for the block; if the block raises, the
    folders this call's own mkdir made are removed again where they are still empty, so that a
    refused or interrupted write leaves no trace. A folder that another process made, even in
    the same instant, is never counted as this call's; one it made and another process filled
    meanwhile stays. (Another writer that chose an empty folder of ours an instant before the
    removal can still find it gone.)"""
    folder, made = Path(folder), []
    try:
        _make_levels(folder, made)
        yield folder
    except BaseException:
        for path in reversed(made):  # deepest first
            with contextlib.suppress(OSError):
                path.rmdir()
        raise


def _make_levels(folder: Path, made: list[Path]) -> None:
    """Make ``folder`` level by level, top first, adding to ``made`` the levels that this
    call's mkdir made (a FileExistsError: someone else's, or there before)."""
    for path in (*reversed(folder.parents), folder):
        if path.is_dir():
            continue
        try:
            path.mkdir()
            made.append(path)
        except FileExistsError:
            pass  # another process made it meanwhile, or a file is in the way: said below
        except OSError:
            break  # no permission, say: make_folder names it
    make_folder(folder)  # the one-line refusals (a file in the way, no permission)


def make_folder(folder: Path) -> Path:
    """``folder`` and its parents made as needed; one line naming it when that cannot be (a
    file in the way, no permission)."""
    try:
        Path(folder).mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise BenchError(f"cannot make folder {folder}: a file of that name is in the way"
                         ) from None
    except OSError as error:
        raise BenchError(f"cannot make folder {folder}: {error.strerror}") from None
    return Path(folder)


def _check_replaceable(folder: Path) -> None:
    """Nothing is at ``folder``, or an old dataset folder (with its manifest) that a new build
    may replace; anything else (a file, a link, someone's folder) is refused, never deleted."""
    if not folder.exists() and not folder.is_symlink():
        return
    if folder.is_symlink() or not (folder / MANIFEST).is_file():
        raise BenchError(f"{folder} exists and is not a dataset folder; refusing to replace it")


def replace_folder(new: Path, folder: Path) -> None:
    """Move a finished build into place; an old dataset there is moved aside first and removed
    only once the new one is in. Anything else in the way is refused, never deleted."""
    if not folder.exists() and not folder.is_symlink():
        os.rename(new, folder)
        return
    _check_replaceable(folder)
    old = Path(tempfile.mkdtemp(prefix=scratch_prefix(folder), dir=folder.parent))
    os.rename(folder, old / folder.name)
    os.rename(new, folder)
    shutil.rmtree(old, ignore_errors=True)


# --- manifests and checksums --------------------------------------------------------------------
def sha256(path: Path) -> str:
    """The SHA-256 hex digest of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for piece in iter(lambda: handle.read(1 << 20), b""):
            digest.update(piece)
    return digest.hexdigest()


def write_manifest(folder: Path, manifest: Mapping[str, Any]) -> None:
    (Path(folder) / MANIFEST).write_text(json.dumps(manifest, indent=2))


def read_manifest_object(folder: Path, what: str = "dataset") -> dict[str, Any]:
    """The JSON object of ``folder``'s manifest; BenchError when there is none or it is not one."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise BenchError(f"{folder} is not a {what} folder: no {MANIFEST}")
    try:
        manifest = json.loads(schema.read_text(path, f"{path}: manifest"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        reason = getattr(error, "msg", None) or getattr(error, "reason", "")
        raise BenchError(f"{path}: manifest is not valid JSON ({reason})") from None
    except RecursionError:
        raise BenchError(f"{path}: manifest nests deeper than {limits.MAX_NESTING_DEPTH} levels "
                         "(limit MAX_NESTING_DEPTH)") from None
    schema.check_nesting(manifest, f"{path}: manifest")
    schema.validated(schema.Manifest, manifest, f"{path}: manifest")
    return manifest


def check_archive_size(path: Path, rows: int, extra_bytes: int = 0) -> None:
    """Refuse the .npz ``path`` when its members declare more bytes uncompressed than ``rows``
    stated samples may take (limits.MAX_DATASET_BYTES_PER_SAMPLE each) plus ``extra_bytes``:
    read from the zip directory, before any member is decompressed. (A member that inflates
    past its declared size fails zipfile's own check.)"""
    try:
        with zipfile.ZipFile(path) as archive:
            declared = sum(info.file_size for info in archive.infolist())
    except (OSError, zipfile.BadZipFile) as error:
        raise BenchError(f"{path} is not a readable archive ({error})") from None
    # One row more: the arrays' headers, and an archive whose rows are 0.
    bound = (rows + 1) * limits.MAX_DATASET_BYTES_PER_SAMPLE + extra_bytes
    if declared > bound:
        raise BenchError(f"{path} declares {declared} bytes uncompressed; allowed: at most "
                         f"{bound} for the {rows} samples its manifest states (limit "
                         "MAX_DATASET_BYTES_PER_SAMPLE)")


def check_files(folder: Path, files: Any, names: tuple[str, ...], verify: bool = True) -> None:
    """The manifest's ``files`` table names exactly ``names`` (plain names inside ``folder``,
    never a path that leaves it) and, with ``verify``, each file's checksum matches. The error
    says which file differs, never what its checksum is."""
    folder = Path(folder)
    path = folder / MANIFEST  # schema.Manifest made ``files`` a table of names -> sha256
    unexpected = sorted(set(files) - set(names))
    if unexpected:
        raise BenchError(f"{path}: unexpected file entry {unexpected[0][:80]!r}; allowed: "
                         f"{', '.join(names)}")
    missing = [name for name in names if name not in files]
    if missing:
        raise BenchError(f"{path}: no checksum for {missing[0]}")
    if not verify:
        return
    root = folder.resolve()
    for name in names:
        file = folder / name
        if file.is_symlink() or file.resolve().parent != root or not file.is_file():
            raise BenchError(f"{folder}: {name} is missing (or not a plain file in the folder)")
        if sha256(file) != files[name]:
            raise BenchError(f"{folder}: checksum of {name} does not match the manifest")


# --- splits -------------------------------------------------------------------------------------
def hashed_split(num_samples: int, seed: int, fraction: float) -> np.ndarray:
    """True for validation samples: decided by a hash of (seed, sample index), so a sample's
    split never depends on how many samples were asked for."""
    keys = np.arange(num_samples, dtype=np.uint64)
    # The scalar product wraps modulo 2**64 by design; Python ints wrap it without numpy's
    # overflow warning (the array operations below wrap silently).
    mixed = (keys + np.uint64(seed * 0x9E3779B97F4A7C15 % 2**64)) * np.uint64(
        0xBF58476D1CE4E5B9)
    mixed ^= mixed >> np.uint64(31)
    return (mixed % np.uint64(1_000_000)) < int(fraction * 1_000_000)


def split_indices(validation: np.ndarray, split: str) -> np.ndarray:
    """The sample indices of ``split`` ('train' or 'validation') of a validation mask."""
    if split == "train":
        return np.nonzero(~validation)[0]
    if split == "validation":
        return np.nonzero(validation)[0]
    raise BenchError(f"unknown split {split!r}; allowed: {', '.join(SPLITS)}")
