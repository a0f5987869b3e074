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
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from baselines.cpv import Encoder, kaiming_init, triplet_loss
from benchmark.agents import NUM_ACTIONS, Agent, register_agent
from benchmark.errors import BenchError

DL_READINGS = ("equation", "prose")
COMPOSITION_FORMS = ("reference", "demonstration")
RECONSTRUCTION_LOSSES = ("bce", "l1")
MODE_ORIGINAL, MODE_SKILL, MODE_KNOWLEDGE = 0, 1, 2


@dataclass
class SkillConfig:
    learning_rate: float = 1e-3
    """Adam learning rate."""
    latent_dim: int = 256
    """Size of the task latent u = [u_s, u_k]."""
    skill_ratio: float = 0.5
    """Share of the latent that is the skill part u_s (the paper keeps the parts equal)."""
    hidden_dim: int = 256
    """Width of the 5-layer policy and of the current-state branch."""
    sample_latent: bool = True
    """Reparameterised samples of u (False: fixed sampling, the mean; training and evaluation)."""
    use_current_state: bool = True
    """The current-state branch f(O_t) (False: the policy sees only the to-do vector)."""
    dynamic_loss: bool = False
    """Dynamic loss weighting L_G by pair type (equation 8 of the paper)."""
    dynamic_loss_reading: str = "equation"
    """'equation': skill pairs eps*alpha*L_a + beta*L_rec, knowledge pairs alpha*L_a +
    eps*beta*L_rec (equation 8); 'prose': the opposite, as the paper's text argues."""
    epsilon: float = 0.1
    """The small factor of the dynamic loss."""
    action_weight: float = 1.0
    """alpha: weight of the policy loss."""
    reconstruction_weight: float = 1.0
    """beta: weight of the reconstruction loss."""
    kl_weight: float = 1e-4
    """Weight of the KL term to N(0, I) (the paper names a VAE but no weight)."""
    pair_loss_weight: float = 1.0
    """L_P: g(O_0:T) close to g(O^ref_0:T) (triplet margin, as CPV)."""
    composition_loss_weight: float = 1.0
    """Weight of L_C (triplet margin, as CPV)."""
    composition_form: str = "reference"
    """L_C's form: 'reference' as the paper writes it, g(O_0:t) + g(O^ref_t:T) close to
    g(O^ref_0:T) (the reference frame at the same share of its length stands in for t);
    'demonstration' as CPV, g(O_0:t) + g(O_t:T) close to g(O_0:T)."""
    margin: float = 1.0
    """Margin of both triplet losses."""
    empty_pixel_weight: float = 0.1
    """Weight of empty (zero) target pixels in the reconstruction losses (masked L1 and the
    weighted cross-entropy alike). The paper masks them out entirely (0), which a decoder can
    satisfy by painting everything; a small weight keeps empty space honest."""
    reconstruction_loss: str = "bce"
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
    decoder_channels: int = 16
    """Channels of the 4-layer decoders. The paper gives no width; the four decoders' convs
    are most of a SKILL step on a CPU, and 16 channels cost about 0.6x of 32 per step."""

    def __post_init__(self) -> None:
        skill_size = round(self.latent_dim * self.skill_ratio)
        if not 0 < self.skill_ratio < 1 or not 0 < skill_size < self.latent_dim:
            raise BenchError(f"skill_ratio {self.skill_ratio!r} with latent_dim "
                             f"{self.latent_dim} leaves a part empty; allowed: 0 < ratio < 1 "
                             "with both parts at least one dimension")
        if self.composition_form not in COMPOSITION_FORMS:
            raise BenchError(f"unknown composition_form {self.composition_form!r}; allowed: "
                             f"{', '.join(COMPOSITION_FORMS)}")
        if self.reconstruction_loss not in RECONSTRUCTION_LOSSES:
            raise BenchError(f"unknown reconstruction_loss {self.reconstruction_loss!r}; "
                             f"allowed: {', '.join(RECONSTRUCTION_LOSSES)}")
        if self.dynamic_loss_reading not in DL_READINGS:
            raise BenchError(f"unknown dynamic_loss_reading {self.dynamic_loss_reading!r}; "
                             f"allowed: {', '.join(DL_READINGS)}")
        for name in ("learning_rate", "latent_dim", "hidden_dim", "decoder_channels"):
            if not getattr(self, name) > 0:
                raise BenchError(f"SKILL config field {name} must be > 0, got "
                                 f"{getattr(self, name)!r}")
        for name in ("epsilon", "action_weight", "reconstruction_weight", "kl_weight",
                     "pair_loss_weight", "composition_loss_weight", "margin",
                     "empty_pixel_weight"):
            if not getattr(self, name) >= 0:
                raise BenchError(f"SKILL config field {name} must be >= 0, got "
                                 f"{getattr(self, name)!r}")

    @property
    def skill_size(self) -> int:
        return round(self.latent_dim * self.skill_ratio)


# Networks.


class Decoder(nn.Module):
    """4 layers from one latent part to the logits of a frame pair (2C channels).

    A linear layer onto the 11 x 10 cell grid, two convs, and a last conv after upsampling to
    the frame size (3 x 3 pixels per cell for images, none for the one-hot view)."""

    def __init__(self, part_dim: int, out_channels: int, height: int, width: int,
                 channels: int) -> None:
        super().__init__()
        self.cells = (11, 10)
        self.channels = channels
        self.out_size = (height, width)
        self.linear = nn.Linear(part_dim, channels * self.cells[0] * self.cells[1])
        self.body = nn.Sequential(
            nn.ReLU(),
            nn.Conv2d(channels, channels, kernel_size=3, padding=1),
            nn.ReLU(),
            nn.Conv2d(channels, channels, kernel_size=3, padding=1),
            nn.ReLU(),
        )
        self.out = nn.Conv2d(channels, out_channels, kernel_size=3, padding=1)

    def forward(self, part: torch.Tensor) -> torch.Tensor:
        grid = self.linear(part).view(-1, self.channels, *self.cells)
        grid = self.body(grid)
        if self.out_size != self.cells:
            grid = F.interpolate(grid, size=self.out_size, mode="nearest")
        return self.out(grid)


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


class SkillNetwork(nn.Module):
    def __init__(self, observation_shape: tuple[int, int, int], config: SkillConfig) -> None:
        super().__init__()
        channels, height, width = observation_shape
        self.latent_dim = config.latent_dim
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
        for _ in range(4):
            layers += [nn.Linear(width_in, config.hidden_dim), nn.ReLU()]
            width_in = config.hidden_dim
        self.policy = nn.Sequential(*layers, nn.Linear(width_in, NUM_ACTIONS))
        self.reference_decoder = GatedVAEDecoder(config, observation_shape)
        self.current_decoder = GatedVAEDecoder(config, observation_shape)

    def encode(self, first: torch.Tensor, last: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """g(first, last) -> (mean, log-variance) of the latent."""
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


def masked_l1(logits: torch.Tensor, target: torch.Tensor, empty_weight: float) -> torch.Tensor:
    """Per-sample L1 between sigmoid(logits) and the target, over the target's non-zero pixels
    (empty pixels weighted by ``empty_weight``)."""
    weight = torch.where(target > 0, 1.0, empty_weight)
    error = (torch.sigmoid(logits) - target).abs() * weight
    return error.flatten(1).sum(1) / weight.flatten(1).sum(1).clamp_min(1e-6)


def weighted_bce(logits: torch.Tensor, target: torch.Tensor, empty_weight: float) -> torch.Tensor:
    """Per-sample binary cross-entropy of the logits against the target, with masked_l1's
    weights (1 on the target's non-zero pixels, ``empty_weight`` on its empty ones) and its
    per-sample normalisation. What the decoders train on by default (see
    SkillConfig.reconstruction_loss), and the analysis decoders always."""
    weight = torch.where(target > 0, 1.0, empty_weight)
    error = F.binary_cross_entropy_with_logits(logits, target, reduction="none") * weight
    return error.flatten(1).sum(1) / weight.flatten(1).sum(1).clamp_min(1e-6)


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


@register_agent("skill")
class SkillAgent(Agent):
    """SKILL: sampled latent, no dynamic loss weighting (Table I's 'SKILL')."""

    Config = SkillConfig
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
        missing = [key for key in BATCH_KEYS if key not in batch]
        if missing:
            raise BenchError(f"batch lacks {', '.join(missing)}; a SKILL batch needs partner "
                             "targets (BatchSampler(..., partners=True))")
        config, model = self.config, self.model
        size = batch["action"].shape[0]
        # The rest of the task for L_C: from the reference (the paper's form) or, as CPV, from
        # the demonstration itself.
        rest_from = (batch["ref_current"], batch["ref_end"]) if (
            config.composition_form == "reference") else (batch["current"], batch["end"])
        firsts = torch.cat([batch["ref_start"], batch["start"], batch["start"], rest_from[0]])
        lasts = torch.cat([batch["ref_end"], batch["current"], batch["end"], rest_from[1]])
        means, log_variances = model.encode(firsts, lasts)
        mean_ref, mean_progress, mean_full, mean_rest = means.split(size)
        logvar_ref, logvar_progress = log_variances.split(size)[:2]
        latent_ref = self._latent(mean_ref, logvar_ref)
        latent_progress = self._latent(mean_progress, logvar_progress)

        logits = model.act(latent_ref - latent_progress, batch["current"])
        action_loss = F.cross_entropy(logits, batch["action"], reduction="none")

        # Each branch is gated by its own pair type (the grouping is per branch).
        modes, ref_modes = batch["mode"], batch["ref_mode"]
        reference_rec, reference_l1, reference_bce = reconstruction_losses(
            model.reference_decoder(gate(latent_ref, partition_mask(
                ref_modes, config.latent_dim, config.skill_size))),
            torch.cat([batch["ref_target_start"], batch["ref_target_end"]], 1), config)
        current_rec, current_l1, current_bce = reconstruction_losses(
            model.current_decoder(gate(latent_progress, partition_mask(
                modes, config.latent_dim, config.skill_size))),
            torch.cat([batch["target_start"], batch["target_current"]], 1), config)
        # L_G: beta by each branch's mode; alpha by the current branch's, whose trajectory the
        # policy continues.
        alpha, beta = mode_weights(modes, config)
        _, beta_ref = mode_weights(ref_modes, config)
        weighted = (alpha * action_loss + beta_ref * reference_rec + beta * current_rec).mean()

        # Regularisers on the means (CPV's margin losses).
        pair = triplet_loss(mean_ref, mean_full, config.margin)
        composition_target = mean_ref if config.composition_form == "reference" else mean_full
        composition = triplet_loss(mean_progress + mean_rest, composition_target, config.margin)
        kl = kl_to_standard_normal(mean_ref, logvar_ref) + kl_to_standard_normal(
            mean_progress, logvar_progress)
        total = (weighted + config.pair_loss_weight * pair
                 + config.composition_loss_weight * composition + config.kl_weight * kl)
        return {"losses/total": total, "losses/action": action_loss.mean(),
                # masked L1 whatever is trained (the paper's metric; curves stay comparable),
                # kept in the graph so that tests can follow its gradient through the gates
                "losses/reconstruction": (reference_l1 + current_l1).mean(),
                "losses/reconstruction_reference": reference_l1.mean(),
                "losses/reconstruction_current": current_l1.mean(),
                # the weighted cross-entropy, the trained objective by default
                "losses/reconstruction_bce": (reference_bce + current_bce).mean(),
                "losses/pair": pair, "losses/composition": composition, "losses/kl": kl,
                "metrics/accuracy": (logits.argmax(1) == batch["action"]).float().mean()}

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

        try:
            chosen = AnalysisSettings(**settings)
        except TypeError as error:
            raise BenchError(f"bad analysis settings: {error}") from None
        metrics, figure = disentanglement(self, observation, chosen)
        return metrics, {"disentanglement.png": figure}

    @torch.no_grad()
    def embed(self, first: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """The mean latent of frame pairs (for the disentanglement analysis)."""
        self.model.eval()
        return self.model.encode(first.to(self.device), last.to(self.device))[0]

    def latent_parts(self) -> tuple[int, int]:
        return self.config.skill_size, self.config.latent_dim - self.config.skill_size


# Variants (spec agents.md section 3): each a registered name with its own defaults.


@dataclass
class SkillNoOtConfig(SkillConfig):
    use_current_state: bool = False
    """No current-state branch: the policy sees only the to-do vector."""


@dataclass
class SkillFsConfig(SkillConfig):
    sample_latent: bool = False
    """Fixed sampling: the mean latent, in training and evaluation."""


@dataclass
class SkillFsDlConfig(SkillFsConfig):
    dynamic_loss: bool = True
    """Fixed sampling plus dynamic loss weighting."""


@dataclass
class SkillFsKlConfig(SkillFsConfig):
    skill_ratio: float = 0.25
    """A larger knowledge partition: 25 % skill, 75 % knowledge."""


@dataclass
class SkillFsSlConfig(SkillFsConfig):
    skill_ratio: float = 0.75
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
