"""The disentanglement analysis tells a disentangled latent's parts apart.

Our trained SKILL runs get equal probe accuracies and a reconstruction ratio of about 1 from
both parts. These tests make sure that result comes from the trained models and not from the
analysis: a real SkillAgent gets a hand-made ``embed`` whose skill part depends only on the skill
and whose knowledge part depends only on the world, and the real ``disentanglement`` has to
report that. Swapping the parts has to flip what it reports.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from benchmark.agents import get_agent, make_config
from skill.analysis import (
    HAND_BUILT_SKILL_SIZE,
    AnalysisSettings,
    disentanglement,
    hand_built_parts,
)

# Every analysis here trains probes and decoders: minutes in all, so `make check` runs them.
pytestmark = pytest.mark.slow
SHAPE = (9, 11, 10)  # symbolic frames (C, H, W): plane 0 the agent, plane c objects of code c
LATENT = hand_built_parts(torch.zeros(1, *SHAPE), torch.zeros(1, *SHAPE)).shape[1]
# Small enough for about 8 s per analysis on one busy core, large enough for the decoder of
# the first frame to learn more than the empty pair.
SETTINGS = AnalysisSettings(demonstrations=400, held_out=100, probe_steps=200,
                            decoder_steps=300, batch_size=32, decoder_channels=8,
                            validation=60, decoder_check_every=50)
NO_CEILING = dataclasses.replace(SETTINGS, ceiling=False)


def hand_made_agent(skill_first: bool):
    """A real SKILL agent whose latent is skill.analysis.hand_built_parts, [skill features,
    knowledge features] (or, with ``skill_first`` False, the parts swapped: its u_s holds the
    world and its u_k the skill)."""
    skill_dim = HAND_BUILT_SKILL_SIZE
    first_size = skill_dim if skill_first else LATENT - skill_dim
    config = make_config("skill-fs", {"latent_dim": LATENT,
                                      "skill_ratio": first_size / LATENT, "hidden_dim": 8})
    agent = get_agent("skill-fs")(config, SHAPE, seed=0)
    assert agent.config.skill_size == first_size

    def embed(first: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        latent = hand_built_parts(first, last)
        return latent if skill_first else torch.cat([latent[:, skill_dim:],
                                                     latent[:, :skill_dim]], 1)

    agent.embed = embed
    return agent


@pytest.fixture(scope="module")
def results(torch_one_thread):
    out = {}
    # The ceiling is the same hand-built encoder's whatever the agent: analysed once.
    for skill_first, settings in ((True, SETTINGS), (False, NO_CEILING)):
        metrics, _ = disentanglement(hand_made_agent(skill_first), "symbolic", settings)
        out[skill_first] = metrics
    untrained = get_agent("skill-fs")(make_config("skill-fs"), SHAPE, seed=0)
    out["untrained"], _ = disentanglement(untrained, "symbolic", NO_CEILING)
    return out


def test_skill_part_predicts_the_skill_and_knowledge_part_does_not(results):
    metrics = results[True]
    # Measured 0.92 (seeds 0-2: 0.91-0.93). Not 1: in some demonstrations the expert also
    # changes other counts on its way (bread, wheat, sticks), and a few of those count changes
    # are another skill's too.
    assert metrics["analysis/probe_accuracy_skill"] >= 0.85
    # Measured 0.19 (seeds 0-2: 0.19-0.20), chance 0.2; 0.35 is about 3.7 binomial standard
    # deviations above chance on 100 held-out demonstrations.
    assert metrics["analysis/probe_accuracy_knowledge"] <= 0.35


def test_knowledge_part_rebuilds_the_frames_better(results):
    metrics = results[True]
    skill = metrics["analysis/reconstruction_loss_skill"]
    knowledge = metrics["analysis/reconstruction_loss_knowledge"]
    # Measured: skill 0.276, knowledge 0.166, ratio 1.66 (seeds 0-2: 1.60-1.66). A decoder
    # trained on masked L1 itself paints the pair (nearly) empty whatever its part: skill 0.179,
    # knowledge 0.174, ratio 1.03, about the empty pair's 0.183 and our trained runs'
    # 0.172-0.184. At the default settings (2,500 demonstrations, 600 steps of 128, 16
    # channels) the knowledge part reaches 0.079, the skill part 0.264, ratio 3.36.
    assert metrics["analysis/reconstruction_ratio_skill_to_knowledge"] == pytest.approx(
        skill / knowledge)
    assert skill / knowledge >= 1.3


def test_swapping_the_parts_flips_the_verdict(results):
    metrics = results[False]
    # Measured: probe skill 0.26, knowledge 0.92; ratio 0.60.
    assert metrics["analysis/probe_accuracy_skill"] <= 0.35
    assert metrics["analysis/probe_accuracy_knowledge"] >= 0.85
    assert metrics["analysis/reconstruction_ratio_skill_to_knowledge"] <= 1 / 1.3


def test_the_ceiling_is_the_hand_built_encoders_own_analysis(results):
    """Beside every number stands the hand-built encoder's (analysis/ceiling_*): analysing that
    very encoder gives its own ceiling back, number for number."""
    metrics = results[True]
    ours = {key: value for key, value in metrics.items()
            if key.startswith("analysis/") and "ceiling" not in key and "chance" not in key}
    assert len(ours) == 11  # 4 probes, 3 losses, 3 best steps, the ratio
    for key, value in ours.items():
        assert metrics[key.replace("analysis/", "analysis/ceiling_")] == value, key


def test_an_untrained_encoder_is_not_reported_as_split(results):
    """A real SKILL agent's untrained (random) encoder: both parts hold a little of the skill
    and rebuild the frames alike. Measured (seed 0): probes 0.28 / 0.34, ratio 1.02."""
    metrics = results["untrained"]
    assert 0.77 < metrics["analysis/reconstruction_ratio_skill_to_knowledge"] < 1.3
    assert (metrics["analysis/probe_accuracy_skill"]
            - metrics["analysis/probe_accuracy_knowledge"]) < 0.3
    assert "analysis/ceiling_reconstruction_ratio_skill_to_knowledge" not in metrics


def test_the_probe_without_standardisation_is_reported(results):
    metrics = results[True]
    # Measured 0.92 and 0.21: the hand-built parts' scales do not hide what they hold.
    assert metrics["analysis/probe_accuracy_skill_unstandardised"] >= 0.85
    assert metrics["analysis/probe_accuracy_knowledge_unstandardised"] <= 0.35


def test_a_preset_sets_the_decoder_width(monkeypatch):
    """decoder_channels from a preset's [*.analysis] table reaches the analysis decoder (the
    table goes to AnalysisSettings(**table) unchanged)."""
    import skill.analysis

    widths = []
    real = skill.analysis.Decoder

    def spy(*args):
        widths.append(args[4])
        return real(*args)

    monkeypatch.setattr(skill.analysis, "Decoder", spy)
    agent = get_agent("skill-fs")(make_config("skill-fs"), SHAPE, seed=0)
    agent.analyse("symbolic", {"demonstrations": 40, "held_out": 10, "probe_steps": 1,
                               "decoder_steps": 1, "batch_size": 8, "decoder_channels": 4})
    assert widths == [4] * 6  # full, skill and knowledge parts, of the agent and the ceiling
    assert AnalysisSettings().decoder_channels == 16


def test_a_constant_dimension_does_not_blind_the_probe():
    """A part with one constant dimension (a dead latent unit) still shows what its other
    dimensions hold; the probe used to divide it by a std clamped at 1e-6 and sit at chance."""
    from skill.analysis import train_probe

    generator = torch.Generator().manual_seed(0)
    labels = torch.arange(400) % 5
    separable = torch.nn.functional.one_hot(labels, 5).float() + 0.01 * torch.randn(
        400, 5, generator=generator)
    for constant in (0.0, 0.3, 1.0):
        features = torch.cat([separable, torch.full((400, 1), constant)], 1)
        accuracy = train_probe(features, labels, slice(100, None), slice(0, 100), 200,
                               generator, 5)
        assert accuracy > 0.9, (constant, accuracy)
