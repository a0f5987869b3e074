"""SKILL's training modes as the paper's Figure 3 (training_modes "acting"): a sample's mode
picks the episode its current branch acts in, and the batch carries that episode's frames and
its expert's action at its own time t. Checked against the real smoke dataset's episodes."""

from __future__ import annotations

import numpy as np
import pytest

from benchmark.data.batches import MODE_SUFFIXES, BatchSampler
from benchmark.data.dataset import CraftDataset

MODES = ("original", "skill", "knowledge")


@pytest.fixture(scope="module")
def drawn(smoke_dataset):
    dataset = CraftDataset.load(smoke_dataset)
    sampler = BatchSampler(dataset, "train", "symbolic", partners=True)
    return dataset, sampler, sampler.packed_batch(np.random.default_rng(3), 96)


def acting_role(packed: dict[str, np.ndarray], row: int) -> str:
    demo_role = "reference" if packed["swapped"][row] else "current"
    return demo_role + MODE_SUFFIXES[packed["mode"][row]]


def test_every_mode_is_drawn(drawn):
    _, _, packed = drawn
    assert set(packed["mode"].tolist()) == {0, 1, 2}


def test_the_mode_selects_the_acting_episode_and_its_label(drawn):
    _, sampler, packed = drawn
    for row in range(len(packed["mode"])):
        role, sample = acting_role(packed, row), packed["sample"][row]
        frames, offsets = sampler.frames[role]
        actions, action_offsets = sampler.actions[role]
        episode = frames[offsets[sample] : offsets[sample + 1]]
        assert np.array_equal(packed["acting_start"][row], episode[0])
        assert np.array_equal(packed["acting_end"][row], episode[-1])
        # frame t and the action taken there come from the same time of that episode
        times = [t for t in range(len(episode) - 1)
                 if np.array_equal(episode[t], packed["acting_current"][row])
                 and actions[action_offsets[sample] + t] == packed["acting_action"][row]]
        assert times, (row, role)


def test_original_mode_acts_in_the_demonstration_itself(drawn):
    _, _, packed = drawn
    rows = packed["mode"] == 0
    for key in ("start", "current", "end"):
        assert np.array_equal(packed[f"acting_{key}"][rows], packed[key][rows])
    assert np.array_equal(packed["acting_action"][rows], packed["action"][rows])


def test_partner_modes_act_in_the_demonstrations_partners(drawn):
    """Skill mode: the skill partner (the same skill list, another world); knowledge mode: the
    knowledge partner (the same first world, another skill list)."""
    dataset, _, packed = drawn
    for row in np.nonzero(packed["mode"] > 0)[0]:
        kind = MODES[packed["mode"][row]]
        assert np.array_equal(packed["acting_start"][row], packed[f"{kind}_start"][row])
        demo_role = "reference" if packed["swapped"][row] else "current"
        sample = packed["sample"][row]
        same_skills = np.array_equal(dataset.roles[demo_role].skills[sample],
                                     dataset.roles[acting_role(packed, row)].skills[sample])
        same_world = np.array_equal(packed["start"][row], packed["acting_start"][row])
        assert (same_skills, same_world) == ((True, False) if kind == "skill"
                                             else (False, True)), (row, kind)


def test_the_batch_renders_the_acting_episode(drawn):
    _, sampler, _ = drawn
    batch = sampler.batch(np.random.default_rng(3), 96)
    assert batch["acting_current"].shape == batch["current"].shape
    assert batch["acting_action"].dtype == batch["action"].dtype
    original = batch["mode"] == 0
    assert (batch["acting_current"][original] == batch["current"][original]).all()


def test_the_reference_and_the_demonstration_are_a_skill_pair(drawn):
    """What SKILL's gate_scope 'all' gates the policy losses by: CraftWorld's reference has the
    demonstration's skill list in another world."""
    dataset, _, packed = drawn
    assert (packed["policy_pair"] == MODES.index("skill")).all()
    for row in range(len(packed["mode"])):
        sample = packed["sample"][row]
        assert np.array_equal(dataset.roles["current"].skills[sample],
                              dataset.roles["reference"].skills[sample])
        assert not np.array_equal(packed["start"][row], packed["ref_start"][row])
