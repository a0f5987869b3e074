"""SKILL: the gradient gating of the gated VAEs, their reconstruction loss, the dynamic loss and
bad configurations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmark.agents import available_agents, get_agent, make_config
from benchmark.craftworld.core import pack_states, random_worlds
from benchmark.data.batches import (
    ACTING_KEYS,
    FRAME_KEYS,
    PARTNER_KEYS,
    PARTNER_PAIR_KEYS,
    TorchRenderer,
)
from benchmark.errors import BenchError
from skill.agent import (
    MODE_KNOWLEDGE,
    MODE_ORIGINAL,
    MODE_SKILL,
    GatedVAEDecoder,
    SkillConfig,
    gate,
    masked_l1,
    mode_weights,
    partition_mask,
    reconstruction_losses,
)

SHAPE = (9, 11, 10)
SKILL_AGENTS = [name for name in available_agents() if name.startswith("skill")]


def batch_of(mode: int, size: int = 6, seed: int = 0,
             ref_mode: int | None = None) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    batch = {key: (torch.rand((size, *SHAPE), generator=generator) > 0.7).float()
             for key in FRAME_KEYS + PARTNER_KEYS + PARTNER_PAIR_KEYS + ACTING_KEYS}
    batch["action"] = torch.randint(0, 6, (size,), generator=generator)
    batch["acting_action"] = torch.randint(0, 6, (size,), generator=generator)
    batch["policy_pair"] = torch.full((size,), MODE_SKILL, dtype=torch.int64)  # CraftWorld's
    batch["mode"] = torch.full((size,), mode, dtype=torch.int64)
    batch["ref_mode"] = torch.full((size,), mode if ref_mode is None else ref_mode,
                                   dtype=torch.int64)
    return batch


def latent_gradients(name: str, mode: int, loss: str, ref_mode: int | None = None,
                     overrides: dict | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradient norms of one loss on the encoder rows that produce u_s and u_k (mean and
    log-variance rows alike): the weights that only produce one part of the latent."""
    agent = get_agent(name)(make_config(name, overrides or {}), SHAPE, seed=0)
    agent.model.train()
    torch.manual_seed(0)
    agent.losses(batch_of(mode, ref_mode=ref_mode))[loss].backward()
    config = agent.config
    rows = agent.model.plan_encoder.linear.weight.grad
    skill_rows = torch.cat([rows[: config.skill_size],
                            rows[config.latent_dim : config.latent_dim + config.skill_size]])
    knowledge_rows = torch.cat([rows[config.skill_size : config.latent_dim],
                                rows[config.latent_dim + config.skill_size :]])
    return skill_rows.abs().sum(), knowledge_rows.abs().sum()


@pytest.mark.parametrize("name", ["skill", "skill-fs", "skill-fs-kl"])
def test_reconstruction_of_a_skill_pair_reaches_only_the_skill_part(name):
    skill, knowledge = latent_gradients(name, MODE_SKILL, "losses/reconstruction")
    assert skill > 0
    assert knowledge == 0


@pytest.mark.parametrize("name", ["skill", "skill-fs", "skill-fs-sl"])
def test_reconstruction_of_a_knowledge_pair_reaches_only_the_knowledge_part(name):
    skill, knowledge = latent_gradients(name, MODE_KNOWLEDGE, "losses/reconstruction")
    assert skill == 0
    assert knowledge > 0


@pytest.mark.parametrize("name", ["skill", "skill-fs"])
def test_reconstruction_of_an_original_pair_reaches_both_parts(name):
    skill, knowledge = latent_gradients(name, MODE_ORIGINAL, "losses/reconstruction")
    assert skill > 0 and knowledge > 0


def test_each_branch_is_gated_by_its_own_pair_type():
    # Reference branch: a skill pair; current branch: a knowledge pair, in the same samples.
    skill, knowledge = latent_gradients("skill-fs", MODE_KNOWLEDGE,
                                        "losses/reconstruction_reference", MODE_SKILL)
    assert skill > 0 and knowledge == 0
    skill, knowledge = latent_gradients("skill-fs", MODE_KNOWLEDGE,
                                        "losses/reconstruction_current", MODE_SKILL)
    assert skill == 0 and knowledge > 0


@pytest.mark.parametrize(("mode", "skill_open", "knowledge_open"), [
    (MODE_ORIGINAL, True, True), (MODE_SKILL, True, False), (MODE_KNOWLEDGE, False, True)])
def test_trained_cross_entropy_is_gated_like_masked_l1(mode, skill_open, knowledge_open):
    # The default objective (reconstruction_loss "bce") goes through the same gates as the
    # logged masked L1 above: the gate acts on the latent, before any loss.
    assert make_config("skill-fs").reconstruction_loss == "bce"
    skill, knowledge = latent_gradients("skill-fs", mode, "losses/reconstruction_bce")
    assert (skill > 0) == skill_open and (knowledge > 0) == knowledge_open


@pytest.mark.parametrize("mode", [MODE_ORIGINAL, MODE_SKILL, MODE_KNOWLEDGE])
def test_policy_loss_reaches_both_parts_when_only_the_reconstruction_is_gated(mode):
    skill, knowledge = latent_gradients("skill-fs", mode, "losses/action",
                                        overrides={"gate_scope": "reconstruction"})
    assert skill > 0 and knowledge > 0


POLICY_LOSSES = ("losses/action", "losses/pair", "losses/composition")


@pytest.mark.parametrize("loss", POLICY_LOSSES)
@pytest.mark.parametrize("mode", [MODE_ORIGINAL, MODE_SKILL, MODE_KNOWLEDGE])
def test_gate_scope_all_gates_the_policy_losses_to_their_pairs_part(loss, mode):
    """L_a, L_P and L_C read the reference against the demonstration (the same skill list in
    another world): a skill pair whatever mode picks the reconstruction target."""
    skill, knowledge = latent_gradients("skill-fs", mode, loss,
                                        overrides={"gate_scope": "all"})
    assert skill > 0 and knowledge == 0


@pytest.mark.parametrize("loss", POLICY_LOSSES)
@pytest.mark.parametrize(("mode", "skill_open", "knowledge_open"), [
    (MODE_ORIGINAL, True, False), (MODE_SKILL, True, False), (MODE_KNOWLEDGE, False, True)])
def test_gate_scope_all_with_acting_modes_gates_by_the_acting_episode(loss, mode, skill_open,
                                                                     knowledge_open):
    """Acting in the knowledge partner (same world, another skill list) makes the pair a
    knowledge pair; the demonstration and the skill partner share the reference's skills."""
    skill, knowledge = latent_gradients("skill-fs", mode, loss, overrides={
        "gate_scope": "all", "training_modes": "acting"})
    assert (skill > 0) == skill_open and (knowledge > 0) == knowledge_open


@pytest.mark.parametrize("training_modes", ["target", "acting"])
@pytest.mark.parametrize(("mode", "skill_open", "knowledge_open"), [
    (MODE_ORIGINAL, True, True), (MODE_SKILL, True, False), (MODE_KNOWLEDGE, False, True)])
def test_gate_scope_all_keeps_the_reconstruction_gates(training_modes, mode, skill_open,
                                                       knowledge_open):
    skill, knowledge = latent_gradients("skill-fs", mode, "losses/reconstruction", overrides={
        "gate_scope": "all", "training_modes": training_modes})
    assert (skill > 0) == skill_open and (knowledge > 0) == knowledge_open


@pytest.mark.parametrize("loss", POLICY_LOSSES)
def test_gate_scope_all_gates_nothing_where_the_reference_shares_both(loss):
    """Navigation's reference is the episode's own task (its batches carry no policy_pair):
    an original pair, whose losses reach both parts."""
    agent = get_agent("skill-fs")(make_config("skill-fs", {"gate_scope": "all"}), SHAPE, seed=0)
    batch = {key: value for key, value in batch_of(MODE_SKILL).items() if key != "policy_pair"}
    agent.losses(batch)[loss].backward()
    rows = agent.model.plan_encoder.linear.weight.grad[: agent.config.latent_dim]
    size = agent.config.skill_size
    assert rows[:size].abs().sum() > 0 and rows[size:].abs().sum() > 0


@pytest.mark.parametrize("loss", POLICY_LOSSES)
def test_gate_scope_reconstruction_leaves_the_policy_losses_ungated(loss):
    skill, knowledge = latent_gradients("skill-fs", MODE_KNOWLEDGE, loss, overrides={
        "gate_scope": "reconstruction", "training_modes": "acting"})
    assert skill > 0 and knowledge > 0


def test_gate_scope_all_changes_no_value():
    """The gate masks gradients only: the losses' values (the policy's input) are the same."""
    batch = batch_of(MODE_SKILL)
    values = {}
    for scope in ("reconstruction", "all"):
        agent = get_agent("skill-fs")(make_config("skill-fs", {"gate_scope": scope}), SHAPE,
                                      seed=0)
        values[scope] = {key: float(value.detach()) for key, value in agent.losses(batch).items()}
    assert values["all"] == values["reconstruction"]


def test_similarity_loss_pulls_each_part_to_its_own_partner():
    """The skill part of the demonstration's latent meets its skill partner's, the knowledge
    part its knowledge partner's: the partners' other parts get no gradient."""
    from skill.agent import partner_terms

    config = SkillConfig(latent_dim=8, skill_ratio=0.5)
    generator = torch.Generator().manual_seed(0)
    demo, skill_partner, knowledge_partner = (
        torch.randn(16, 8, generator=generator, requires_grad=True) for _ in range(3))
    partner_terms(demo, skill_partner, knowledge_partner, config)["losses/similarity"].backward()
    assert demo.grad[:, :4].abs().sum() > 0 and demo.grad[:, 4:].abs().sum() > 0
    assert skill_partner.grad[:, :4].abs().sum() > 0
    assert torch.equal(skill_partner.grad[:, 4:], torch.zeros(16, 4))
    assert torch.equal(knowledge_partner.grad[:, :4], torch.zeros(16, 4))
    assert knowledge_partner.grad[:, 4:].abs().sum() > 0


def test_similarity_loss_does_not_saturate():
    """InfoNCE keeps a gradient when every partner is already nearer than every negative by a
    wide margin (where a margin-1 triplet has none)."""
    from skill.losses import info_nce

    anchors = torch.eye(8) * 3
    positives = (anchors + 0.1 * torch.randn(8, 8, generator=torch.Generator().manual_seed(0))
                 ).requires_grad_()
    info_nce(anchors, positives, 0.5).backward()
    assert positives.grad.abs().sum() > 1e-4


def test_partner_distances_are_relative_to_a_random_sample():
    from skill.losses import relative_distance

    generator = torch.Generator().manual_seed(0)
    part = torch.randn(512, 6, generator=generator)
    assert float(relative_distance(part, part)) == 0.0
    stranger = torch.randn(512, 6, generator=generator)
    assert 0.9 < float(relative_distance(part, stranger)) < 1.1
    assert float(relative_distance(part, part + 0.1 * stranger)) < 0.1


def test_partner_distances_and_similarity_are_logged_with_partner_pairs():
    agent = get_agent("skill-fs")(make_config("skill-fs"), SHAPE, seed=0)
    values = agent.train_step(batch_of(MODE_ORIGINAL))
    for part in ("skill", "knowledge"):
        for partner in ("skill", "knowledge"):
            assert values[f"metrics/partner_distance_{part}_part_to_{partner}_partner"] > 0
    assert values["losses/similarity"] > 0
    navigation_like = {key: value for key, value in batch_of(MODE_ORIGINAL).items()
                       if key not in PARTNER_PAIR_KEYS}
    assert "losses/similarity" not in agent.train_step(navigation_like)


@pytest.mark.parametrize(("training_modes", "read", "ignored"), [
    ("target", ("current", "action"), ("acting_current", "acting_action")),
    ("acting", ("acting_current", "acting_action"), ("current", "action"))])
def test_training_modes_pick_the_frames_and_label_the_policy_reads(training_modes, read,
                                                                   ignored):
    agent = get_agent("skill-fs")(make_config("skill-fs", {"training_modes": training_modes}),
                                  SHAPE, seed=0)
    batch = batch_of(MODE_SKILL)
    base = float(agent.losses(batch)["losses/action"].detach())
    for frame_key, label_key, changes in ((*read, True), (*ignored, False)):
        changed = dict(batch, **{frame_key: 1 - batch[frame_key],
                                 label_key: (batch[label_key] + 1) % 6})
        assert (float(agent.losses(changed)["losses/action"].detach()) != base) == changes


def test_acting_modes_need_the_acting_episode_in_the_batch():
    agent = get_agent("skill-fs")(make_config("skill-fs", {"training_modes": "acting"}),
                                  SHAPE, seed=0)
    batch = {key: value for key, value in batch_of(MODE_SKILL).items()
             if key not in ACTING_KEYS}
    with pytest.raises(BenchError, match="acting_start"):
        agent.losses(batch)


def test_new_options_are_later_fields_and_the_chosen_defaults_are_in_unit_keys():
    """gate_scope, training_modes and the similarity loss are later fields of SkillConfig, at
    defaults that keep the old behaviour. The variants' chosen defaults (gate_scope 'all',
    similarity 0.3) are plain fields: always in the unit key, so a run stored under the old
    behaviour is never taken for one of them; options left at the old behaviour stay out."""
    from dataclasses import asdict, fields

    from benchmark.agents import LATER_FIELD, key_config

    later = {field.name: field.default for field in fields(SkillConfig)
             if field.metadata.get(LATER_FIELD)}
    assert later == {"gate_scope": "reconstruction", "training_modes": "target",
                     "similarity_weight": 0.0, "similarity_temperature": 0.1,
                     "policy_hidden_layers": 4, "plan_inputs": "stacked"}
    for name in SKILL_AGENTS:
        key = key_config(name, asdict(make_config(name)))
        assert key["gate_scope"] == "all" and key["similarity_weight"] == 0.3, name
        assert not {"training_modes", "similarity_temperature", "policy_hidden_layers",
                    "plan_inputs"} & set(key)
        acting = key_config(name, asdict(make_config(name, {"training_modes": "acting"})))
        assert acting["training_modes"] == "acting"


def test_gate_mixes_modes_per_sample_inside_one_batch():
    latent = torch.randn(3, 4, requires_grad=True)
    mask = partition_mask(torch.tensor([MODE_ORIGINAL, MODE_SKILL, MODE_KNOWLEDGE]), 4, 1)
    gated = gate(latent, mask)
    assert torch.equal(gated, latent)  # same values: only the gradient is masked
    gated.sum().backward()
    expected = torch.tensor([[1.0, 1, 1, 1], [1, 0, 0, 0], [0, 1, 1, 1]])
    assert torch.equal(latent.grad, expected)


def test_dynamic_loss_readings():
    modes = torch.tensor([MODE_ORIGINAL, MODE_SKILL, MODE_KNOWLEDGE])
    config = SkillConfig(dynamic_loss=True, epsilon=0.1, action_weight=2.0,
                         reconstruction_weight=3.0)
    alpha, beta = mode_weights(modes, config)
    assert torch.allclose(alpha, torch.tensor([2.0, 0.2, 2.0]))  # equation 8: eps*alpha on S
    assert torch.allclose(beta, torch.tensor([3.0, 3.0, 0.3]))  # and eps*beta on K
    prose = SkillConfig(dynamic_loss=True, dynamic_loss_reading="prose", epsilon=0.1)
    alpha, beta = mode_weights(modes, prose)
    assert torch.allclose(alpha, torch.tensor([1.0, 1.0, 0.1]))
    assert torch.allclose(beta, torch.tensor([1.0, 0.1, 1.0]))
    alpha, beta = mode_weights(modes, SkillConfig(dynamic_loss=False))
    assert torch.equal(alpha, torch.ones(3)) and torch.equal(beta, torch.ones(3))


def test_variants_differ_where_the_spec_says():
    configs = {name: make_config(name) for name in SKILL_AGENTS}
    assert set(configs) == {"skill", "skill-no-ot", "skill-fs", "skill-fs-dl", "skill-fs-kl",
                            "skill-fs-sl"}
    assert configs["skill"].sample_latent and not configs["skill-fs"].sample_latent
    assert not configs["skill-no-ot"].use_current_state
    assert configs["skill-fs-dl"].dynamic_loss and not configs["skill-fs"].dynamic_loss
    assert configs["skill-fs-kl"].skill_ratio == 0.25
    assert configs["skill-fs-sl"].skill_ratio == 0.75


@pytest.mark.parametrize("layers", [1, 2, 4])
def test_policy_has_the_hidden_layers_asked_for_and_trains_through_all(layers):
    agent = get_agent("skill-fs")(make_config("skill-fs", {"policy_hidden_layers": layers}),
                                  SHAPE, seed=0)
    linears = [module for module in agent.model.policy if isinstance(module, torch.nn.Linear)]
    assert len(linears) == layers + 1  # the hidden layers and the output layer
    assert linears[-1].out_features == 6
    losses = agent.losses(batch_of(MODE_ORIGINAL))
    losses["losses/total"].backward()
    assert all(layer.weight.grad is not None for layer in linears)


def test_difference_plan_encoder_means_add_up_and_are_gated_per_part():
    """plan_inputs 'difference': g(a, b) + g(b, c) = g(a, c) for the means (no bias), "no
    change" has mean 0 and the log-variance bias; the gates reach the rows of each part."""
    agent = get_agent("skill-fs")(make_config("skill-fs", {"plan_inputs": "difference"}),
                                  SHAPE, seed=0)
    frames = batch_of(MODE_ORIGINAL)
    a, b, c = frames["ref_start"], frames["ref_current"], frames["ref_end"]
    with torch.no_grad():
        (ab, _), (bc, _), (ac, _) = (agent.model.encode(*pair) for pair in ((a, b), (b, c), (a, c)))
        still, still_log_variance = agent.model.encode(a, a)
    assert torch.allclose(ab + bc, ac, atol=1e-5) and not torch.allclose(ab, ac, atol=1e-3)
    assert torch.equal(still, torch.zeros_like(still))
    expected = agent.model.plan_encoder.log_variance.bias.clamp(-10, 10).expand_as(still)
    assert torch.allclose(still_log_variance, expected)
    agent.model.train()
    agent.losses(batch_of(MODE_SKILL))["losses/reconstruction"].backward()
    rows = agent.model.plan_encoder.mean.weight.grad.abs().sum(1)  # skill-fs: the means
    size = agent.config.skill_size
    assert rows[:size].sum() > 0 and rows[size:].sum() == 0  # a skill pair: u_s only


@pytest.mark.parametrize("overrides", [
    {"skill_ratio": 0.0}, {"skill_ratio": 1.0}, {"skill_ratio": 1.5},
    {"skill_ratio": 0.001}, {"skill_ratio": 0.999}, {"epsilon": -0.1},
    {"kl_weight": -1.0}, {"reconstruction_weight": -2}, {"dynamic_loss_reading": "both"},
    {"reconstruction_loss": "mse"}, {"policy_hidden_layers": 0},
    {"policy_hidden_layers": 17}, {"policy_hidden_layers": 2.5}, {"plan_inputs": "sum"},
])
def test_bad_configs_are_one_line_errors(overrides):
    with pytest.raises(BenchError) as error:
        make_config("skill", overrides)
    message = str(error.value)
    assert "\n" not in message
    assert str(next(iter(overrides.values()))) in message


def symbolic_pairs(count: int, seed: int) -> torch.Tensor:
    """(count, 18, 11, 10) real symbolic frame pairs of random worlds (about 43 of a pair's
    1980 values are objects)."""
    rng = np.random.default_rng(seed)
    render = TorchRenderer("symbolic")
    halves = []
    for _ in range(2):
        world = random_worlds(rng, count)
        halves.append(render(pack_states(world["grid"], world["agent"], world["holding"],
                                         world["hunger"])))
    return torch.cat(halves, 1)


def fitted_masked_l1(reconstruction_loss: str, steps: int = 150) -> tuple[float, float, float]:
    """(masked L1 after ``steps`` Adam steps of the agent's gated VAE decoder, the all-empty
    prediction's, the best code-blind prediction's) on 32 fixed latent codes -> 32 fixed
    symbolic pairs, trained on the agent's reconstruction loss of that name."""
    config = SkillConfig(decoder_channels=8, reconstruction_loss=reconstruction_loss)
    targets = symbolic_pairs(32, seed=0)
    codes = torch.randn(32, config.latent_dim, generator=torch.Generator().manual_seed(1))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        decoder = GatedVAEDecoder(config, (9, 11, 10))
    optimiser = torch.optim.Adam(decoder.parameters(), lr=config.learning_rate)
    for _ in range(steps):
        trained, _, _ = reconstruction_losses(decoder(codes), targets, config)
        optimiser.zero_grad()
        trained.mean().backward()
        optimiser.step()
    with torch.no_grad():
        fitted = masked_l1(decoder(codes), targets, config.empty_pixel_weight).mean()
    all_empty = masked_l1(torch.full_like(targets, -30.0), targets, config.empty_pixel_weight)
    # Without the code, masked L1's best call on a pixel is "object" where objects outweigh
    # empties there: where they are more common than empty_pixel_weight / (1 + it).
    share = (targets > 0).float().mean(0, keepdim=True).expand_as(targets)
    blind_logits = torch.where(share > config.empty_pixel_weight / (1 + config.empty_pixel_weight),
                               30.0, -30.0)
    blind = masked_l1(blind_logits, targets, config.empty_pixel_weight)
    return float(fitted), float(all_empty.mean()), float(blind.mean())


def test_decoder_learns_on_the_agents_reconstruction_loss(torch_one_thread):
    """The default loss (weighted cross-entropy) rebuilds the pairs from the codes. Measured
    (seeds 0-2 of the targets, codes and weights): 0.021, 0.023, 0.019 after 150 steps, against
    0.184 for the all-empty prediction and 0.169 for the best code-blind one (seed 0); the
    paper's masked L1 stays at 0.175 (next test). About 1.3 s on one busy core."""
    fitted, all_empty, blind = fitted_masked_l1("bce")
    assert 0.17 < all_empty < 0.2  # ~43 objects vs ~1937 empties at 0.1 a pair
    assert blind > 0.8 * all_empty  # measured 0.169: little to learn without the code
    assert fitted < 0.3 * blind, (fitted, blind)


def test_decoder_on_the_papers_masked_l1_collapses_to_all_empty(torch_one_thread):
    """Pins the known collapse of reconstruction_loss "l1" (why it is not the default): its
    sigmoid's gradient vanishes once a logit is negative and the empty pixels outweigh the
    objects, so the decoder paints the pairs empty whatever the code. Measured (seeds 0-2):
    0.175, 0.177, 0.171 after 150 steps, 0.95-0.98 of the all-empty prediction's (seed 0:
    0.184), above even the best code-blind prediction's (0.169)."""
    fitted, all_empty, _ = fitted_masked_l1("l1")
    assert fitted > 0.8 * all_empty, (fitted, all_empty)


def test_sampling_agent_acts_reproducibly_after_seeding():
    agent = get_agent("skill")(make_config("skill"), SHAPE, seed=0)
    batch = batch_of(MODE_ORIGINAL)

    def logits() -> torch.Tensor:
        task = agent.encode_task(batch["ref_start"], batch["ref_end"])
        return agent.action_logits(task, batch["start"], batch["current"])

    agent.seed_acting(4)
    first = logits()
    agent.seed_acting(4)
    assert torch.equal(first, logits())
    assert not torch.equal(first, logits())  # a new draw without reseeding


def test_disentanglement_analysis_reports_both_parts(tmp_path):
    from skill.analysis import AnalysisSettings, disentanglement

    agent = get_agent("skill-fs")(make_config("skill-fs"), SHAPE, seed=0)
    settings = AnalysisSettings(demonstrations=60, held_out=20, probe_steps=5, decoder_steps=2,
                                batch_size=16)
    metrics, figure = disentanglement(agent, "symbolic", settings)
    for part in ("skill", "knowledge"):
        assert 0.0 <= metrics[f"analysis/probe_accuracy_{part}"] <= 1.0
        assert metrics[f"analysis/reconstruction_loss_{part}"] > 0
    assert metrics["analysis/reconstruction_ratio_skill_to_knowledge"] == pytest.approx(
        metrics["analysis/reconstruction_loss_skill"]
        / metrics["analysis/reconstruction_loss_knowledge"])
    figure.savefig(tmp_path / "grid.png")
    assert (tmp_path / "grid.png").stat().st_size > 0
    # The same seed gives the same analysis.
    again, _ = disentanglement(agent, "symbolic", settings)
    assert again == metrics


def test_probe_has_one_output_per_class():
    """Navigation's probe has 4 classes, CraftWorld's 5; eight well-separated classes are
    learned (a probe fixed at NUM_SKILLS outputs could not even score labels above 4)."""
    from skill.analysis import train_probe

    generator = torch.Generator().manual_seed(0)
    labels = torch.arange(400) % 8
    features = torch.nn.functional.one_hot(labels, 8).float() + 0.01 * torch.randn(
        400, 8, generator=generator)
    train, test = slice(100, None), slice(0, 100)
    for classes in (None, 8, 11):
        accuracy = train_probe(features, labels, train, test, 200, generator, classes)
        assert accuracy > 0.9, (classes, accuracy)


def test_navigation_analysis_probes_its_four_directions(monkeypatch):
    from benchmark.navigation import analysis
    from benchmark.navigation.data import NavDatasetConfig
    from skill.analysis import AnalysisSettings

    seen = []
    real = analysis.train_probe

    def spy(*args, **kwargs):
        seen.append(args[6] if len(args) > 6 else kwargs.get("num_classes"))
        return real(*args, **kwargs)

    monkeypatch.setattr(analysis, "train_probe", spy)
    config = NavDatasetConfig(num_samples=64, num_maps=4)
    agent = get_agent("skill-fs")(make_config("skill-fs"), (3, config.grid_size, config.grid_size),
                                  seed=0)
    settings = AnalysisSettings(demonstrations=40, held_out=10, probe_steps=3, decoder_steps=1,
                                batch_size=8)
    metrics, _ = analysis.disentanglement(agent, config, settings)
    assert seen == [4, 4]
    assert 0.0 <= metrics["analysis/probe_accuracy_skill"] <= 1.0
