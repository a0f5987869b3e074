"""A corpus of bad inputs: command lines, suite files, dataset folders, checkpoints, map files
and storage URLs. Each is one `error:` line on stderr, a non-zero exit, no traceback, and leaves
the tracking store and the output folder exactly as they were (every file's size and checksum,
every run).

Also what keeps the harness safe by default: checkpoints load with
``torch.load(weights_only=True)``, data files without pickle, no config value is evaluated, and
servers listen on 127.0.0.1. The pickled payloads here would create a marker folder if anything
unpickled them; the tests check that it never appears.

(test_cli.py holds the first bad-input cases of `bench run` and `bench data`; this corpus adds
to them rather than repeating them.)
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from benchmark import cli, limits
from benchmark.agents import get_agent, make_config, save_checkpoint
from benchmark.data.batches import observation_shape
from benchmark.data.dataset import CraftDataset
from benchmark.runner import Unit
from benchmark.suites import load_preset, load_suite

pytestmark = pytest.mark.usefixtures("isolated_mlflow", "torch_one_thread")

REPO_ROOT = Path(__file__).resolve().parents[1]
SUITE = 'name = "mine"\nagents = ["cpv-full"]\nprotocols = ["1,1"]\nseeds = [0]\n'
MARKER = "unpickled-marker"
MAX_ERROR_LINE = 2000  # characters: what one refusal may take, whatever the value refused


@dataclass
class Place:
    """A test's folder: the store, the work folder (with the smoke dataset) and inputs."""

    root: Path
    uri: str
    work: Path
    dataset: Path

    def write(self, name: str, text: str | bytes) -> Path:
        path = self.root / "inputs" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text)
        return path

    def run(self, *extra: str, suite: str = "sota") -> list[str]:
        return ["run", "--suite", suite, "--preset", "smoke", "--agents", "cpv-full",
                "--seeds", "0", "--tracking-uri", self.uri, "--work-dir", str(self.work),
                "--no-progress", *extra]


class Evil:
    """Unpickling this makes the marker folder: proof that nothing unpickled it."""

    def __init__(self, folder: Path) -> None:
        self.folder = str(folder / MARKER)

    def __reduce__(self):
        return os.mkdir, (self.folder,)


def snapshot(root: Path, uri: str) -> tuple[dict[str, tuple[int, str]], list[tuple]]:
    """Every file under ``root`` (size, sha256) and every run of the store (id, status)."""
    files = {}
    for path in sorted(root.rglob("*")):
        if path.is_file():
            files[str(path.relative_to(root))] = (path.stat().st_size,
                                                  hashlib.sha256(path.read_bytes()).hexdigest())
    client = MlflowClient(tracking_uri=uri)
    experiments = [e.experiment_id for e in client.search_experiments()]
    runs = client.search_runs(experiments) if experiments else []
    return files, sorted((run.info.run_id, run.info.status) for run in runs)


# --- builders of bad inputs: each returns the command line ------------------------------------
def unit_checkpoint(place: Place) -> Path:
    """Where the cpv-full / seed 0 smoke unit of sota keeps its checkpoint."""
    suite, preset = load_suite("sota"), load_preset("smoke")
    dataset = CraftDataset.load(place.dataset)
    unit = Unit("cpv-full", 0, vars(make_config("cpv-full")))
    return place.work / "checkpoints" / f"{unit.key(suite, preset, dataset.config.digest())}.pt"


def pickled_checkpoint(place: Place) -> list[str]:
    path = unit_checkpoint(place)
    path.parent.mkdir(parents=True)
    torch.save({"agent": "cpv-full", "payload": Evil(place.root)}, path)
    return place.run()


def garbage_checkpoint(place: Place) -> list[str]:
    path = unit_checkpoint(place)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"PK\x03\x04 not a torch file")
    return place.run()


def foreign_checkpoint(place: Place) -> list[str]:
    path = unit_checkpoint(place)
    agent = get_agent("cpv-naive")(make_config("cpv-naive"), observation_shape("symbolic"),
                                   "cpu", 0)
    save_checkpoint(agent, path, extra={"step": 5})
    return place.run()


def checkpoint_of_another_config(place: Place) -> list[str]:
    path = unit_checkpoint(place)
    agent = get_agent("cpv-full")(make_config("cpv-full", {"learning_rate": 0.5}),
                                  observation_shape("symbolic"), "cpu", 0)
    save_checkpoint(agent, path, extra={"step": 5})
    return place.run()


def rewrite_dataset(place: Place, change: Callable[[dict], None]) -> None:
    """Change train.npz of the work folder's dataset and make the manifest match it again, so
    that only the content, not a checksum, is wrong."""
    path = place.dataset_in_work / "train.npz"
    with np.load(path, allow_pickle=False) as archive:
        arrays = dict(archive)
    change(arrays)
    np.savez(path, **arrays)
    manifest_path = place.dataset_in_work / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["files"]["train.npz"] = hashlib.sha256(path.read_bytes()).hexdigest()
    manifest_path.write_text(json.dumps(manifest))


def object_array_dataset(place: Place) -> list[str]:
    def add_pickle(arrays: dict) -> None:
        payload = np.empty(1, dtype=object)
        payload[0] = Evil(place.root)
        arrays["current/actions"] = payload

    rewrite_dataset(place, add_pickle)
    return place.run()


def dataset_missing_array(place: Place) -> list[str]:
    rewrite_dataset(place, lambda arrays: arrays.pop("reference/skills"))
    return place.run()


def dataset_wrong_counts(place: Place) -> list[str]:
    def cut(arrays: dict) -> None:
        arrays["validation"] = arrays["validation"][:10]

    rewrite_dataset(place, cut)
    return place.run()


def info_of(folder_change: Callable[[Path], None]) -> Callable[[Place], list[str]]:
    def build(place: Place) -> list[str]:
        folder = place.root / "inputs" / "dataset"
        shutil.copytree(place.dataset, folder)
        folder_change(folder)
        return ["data", "info", str(folder)]

    return build


def _manifest_edit(edit: Callable[[dict], None]) -> Callable[[Path], None]:
    def change(folder: Path) -> None:
        manifest = json.loads((folder / "manifest.json").read_text())
        edit(manifest)
        (folder / "manifest.json").write_text(json.dumps(manifest))

    return change


def _truncate(folder: Path) -> None:
    data = (folder / "train.npz").read_bytes()
    (folder / "train.npz").write_bytes(data[: len(data) // 2])


def _inflating_references(folder: Path) -> None:
    """test_references.npz with one more member of 96 MiB of zeros (96 KiB compressed), and a
    manifest whose checksum matches: it declares more than its stated references may take."""
    path = folder / "test_references.npz"
    with (zipfile.ZipFile(path, "a", compression=zipfile.ZIP_DEFLATED) as archive,
          archive.open("bomb.npy", "w", force_zip64=True) as member):
        for _ in range(96):  # the smoke dataset's 62 references may take 63 MiB
            member.write(bytes(1024 * 1024))
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["files"]["test_references.npz"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))


def _not_json(folder: Path) -> None:
    (folder / "manifest.json").write_text("{ not json")


def _config_hash(manifest: dict) -> None:
    manifest["config"]["seed"] = 99  # the content no longer matches the hash that names it


def suite_file(text: str | bytes, *extra: str) -> Callable[[Place], list[str]]:
    def build(place: Place) -> list[str]:
        path = place.write("suite.toml", text)
        return place.run(*extra, suite=str(path))

    return build


def map_import(yaml_text: str | None, image: bytes | None = None,
               image_size: int | None = None) -> Callable[[Place], list]:
    """``bench maps import`` of a map.yaml beside map.pgm; ``image_size`` extends the image with
    a sparse tail (a file that large without writing it)."""
    def build(place: Place) -> list[str]:
        if image is not None:
            written = place.write("map.pgm", image)
            if image_size is not None:
                os.truncate(written, image_size)
        path = place.write("map.yaml", yaml_text) if yaml_text is not None else (
            place.root / "inputs" / "absent.yaml")
        return ["maps", "import", str(path), "--map-set", str(place.work / "maps")]

    return build


def study(place: Place, storage: str) -> list[str]:
    return ["study", "partition-ratio", "--preset", "smoke", "--storage", storage,
            "--tracking-uri", place.uri, "--work-dir", str(place.work), "--n-trials", "1",
            "--no-progress"]


def command_of(*args: str) -> Callable[[Place], list[str]]:
    """A whole command line, as given (no store or work folder of the place)."""
    return lambda place: list(args)


def command(*args: str) -> Callable[[Place], list[str]]:
    return lambda place: place.run(*args)


CODE = "__import__('os').mkdir('" + MARKER + "')"
MAP_YAML = "image: map.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\n"
PGM = b"P5\n4 4\n255\n" + bytes(range(0, 256, 16))

CASES: dict[str, tuple[Callable[[Place], list[str]], tuple[str, ...]]] = {
    # command line
    "workers-zero": (command("--workers", "0"), ("--workers", "0")),
    "workers-not-a-number": (command("--workers", "two"), ("'two'",)),
    "negative-seed": (command("--seeds=-1"), ("-1",)),
    "one-unknown-agent-of-two": (command("--agents", "cpv-full,cpv-huge"), ("'cpv-huge'",)),
    "device-index-without-gpu": (command("--device", "cuda:x"), ("'cuda:x'",)),
    # suite files
    "suite-seeds-not-a-list": (suite_file(SUITE.replace("[0]", "3")), ("seeds",)),
    "suite-no-agents": (suite_file(SUITE.replace('["cpv-full"]', "[]")), ("agents",)),
    "suite-unknown-environment": (suite_file(SUITE + 'environment = "mars"\n'), ("'mars'",)),
    "suite-unknown-config-field": (
        suite_file(SUITE + "[agent_config.cpv-full]\ncolour = 1\n"), ("'colour'",)),
    "suite-code-as-a-number": (
        suite_file(SUITE + f"[agent_config.cpv-full]\nlearning_rate = \"{CODE}\"\n"),
        ("learning_rate",)),
    "suite-not-utf8": (suite_file(b"name = \"\xff\xfe\"\n"), ("suite.toml",)),
    "suite-own-preset-zero-steps": (
        suite_file(SUITE + 'preset = "tiny"\n[presets.tiny]\nobservation = "symbolic"\n'
                   "[presets.tiny.train]\nsteps = 0\n", "--preset", "tiny"), ("steps",)),
    "suite-own-preset-unknown-lr-schedule": (
        suite_file(SUITE + 'preset = "tiny"\n[presets.tiny]\nobservation = "symbolic"\n'
                   "[presets.tiny.train]\nlr_schedule = \"warp\"\n", "--preset", "tiny"),
        ("'warp'", "cosine")),
    "suite-own-preset-unknown-precision": (
        suite_file(SUITE + 'preset = "tiny"\n[presets.tiny]\nobservation = "symbolic"\n'
                   "[presets.tiny.train]\nprecision = \"float16\"\n", "--preset", "tiny"),
        ("'float16'", "bfloat16")),
    # dataset folders
    "dataset-with-pickled-objects": (object_array_dataset, ("allow_pickle=False",)),
    "dataset-missing-array": (dataset_missing_array, ("reference/skills",)),
    "dataset-wrong-counts": (dataset_wrong_counts, ("samples = 256",)),
    "info-truncated-archive": (info_of(_truncate), ("train.npz",)),
    "info-manifest-not-json": (info_of(_not_json), ("manifest",)),
    "info-config-hash-mismatch": (info_of(_manifest_edit(_config_hash)), ("config_hash",)),
    "info-future-format": (info_of(_manifest_edit(lambda m: m.update(format_version=99))),
                           ("format_version",)),
    # checkpoints
    "checkpoint-with-pickled-object": (pickled_checkpoint, ("checkpoint", "weights")),
    "checkpoint-garbage": (garbage_checkpoint, ("checkpoint",)),
    "checkpoint-of-another-agent": (foreign_checkpoint, ("'cpv-naive'",)),
    "checkpoint-of-another-config": (checkpoint_of_another_config, ("learning_rate",)),
    # storage URLs
    "tracking-postgres-refused": (command("--tracking-uri", "postgresql://x@127.0.0.1:9/none"),
                                  ("postgresql://",)),
    "tracking-sqlite-in-memory": (command("--tracking-uri", "sqlite:///:memory:"),
                                  ("an in-memory store keeps nothing",)),
    "tracking-sqlite-folder": (lambda place: place.run("--tracking-uri",
                                                       f"sqlite:///{place.work}"),
                               ("sqlite:///",)),
    "tracking-mysql-without-driver-or-server": (
        command("--tracking-uri", "mysql://x@127.0.0.1:9/none"), ("mysql://",)),
    "tracking-server-down": (command("--tracking-uri", "http://127.0.0.1:9"),
                             ("http://127.0.0.1:9", "refused")),
    "tracking-password-not-shown": (
        command("--tracking-uri", "postgresql+psycopg://x:hunter2@127.0.0.1:9/none"),
        ("x:***@",)),
    "study-journal-is-a-folder": (lambda place: study(place, str(place.work)), ("journal",)),
    "study-postgres-refused": (lambda place: study(place, "postgresql+psycopg://x@127.0.0.1:9/n"),
                               ("postgresql",)),
    # map files
    "map-missing": (map_import(None), ("absent.yaml",)),
    "map-python-tag": (map_import("!!python/object/apply:os.mkdir ['" + MARKER + "']\n"),
                       ("map.yaml",)),
    "map-negative-resolution": (map_import(MAP_YAML.replace("0.05", "-1"), PGM),
                                ("resolution",)),
    "map-image-not-an-image": (map_import(MAP_YAML, b"\x00\x01 garbage"), ("map.pgm",)),
    "map-image-bad-pgm-header": (map_import(MAP_YAML, b"P5 garbage"), ("map.pgm",)),
}


# --- more builders: paths, manifests, stores, suites -----------------------------------------
def with_uri(uri_of: Callable[[Place], str], build: Callable[[Place], list[str]] | None = None
             ) -> Callable[[Place], list[str]]:
    """``build`` (default: a plain run) with --tracking-uri replaced by ``uri_of(place)``."""
    def make(place: Place) -> list[str]:
        args = (build or command())(place)
        uri = uri_of(place)
        index = args.index("--tracking-uri") if "--tracking-uri" in args else None
        if index is None:
            return [*args, "--tracking-uri", uri]
        return [*args[:index + 1], uri, *args[index + 2:]]

    return make


def fresh_store(place: Place) -> str:
    """A store that does not exist yet: a refusal must not create it."""
    return f"sqlite:///{place.root / 'fresh' / 'mlflow.db'}"


def _fresh_folder(build: Callable[[Place], list[str]]) -> Callable[[Place], list[str]]:
    def make(place: Place) -> list[str]:
        (place.root / "fresh").mkdir(exist_ok=True)
        return with_uri(fresh_store, build)(place)

    return make


def file_store(content: bytes) -> Callable[[Place], str]:
    def uri(place: Place) -> str:
        return f"sqlite:///{place.write('store.db', content)}"

    return uri


def foreign_database(place: Place, name: str = "shop.db") -> Path:
    import sqlite3

    path = place.root / "inputs" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.closing(sqlite3.connect(path)) as connection:
        connection.execute("CREATE TABLE customers (id INTEGER PRIMARY KEY, name TEXT)")
        connection.execute("INSERT INTO customers (name) VALUES ('Ada')")
        connection.commit()
    return path


def read_only_store(place: Place) -> str:
    path = Path(place.uri[len("sqlite:///"):])
    path.chmod(0o444)
    return place.uri


def read_only_folder(place: Place) -> str:
    folder = place.root / "locked"
    folder.mkdir()
    folder.chmod(0o555)
    return f"sqlite:///{folder / 'mlflow.db'}"


def journal(content: bytes) -> Callable[[Place], list[str]]:
    return lambda place: study(place, str(place.write("journal.log", content)))


def study_sqlite(path_of: Callable[[Place], Path]) -> Callable[[Place], list[str]]:
    return lambda place: study(place, f"sqlite:///{path_of(place)}")


def _files_entry(name: str) -> Callable[[dict], None]:
    return lambda manifest: manifest["files"].update({name: "0" * 64})


def _replace_manifest(text: str | bytes) -> Callable[[Path], None]:
    def change(folder: Path) -> None:
        path = folder / "manifest.json"
        path.write_bytes(text if isinstance(text, bytes) else text.encode())

    return change


def _symlinked_data_file(folder: Path) -> None:
    """train.npz moved outside the folder and linked back: the checksum still matches."""
    outside = folder.parent / "elsewhere.npz"
    (folder / "train.npz").rename(outside)
    (folder / "train.npz").symlink_to(outside)


def _data_file_is_a_folder(folder: Path) -> None:
    (folder / "test_references.npz").unlink()
    (folder / "test_references.npz").mkdir()


def checkpoint_bytes(cut: Callable[[bytes], bytes] | None) -> Callable[[Place], list[str]]:
    def build(place: Place) -> list[str]:
        path = unit_checkpoint(place)
        agent = get_agent("cpv-full")(make_config("cpv-full"), observation_shape("symbolic"),
                                      "cpu", 0)
        save_checkpoint(agent, path, extra={"step": 5})
        if cut is None:
            path.unlink()
            path.mkdir()
        else:
            path.write_bytes(cut(path.read_bytes()))
        return place.run()

    return build


def fresh_work(change: Callable[[Path, Place], None]) -> Callable[[Place], list[str]]:
    """A run in a new work folder (no dataset yet) that ``change`` prepared."""
    def build(place: Place) -> list[str]:
        work = place.root / "fresh-work"
        work.mkdir()
        change(work, place)
        return _with_option(place.run(), "--work-dir", str(work))

    return build


def _dangling_dataset_link(work: Path, place: Place) -> None:
    """Where the smoke dataset would be built: a link to nowhere."""
    (work / "data").mkdir()
    (work / "data" / place.dataset.name).symlink_to(work / "gone")


def _dangling_data_link(work: Path, place: Place) -> None:
    (work / "data").symlink_to(work / "gone")


def _with_option(args: list[str], option: str, value: str) -> list[str]:
    index = args.index(option)
    return [*args[:index + 1], value, *args[index + 2:]]


def checkpoint_step(step: object) -> Callable[[Place], list[str]]:
    """The unit's own checkpoint, with a stored step it could not have written."""
    def build(place: Place) -> list[str]:
        agent = get_agent("cpv-full")(make_config("cpv-full"), observation_shape("symbolic"),
                                      "cpu", 0)
        save_checkpoint(agent, unit_checkpoint(place), extra={"step": step})
        return place.run()

    return build


def checkpoint_state(change: Callable[[dict], None]) -> Callable[[Place], list[str]]:
    """The unit's own checkpoint, its state changed by ``change`` (a hostile structure), for
    `bench run` to resume from."""
    def build(place: Place) -> list[str]:
        agent = get_agent("cpv-full")(make_config("cpv-full"), observation_shape("symbolic"),
                                      "cpu", 0)
        state = {**agent.state_dict(), "extra": {"step": 5}}
        change(state)
        path = unit_checkpoint(place)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(state, path)
        return place.run()

    return build


def _nan_weights(state: dict) -> None:
    state["model"] = {key: torch.full_like(value, float("nan")) if value.is_floating_point()
                      else value for key, value in state["model"].items()}


def suite_preset(table: str, *extra: str) -> Callable[[Place], list[str]]:
    """A suite file with its own preset ``tiny`` (``table``: the lines of [presets.tiny])."""
    text = SUITE + 'preset = "tiny"\n[presets.tiny]\n' + table
    return suite_file(text, "--preset", "tiny", *extra)


TINY = 'observation = "symbolic"\n'
DATASET = "[presets.tiny.dataset]\n"
TRAIN = "[presets.tiny.train]\n"
CHECKSUM = "0" * 64

MORE_CASES: dict[str, tuple[Callable[[Place], list[str]], tuple[str, ...]]] = {
    # paths confined: suite names, preset names, manifest entries, data files
    "suite-name-climbs-out": (suite_file(SUITE.replace('"mine"', '"../../../x"')),
                              ("name", "'../../../x'")),
    "suite-name-absolute": (suite_file(SUITE.replace('"mine"', '"/tmp/x"')), ("name",)),
    "suite-name-with-a-slash": (suite_file(SUITE.replace('"mine"', '"a/b"')), ("name",)),
    "suite-name-hidden": (suite_file(SUITE.replace('"mine"', '".."')), ("name",)),
    "suite-name-not-a-string": (suite_file(SUITE.replace('"mine"', "3")), ("name",)),
    "suite-own-preset-name-climbs-out": (
        suite_file(SUITE + '[presets."../p"]\n' + TINY, "--preset", "../p"), ("preset",)),
    "info-manifest-entry-climbs-out": (info_of(_manifest_edit(_files_entry(
        "../../../../etc/passwd"))), ("unexpected file entry",)),
    "info-manifest-entry-absolute": (info_of(_manifest_edit(_files_entry("/etc/passwd"))),
                                     ("unexpected file entry",)),
    "info-data-file-is-a-symlink": (info_of(_symlinked_data_file), ("train.npz",)),
    "info-data-file-is-a-folder": (info_of(_data_file_is_a_folder), ("test_references.npz",)),
    # dataset manifests of the wrong shape
    "info-manifest-a-list": (info_of(_replace_manifest("[1, 2]")), ("JSON object",)),
    "info-manifest-a-number": (info_of(_replace_manifest("42")), ("JSON object",)),
    "info-manifest-empty": (info_of(_replace_manifest("")), ("manifest",)),
    "info-manifest-deeply-nested": (info_of(_replace_manifest("[" * 100_000)), ("manifest",)),
    "info-manifest-not-utf8": (info_of(_replace_manifest(b"\xff\xfe{}")), ("manifest",)),
    "info-manifest-files-not-a-table": (
        info_of(_manifest_edit(lambda m: m.update(files="x"))), ("files",)),
    "info-manifest-config-not-a-table": (
        info_of(_manifest_edit(lambda m: m.update(config=[1]))), ("config",)),
    "info-manifest-checksum-missing": (
        info_of(_manifest_edit(lambda m: m["files"].pop("train.npz"))), ("train.npz",)),
    "info-no-manifest": (info_of(lambda folder: (folder / "manifest.json").unlink()),
                         ("manifest.json",)),
    "info-data-file-missing": (info_of(lambda folder: (folder / "train.npz").unlink()),
                               ("train.npz",)),
    "info-archive-declares-too-much": (info_of(_inflating_references),
                                       ("test_references.npz declares", "bytes uncompressed",
                                        "MAX_DATASET_BYTES_PER_SAMPLE")),
    "info-not-a-folder": (lambda place: ["data", "info", str(place.write("x.txt", "x"))],
                          ("x.txt",)),
    # stores: a refusal creates none; foreign, broken and read-only stores are refused untouched
    "tracking-fresh-store-unknown-agent": (
        _fresh_folder(command("--agents", "cpv-huge")), ("'cpv-huge'",)),
    "tracking-fresh-store-garbage-checkpoint": (_fresh_folder(garbage_checkpoint),
                                                ("checkpoint",)),
    "tracking-fresh-store-dataset-wrong-counts": (_fresh_folder(dataset_wrong_counts),
                                                  ("samples = 256",)),
    "tracking-fresh-store-pickled-checkpoint": (_fresh_folder(pickled_checkpoint),
                                                ("weights",)),
    "tracking-not-a-database": (with_uri(file_store(b"hello, this is text\n" * 100)),
                                ("not an SQLite database",)),
    "tracking-another-applications-database": (
        with_uri(lambda place: f"sqlite:///{foreign_database(place)}"),
        ("another application's", "customers")),
    "tracking-read-only-file": (with_uri(read_only_store), ("read-only",)),
    "tracking-read-only-folder": (with_uri(read_only_folder), ("read-only",)),
    "tracking-unknown-scheme": (command("--tracking-uri", "ftp://example.org/x"), ("'ftp",)),
    "tracking-file-store": (command("--tracking-uri", "./mlruns"), ("mlruns",)),
    "tracking-sqlite-folder-missing": (
        with_uri(lambda place: f"sqlite:///{place.root / 'absent' / 'mlflow.db'}"),
        ("does not exist",)),
    "tracking-sqlite-no-path": (command("--tracking-uri", "sqlite://"), ("sqlite://",)),
    "study-journal-garbage": (journal(b"garbage\n"), ("journal", "line 1")),
    "study-journal-json-not-a-record": (journal(b"[1, 2]\n"), ("journal",)),
    "study-journal-garbage-after-a-record": (journal(b'{"op_code": 0}\nnot json\n'),
                                             ("line 2",)),
    "study-sqlite-not-a-database": (
        study_sqlite(lambda place: place.write("optuna.db", b"not a database" * 100)),
        ("not an SQLite database",)),
    "study-sqlite-another-applications-database": (
        study_sqlite(lambda place: foreign_database(place, "optuna.db")),
        ("another application's",)),
    "study-unknown-scheme": (lambda place: study(place, "ftp://example.org/x"), ("'ftp'",)),
    # checkpoints
    "checkpoint-empty-file": (checkpoint_bytes(lambda data: b""), ("checkpoint",)),
    "checkpoint-truncated": (checkpoint_bytes(lambda data: data[: len(data) // 2]),
                             ("checkpoint",)),
    "checkpoint-is-a-folder": (checkpoint_bytes(None), ("checkpoint",)),
    "checkpoint-step-negative": (checkpoint_step(-3), ("extra.step = -3", "MAX_TRAIN_STEPS")),
    "checkpoint-step-not-a-number": (checkpoint_step("ten"), ("extra.step = 'ten'",)),
    "checkpoint-step-beyond-the-preset": (checkpoint_step(10**6), (
        "extra.step = 1000000", "0..20, the preset's steps")),
    "checkpoint-config-not-a-table": (checkpoint_state(lambda state: state.update(config=3)),
                                      ("config is a int, not a checkpoint's config",)),
    "checkpoint-model-not-a-table": (checkpoint_state(lambda state: state.update(model=3)),
                                     ("model is a int",)),
    "checkpoint-model-not-tensors": (
        checkpoint_state(lambda state: state.update(model={"w": [1.0]})),
        ("model holds values that are not tensors",)),
    "checkpoint-optimizer-a-list": (checkpoint_state(lambda state: state.update(optimizer=[1])),
                                    ("optimizer is a list",)),
    "checkpoint-optimizer-state-garbled": (
        checkpoint_state(lambda state: state["optimizer"].update(param_groups=[1])),
        ("checkpoint weights do not fit cpv-full",)),
    "checkpoint-weights-nan": (checkpoint_state(_nan_weights), ("NaN or infinite values",)),
    "checkpoint-observation-shape-huge": (
        checkpoint_state(lambda state: state.update(observation_shape=[3, 20000, 20000])),
        ("observation_shape [3, 20000, 20000]", "MAX_GRID_CELLS")),
    "checkpoint-observation-shape-not-sizes": (
        checkpoint_state(lambda state: state.update(observation_shape=["a", 1, 1])),
        ("observation_shape ['a', 1, 1]",)),
    # suite files
    "suite-malformed-toml": (suite_file("name = \n"), ("suite.toml",)),
    "suite-unknown-key": (suite_file(SUITE + "colour = 1\n"), ("'colour'",)),
    "suite-agents-missing": (suite_file(SUITE.replace('agents = ["cpv-full"]\n', "")),
                             ("agents",)),
    "suite-protocols-empty": (suite_file(SUITE.replace('["1,1"]', "[]")), ("protocols",)),
    "suite-protocol-unknown": (suite_file(SUITE.replace('["1,1"]', '["9,9"]')), ("9,9",)),
    "suite-seed-negative": (suite_file(SUITE.replace("[0]", "[-1]")), ("seeds",)),
    "suite-seed-a-boolean": (suite_file(SUITE.replace("[0]", "[true]")), ("seeds",)),
    "suite-observation-unknown": (suite_file(SUITE + 'observation = "smell"\n'), ("'smell'",)),
    "suite-agent-config-not-a-table": (suite_file(SUITE + "agent_config = 3\n"),
                                       ("agent_config",)),
    "suite-presets-entry-not-a-table": (suite_file(SUITE + "[presets]\ntiny = 3\n"),
                                        ("presets.tiny",)),
    "suite-reference-results-not-tables": (suite_file(SUITE + "reference_results = [1]\n"),
                                           ("reference_results",)),
    "suite-file-missing": (lambda place: place.run(suite=str(place.root / "absent.toml")),
                           ("absent.toml",)),
    "suite-builtin-unknown": (lambda place: place.run(suite="nosuch"), ("'nosuch'",)),
    "suite-own-preset-unknown-key": (suite_preset(TINY + "colour = 1\n"), ("'colour'",)),
    "suite-own-preset-observation-missing": (suite_preset('device = "cpu"\n'),
                                             ("observation",)),
    "suite-own-preset-imitation-samples-zero": (suite_preset(TINY + "imitation_samples = 0\n"),
                                                ("imitation_samples",)),
    "suite-own-preset-dataset-not-a-table": (suite_preset(TINY + "dataset = 3\n"),
                                             ("dataset",)),
    "suite-own-preset-device-not-a-string": (suite_preset(TINY + "device = 3\n"), ("device",)),
    "suite-own-preset-unknown": (suite_preset(TINY, "--preset", "huge"), ("'huge'",)),
    # preset [train] values: known keys, each of its field's type
    "train-unknown-setting": (suite_preset(TINY + TRAIN + "colour = 1\n"),
                              ("presets.tiny.train: unknown key 'colour'",)),
    "train-steps-a-string": (suite_preset(TINY + TRAIN + 'steps = "2000"\n'),
                             ("train.steps = '2000'", "an integer", "MAX_TRAIN_STEPS")),
    "train-steps-a-fraction": (suite_preset(TINY + TRAIN + "steps = 20.5\n"),
                               ("train.steps = 20.5", "an integer")),
    "train-batch-size-a-table": (suite_preset(TINY + TRAIN + "batch_size = { a = 1 }\n"),
                                 ("train.batch_size = {'a': 1}", "MAX_BATCH_SIZE")),
    "train-lr-schedule-a-number": (suite_preset(TINY + TRAIN + "lr_schedule = 3\n"),
                                   ("train.lr_schedule = 3", "'cosine'")),
    "train-warmup-as-long-as-training": (
        suite_preset(TINY + TRAIN + "steps = 40\nwarmup_steps = 40\n"),
        ("warmup_steps 40 must be below steps 40",)),
    "train-warmup-a-fraction": (suite_preset(TINY + TRAIN + "warmup_steps = 0.1\n"),
                                ("train.warmup_steps = 0.1", "an integer")),
    "train-checkpoint-every-a-boolean": (suite_preset(TINY + TRAIN + "checkpoint_every = true\n"),
                                         ("train.checkpoint_every = True", "an integer")),
    # preset [dataset] values: types, ranges and the limits of benchmark/limits.py
    "dataset-unknown-setting": (suite_preset(TINY + DATASET + "colour = 1\n"),
                                ("presets.tiny.dataset: unknown key 'colour'",)),
    "dataset-samples-a-string": (suite_preset(TINY + DATASET + 'num_samples = "2000"\n'),
                                 ("num_samples", "'2000'")),
    "dataset-samples-a-fraction": (suite_preset(TINY + DATASET + "num_samples = 20.5\n"),
                                   ("num_samples", "20.5")),
    "dataset-samples-beyond-the-limit": (
        suite_preset(TINY + DATASET + "num_samples = 1_000_000_000_000\n"),
        ("num_samples", "10000000")),
    "dataset-samples-a-table": (suite_preset(TINY + DATASET + "num_samples = { a = 1 }\n"),
                                ("num_samples",)),
    "dataset-validation-fraction-infinite": (
        suite_preset(TINY + DATASET + "validation_fraction = inf\n"), ("validation_fraction",)),
    "dataset-validation-fraction-nan": (
        suite_preset(TINY + DATASET + "validation_fraction = nan\n"), ("validation_fraction",)),
    "dataset-seed-negative": (suite_preset(TINY + DATASET + "seed = -1\n"), ("seed", "-1")),
    "dataset-test-references-beyond-the-limit": (
        suite_preset(TINY + DATASET + "test_references_per_skill = 100_000_000\n"),
        ("test_references_per_skill", "10000")),
    "dataset-test-lengths-not-a-list": (suite_preset(TINY + DATASET + 'test_lengths = "x"\n'),
                                        ("test_lengths",)),
    "dataset-test-length-a-string": (suite_preset(TINY + DATASET + 'test_lengths = ["1"]\n'),
                                     ("test_lengths[0] = '1'",)),
    "dataset-expert-style-a-list": (suite_preset(TINY + DATASET + "expert_style = [1]\n"),
                                    ("expert_style = [1]", "'clean'")),
    # command line
    "command-unknown-option": (command("--colour", "red"), ("--colour",)),
    "command-seeds-not-numbers": (command("--seeds", "a,b"), ("seed = 'a'", "an integer")),
    "command-device-unknown": (command("--device", "tpu"), ("'tpu'",)),
    "command-observation-unknown": (command("--observation", "smell"), ("'smell'",)),
    "command-preset-unknown": (command("--preset", "huge"), ("'huge'",)),
    "command-workers-negative": (command("--workers", "-1"), ("-1",)),
    "command-no-suite": (lambda place: ["run", "--preset", "smoke"], ("--suite",)),
    "command-unknown-command": (lambda place: ["fly"], ("'fly'",)),
    "dataset-folder-a-dangling-link": (fresh_work(_dangling_dataset_link), ("not a dataset",)),
    "dataset-data-folder-a-dangling-link": (fresh_work(_dangling_data_link), ("data",)),
    "command-work-dir-a-file": (
        lambda place: _with_option(place.run(), "--work-dir", str(place.write("afile", "x"))),
        ("cannot make folder", "afile")),
    "command-work-dir-under-a-file": (
        lambda place: _with_option(place.run(), "--work-dir",
                                   str(place.write("bfile", "x") / "work")), ("bfile",)),
}
CASES.update(MORE_CASES)

# --- one schema for every file (benchmark/schema.py) and limits in one place (limits.py) ------
EVAL = "[presets.tiny.eval]\n"
ANALYSIS = "[presets.tiny.analysis]\n"
AGENT = "[agent_config.cpv-full]\n"
NAV_SUITE = ('name = "navy"\nenvironment = "navigation"\nagents = ["cpv-full"]\n'
             'protocols = ["procedural"]\nseeds = [0]\npreset = "tiny"\n[presets.tiny]\n'
             'observation = "image"\n')


def nested_toml(depth: int) -> str:
    return SUITE + "deep = " + "[" * depth + "]" * depth + "\n"


def nested_list(depth: int) -> list:
    value: list = []
    for _ in range(depth - 1):
        value = [value]
    return value


def map_yaml(text: str) -> Callable[[Place], list[str]]:
    return map_import(text, PGM)


SCHEMA_CASES: dict[str, tuple[Callable[[Place], list[str]], tuple[str, ...]]] = {
    # [eval]: unknown keys, types, ranges, limits
    "eval-unknown-setting": (suite_preset(TINY + EVAL + "colour = 1\n"),
                             ("presets.tiny.eval: unknown key 'colour'", "episodes_scale")),
    "eval-episodes-scale-a-string": (suite_preset(TINY + EVAL + 'episodes_scale = "1"\n'),
                                     ("eval.episodes_scale = '1'", "a finite number")),
    "eval-episodes-scale-infinite": (suite_preset(TINY + EVAL + "episodes_scale = inf\n"),
                                     ("eval.episodes_scale = inf",)),
    "eval-episodes-scale-beyond-the-limit": (
        suite_preset(TINY + EVAL + "episodes_scale = 1e9\n"), ("MAX_EPISODES_SCALE",)),
    "eval-greedy-a-number": (suite_preset(TINY + EVAL + "greedy = 1\n"),
                             ("eval.greedy = 1", "true or false")),
    "eval-criterion-unknown": (suite_preset(TINY + EVAL + 'criterion = "loose"\n'),
                               ("eval.criterion = 'loose'", "'ordered'")),
    "eval-step-cap-key-not-a-number": (suite_preset(TINY + EVAL + "step_caps = { x = 9 }\n"),
                                       ("eval.step_caps.x = 'x'", "a number of skills")),
    "eval-step-cap-a-fraction": (suite_preset(TINY + EVAL + 'step_caps = { "1" = 9.5 }\n'),
                                 ("eval.step_caps.1 = 9.5", "MAX_EPISODE_STEPS")),
    "eval-episode-count-a-string": (
        suite_preset(TINY + EVAL + 'episode_counts = { "1,1" = "20" }\n'),
        ("eval.episode_counts.1,1 = '20'", "MAX_EPISODES")),
    "eval-episode-count-beyond-the-limit": (
        suite_preset(TINY + EVAL + 'episode_counts = { "1,1" = 1_000_000_000_000 }\n'),
        ("1000000000000", "1..100000", "MAX_EPISODES")),
    "eval-episode-count-of-an-unknown-protocol": (
        suite_preset(TINY + EVAL + 'episode_counts = { "9,9" = 5 }\n'), ("'9,9'",)),
    "eval-episodes-beyond-the-total-limit": (
        suite_file(SUITE.replace('["1,1"]', '["1,1", "2,2", "4,4", "1-skills", "2-skills", '
                                 '"4-skills"]') + 'preset = "tiny"\n[presets.tiny]\n' + TINY
                   + EVAL + 'episode_counts = { "1,1" = 100000, "2,2" = 100000, "4,4" = '
                   '100000, "1-skills" = 100000, "2-skills" = 100000, "4-skills" = 100000 }\n',
                   "--preset", "tiny"), ("600000", "MAX_EPISODES_TOTAL")),
    # [analysis]
    "analysis-unknown-setting": (suite_preset(TINY + ANALYSIS + "colour = 1\n"),
                                 ("presets.tiny.analysis: unknown key 'colour'",)),
    "analysis-probe-steps-a-string": (suite_preset(TINY + ANALYSIS + 'probe_steps = "20"\n'),
                                      ("analysis.probe_steps = '20'", "MAX_TRAIN_STEPS")),
    "analysis-ceiling-a-number": (suite_preset(TINY + ANALYSIS + "ceiling = 0\n"),
                                  ("analysis.ceiling = 0", "true or false")),
    "analysis-decoder-channels-beyond-the-limit": (
        suite_preset(TINY + ANALYSIS + "decoder_channels = 1_000_000\n"),
        ("analysis.decoder_channels = 1000000", "MAX_NETWORK_WIDTH")),
    "analysis-every-negative": (suite_preset(TINY + ANALYSIS + "every = -600\n"),
                                ("analysis.every = -600", "MAX_TRAIN_STEPS")),
    # [train], [dataset] and the preset's own keys: the limits
    "train-steps-beyond-the-limit": (
        suite_preset(TINY + TRAIN + "steps = 1_000_000_000_000_000_000_000\n"),
        ("train.steps = 1000000000000000000000", "MAX_TRAIN_STEPS")),
    "train-batch-size-beyond-the-limit": (suite_preset(TINY + TRAIN + "batch_size = 10_000_000\n"),
                                          ("train.batch_size = 10000000", "MAX_BATCH_SIZE")),
    "train-precision-a-list": (suite_preset(TINY + TRAIN + 'precision = ["auto"]\n'),
                               ("train.precision = ['auto']", "'bfloat16'")),
    "dataset-min-above-max-skills": (suite_preset(TINY + DATASET + "min_skills = 3\n"
                                                  "max_skills = 2\n"),
                                     ("min_skills 3 > max_skills 2",)),
    "preset-description-a-number": (suite_preset(TINY + "description = 3\n"),
                                    ("presets.tiny.description = 3", "a string")),
    "preset-imitation-samples-beyond-the-limit": (
        suite_preset(TINY + "imitation_samples = 100_000_000_000\n"),
        ("imitation_samples = 100000000000", "MAX_DATASET_SAMPLES")),
    "preset-observation-a-number": (suite_preset("observation = 1\n"),
                                    ("presets.tiny.observation = 1", "'symbolic'")),
    # navigation presets: their own dataset and eval tables
    "nav-dataset-unknown-setting": (suite_file(NAV_SUITE + DATASET + "min_skills = 1\n",
                                               "--preset", "tiny"),
                                    ("presets.tiny.dataset: unknown key 'min_skills'",
                                     "num_maps")),
    "nav-dataset-grid-beyond-the-limit": (
        suite_file(NAV_SUITE + DATASET + "grid_size = 100_000\n", "--preset", "tiny"),
        ("dataset.grid_size = 100000", "MAX_GRID_CELLS")),
    "nav-dataset-world-beyond-the-pixel-limit": (
        suite_file(NAV_SUITE + DATASET + "grid_size = 512\ncell_size = 100.0\n", "--preset",
                   "tiny"),
        ("grid_size 512 x cell_size 100 m is 1,024,000 pixels a side", "MAX_MAP_PIXELS")),
    "nav-dataset-min-distance-beyond-the-grid": (
        suite_file(NAV_SUITE + DATASET + "grid_size = 8\nmin_distance = 1024\n", "--preset",
                   "tiny"),
        ("min_distance 1024 on a 8 x 8 grid; allowed: below its 64 cells",)),
    "nav-dataset-cell-size-nan": (suite_file(NAV_SUITE + DATASET + "cell_size = nan\n",
                                             "--preset", "tiny"), ("dataset.cell_size = nan",)),
    "nav-eval-criterion-is-craftworlds": (
        suite_file(NAV_SUITE + EVAL + 'criterion = "ordered"\n', "--preset", "tiny"),
        ("presets.tiny.eval: unknown key 'criterion'", "step_cap_factor")),
    "nav-eval-min-free-a-fraction": (suite_file(NAV_SUITE + EVAL + "min_free = 2.5\n",
                                                "--preset", "tiny"),
                                     ("eval.min_free = 2.5",)),
    # suite files: agent configs out of range, nesting, seeds, names
    "agent-config-width-beyond-the-limit": (
        suite_file(SUITE + AGENT + "hidden_dim = 1_000_000_000\n"),
        ("agent_config.cpv-full.hidden_dim = 1000000000", "MAX_NETWORK_WIDTH")),
    "agent-config-learning-rate-infinite": (
        suite_file(SUITE + AGENT + "learning_rate = inf\n"),
        ("agent_config.cpv-full.learning_rate = inf", "MAX_LEARNING_RATE")),
    "agent-config-learning-rate-negative": (
        suite_file(SUITE + AGENT + "learning_rate = -0.1\n"), ("learning_rate = -0.1",)),
    "agent-config-weight-a-boolean": (suite_file(SUITE + AGENT + "margin = true\n"),
                                      ("agent_config.cpv-full.margin = True",)),
    "agent-config-choice-unknown": (suite_file(SUITE + AGENT + 'plan_pooling = "max"\n'),
                                    ("plan_pooling = 'max'", "'sum'")),
    "agent-config-of-an-unknown-agent": (suite_file(SUITE + "[agent_config.cpv-huge]\nx = 1\n"),
                                         ("'cpv-huge'",)),
    "agent-config-skill-ratio-out-of-range": (
        suite_file(SUITE.replace('"cpv-full"', '"skill"') + "[agent_config.skill]\n"
                   "skill_ratio = 1.5\n"), ("agent_config.skill.skill_ratio = 1.5", "(0, 1)")),
    "suite-nested-too-deeply": (suite_file(nested_toml(40)), ("MAX_NESTING_DEPTH",)),
    "suite-nested-beyond-the-parser": (suite_file(nested_toml(100_000)),
                                       ("MAX_NESTING_DEPTH",)),
    "suite-seed-beyond-64-bits": (suite_file(SUITE.replace("[0]", f"[{2**63}]")),
                                  ("seeds[0] = 9223372036854775808", "MAX_SEED")),
    "suite-seed-a-fraction": (suite_file(SUITE.replace("[0]", "[1.5]")), ("seeds[0] = 1.5",)),
    "suite-description-a-table": (suite_file(SUITE + "[description]\nx = 1\n"),
                                  ("description = {'x': 1}",)),
    "suite-reference-result-unknown-key": (
        suite_file(SUITE + '[[reference_results]]\nlabel = "x"\ncitation = "y"\nscore = 1\n'),
        ("reference_results[0]: unknown key 'score'",)),
    "suite-reference-result-figure-nan": (
        suite_file(SUITE + '[[reference_results]]\nlabel = "x"\ncitation = "y"\n'
                   "success_rate = nan\n"), ("reference_results[0].success_rate = nan",)),
    "command-seed-beyond-64-bits": (command("--seeds", str(2**64)), ("MAX_SEED",)),
    # map YAMLs
    "map-origin-nan": (map_yaml(MAP_YAML.replace("[0.0, 0.0, 0.0]", "[.nan, 0.0, 0.0]")),
                       ("origin[0] = nan",)),
    "map-origin-infinite": (map_yaml(MAP_YAML.replace("[0.0, 0.0, 0.0]", "[0.0, .inf, 0.0]")),
                            ("origin[1] = inf",)),
    "map-origin-two-values": (map_yaml(MAP_YAML.replace("[0.0, 0.0, 0.0]", "[0.0, 0.0]")),
                              ("origin has too few items",)),
    "map-unknown-key": (map_yaml(MAP_YAML + "colour: red\n"), ("unknown key 'colour'",)),
    "map-nested-too-deeply": (map_yaml(MAP_YAML + "extra: " + "[" * 40 + "]" * 40 + "\n"),
                              ("MAX_NESTING_DEPTH",)),
    "map-nested-beyond-the-parser": (
        map_yaml(MAP_YAML + "extra: " + "[" * 20_000 + "]" * 20_000 + "\n"),
        ("MAX_NESTING_DEPTH",)),
    "map-resolution-a-string": (map_yaml(MAP_YAML.replace("0.05", "'0.05'")),
                                ("resolution = '0.05'",)),
    "map-image-beyond-the-pixel-limit": (
        map_import(MAP_YAML, b"P5\n100000 100000\n255\n" + bytes(16)), ("MAX_MAP_PIXELS",)),
    "map-image-beyond-the-byte-limit": (  # a small image with data appended after its pixels
        map_import(MAP_YAML, b"P5\n4 4\n255\n" + bytes(16),
                   image_size=limits.MAX_MAP_IMAGE_BYTES + 1),
        ("map.pgm holds 134217729 bytes", "MAX_MAP_IMAGE_BYTES")),
    # dataset manifests
    "info-manifest-checksum-not-hex": (
        info_of(_manifest_edit(lambda m: m["files"].update({"train.npz": "zz"}))),
        ("files.train.npz = 'zz'", "sha256")),
    "info-manifest-unknown-key": (info_of(_manifest_edit(lambda m: m.update(colour=1))),
                                  ("unknown key 'colour'",)),
    "info-manifest-config-steps-a-string": (
        info_of(_manifest_edit(lambda m: m["config"].update(num_samples="256"))),
        ("config.num_samples = '256'",)),
    "info-manifest-deeper-than-the-limit": (
        info_of(_manifest_edit(lambda m: m["counts"].update(x=nested_list(40)))),
        ("MAX_NESTING_DEPTH",)),
}
CASES.update(SCHEMA_CASES)


# --- flags checked by kind: outputs, seeds, counts, repeats (found by a reviewer's probe) ---------
def a_file(place: Place) -> str:
    return str(place.write("a-file", "not a folder"))


def with_file(build: Callable[[Place, str], list[str]]) -> Callable[[Place], list[str]]:
    return lambda place: build(place, a_file(place))


def report(place: Place, *extra: str) -> list[str]:
    return ["report", "--suite", "sota", "--tracking-uri", place.uri, "--no-progress", *extra]


def data_make(place: Place, *extra: str) -> list[str]:
    return ["data", "make", "--samples", "64", "--root", str(place.work / "data"),
            "--no-progress", *extra]


def study_with(*extra: str) -> Callable[[Place], list[str]]:
    return lambda place: [*study(place, str(place.root / "j.log")), *extra]


def _folder(path: Path) -> Path:
    path.mkdir(parents=True)
    return path


def a_fifo(place: Place, name: str = "a-fifo") -> str:
    """A FIFO: opening it blocks, and a rename over it would replace it (a device alike)."""
    path = place.root / "inputs" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    os.mkfifo(path)
    return str(path)


def named_file(name: str, text: str) -> Callable[[Place], list[str]]:
    return lambda place: place.run(suite=str(place.write(name, text)))


KIND_CASES: dict[str, tuple[Callable[[Place], list[str]], tuple[str, ...]]] = {
    "command-agents-repeated": (command("--agents", "cpv-full,cpv-full"),
                                ("'cpv-full' given more than once",)),
    "command-seeds-repeated": (command("--seeds", "0,0"), ("0 given more than once",)),
    "command-seeds-too-many": (command("--seeds", ",".join(map(str, range(1001)))),
                               ("names 1001 items", "at most 1000")),
    "command-work-dir-a-file": (with_file(lambda place, path: place.run("--work-dir", path)),
                                ("--work-dir", "it is a file; give a folder")),
    "command-work-dir-inside-a-file": (
        with_file(lambda place, path: place.run("--work-dir", f"{path}/work")),
        ("a-file is a file, so nothing can be made inside it",)),
    "command-max-retries-beyond-the-limit": (
        command("--executor", "ray", "--max-retries", "99999999999"),
        ("--max-retries = '99999999999'", "MAX_RETRIES")),
    "command-slurm-parallelism-beyond-the-limit": (
        command("--executor", "slurm", "--slurm-parallelism", "99999999999"),
        ("--slurm-parallelism = '99999999999'", "MAX_PARALLEL_TASKS")),
    # A huge value is shown shortened (errors.one_line) and a path the OS cannot take is one
    # line, not an OSError's traceback, whichever flag or file names it.
    "command-agent-name-huge": (command("--agents", "a" * 100_000),
                                ("unknown agent 'aaaa", "a...aaaa")),
    "command-suite-path-too-long": (lambda place: place.run(suite=f"/tmp/{'d' * 5000}.toml"),
                                    ("File name too long",)),
    "command-tracking-uri-path-too-long": (
        command("--tracking-uri", f"sqlite:////tmp/{'d' * 5000}.db"), ("File name too long",)),
    "data-info-path-too-long": (lambda place: ["data", "info", f"/tmp/{'d' * 5000}"],
                                ("File name too long",)),
    "suite-agent-name-too-long": (suite_file(SUITE.replace('"cpv-full"', f'"{"a" * 300}"')),
                                  ("a string of 1..200 characters",)),
    "suite-agents-repeated": (suite_file(SUITE.replace('["cpv-full"]', '["cpv-full", "cpv-full"]')),
                              ("agents: 'cpv-full' given more than once",)),
    "suite-seeds-repeated": (suite_file(SUITE.replace("[0]", "[1, 1]")),
                             ("seeds: 1 given more than once",)),
    "suite-stem-not-a-plain-name": (named_file("...toml", SUITE.replace('name = "mine"\n', "")),
                                    ("has no name, and its stem '..' is not a plain name",)),
    "suite-stem-with-spaces": (named_file("my suite!.toml", SUITE.replace('name = "mine"\n', "")),
                               ("its stem 'my suite!' is not a plain name",)),
    "suite-beyond-the-size-limit": (suite_file(SUITE + "#" * (4 * 1024 * 1024) + "\n"),
                                    ("MAX_TEXT_FILE_BYTES",)),
    "data-make-workers-beyond-the-cores": (lambda place: data_make(place, "--workers", "100000"),
                                           ("--workers = 100000", "CPU cores")),
    "data-make-seed-negative": (lambda place: data_make(place, "--seed=-1"),
                                ("seed = '-1'", "MAX_SEED")),
    "data-make-root-a-file": (with_file(lambda place, path: data_make(place, "--root", path)),
                              ("--root", "it is a file")),
    "report-out-a-file": (with_file(lambda place, path: report(place, "--out", path)),
                          ("--out", "it is a file; give a folder")),
    "report-reps-beyond-the-limit": (lambda place: report(place, "--reps", "100000000000"),
                                     ("--reps = 100000000000", "MAX_BOOTSTRAP_REPS")),
    "report-seed-negative": (lambda place: report(place, "--seed=-1"), ("seed = '-1'",)),
    "report-seed-beyond-64-bits": (lambda place: report(place, "--seed", str(10**23)),
                                   ("MAX_SEED",)),
    "study-sampler-seed-negative": (study_with("--sampler-seed=-1"), ("seed = '-1'",)),
    "study-timeout-nan": (study_with("--timeout", "nan"), ("--timeout = 'nan'", "finite")),
    "study-name-empty": (study_with("--study-name", ""), ("--study-name", "must not be empty")),
    # a thread count beyond the cores ran a study on that many OpenMP threads
    "study-threads-beyond-the-cores": (study_with("--threads", "1000"),
                                       ("--threads = 1000", "CPU cores")),
    "study-workers-beyond-the-cores": (study_with("--workers", "1000"),
                                       ("--workers = 1000", "CPU cores")),
    "study-n-trials-beyond-the-limit": (study_with("--n-trials", str(10**12)),
                                        ("--n-trials = '1000000000000'", "MAX_TRIALS")),
    "study-n-trials-zero": (study_with("--n-trials", "0"), ("--n-trials = '0'",)),
    "study-name-not-a-plain-name": (study_with("--study-name", "a/../b"),
                                    ("study name 'a/../b' is not a plain name",)),
    "study-pruner-threshold-nan": (study_with("--pruner", "threshold:nan"),
                                   ("'threshold:nan'",)),
    "study-work-dir-a-file": (with_file(lambda place, path: study_with("--work-dir", path)(place)),
                              ("--work-dir", "it is a file")),
    "perf-output-a-folder": (lambda place: ["perf", "env", "--quick", "--output",
                                            str(place.root)], ("--output", "it is a folder")),
    "perf-output-inside-a-file": (
        with_file(lambda place, path: ["perf", "contention", "--output", f"{path}/c.json"]),
        ("nothing can be made inside it",)),
    "perf-batch-sizes-zero": (lambda place: ["perf", "train", "--quick", "--batch-sizes", "64,0"],
                              ("batch size = '0'", "MAX_BATCH_SIZE")),
    "perf-batch-sizes-repeated": (lambda place: ["perf", "train", "--batch-sizes", "64,64"],
                                  ("64 given more than once",)),
    "tracking-store-a-fifo": (
        lambda place: [*place.run(), "--tracking-uri", f"sqlite:///{a_fifo(place)}"],
        ("a-fifo is a FIFO; allowed: a regular file or a new name",)),
    "study-journal-a-fifo": (lambda place: study(place, a_fifo(place)),
                             ("journal storage", "a-fifo is a FIFO")),
    "perf-output-a-fifo": (lambda place: ["perf", "env", "--quick", "--output", a_fifo(place)],
                           ("--output", "it is a FIFO; give a regular file or a new name")),
    "report-preset-empty": (lambda place: report(place, "--preset="),
                            ("--preset: must not be empty",)),
    "report-tracking-uri-empty": (lambda place: [*report(place), "--tracking-uri="],
                                  ("--tracking-uri: must not be empty",)),
    "run-map-set-empty": (lambda place: place.run("--map-set="), ("--map-set: must not be empty",)),
    "eval-run-empty": (lambda place: ["eval", "", "--tracking-uri", place.uri],
                       ("argument run: must not be empty",)),
    "study-protocols-only-commas": (study_with("--protocols", ",,"),
                                    ("--protocols", "must name at least one")),
    "study-protocols-a-composed-one-with-its-comma": (
        study_with("--protocols", "1,1"), ("'1,1': protocols are comma-separated here",
                                           "1_1 for 1,1")),
    "study-preset-not-a-plain-name": (study_with("--preset", "../smoke"),
                                      ("argument --preset", "'../smoke' is not a plain name")),
    "study-protocols-repeated": (study_with("--protocols", "1_1,1_1"),
                                 ("'1_1' given more than once",)),
    "analyze-on-a-store-that-does-not-exist": (
        lambda place: ["analyze", "disentanglement", "--run", "abc", "--tracking-uri",
                       f"sqlite:///{place.root / 'none.db'}"], ("no tracking store at",)),
    "plan-run-on-a-store-that-does-not-exist": (
        lambda place: ["maps", "plan", "--map", "m.yaml", "--run", "abc", "--pose", "1,1",
                       "--goal", "1,1", "--tracking-uri", f"sqlite:///{place.root / 'none.db'}"],
        ("no tracking store at",)),
    "suite-file-a-fifo": (lambda place: place.run(suite=a_fifo(place, "s.toml")),
                          ("suite file", "s.toml is a FIFO; give a file")),
    "suite-file-a-folder": (lambda place: place.run(suite=str(_folder(place.root / "d.toml"))),
                            ("suite file", "d.toml is a folder; give a file")),
    "suite-name-with-terminal-escapes": (command_of("run", "--suite", "\x1b[2J\x1b[31mx.toml"),
                                         ("\\x1b[2J\\x1b[31mx.toml",)),
    "plan-pose-not-finite": (
        lambda place: ["maps", "plan", "--map", "m.yaml", "--checkpoint", "c.pt", "--pose",
                       "nan,nan", "--goal", "1,1"],
        ("--pose", "'nan,nan'", "finite numbers within", "MAX_WORLD_METRES")),
    "plan-goal-beyond-the-limit": (
        lambda place: ["maps", "plan", "--map", "m.yaml", "--checkpoint", "c.pt", "--pose",
                       "1,1", "--goal", "1e308,1"],
        ("--goal", "'1e308,1'", "MAX_WORLD_METRES")),
    "plan-picture-not-png": (
        lambda place: ["maps", "plan", "--map", str(place.root / "m.yaml"), "--checkpoint",
                       str(place.root / "c.pt"), "--pose", "1,1", "--goal", "2,2", "--picture",
                       str(place.root / "plan.jpg")],
        ("--picture", "picture 'plan.jpg' does not end in .png: the file written is PNG")),
    "map-set-a-file": (with_file(lambda place, path: [*map_import(MAP_YAML, PGM)(place),
                                                      "--map-set", path]),
                       ("--map-set", "it is a file")),
}
CASES.update(KIND_CASES)


@pytest.fixture
def place(tmp_path, tracking_uri, work_dir, smoke_dataset, monkeypatch) -> Place:
    monkeypatch.chdir(tmp_path)  # a stray ./mlflow.db or ./.bench would show in the snapshot
    found = Place(tmp_path, tracking_uri, work_dir, smoke_dataset)
    found.dataset_in_work = work_dir / "data" / smoke_dataset.name
    return found


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_and_changes_nothing(case, place, capsys):
    build, named = CASES[case]
    args = build(place)
    before = snapshot(place.root, place.uri)
    capsys.readouterr()
    code = cli.main(args)  # an uncaught exception (a traceback) fails the test here
    out, err = capsys.readouterr()
    assert code not in (0, None), (code, err)
    assert out == ""
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert len(lines[0]) <= MAX_ERROR_LINE, len(lines[0])  # a huge value is shown shortened
    for word in named:
        assert word in lines[0], (word, lines[0])
    assert "\x1b" not in err  # a value's control characters are shown escaped
    assert "hunter2" not in err  # a password in a storage URL is never printed
    assert snapshot(place.root, place.uri) == before
    assert not (place.root / MARKER).exists() and not Path(MARKER).exists()


def test_the_corpus_is_broad():
    assert len(CASES) >= 100 + len(SCHEMA_CASES)
    kinds = {name.split("-")[0] for name in CASES}
    assert {"suite", "dataset", "info", "checkpoint", "tracking", "study", "map", "command",
            "train", "eval", "analysis", "preset", "nav", "agent"} <= kinds


# --- safe by default ---------------------------------------------------------------------------
@pytest.mark.slow
def test_pickled_checkpoint_is_refused_in_a_real_process(place):
    """The same refusal from `python -m benchmark.cli`: one line, exit 2, nothing unpickled."""
    args = pickled_checkpoint(place)
    before = snapshot(place.root, place.uri)
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "OMP_NUM_THREADS": "1",
           "MLFLOW_DISABLE_TELEMETRY": "true"}
    done = subprocess.run([sys.executable, "-m", "benchmark.cli", *args], cwd=place.root,
                          env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 2 and done.stdout == ""
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "weights" in done.stderr and "Traceback" not in done.stderr
    assert snapshot(place.root, place.uri) == before
    assert not (place.root / MARKER).exists()


def test_checkpoint_loading_goes_through_weights_only():
    """Every torch.load in the package passes weights_only=True, and every np.load
    allow_pickle=False (a reading of the sources, so that a new loader cannot slip by)."""
    offenders = []
    for folder in ("benchmark", "baselines", "skill", "studies", "reports"):
        for path in (REPO_ROOT / folder).rglob("*.py"):
            for number, line in enumerate(path.read_text().splitlines(), 1):
                if "torch.load(" in line and "weights_only=True" not in line:
                    offenders.append(f"{path.name}:{number}")
                if "np.load(" in line and "allow_pickle=False" not in line:
                    offenders.append(f"{path.name}:{number}")
                # exec("") runs no code: cli.run uses it to clear CPython's interrupt mark
                if "pickle.load" in line or re.search(r'(?<![\w.])(eval|exec)\((?!""\))', line):
                    offenders.append(f"{path.name}:{number}")
    assert offenders == []


def test_a_pickled_data_file_is_refused_even_with_matching_checksums(place):
    object_array_dataset(place)
    with pytest.raises(ValueError, match="allow_pickle=False"):
        CraftDataset.load(place.dataset_in_work)
    assert not (place.root / MARKER).exists()
    with zipfile.ZipFile(place.dataset_in_work / "train.npz") as archive:
        assert "current/actions.npy" in archive.namelist()  # the payload really is in there


def test_servers_listen_on_loopback_unless_told():
    from reports import ui

    assert ui.HOST == "127.0.0.1"
    command_line = ui.mlflow_command("sqlite:///x.db", 5000)
    assert command_line[command_line.index("--host") + 1] == "127.0.0.1"


def test_a_read_only_store_is_refused_at_once(place, capsys):
    """MLflow retries a store it cannot write for half a minute, logging each try; the harness
    says so at once, in one line."""
    read_only_store(place)
    started = time.monotonic()
    assert cli.main(place.run()) == 2
    assert time.monotonic() - started < 15
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "read-only" in lines[0], lines[:3]
