"""SKILL (Skill and Knowledge Independent Latent Learning) and its variants.

The plan encoder g is a VAE encoder: each pair of frames gives a mean and a log-variance per
latent dimension, and the latent u = [u_s, u_k] is hard-partitioned into a skill part and a
knowledge part. Two gated VAEs (the reference branch, input O^ref_0:T, and the current branch,
input O_0:t) reconstruct a target frame pair from u, one decoder per partition. A training
sample's target comes from the sample itself, its skill partner (same skill list, another world)
or its knowledge partner (same world, another skill list); the gate lets the reconstruction
gradient reach only the part of u that the pair shares. The policy sees the whole latent.

Reads top to bottom: config, networks, gating and losses, train step, acting side, variants.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import nn

from baselines.cpv import PLAN_INPUTS, Encoder, kaiming_init, triplet_loss
from benchmark import schema
from benchmark.agents import LATER_FIELD, NUM_ACTIONS, Agent, register_agent
from benchmark.errors import BenchError
from skill.losses import Decoder, info_nce, masked_l1, relative_distance, weighted_bce

DL_READINGS = ("equation", "prose")
COMPOSITION_FORMS = ("reference", "demonstration")
RECONSTRUCTION_LOSSES = ("bce", "l1")
GATE_SCOPES = ("reconstruction", "all")
TRAINING_MODES = ("target", "acting")
MODE_ORIGINAL, MODE_SKILL, MODE_KNOWLEDGE = 0, 1, 2


@dataclass
class SkillConfig:
    learning_rate: schema.Rate = 1e-3
    """Adam learning rate."""
    latent_dim: schema.Width = 256
    """Size of the task latent u = [u_s, u_k]."""
    skill_ratio: schema.number(gt=0, lt=1) = 0.5
    """Share of the latent that is the skill part u_s (the paper keeps the parts equal)."""
    hidden_dim: schema.Width = 256
    """Width of the policy's hidden layers and of the current-state branch."""
    sample_latent: bool = True
    """Reparameterised samples of u (False: fixed sampling, the mean; training and evaluation)."""
    use_current_state: bool = True
    """The current-state branch f(O_t) (False: the policy sees only the to-do vector)."""
    dynamic_loss: bool = False
    """Dynamic loss weighting L_G by pair type (equation 8 of the paper)."""
    dynamic_loss_reading: Literal[DL_READINGS] = "equation"
    """'equation': skill pairs eps*alpha*L_a + beta*L_rec, knowledge pairs alpha*L_a +
    eps*beta*L_rec (equation 8); 'prose': the opposite, as the paper's text argues."""
    epsilon: schema.Weight = 0.1
    """The small factor of the dynamic loss."""
    action_weight: schema.Weight = 1.0
    """alpha: weight of the policy loss."""
    reconstruction_weight: schema.Weight = 1.0
    """beta: weight of the reconstruction loss."""
    kl_weight: schema.Weight = 1e-4
    """Weight of the KL term to N(0, I) (the paper names a VAE but no weight)."""
    pair_loss_weight: schema.Weight = 1.0
    """L_P: g(O_0:T) close to g(O^ref_0:T) (triplet margin, as CPV)."""
    composition_loss_weight: schema.Weight = 1.0
    """Weight of L_C (triplet margin, as CPV)."""
    composition_form: Literal[COMPOSITION_FORMS] = "reference"
    """L_C's form: 'reference' as the paper writes it, g(O_0:t) + g(O^ref_t:T) close to
    g(O^ref_0:T) (the reference frame at the same share of its length stands in for t);
    'demonstration' as CPV, g(O_0:t) + g(O_t:T) close to g(O_0:T)."""
    margin: schema.Weight = 1.0
    """Margin of both triplet losses."""
    empty_pixel_weight: schema.Weight = 0.1
    """Weight of empty (zero) target pixels in the reconstruction losses (masked L1 and the
    weighted cross-entropy alike). The paper masks them out entirely (0), which a decoder can
    satisfy by painting everything; a small weight keeps empty space honest."""
    reconstruction_loss: Literal[RECONSTRUCTION_LOSSES] = "bce"
    """What the gated VAEs' decoders are trained on: 'bce', the binary cross-entropy of their
    logits with masked L1's pixel weights (weighted_bce), or 'l1', the paper's masked L1 of
    their sigmoid (masked_l1). Both are logged whichever is trained: losses/reconstruction
    (and its _reference and _current parts) is always masked L1, the paper's number, and
    losses/reconstruction_bce the cross-entropy.

    'bce' is the default because the L1 form collapses: its gradient through the sigmoid
    vanishes once a logit is negative, and a symbolic pair's ~1940 empty values at 0.1 outweigh
    its ~43 object values, so the decoders paint every pixel empty whatever the latent (masked
    L1 ~0.18) and give the encoder no reason to split skill from knowledge. Our SKILL runs
    trained on it logged 0.172 / 0.175 (current / reference branch) at step 2000, and their
    parts were not disentangled. The cross-entropy keeps its gradient, and its best sigmoid is
    above 0.5 exactly where masked L1's best call is "object". A decoder fitting 32 fixed codes
    to 32 symbolic pairs for 150 steps reaches masked L1 0.021 on it and 0.175 on 'l1', the
    all-empty pair being 0.184:
    tests/test_skill.py::test_decoder_learns_on_the_agents_reconstruction_loss. Reading the
    curves: while the cross-entropy's sigmoids are still soft, their masked L1 is above the
    all-empty pair's (0.27 a branch after 250 steps of batch 32 on the smoke data, vs 0.18;
    trained on 'l1', 0.18), and it falls below only as the decoders turn confident."""
    decoder_channels: schema.Width = 16
    """Channels of the 4-layer decoders. The paper gives no width; the four decoders' convs
    are most of a SKILL step on a CPU, and 16 channels cost about 0.6x of 32 per step."""
    gate_scope: Literal[GATE_SCOPES] = field(default="reconstruction", metadata={LATER_FIELD: True})
    """Which losses the gate of equation 7 applies to. 'reconstruction': only the gated VAEs'
    reconstruction (each branch by its own pair type). 'all': every loss that passes through
    the latent, each gated by the type of the pair it reads (the paper: "for each training
    pair, gradient flow and parameter updates only occur for the subdivision of the latent
    space which is shared"): L_a, L_P and L_C read the reference against the episode the agent
    acts in: in CraftWorld a skill pair (same skill list, another world) unless that episode is
    the knowledge partner (training_modes 'acting', knowledge mode: a knowledge pair); in
    navigation, whose reference is the episode's own task, a pair that shares both, so there
    'all' gates only the reconstruction, like 'reconstruction' (policy_pair_modes); the similarity
    loss reads only the shared part by construction. The forward pass, the policy's input
    included, still uses the whole latent."""
    training_modes: Literal[TRAINING_MODES] = field(default="target", metadata={LATER_FIELD: True})
    """What a sample's current-branch mode changes. 'target': only the reconstruction target
    (the sample's own frames, its skill partner's or its knowledge partner's); the policy always
    acts in the demonstration. 'acting', as the paper's Figure 3 and section IV-A: the mode
    picks the episode the current branch acts in against the original reference (the
    demonstration, its skill partner: same skill list, another world; or its knowledge partner:
    same world, another skill list), with that episode's frames and expert action at its time t;
    the current branch then reconstructs the demonstration's (first frame, frame t), so its
    pair (acting episode, demonstration) has the mode's type, and the dynamic loss weights by
    the mode the policy really saw."""
    similarity_weight: schema.Weight = field(default=0.0, metadata={LATER_FIELD: True})
    """Weight of the partner similarity loss (our choice beyond the paper, which only says the
    latent is "updated by similarity loss between pairs"): InfoNCE of the demonstration's skill
    part against its skill partner's and of its knowledge part against its knowledge
    partner's, the batch's other samples as negatives (skill.losses.info_nce). A margin-1
    triplet between partners is met within ~100 steps and stops pulling; InfoNCE does not
    saturate. 0 turns it off. It needs the partners' frames in the batch: navigation's batches
    carry none (its partners are reconstruction targets only), so there it is not computed."""
    similarity_temperature: schema.number(gt=0, le=100) = field(default=0.1,
                                                                metadata={LATER_FIELD: True})
    """Temperature of the partner similarity loss's cosine similarities."""
    plan_inputs: Literal[PLAN_INPUTS] = field(default="stacked", metadata={LATER_FIELD: True})
    """What the plan encoder g reads. 'stacked' (the paper's, as CPV's reference): both frames
    on channels, one CNN over the pair. 'difference' (beyond the paper; cpv-additive's encoder):
    one CNN h per frame with its features summed over the grid, and the latent's mean
    W (h(b) - h(a)) with no bias, so means add up exactly, g(a, b) + g(b, c) = g(a, c); the
    log-variance W' (h(b) - h(a)) + b', its bias the variance of "no change". A measurement
    option (issue 16: the SKILL variants on the additive encoder, if they learn)."""
    policy_hidden_layers: schema.PolicyLayers = field(default=4, metadata={LATER_FIELD: True})
    """Hidden layers of the policy MLP before its output layer. 4 is the paper's "5-layer
    policy network"; CPV's policy has 2. A measurement option: at the cpu preset 2 layers gave
    skill-fs-dl 3.3 points more imitation accuracy and no more success (3 seeds,
    docs/skill-disentanglement.md), so the variants keep the paper's depth."""

    def __post_init__(self) -> None:
        skill_size = round(self.latent_dim * self.skill_ratio)
        if not 0 < self.skill_ratio < 1 or not 0 < skill_size < self.latent_dim:
            raise BenchError(f"skill_ratio {self.skill_ratio!r} with latent_dim "
                             f"{self.latent_dim} leaves a part empty; allowed: 0 < ratio < 1 "
                             "with both parts at least one dimension")

    @property
    def skill_size(self) -> int:
        return round(self.latent_dim * self.skill_ratio)


@dataclass
class SkillDesignConfig(SkillConfig):
    """SkillConfig with the disentanglement options chosen by the option ablation of issue 15
    (docs/skill-disentanglement.md; one seed, 300 steps of 96, skill-fs): gating every latent
    loss by its pair moved the knowledge part's probe from 0.59 to 0.42 (chance 0.2) and adding
    the partner similarity loss to 0.30, at the same imitation accuracy. Plain fields (not
    LATER_FIELD): these values are in every unit key, so runs stored under the old defaults
    are not taken for runs of these."""

    gate_scope: Literal[GATE_SCOPES] = "all"
    """Every latent loss gated by its pair's type (see SkillConfig.gate_scope)."""
    similarity_weight: schema.Weight = 0.3
    """The partner similarity loss on (see SkillConfig.similarity_weight)."""


# Networks.


class GatedVAEDecoder(nn.Module):
    """One decoder per partition; the pair's logits are the sum of both parts' logits."""

    def __init__(self, config: SkillConfig, observation_shape: tuple[int, int, int]) -> None:
        super().__init__()
        channels, height, width = observation_shape
        knowledge_size = config.latent_dim - config.skill_size
        self.skill_size = config.skill_size
        self.skill = Decoder(config.skill_size, 2 * channels, height, width,
                             config.decoder_channels)
        self.knowledge = Decoder(knowledge_size, 2 * channels, height, width,
                                 config.decoder_channels)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        skill, knowledge = latent.split([self.skill_size, latent.shape[1] - self.skill_size], 1)
        return self.skill(skill) + self.knowledge(knowledge)


class DifferenceEncoder(nn.Module):
    """g(a, b) from h(b) - h(a): one CNN h per frame, its features summed over the grid (CPV's
    sum pooling), then the mean's linear map without bias (means add up exactly) and the
    log-variance's with one."""

    def __init__(self, channels: int, height: int, width: int, latent_dim: int) -> None:
        super().__init__()
        features = Encoder(channels, height, width, latent_dim, pooling="sum")
        self.convs = features.convs
        width_in = features.linear.in_features
        self.mean = nn.Linear(width_in, latent_dim, bias=False)
        self.log_variance = nn.Linear(width_in, latent_dim)

    def forward(self, first: torch.Tensor, last: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        pooled = self.convs(torch.cat([first, last])).sum(dim=(2, 3))
        change = pooled[len(first):] - pooled[:len(first)]
        return self.mean(change), self.log_variance(change)


class SkillNetwork(nn.Module):
    def __init__(self, observation_shape: tuple[int, int, int], config: SkillConfig) -> None:
        super().__init__()
        channels, height, width = observation_shape
        self.latent_dim = config.latent_dim
        self.plan_inputs = config.plan_inputs
        if config.plan_inputs == "difference":
            self.plan_encoder = DifferenceEncoder(channels, height, width, config.latent_dim)
        else:
            self.plan_encoder = Encoder(2 * channels, height, width, 2 * config.latent_dim)
        self.use_current_state = config.use_current_state
        state_dim = 0
        if config.use_current_state:
            self.state_encoder = nn.Sequential(
                Encoder(channels, height, width, config.hidden_dim), nn.ReLU(),
                nn.Linear(config.hidden_dim, config.hidden_dim))
            state_dim = config.hidden_dim
        layers: list[nn.Module] = []
        width_in = config.latent_dim + state_dim
        for _ in range(config.policy_hidden_layers):
            layers += [nn.Linear(width_in, config.hidden_dim), nn.ReLU()]
            width_in = config.hidden_dim
        self.policy = nn.Sequential(*layers, nn.Linear(width_in, NUM_ACTIONS))
        self.reference_decoder = GatedVAEDecoder(config, observation_shape)
        self.current_decoder = GatedVAEDecoder(config, observation_shape)

    def encode(self, first: torch.Tensor, last: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """g(first, last) -> (mean, log-variance) of the latent."""
        if self.plan_inputs == "difference":
            mean, log_variance = self.plan_encoder(first, last)
        else:
            mean, log_variance = self.plan_encoder(torch.cat([first, last], 1)).chunk(2, dim=1)
        return mean, log_variance.clamp(-10.0, 10.0)

    def act(self, todo: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        if self.use_current_state:
            todo = torch.cat([self.state_encoder(current), todo], dim=1)
        return self.policy(todo)


# Gating and losses.


def partition_mask(modes: torch.Tensor, latent_dim: int, skill_size: int) -> torch.Tensor:
    """(N, D) 0/1: the latent dimensions a pair of each mode may update.

    Original pairs share both skill and knowledge, skill pairs only the skill part, knowledge
    pairs only the knowledge part."""
    is_skill_dim = torch.arange(latent_dim, device=modes.device) < skill_size
    skill_open = (modes != MODE_KNOWLEDGE)[:, None]
    knowledge_open = (modes != MODE_SKILL)[:, None]
    return torch.where(is_skill_dim[None, :], skill_open, knowledge_open).float()


def gate(latent: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Same values as ``latent``; gradient only where ``mask`` is 1 (stop() per sample)."""
    frozen = latent.detach()
    return frozen + mask * (latent - frozen)


def reconstruction_losses(logits: torch.Tensor, target: torch.Tensor, config: SkillConfig
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-sample (trained, masked L1, weighted BCE) reconstruction losses of one branch's
    logits. The trained one is ``config.reconstruction_loss``'s (the same tensor as one of the
    other two); both others are logged whichever is trained."""
    l1 = masked_l1(logits, target, config.empty_pixel_weight)
    bce = weighted_bce(logits, target, config.empty_pixel_weight)
    return (bce if config.reconstruction_loss == "bce" else l1), l1, bce


def mode_weights(modes: torch.Tensor, config: SkillConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample (alpha, beta) of L_G."""
    alpha = torch.full(modes.shape, config.action_weight, device=modes.device)
    beta = torch.full(modes.shape, config.reconstruction_weight, device=modes.device)
    if not config.dynamic_loss:
        return alpha, beta
    eps = config.epsilon
    skill, knowledge = modes == MODE_SKILL, modes == MODE_KNOWLEDGE
    if config.dynamic_loss_reading == "equation":
        alpha = torch.where(skill, eps * alpha, alpha)
        beta = torch.where(knowledge, eps * beta, beta)
    else:
        beta = torch.where(skill, eps * beta, beta)
        alpha = torch.where(knowledge, eps * alpha, alpha)
    return alpha, beta


def kl_to_standard_normal(mean: torch.Tensor, log_variance: torch.Tensor) -> torch.Tensor:
    return 0.5 * (mean.pow(2) + log_variance.exp() - 1.0 - log_variance).sum(1).mean()


BATCH_KEYS = ("ref_start", "ref_end", "start", "current", "end", "action", "mode", "ref_mode",
              "ref_target_start", "ref_target_end", "target_start", "target_current",
              "ref_current")
# The demonstration's partners' (first, last) frames (benchmark.data.batches.PARTNER_PAIR_KEYS):
# what the similarity loss and the partner distances read.
PARTNER_PAIR_KEYS = ("skill_start", "skill_end", "knowledge_start", "knowledge_end")
# The episode the current branch acts in under training_modes "acting" (ACTING_KEYS there).
ACTING_KEYS = ("acting_start", "acting_current", "acting_end", "acting_action")
PARTS = ("skill", "knowledge")
# The partner terms read the batch's first samples only (the batch is drawn at random): on all
# 128 the three extra encodings cost 1.4x a step, over issue 15's 1.3x budget. The similarity
# loss keeps 63 negatives a sample; the distances, only watched, are means over 32 samples.
SIMILARITY_ROWS, WATCH_ROWS = 64, 32


def policy_pair_modes(batch: dict[str, torch.Tensor], config: SkillConfig) -> torch.Tensor:
    """Pair type of the losses that read the reference against the acting episode (L_a, L_P,
    L_C), for gate_scope 'all'. The batch's "policy_pair" says what the reference shares with
    the demonstration: CraftWorld's sampler gives a skill pair (the same skill list in another
    world); a batch that does not say shares both (navigation, whose reference is the episode's
    own task), and nothing is gated. Where the agent acts in the knowledge partner
    (training_modes 'acting'), a knowledge pair."""
    modes = batch["mode"]
    shared = batch.get("policy_pair", torch.full_like(modes, MODE_ORIGINAL))
    if config.training_modes == "acting":
        return torch.where(modes == MODE_KNOWLEDGE, MODE_KNOWLEDGE, shared)
    return shared


def acting_episode(batch: dict[str, torch.Tensor], config: SkillConfig
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(first frame, frame t, last frame, expert action at t) of the episode the current
    branch acts in: the demonstration, or under training_modes 'acting' the episode its mode
    picks."""
    if config.training_modes == "acting":
        return tuple(batch[key] for key in ACTING_KEYS)  # type: ignore[return-value]
    return batch["start"], batch["current"], batch["end"], batch["action"]


def split_parts(latent: torch.Tensor, skill_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    return latent[:, :skill_size], latent[:, skill_size:]


def partner_terms(demo: torch.Tensor, skill_partner: torch.Tensor,
                  knowledge_partner: torch.Tensor, config: SkillConfig
                  ) -> dict[str, torch.Tensor]:
    """The partner similarity loss (InfoNCE: skill part against the skill partner, knowledge
    part against the knowledge partner) and the partner distances of both parts to both
    partners relative to a random sample (detached; watchable in MLflow while a run trains:
    a disentangled latent has skill-part-to-skill-partner and knowledge-part-to-knowledge-
    partner well below 1, the other two about 1)."""
    size = config.skill_size
    parts = {"demo": split_parts(demo, size), "skill": split_parts(skill_partner, size),
             "knowledge": split_parts(knowledge_partner, size)}
    similarity = (info_nce(parts["demo"][0], parts["skill"][0], config.similarity_temperature)
                  + info_nce(parts["demo"][1], parts["knowledge"][1],
                             config.similarity_temperature))
    terms = {"losses/similarity": similarity}
    for index, part in enumerate(PARTS):
        for partner in PARTS:
            terms[f"metrics/partner_distance_{part}_part_to_{partner}_partner"] = (
                relative_distance(parts["demo"][index].detach(),
                                  parts[partner][index].detach()))
    return terms


@register_agent("skill")
class SkillAgent(Agent):
    """SKILL: sampled latent, no dynamic loss weighting (Table I's 'SKILL')."""

    Config = SkillDesignConfig
    needs_partners: ClassVar[bool] = True

    def __init__(self, config: SkillConfig, observation_shape: tuple[int, int, int],
                 device: torch.device | str = "cpu", seed: int = 0) -> None:
        super().__init__(config, observation_shape, device, seed)
        generator = torch.Generator().manual_seed(seed)
        with torch.random.fork_rng(devices=[]):
            model = SkillNetwork(self.observation_shape, config)
        kaiming_init(model, generator)
        self.model = model.to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.learning_rate)
        self.seed_acting(seed)

    def seed_acting(self, seed: int) -> None:
        # Latent samples drawn while acting come from the agent's own generator, so rollouts
        # repeat under a seed whatever else used torch's global generator.
        self._acting_noise = torch.Generator(device=self.device).manual_seed(seed)

    def _latent(self, mean: torch.Tensor, log_variance: torch.Tensor) -> torch.Tensor:
        if not self.config.sample_latent:
            return mean
        if self.model.training:
            noise = torch.randn_like(mean)
        else:
            noise = torch.randn(mean.shape, generator=self._acting_noise, device=mean.device)
        return mean + noise * (0.5 * log_variance).exp()

    # Training side.

    def losses(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Every loss of one batch (tensors, the total included); train_step minimises it."""
        self._check_batch(batch)
        config, model = self.config, self.model
        start, current, end, action = acting_episode(batch, config)
        # The rest of the task for L_C: from the reference (the paper's form) or, as CPV, from
        # the acting episode itself.
        rest_from = (batch["ref_current"], batch["ref_end"]) if (
            config.composition_form == "reference") else (current, end)
        pairs = [(batch["ref_start"], batch["ref_end"]), (start, current), (start, end),
                 rest_from]
        train_partners = config.similarity_weight > 0 and all(
            key in batch for key in PARTNER_PAIR_KEYS)
        if train_partners:
            pairs += self._partner_pairs(batch, SIMILARITY_ROWS)
        means, log_variances = model.encode(torch.cat([pair[0] for pair in pairs]),
                                            torch.cat([pair[1] for pair in pairs]))
        sizes = [len(pair[0]) for pair in pairs]
        means, log_variances = means.split(sizes), log_variances.split(sizes)
        mean_ref, mean_progress, mean_full, mean_rest = means[:4]
        logvar_ref, logvar_progress = log_variances[:2]
        latent_ref = self._latent(mean_ref, logvar_ref)
        latent_progress = self._latent(mean_progress, logvar_progress)

        # Under gate_scope "all" the losses of the (reference, acting episode) pair reach only
        # the part that pair shares; the values (and so the policy's input) are unchanged.
        policy_gate = self._policy_gate(batch)
        logits = model.act(policy_gate(latent_ref) - policy_gate(latent_progress), current)
        action_loss = F.cross_entropy(logits, action, reduction="none")
        reconstruction = self._reconstruction(batch, latent_ref, latent_progress)
        # L_G: beta by each branch's mode; alpha by the current branch's, whose trajectory the
        # policy continues.
        alpha, beta = mode_weights(batch["mode"], config)
        _, beta_ref = mode_weights(batch["ref_mode"], config)
        weighted = (alpha * action_loss + beta_ref * reconstruction["reference"][0]
                    + beta * reconstruction["current"][0]).mean()

        # Regularisers on the means (CPV's margin losses), gated like L_a.
        pair = triplet_loss(policy_gate(mean_ref), policy_gate(mean_full), config.margin)
        composition_target = mean_ref if config.composition_form == "reference" else mean_full
        composition = triplet_loss(policy_gate(mean_progress) + policy_gate(mean_rest),
                                   policy_gate(composition_target), config.margin)
        kl = kl_to_standard_normal(mean_ref, logvar_ref) + kl_to_standard_normal(
            mean_progress, logvar_progress)
        partners = self._partner_terms(batch, means, mean_full)
        total = (weighted + config.pair_loss_weight * pair
                 + config.composition_loss_weight * composition + config.kl_weight * kl)
        if train_partners:
            total = total + config.similarity_weight * partners["losses/similarity"]
        (reference_l1, reference_bce), (current_l1, current_bce) = (
            reconstruction["reference"][1:], reconstruction["current"][1:])
        return {"losses/total": total, "losses/action": action_loss.mean(),
                # masked L1 whatever is trained (the paper's metric; curves stay comparable),
                # kept in the graph so that tests can follow its gradient through the gates
                "losses/reconstruction": (reference_l1 + current_l1).mean(),
                "losses/reconstruction_reference": reference_l1.mean(),
                "losses/reconstruction_current": current_l1.mean(),
                # the weighted cross-entropy, the trained objective by default
                "losses/reconstruction_bce": (reference_bce + current_bce).mean(),
                "losses/pair": pair, "losses/composition": composition, "losses/kl": kl,
                **partners,
                "metrics/accuracy": (logits.argmax(1) == action).float().mean()}

    def _check_batch(self, batch: dict[str, torch.Tensor]) -> None:
        needed = BATCH_KEYS + (ACTING_KEYS if self.config.training_modes == "acting" else ())
        missing = [key for key in needed if key not in batch]
        if missing:
            raise BenchError(f"batch lacks {', '.join(missing)}; a SKILL batch needs partner "
                             "targets (BatchSampler(..., partners=True))")

    def _partner_pairs(self, batch: dict[str, torch.Tensor], rows: int,
                       with_demo: bool | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(first, last) frame pairs of the first ``rows`` samples: the demonstration's (by
        default when the agent acts in another episode, where mean_full is not its), then its
        skill and knowledge partners'."""
        if with_demo is None:
            with_demo = self.config.training_modes == "acting"
        keys = ((("start", "end"),) if with_demo else ()) + (
            ("skill_start", "skill_end"), ("knowledge_start", "knowledge_end"))
        return [(batch[first][:rows], batch[last][:rows]) for first, last in keys]

    def _partner_terms(self, batch: dict[str, torch.Tensor], means: tuple[torch.Tensor, ...],
                       mean_full: torch.Tensor) -> dict[str, torch.Tensor]:
        """partner_terms of the demonstration's latent: from this step's encoding when the
        similarity loss trains, else encoded apart without gradient for the metrics alone
        (nothing when the batch has no partner pairs, as navigation's)."""
        if len(means) > 4:  # the similarity loss trains: the partners were encoded above
            demo = means[4] if self.config.training_modes == "acting" else mean_full
            return partner_terms(demo[: len(means[-1])], means[-2], means[-1], self.config)
        if any(key not in batch for key in PARTNER_PAIR_KEYS):
            return {}
        with torch.no_grad():
            pairs = self._partner_pairs(batch, WATCH_ROWS, with_demo=True)
            encoded = self.model.encode(torch.cat([pair[0] for pair in pairs]),
                                        torch.cat([pair[1] for pair in pairs]))[0]
            terms = partner_terms(*encoded.split(len(pairs[0][0])), self.config)
        return terms

    def _policy_gate(self, batch: dict[str, torch.Tensor]):
        """latent -> latent gated by the (reference, acting episode) pair's type under
        gate_scope 'all'; unchanged otherwise."""
        config = self.config
        if config.gate_scope != "all":
            return lambda latent: latent
        mask = partition_mask(policy_pair_modes(batch, config), config.latent_dim,
                              config.skill_size)
        return lambda latent: gate(latent, mask)

    def _reconstruction(self, batch: dict[str, torch.Tensor], latent_ref: torch.Tensor,
                        latent_progress: torch.Tensor
                        ) -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Per branch, reconstruction_losses of its gated VAE, each gated by its own pair type
        (the grouping is per branch). Under training_modes 'acting' the current branch, which
        read the acting episode, rebuilds the demonstration's (first frame, frame t)."""
        config, model = self.config, self.model
        current_target = (batch["start"], batch["current"]) if (
            config.training_modes == "acting") else (batch["target_start"],
                                                     batch["target_current"])
        branches = {
            "reference": (model.reference_decoder, latent_ref, batch["ref_mode"],
                          (batch["ref_target_start"], batch["ref_target_end"])),
            "current": (model.current_decoder, latent_progress, batch["mode"],
                        current_target)}
        out = {}
        for name, (decoder, latent, modes, target) in branches.items():
            mask = partition_mask(modes, config.latent_dim, config.skill_size)
            out[name] = reconstruction_losses(decoder(gate(latent, mask)),
                                              torch.cat(target, 1), config)
        return out

    def train_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        self.model.train()
        losses = self.losses(batch)
        self.optimizer.zero_grad(set_to_none=True)
        losses["losses/total"].backward()
        self.optimizer.step()
        values = torch.stack([v.detach().float() for v in losses.values()]).tolist()
        return dict(zip(losses, values, strict=True))

    # Acting side.

    @torch.no_grad()
    def encode_task(self, ref_start: torch.Tensor, ref_end: torch.Tensor) -> torch.Tensor:
        self.model.eval()
        return self._latent(*self.model.encode(ref_start.to(self.device),
                                               ref_end.to(self.device)))

    @torch.no_grad()
    def action_logits(self, task: torch.Tensor, start: torch.Tensor,
                      current: torch.Tensor) -> torch.Tensor:
        self.model.eval()
        current = current.to(self.device)
        progress = self._latent(*self.model.encode(start.to(self.device), current))
        return self.model.act(task.to(self.device) - progress, current)

    def analyse(self, observation: str, settings: Mapping[str, Any]) -> tuple[
            dict[str, float], dict[str, Any]]:
        from skill.analysis import AnalysisSettings, disentanglement

        metrics, figure = disentanglement(self, observation,
                                          AnalysisSettings.from_mapping(settings))
        return metrics, {"disentanglement.png": figure}

    @torch.no_grad()
    def embed(self, first: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """The mean latent of frame pairs (for the disentanglement analysis)."""
        self.model.eval()
        return self.model.encode(first.to(self.device), last.to(self.device))[0]

    def latent_parts(self) -> tuple[int, int]:
        return self.config.skill_size, self.config.latent_dim - self.config.skill_size

    def reconstruction_empty_weight(self) -> float:
        return self.config.empty_pixel_weight


# Variants (spec agents.md section 3): each a registered name with its own defaults.


@dataclass
class SkillNoOtConfig(SkillDesignConfig):
    use_current_state: bool = False
    """No current-state branch: the policy sees only the to-do vector."""


@dataclass
class SkillFsConfig(SkillDesignConfig):
    sample_latent: bool = False
    """Fixed sampling: the mean latent, in training and evaluation."""


@dataclass
class SkillFsDlConfig(SkillFsConfig):
    dynamic_loss: bool = True
    """Fixed sampling plus dynamic loss weighting."""


@dataclass
class SkillFsKlConfig(SkillFsConfig):
    skill_ratio: schema.number(gt=0, lt=1) = 0.25
    """A larger knowledge partition: 25 % skill, 75 % knowledge."""


@dataclass
class SkillFsSlConfig(SkillFsConfig):
    skill_ratio: schema.number(gt=0, lt=1) = 0.75
    """A larger skill partition: 75 % skill, 25 % knowledge."""


@register_agent("skill-no-ot")
class SkillNoOtAgent(SkillAgent):
    Config = SkillNoOtConfig


@register_agent("skill-fs")
class SkillFsAgent(SkillAgent):
    Config = SkillFsConfig


@register_agent("skill-fs-dl")
class SkillFsDlAgent(SkillAgent):
    Config = SkillFsDlConfig


@register_agent("skill-fs-kl")
class SkillFsKlAgent(SkillAgent):
    Config = SkillFsKlConfig


@register_agent("skill-fs-sl")
class SkillFsSlAgent(SkillAgent):
    Config = SkillFsSlConfig
