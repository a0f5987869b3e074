"""Evaluation during training (benchmark.validation): episodes of the validation split every N
steps, the best checkpoint kept beside the last, the training itself untouched.

Real parts: the smoke dataset, real agents trained by the harness's loop, the protocols' own
rollouts; a navigation dataset built small in a tmp folder.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmark.agents import get_agent, load_checkpoint, make_config
from benchmark.data.batches import BatchSampler, observation_shape
from benchmark.data.dataset import CraftDataset
from benchmark.errors import BenchError
from benchmark.protocols import EvalSettings
from benchmark.runner import environment
from benchmark.training import VALIDATION_SCORE, TrainSettings, key_train, train
from benchmark.validation import (
    best_checkpoint,
    keep_best_once,
    make_validation,
    validation_protocols,
    validation_references,
    validation_seed,
)

pytestmark = pytest.mark.usefixtures("torch_one_thread")

SOTA_PROTOCOLS = ("4-skills", "8-skills", "16-skills", "1,1", "2,2", "4,4")


@pytest.fixture(scope="module")
def dataset(smoke_dataset) -> CraftDataset:
    return CraftDataset.load(smoke_dataset)


def new_agent(seed: int = 3):
    return get_agent("cpv-full")(make_config("cpv-full", {}), observation_shape("symbolic"),
                                 "cpu", seed)


def trained(dataset, folder: Path, validate_every: int, stop_after: int | None = None,
            checkpoint: Path | None = None) -> tuple[list, object, object]:
    """(every logged (step, metrics), the agent, its validation) of 20 smoke steps."""
    settings = TrainSettings(steps=20, batch_size=32, checkpoint_every=5, log_every=5, seed=3,
                             validate_every=validate_every, validation_episodes=4)
    checkpoint = checkpoint or folder / "unit.pt"
    validation = make_validation(environment("craftworld"), dataset, SOTA_PROTOCOLS, settings,
                                 EvalSettings(seed=3), "symbolic", checkpoint)
    logged: list[tuple[int, dict]] = []
    agent = new_agent()
    train(agent, BatchSampler(dataset, "train", "symbolic"), settings, checkpoint,
          log=lambda metrics, step: logged.append((step, dict(metrics))), progress=False,
          stop_after=stop_after, validation=validation)
    return logged, agent, validation


def losses(logged: list) -> list[tuple[int, dict]]:
    return [(step, {k: v for k, v in m.items() if k.startswith("losses/")})
            for step, m in logged if any(k.startswith("losses/") for k in m)]


def validations(logged: list) -> list[tuple[int, dict]]:
    return [(step, m) for step, m in logged if VALIDATION_SCORE in m]


def test_validation_leaves_the_training_trajectory_unchanged(dataset, tmp_path):
    """The same losses at every logged step and the same final weights, validation on or off;
    with it on, val/ metrics at every validate_every steps and a best.pt of the best score."""
    (tmp_path / "off").mkdir(), (tmp_path / "on").mkdir()
    plain, plain_agent, none = trained(dataset, tmp_path / "off", validate_every=0)
    watched, watched_agent, validation = trained(dataset, tmp_path / "on", validate_every=5)
    assert none is None
    assert losses(watched) == losses(plain) and len(losses(plain)) == 4
    for key, tensor in plain_agent.model.state_dict().items():
        assert torch.equal(tensor, watched_agent.model.state_dict()[key]), key
    points = validations(watched)
    assert [step for step, _ in points] == [5, 10, 15, 20]
    for step, metrics in points:
        assert metrics["val/samples"] == step * 32
        assert 0.0 <= metrics[VALIDATION_SCORE] <= 1.0
        assert {"val/1_1/success_rate", "val/2_2/success_rate"} <= set(metrics)
    best = load_checkpoint(new_agent(), validation.best_path)
    scores = [metrics[VALIDATION_SCORE] for _, metrics in points]
    assert best["validation_success"] == max(scores)
    assert best["step"] == points[scores.index(max(scores))][0]  # the earliest of the best
    assert validation.best_path == best_checkpoint(tmp_path / "on" / "unit.pt")
    assert validation.best_path.name == "unit.best.pt"


def test_validation_is_the_same_after_a_resume(dataset, tmp_path):
    """A unit interrupted at step 10 and resumed logs the validations and keeps the best.pt of
    an uninterrupted one: the best so far travels in the checkpoint."""
    (tmp_path / "whole").mkdir(), (tmp_path / "cut").mkdir()
    whole, _, whole_validation = trained(dataset, tmp_path / "whole", validate_every=5)
    first, _, _ = trained(dataset, tmp_path / "cut", validate_every=5, stop_after=10)
    second, _, cut_validation = trained(dataset, tmp_path / "cut", validate_every=5)
    assert validations(first) + validations(second) == validations(whole)
    expected = load_checkpoint(new_agent(), whole_validation.best_path)
    assert load_checkpoint(new_agent(), cut_validation.best_path) == expected


def test_validation_episodes_come_from_the_validation_split(dataset):
    """The references are the validation samples' own (never a test reference), grouped by the
    number of skills; validation runs with the test references gone."""
    import dataclasses

    references = validation_references(dataset)
    rows = dataset.split_indices("validation")
    pool = {bytes(row) for row in dataset.roles["reference"].initial[rows]}
    tests = {bytes(row) for block in dataset.test_references.values() for row in block.initial}
    for n, block in references.items():
        assert ((block.skills >= 0).sum(axis=1) == n).all()
        assert {bytes(row) for row in block.initial} <= pool
        assert not {bytes(row) for row in block.initial} & tests
    assert sum(len(b.initial) for b in references.values()) == len(rows)
    blind = dataclasses.replace(dataset, test_references={})
    settings = TrainSettings(steps=1, validate_every=1, validation_episodes=3)
    validation = make_validation(environment("craftworld"), blind, ("1,1",), settings,
                                 EvalSettings(seed=0), "symbolic", Path("unused.pt"))
    agent = new_agent()
    agent.eval_mode()
    first, again = validation.score(agent), validation.score(agent)
    assert first == again and set(first) == {"val/1_1/success_rate", VALIDATION_SCORE}


def test_validation_protocols_follow_the_training_lists():
    env = environment("craftworld")
    names = [p.name for p in validation_protocols(env, SOTA_PROTOCOLS, {1, 2, 3})]
    assert names == ["1,1", "2,2"]
    assert [p.name for p in validation_protocols(env, ("8-skills",), {1, 2, 3})] == ["1-skills"]
    assert validation_seed(0) != 0 and validation_seed(0) == validation_seed(0)
    assert validation_seed(0) != validation_seed(1)


def test_train_settings_for_validation_are_checked():
    with pytest.raises(BenchError, match="eval_checkpoint 'best' needs validation"):
        TrainSettings(eval_checkpoint="best")
    with pytest.raises(BenchError, match="eval_checkpoint = 'first'; allowed: one of 'last', "
                                         "'best'"):
        TrainSettings(eval_checkpoint="first", validate_every=5)
    with pytest.raises(BenchError, match=r"validate_every = -1; allowed: an integer in 0\.\."):
        TrainSettings(validate_every=-1)
    with pytest.raises(BenchError, match=r"validation_episodes = 0; allowed: an integer in "
                                         r"1\.\.100000 \(limit MAX_EPISODES\)"):
        TrainSettings(validation_episodes=0)
    with pytest.raises(BenchError, match=r"rollout_episodes = 99; allowed: an integer in 0\.\.16"):
        TrainSettings(rollout_episodes=99)


def test_unit_keys_leave_out_what_changes_no_result():
    """Rollout pictures never enter a key; the validation settings only while validation is
    on, so a preset that spells out the defaults keeps its stored runs' keys."""
    base = {"steps": 20, "batch_size": 32}
    assert key_train({**base, "rollout_episodes": 0, "rollout_protocol": "1,1"}) == base
    assert key_train({**base, "validate_every": 0, "validation_episodes": 8,
                      "eval_checkpoint": "last"}) == base
    on = {**base, "validate_every": 10, "validation_episodes": 8}
    assert key_train(on) == on


def test_finished_unit_keeps_its_best_weights_once(tmp_path):
    checkpoint = tmp_path / "KEY.pt"
    best = best_checkpoint(checkpoint)
    best.write_bytes(b"weights")
    keep_best_once(checkpoint, "run123")
    assert not best.exists()
    assert "run123" in (tmp_path / "KEY.best.pt.txt").read_text()


@pytest.fixture(scope="module")
def nav_dataset(tmp_path_factory):
    from benchmark.navigation.data import NavDataset, NavDatasetConfig, make_dataset

    config = NavDatasetConfig(num_samples=256, num_maps=16)
    folder, _ = make_dataset(config, tmp_path_factory.mktemp("nav-data"), progress=False)
    return NavDataset.load(folder)


def test_navigation_validation_runs_the_validation_tasks(nav_dataset):
    from benchmark.navigation.protocols import NavEvalSettings

    env = environment("navigation")
    settings = TrainSettings(steps=1, validate_every=1, validation_episodes=6)
    validation = make_validation(env, nav_dataset, ("procedural",), settings,
                                 NavEvalSettings(seed=0), "image", Path("unused.pt"))
    agent = get_agent("cpv-full")(make_config("cpv-full", {}),
                                  env.observation_shape("image", nav_dataset), "cpu", 0)
    agent.eval_mode()
    first = validation.score(agent)
    assert set(first) == {VALIDATION_SCORE}
    assert first == validation.score(agent)
    assert math.isclose(first[VALIDATION_SCORE] * 6, round(first[VALIDATION_SCORE] * 6))
    assert np.isfinite(first[VALIDATION_SCORE])
