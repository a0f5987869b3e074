"""Datasets (spec sections 7-8): build round trip, determinism, the cache, broken artefacts,
bad configs, interrupted builds, the partners of a sample, test references and batches."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmark.craftworld import core, rules
from benchmark.craftworld.core import CraftWorldBatch
from benchmark.craftworld.skills import EventInclusionCheck, event_counts
from benchmark.data import generate, stats
from benchmark.data.batches import FRAME_KEYS, BatchSampler, TorchRenderer, observation_shape
from benchmark.data.dataset import (
    CraftDataset,
    DatasetConfig,
    build_dataset,
    dataset_folder,
    make_dataset,
    read_manifest,
)
from benchmark.data.generate import ROLES, DemoBlock
from benchmark.data.replay import replay_final, replay_frames
from benchmark.errors import BenchError

CONFIG = DatasetConfig(num_samples=300, test_references_per_skill=2, test_lengths=(1, 2, 4))
FILES = ("manifest.json", "train.npz", "test_references.npz")
ARRAYS = ("initial", "skills", "actions", "offsets", "events")


def checksums(folder: Path) -> dict[str, str]:
    return {name: hashlib.sha256((folder / name).read_bytes()).hexdigest() for name in FILES}


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The cache root holding CONFIG's dataset, built once with two workers."""
    root = tmp_path_factory.mktemp("datasets")
    folder, reused = make_dataset(CONFIG, root, workers=2, progress=False)
    assert not reused
    assert folder == dataset_folder(CONFIG, root)
    return root


@pytest.fixture(scope="module")
def dataset(built: Path) -> CraftDataset:
    return CraftDataset.load(dataset_folder(CONFIG, built))


@pytest.fixture
def scratch_root(built: Path, tmp_path: Path) -> Path:
    """A private copy of the cache root, for tests that break things."""
    root = tmp_path / "root"
    shutil.copytree(built, root)
    return root


def expected_training(config: DatasetConfig) -> dict[str, DemoBlock]:
    """What the build should contain: the first num_samples kept samples of chunks 0, 1, ..."""
    pieces: dict[str, list[DemoBlock]] = {role: [] for role in ROLES}
    kept, chunk = 0, 0
    while kept < config.num_samples:
        result = generate.training_chunk((config.seed, chunk, config.min_skills,
                                          config.max_skills, config.expert_style))
        for role in ROLES:
            pieces[role].append(result[role])
        kept += len(result["current"].initial)
        chunk += 1
    rows = np.arange(config.num_samples)
    return {role: DemoBlock.concatenate(pieces[role]).take(rows) for role in ROLES}


def expected_references(config: DatasetConfig, n: int) -> DemoBlock:
    wanted = config.test_references_per_skill * n
    pieces, kept, chunk = [], 0, 0
    while kept < wanted:
        pieces.append(generate.test_reference_chunk((config.seed, n, chunk, config.expert_style)))
        kept += len(pieces[-1].initial)
        chunk += 1
    return DemoBlock.concatenate(pieces).take(np.arange(wanted))


def assert_blocks_equal(got: DemoBlock, want: DemoBlock, what: str) -> None:
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name),
                                      err_msg=f"{what}: {name}")


def replayed_events(block: DemoBlock) -> np.ndarray:
    """(M, 16) events of every demonstration, stepped through CraftWorldBatch."""
    world = CraftWorldBatch(len(block.initial), keep_images=False)
    world.load(core.unpack_states(block.initial))
    lengths = block.lengths()
    events = np.zeros((len(lengths), 16), dtype=np.int32)
    for step in range(int(lengths.max())):
        live = lengths > step
        actions = np.full(len(lengths), -1, dtype=np.int16)
        actions[live] = block.actions[block.offsets[:-1][live] + step]
        events += event_counts(world.step(actions))
    return events


# --- round trip -----------------------------------------------------------------------------
def test_load_gives_what_was_built(dataset: CraftDataset) -> None:
    expected = expected_training(CONFIG)
    for role in ROLES:
        assert_blocks_equal(dataset.roles[role], expected[role], role)
    for n in CONFIG.test_lengths:
        assert_blocks_equal(dataset.test_references[n], expected_references(CONFIG, n), f"n{n}")
    assert dataset.config == CONFIG


def test_manifest_counts(dataset: CraftDataset) -> None:
    manifest = dataset.manifest
    counts = manifest["counts"]
    assert manifest["config"] == CONFIG.to_dict()
    assert manifest["config_hash"] == CONFIG.digest()
    assert counts["samples"] == 300
    assert counts["train"] + counts["validation"] == 300
    assert counts["validation"] == int(dataset.validation.sum())
    assert counts["demonstrations"] == 300 * len(ROLES)
    assert counts["test_references"] == {"1": 2, "2": 4, "4": 8}
    frames = sum(int(block.lengths().sum()) + len(block.initial)
                 for block in dataset.roles.values())
    assert counts["frames"] == frames
    for role in ROLES:
        assert len(dataset.roles[role].initial) == 300
    assert set(manifest["files"]) == {"train.npz", "test_references.npz"}


def test_validation_split(dataset: CraftDataset) -> None:
    train = dataset.split_indices("train")
    validation = dataset.split_indices("validation")
    assert len(validation) > 0 and len(train) > 0
    assert not set(train) & set(validation)
    np.testing.assert_array_equal(np.sort(np.concatenate([train, validation])), np.arange(300))
    with pytest.raises(BenchError, match="unknown split 'test'"):
        dataset.split_indices("test")


def test_training_lists_respect_the_config(dataset: CraftDataset) -> None:
    for role in ROLES:
        lengths = (dataset.roles[role].skills >= 0).sum(axis=1)
        assert lengths.min() >= CONFIG.min_skills and lengths.max() <= CONFIG.max_skills
        assert dataset.roles[role].actions.max() < rules.NUM_ACTIONS  # no exit marker stored


# --- determinism and the cache --------------------------------------------------------------
def test_same_config_same_files(built: Path, tmp_path: Path) -> None:
    original = checksums(dataset_folder(CONFIG, built))
    two = build_dataset(CONFIG, tmp_path / "two", workers=2, progress=False)
    one = build_dataset(CONFIG, tmp_path / "one", workers=1, progress=False)
    assert checksums(two) == original
    assert checksums(one) == original


def test_other_seed_other_data(built: Path, tmp_path: Path) -> None:
    other = DatasetConfig(num_samples=20, test_references_per_skill=1, test_lengths=(1,), seed=1)
    assert other.digest() != CONFIG.digest()
    folder = build_dataset(other, tmp_path / "other", workers=1, progress=False)
    first = CraftDataset.load(dataset_folder(CONFIG, built)).roles["current"].initial[:20]
    assert not np.array_equal(CraftDataset.load(folder).roles["current"].initial, first)


def test_cache_is_reused_without_rewriting(scratch_root: Path) -> None:
    folder = dataset_folder(CONFIG, scratch_root)
    mtimes = {name: (folder / name).stat().st_mtime_ns for name in FILES}
    again, reused = make_dataset(CONFIG, scratch_root, workers=2, progress=False)
    assert reused and again == folder
    assert {name: (folder / name).stat().st_mtime_ns for name in FILES} == mtimes
    assert [p.name for p in scratch_root.iterdir()] == [folder.name]


def test_force_rebuilds(scratch_root: Path) -> None:
    folder = dataset_folder(CONFIG, scratch_root)
    before = checksums(folder)
    _, reused = make_dataset(CONFIG, scratch_root, workers=1, progress=False, force=True)
    assert not reused
    assert checksums(folder) == before


# --- broken artefacts -----------------------------------------------------------------------
def flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def edit_manifest(folder: Path, edit) -> None:
    path = folder / "manifest.json"
    manifest = json.loads(path.read_text())
    edit(manifest)
    path.write_text(json.dumps(manifest, indent=2))


def test_flipped_byte_is_found_and_rebuilt(scratch_root: Path) -> None:
    folder = dataset_folder(CONFIG, scratch_root)
    before = checksums(folder)
    flip_byte(folder / "train.npz")
    with pytest.raises(BenchError, match=r"checksum of train\.npz does not match"):
        read_manifest(folder)
    with pytest.raises(BenchError, match=r"train\.npz"):
        CraftDataset.load(folder)
    again, reused = make_dataset(CONFIG, scratch_root, workers=1, progress=False)
    assert not reused and again == folder
    assert checksums(folder) == before
    assert sorted(p.name for p in scratch_root.iterdir()) == [folder.name]  # no leftovers


def test_truncated_and_missing_files(scratch_root: Path) -> None:
    folder = dataset_folder(CONFIG, scratch_root)
    data = (folder / "test_references.npz").read_bytes()
    (folder / "test_references.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(BenchError, match=r"checksum of test_references\.npz"):
        CraftDataset.load(folder)
    (folder / "test_references.npz").unlink()
    with pytest.raises(BenchError, match=r"test_references\.npz is missing"):
        read_manifest(folder)
    _, reused = make_dataset(CONFIG, scratch_root, workers=1, progress=False)
    assert not reused
    read_manifest(folder)


MANIFEST_EDITS = {
    "seed": (lambda m: m["config"].update(seed=7), "config_hash does not match"),
    "num_samples": (lambda m: m["config"].update(num_samples=301), "config_hash does not match"),
    "config_hash": (lambda m: m.update(config_hash="0" * 16), "config_hash does not match"),
    "format_version": (lambda m: m.update(format_version=99), "format_version 99"),
    "checksum": (lambda m: m["files"].update({"train.npz": "0" * 64}), "checksum of train.npz"),
    "unknown_field": (lambda m: m["config"].update(colour="red"),
                      "config: unknown key 'colour'; allowed: num_samples"),
    "no_config": (lambda m: m.pop("config"), "missing key 'config'"),
    "config_steps_a_string": (lambda m: m["config"].update(num_samples="300"),
                              r"config.num_samples = '300'; allowed: an integer in 1\.\.10000000"),
    "files_a_list": (lambda m: m.update(files=["train.npz"]), "files = \\['train.npz'\\]"),
    "checksum_not_hex": (lambda m: m["files"].update({"train.npz": "x"}),
                         r"files.train.npz = 'x'; allowed: a sha256"),
    "unknown_key": (lambda m: m.update(colour=1), "unknown key 'colour'"),
}


@pytest.mark.parametrize(("edit", "problem"), MANIFEST_EDITS.values(), ids=MANIFEST_EDITS.keys())
def test_edited_manifest_is_refused(scratch_root: Path, edit, problem: str) -> None:
    folder = dataset_folder(CONFIG, scratch_root)
    before = checksums(folder)
    edit_manifest(folder, edit)
    with pytest.raises(BenchError, match=problem):
        read_manifest(folder)
    with pytest.raises(BenchError, match=problem):
        CraftDataset.load(folder)
    _, reused = make_dataset(CONFIG, scratch_root, workers=1, progress=False)
    assert not reused
    assert checksums(folder) == before


@pytest.mark.parametrize("edit", [
    lambda m: m.pop("files"),
    lambda m: m["files"].pop("train.npz"),
], ids=["no_files", "no_train_checksum"])
def test_manifest_without_checksums_is_refused(scratch_root: Path, edit) -> None:
    """KNOWN BUG (benchmark/data/dataset.py:255, read_manifest): it verifies only the files the
    manifest lists (``manifest.get("files", {})``), so deleting the "files" entry (or one name in
    it) switches the integrity check off: a corrupted train.npz then passes read_manifest,
    CraftDataset.load fails with zipfile.BadZipFile instead of BenchError, and make_dataset
    reuses the broken folder. Expected: both data files must be listed, else BenchError."""
    folder = dataset_folder(CONFIG, scratch_root)
    edit_manifest(folder, edit)
    flip_byte(folder / "train.npz")
    named = r"train\.npz|missing key 'files'"  # the entry, or the whole table, is missing
    with pytest.raises(BenchError, match=named):
        read_manifest(folder)
    with pytest.raises(BenchError, match=named):
        CraftDataset.load(folder)
    _, reused = make_dataset(CONFIG, scratch_root, workers=1, progress=False)
    assert not reused


def test_manifest_counts_must_match_the_arrays(scratch_root: Path) -> None:
    """KNOWN BUG (benchmark/data/dataset.py:280, CraftDataset.load): the manifest's "counts" are
    never compared with the arrays, so an edited count loads silently and ``bench data info``
    (stats.dataset_summary) reports it. Expected: BenchError naming the count."""
    folder = dataset_folder(CONFIG, scratch_root)
    edit_manifest(folder, lambda m: m["counts"].update(samples=999))
    with pytest.raises(BenchError, match="samples"):
        CraftDataset.load(folder)


def test_manifest_that_is_not_json(scratch_root: Path) -> None:
    folder = dataset_folder(CONFIG, scratch_root)
    (folder / "manifest.json").write_text("{not json")
    with pytest.raises(BenchError, match="not valid JSON"):
        CraftDataset.load(folder)


def test_missing_manifest(scratch_root: Path, tmp_path: Path) -> None:
    folder = dataset_folder(CONFIG, scratch_root)
    (folder / "manifest.json").unlink()
    with pytest.raises(BenchError, match=r"no manifest\.json"):
        read_manifest(folder)
    with pytest.raises(BenchError, match=r"no manifest\.json"):
        CraftDataset.load(tmp_path / "nowhere")


# --- bad configs ----------------------------------------------------------------------------
@pytest.mark.parametrize(("values", "problem"), [
    ({"num_samples": 0}, "num_samples"),
    ({"num_samples": -5}, "num_samples"),
    ({"min_skills": 0}, r"min_skills = 0; allowed: an integer in 1\.\.16"),
    ({"max_skills": 17}, r"max_skills = 17; allowed: an integer in 1\.\.16"),
    ({"min_skills": 3, "max_skills": 2}, "min_skills 3 > max_skills 2"),
    ({"expert_style": "fancy"}, "expert_style = 'fancy'; allowed: one of 'reference', 'clean'"),
    ({"validation_fraction": 1.0}, "validation_fraction"),
    ({"validation_fraction": -0.1}, "validation_fraction"),
    ({"test_references_per_skill": 0}, "test_references_per_skill"),
    ({"test_lengths": (0,)}, r"test_lengths\[0\] = 0"),
    ({"test_lengths": (17,)}, r"test_lengths\[0\] = 17"),
    ({"test_lengths": ()}, r"test_lengths = \[\]; allowed: a list of 1\.\.16 items"),
    ({"num_samples": 10**12}, r"num_samples = 1000000000000; allowed: an integer in "
                              r"1\.\.10000000 \(limit MAX_DATASET_SAMPLES\)"),
    ({"num_samples": "2000"}, "num_samples = '2000'; allowed: an integer"),
    ({"seed": 2**64}, r"seed = 18446744073709551616; allowed: .* \(limit MAX_SEED\)"),
    ({"num_samples": True}, "num_samples = True"),
    ({"num_samples": 20.5}, "num_samples = 20.5"),
    ({"validation_fraction": float("nan")}, "validation_fraction"),
])
def test_bad_config_is_a_bench_error(values: dict, problem: str) -> None:
    with pytest.raises(BenchError, match=problem):
        DatasetConfig(**values)


# --- interrupted builds ---------------------------------------------------------------------
def test_interrupted_build_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(args):
        raise RuntimeError("worker died")

    monkeypatch.setattr(generate, "training_chunk", broken)
    root = tmp_path / "root"
    with pytest.raises(RuntimeError, match="worker died"):
        build_dataset(CONFIG, root / "dataset", workers=1, progress=False)
    assert not root.exists()  # the root it made is gone with the scratch
    root.mkdir()
    with pytest.raises(RuntimeError, match="worker died"):
        make_dataset(CONFIG, root, workers=1, progress=False)
    assert list(root.iterdir()) == []  # a root that was there stays


def test_interrupted_rebuild_keeps_the_old_dataset(
    scratch_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = dataset_folder(CONFIG, scratch_root)
    before = checksums(folder)

    def broken(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(generate, "test_reference_chunk", broken)
    with pytest.raises(KeyboardInterrupt):
        make_dataset(CONFIG, scratch_root, workers=1, progress=False, force=True)
    assert [p.name for p in scratch_root.iterdir()] == [folder.name]
    assert checksums(folder) == before


# --- what a sample holds --------------------------------------------------------------------
def test_knowledge_partners_share_the_world(dataset: CraftDataset) -> None:
    for role in ("current", "reference"):
        block, partner = dataset.roles[role], dataset.roles[f"{role}_knowledge"]
        np.testing.assert_array_equal(partner.initial, block.initial)
        assert np.all(np.any(partner.skills != block.skills, axis=1)), role


def test_skill_partners_share_the_list(dataset: CraftDataset) -> None:
    for role in ("current", "reference"):
        block, partner = dataset.roles[role], dataset.roles[f"{role}_skill"]
        np.testing.assert_array_equal(partner.skills, block.skills)
        assert np.all(np.any(partner.initial != block.initial, axis=1)), role


def test_reference_is_the_same_list_in_another_world(dataset: CraftDataset) -> None:
    current, reference = dataset.roles["current"], dataset.roles["reference"]
    np.testing.assert_array_equal(reference.skills, current.skills)
    assert np.all(np.any(reference.initial != current.initial, axis=1))


def test_every_world_has_what_its_lists_need(dataset: CraftDataset) -> None:
    for role in ROLES:
        block = dataset.roles[role]
        state = core.unpack_states(block.initial)
        counts = core.count_types(state["grid"], state["holding"])
        for row in range(len(block.initial)):
            need = rules.required_counts(block.skills[row][block.skills[row] >= 0])
            assert np.all(counts[row] >= need), (role, row)


def test_training_demonstrations_replay_to_their_events(dataset: CraftDataset) -> None:
    for role in ROLES:
        block = dataset.roles[role]
        events = replayed_events(block)
        np.testing.assert_array_equal(events, block.events, err_msg=role)
        assert np.all(events >= stats.nominal_events_rows(block.skills)), role


# --- test references ------------------------------------------------------------------------
def test_test_references_succeed_when_replayed(dataset: CraftDataset) -> None:
    for n, block in dataset.test_references.items():
        assert len(block.initial) == CONFIG.test_references_per_skill * n
        assert np.all((block.skills >= 0).sum(axis=1) == n)
        events = replayed_events(block)
        np.testing.assert_array_equal(events, block.events, err_msg=f"n{n}")
        check = EventInclusionCheck(block.events)
        check.achieved[:] = events
        assert check.succeeded().all()
        assert np.all(events >= stats.nominal_events_rows(block.skills))
        frames, offsets = replay_frames(block)
        np.testing.assert_array_equal(np.diff(offsets), block.lengths() + 1)
        np.testing.assert_array_equal(frames[offsets[:-1]], block.initial)
        np.testing.assert_array_equal(frames[offsets[1:] - 1], replay_final(block))


# --- batches --------------------------------------------------------------------------------
@pytest.mark.parametrize("observation", ["image", "symbolic"])
def test_batches(dataset: CraftDataset, observation: str) -> None:
    sampler = BatchSampler(dataset, "train", observation)
    assert len(sampler) == len(dataset.split_indices("train"))
    batch = sampler.batch(np.random.default_rng(0), 32)
    assert set(batch) == {*FRAME_KEYS, "action"}
    for key in FRAME_KEYS:
        assert batch[key].shape == (32, *observation_shape(observation))
        assert batch[key].dtype == torch.float32
        assert float(batch[key].min()) >= 0.0 and float(batch[key].max()) <= 1.0
    assert batch["action"].shape == (32,)
    assert batch["action"].dtype == torch.int64
    assert int(batch["action"].min()) >= 0 and int(batch["action"].max()) <= 5
    # The same seed gives the same batch, rendered from the packed batch.
    packed = sampler.packed_batch(np.random.default_rng(0), 32)
    for key in FRAME_KEYS:
        assert torch.equal(batch[key], sampler.render(packed[key]))
    np.testing.assert_array_equal(batch["action"].numpy(), packed["action"])


def test_validation_batches_come_from_validation_samples(dataset: CraftDataset) -> None:
    sampler = BatchSampler(dataset, "validation", "symbolic")
    packed = sampler.packed_batch(np.random.default_rng(1), 64)
    validation = dataset.split_indices("validation")
    starts = {bytes(dataset.roles[role].initial[i]) for role in ("current", "reference")
              for i in validation}
    assert all(bytes(row) in starts for row in packed["start"])
    assert all(bytes(row) in starts for row in packed["ref_start"])


def test_packed_batch_frames_belong_to_one_demonstration(dataset: CraftDataset) -> None:
    sampler = BatchSampler(dataset, "train", "image")
    packed = sampler.packed_batch(np.random.default_rng(2), 64)
    pairs = {}
    for demo_role, ref_role in (("current", "reference"), ("reference", "current")):
        frames, offsets = sampler.frames[demo_role]
        for i in dataset.split_indices("train"):
            pairs[bytes(dataset.roles[demo_role].initial[i])] = (
                frames[offsets[i] : offsets[i + 1]], dataset.roles[ref_role].initial[i])
    for row in range(64):
        demo_frames, ref_start = pairs[bytes(packed["start"][row])]
        np.testing.assert_array_equal(packed["ref_start"][row], ref_start)
        np.testing.assert_array_equal(packed["end"][row], demo_frames[-1])
        # The current frame carries an expert action: it is never the last frame.
        matches = np.nonzero(np.all(demo_frames[:-1] == packed["current"][row], axis=1))[0]
        assert len(matches), row
        # Stepping the current frame with the label gives the demonstration's next frame.
        world = CraftWorldBatch(1, keep_images=False)
        world.load(core.unpack_states(packed["current"][row]))
        world.step(np.array([packed["action"][row]]))
        assert any(np.array_equal(world.pack()[0], demo_frames[m + 1]) for m in matches)


@pytest.mark.parametrize("observation", ["image", "symbolic"])
def test_torch_renderer_equals_numpy_render(dataset: CraftDataset, observation: str) -> None:
    frames, _ = replay_frames(dataset.roles["current"])
    packed = frames[::7]
    got = TorchRenderer(observation)(packed)
    want = torch.as_tensor(core.render_packed(packed, observation)).permute(0, 3, 1, 2).float()
    if observation == "image":
        want = want / 255.0
    assert got.shape == want.shape == (len(packed), *observation_shape(observation))
    assert torch.equal(got, want)


def test_torch_renderer_status_row() -> None:
    # Hunger between 0 and 1 and every held object: the status row must match exactly too.
    rng = np.random.default_rng(3)
    worlds = core.random_worlds(rng, 9)
    worlds["holding"] = np.arange(9, dtype=np.int8)
    worlds["hunger"] = np.linspace(0, 1, 9).astype(np.float32)
    packed = core.pack_states(worlds["grid"], worlds["agent"], worlds["holding"],
                              worlds["hunger"])
    for observation in ("image", "symbolic"):
        got = TorchRenderer(observation)(packed)
        want = torch.as_tensor(core.render_packed(packed, observation)).permute(0, 3, 1, 2)
        want = want.float() / 255.0 if observation == "image" else want.float()
        assert torch.equal(got, want), observation


# --- the summary ----------------------------------------------------------------------------
def test_dataset_summary(built: Path, dataset: CraftDataset) -> None:
    folder = dataset_folder(CONFIG, built)
    summary = stats.dataset_summary(folder)
    assert json.loads(json.dumps(summary)) == summary
    assert summary["counts"] == dataset.manifest["counts"]
    assert set(summary["roles"]) == set(ROLES)
    train = len(dataset.split_indices("train"))
    assert sum(summary["train_list_lengths"].values()) == train
    assert set(summary["train_list_lengths"]) == {"1", "2", "3"}
    assert sum(summary["train_skill_use"].values()) == int(
        (dataset.roles["current"].skills[dataset.split_indices("train")] >= 0).sum())
    assert {n: t["references"] for n, t in summary["test_references"].items()} == {
        "1": 2, "2": 4, "4": 8}
    for role in ROLES:
        block = dataset.roles[role]
        assert summary["roles"][role]["mean_frames"] == pytest.approx(block.lengths().mean() + 1)
        assert 0.0 <= summary["roles"][role]["incidental_rate"] <= 1.0
    text = stats.format_summary(summary)
    assert str(folder) in text and "test references" in text
    with pytest.raises(BenchError, match=r"no manifest\.json"):
        stats.dataset_summary(folder.parent / "missing")
