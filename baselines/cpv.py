"""CPV (compositional plan vectors): the baselines CPV-full and CPV-naive, and our CPV-additive.

A plan encoder g maps a pair of frames (first, last) to a plan vector; a state encoder f maps the
current frame to a state vector. The policy sees f(s_t) and what is left to do,
g(ref_0, ref_T) - g(s_0, s_t). CPV-full adds two triplet margin losses that make plan vectors
additive; CPV-naive is the same network trained on cross-entropy only. CPV-additive is CPV-full
with our plan encoder (not the paper's): g(a, b) = h(b) - h(a), h summing its features over the
grid, so plan vectors add up exactly.

Reads top to bottom: config, networks, losses, train step, acting side.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from benchmark import schema
from benchmark.agents import LATER_FIELD, NUM_ACTIONS, Agent, register_agent
from benchmark.errors import BenchError

PLAN_POOLINGS = ("flatten", "sum")
PLAN_INPUTS = ("stacked", "difference")


@dataclass
class CPVConfig:
    """What a CPV agent accepts, bounds included (the schema.* types): a suite's
    [agent_config.cpv-full] table is checked against these fields (schema.agent_config_model)."""

    learning_rate: schema.Rate = 1e-3
    """Adam learning rate (the reference's)."""
    embedding_dim: schema.Width = 256
    """Size of plan vectors g(.) and state vectors f(.)."""
    hidden_dim: schema.Width = 256
    """Width of the policy MLP's two hidden layers."""
    pair_loss_weight: schema.Weight = 1.0
    """Weight of the pair loss: g(ref_0, ref_T) close to g(s_0, s_T) of the imitated trajectory."""
    composition_loss_weight: schema.Weight = 1.0
    """Weight of the compositionality loss: g(s_0, s_t) + g(s_t, s_T) close to g(s_0, s_T)."""
    margin: schema.Weight = 1.0
    """Margin of both triplet losses."""
    plan_pooling: Literal[PLAN_POOLINGS] = field(default="flatten", metadata={LATER_FIELD: True})
    """How g turns its conv features into a plan vector: "flatten" (the reference: a linear
    layer over every grid position) or "sum" (the features summed over the grid, then the
    linear layer: the same change gives the same plan vector wherever it happens, in the
    reference's world or the agent's; the learning check's best on the one-hot grid, README)."""
    plan_inputs: Literal[PLAN_INPUTS] = field(default="stacked", metadata={LATER_FIELD: True})
    """What g reads: "stacked" (the reference: both frames stacked on channels, one CNN over
    the pair) or "difference" (one CNN h per frame and g(a, b) = h(b) - h(a): plan vectors
    add up exactly, g(a, b) + g(b, c) = g(a, c), so the to-do vector is exactly the plan of
    what is left; with "sum" pooling h counts local patterns, so g measures what changed)."""


@dataclass
class CPVNaiveConfig(CPVConfig):
    pair_loss_weight: schema.Weight = 0.0
    """Off for CPV-naive; a loss term with weight 0 is neither computed nor reported."""
    composition_loss_weight: schema.Weight = 0.0
    """Off for CPV-naive."""


@dataclass
class CPVAdditiveConfig(CPVConfig):
    plan_pooling: Literal[PLAN_POOLINGS] = "sum"
    """"sum": the plan encoder's conv features summed over the grid (see CPVConfig)."""
    plan_inputs: Literal[PLAN_INPUTS] = "difference"
    """"difference": g(a, b) = h(b) - h(a), one encoder h per frame (see CPVConfig)."""


# Networks.

# CraftWorld images have 3 x 3 pixels per cell, and the reference's first conv (k3 s3) turns each
# cell into one position: 33 x 30 -> 11 x 10. A symbolic observation already is the 11 x 10 cell
# grid, so there the first conv keeps its size (k3 s1 p1). Frames with a side below this are
# treated as cell grids.
PIXEL_FRAME_MIN_SIDE = 30
# A cell grid this small keeps its resolution one layer longer (conv 32 k3 s1 instead of k5 s2):
# on CraftWorld's one-hot 11 x 10 grid that learned faster per minute and composed better (the
# learning check: 35 % vs 26 % at 4 skills, see README), at 1.8x the encoder's cost per sample.
SMALL_GRID_MAX_SIDE = 16


class Encoder(nn.Module):
    """The CPV CNN: 3 convs with ReLU, then a linear layer to ``embedding_dim`` (no activation).

    The reference's layout for images; on small cell grids the second conv keeps the grid.
    ``pooling="sum"`` keeps the grid through all three convs and sums their features over it
    before the linear layer."""

    def __init__(self, in_channels: int, height: int, width: int, embedding_dim: int,
                 pooling: str = "flatten") -> None:
        super().__init__()
        if min(height, width) >= PIXEL_FRAME_MIN_SIDE:
            first = nn.Conv2d(in_channels, 16, kernel_size=3, stride=3)
        else:
            first = nn.Conv2d(in_channels, 16, kernel_size=3, stride=1, padding=1)
        if pooling == "sum":
            # Same cost per sample as the small-grid layout on 11 x 10: 32 channels kept at
            # full resolution instead of 64 at half.
            rest = [nn.Conv2d(16, 32, kernel_size=3, stride=1, padding=1), nn.ReLU(),
                    nn.Conv2d(32, 32, kernel_size=3, stride=1, padding=1), nn.ReLU()]
        else:
            if max(height, width) <= SMALL_GRID_MAX_SIDE:
                second = nn.Conv2d(16, 32, kernel_size=3, stride=1, padding=1)
            else:
                second = nn.Conv2d(16, 32, kernel_size=5, stride=2, padding=2)
            rest = [second, nn.ReLU(), nn.Conv2d(32, 64, kernel_size=3, stride=2, padding=1),
                    nn.ReLU()]
        self.pooling = pooling
        self.convs = nn.Sequential(first, nn.ReLU(), *rest)
        with torch.no_grad():
            features = self._pool(self.convs(torch.zeros(1, in_channels, height, width)))
        self.linear = nn.Linear(features.shape[1], embedding_dim)

    def _pool(self, features: torch.Tensor) -> torch.Tensor:
        return features.sum(dim=(2, 3)) if self.pooling == "sum" else features.flatten(1)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.linear(self._pool(self.convs(frames)))


class CPVNetwork(nn.Module):
    """Plan encoder g over 2 frames on channels, state encoder f, policy MLP to 6 logits."""

    def __init__(self, observation_shape: tuple[int, int, int], config: CPVConfig) -> None:
        super().__init__()
        channels, height, width = observation_shape
        # Only g pools: the policy needs to know where things are from f(s_t).
        self.plan_inputs = config.plan_inputs
        plan_channels = channels if config.plan_inputs == "difference" else 2 * channels
        self.plan_encoder = Encoder(plan_channels, height, width, config.embedding_dim,
                                    config.plan_pooling)
        self.state_encoder = Encoder(channels, height, width, config.embedding_dim)
        self.policy = nn.Sequential(
            nn.Linear(2 * config.embedding_dim, config.hidden_dim),
            nn.ReLU(),
            nn.Linear(config.hidden_dim, config.hidden_dim),
            nn.ReLU(),
            nn.Linear(config.hidden_dim, NUM_ACTIONS),
        )

    def plan(self, first: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """g(first, last): the plan vector of going from frame ``first`` to frame ``last``."""
        return self.plans([(first, last)])[0]

    def plans(self, pairs: list[tuple[torch.Tensor, torch.Tensor]]) -> list[torch.Tensor]:
        """g of every (first, last) pair, in one pass of the plan encoder."""
        if self.plan_inputs == "stacked":
            stacked = torch.cat([torch.cat(pair, dim=1) for pair in pairs])
            return list(self.plan_encoder(stacked).split([first.shape[0] for first, _ in pairs]))
        # h(frame) once per distinct tensor: a training batch's 4 pairs hold 5 frames.
        frames: dict[int, torch.Tensor] = {}
        for pair in pairs:
            for frame in pair:
                frames.setdefault(id(frame), frame)
        encoded = self.plan_encoder(torch.cat(list(frames.values())))
        by_id = dict(zip(frames, encoded.split([f.shape[0] for f in frames.values()]),
                         strict=True))
        return [by_id[id(last)] - by_id[id(first)] for first, last in pairs]

    def act(
        self, task: torch.Tensor, progress: torch.Tensor, current: torch.Tensor
    ) -> torch.Tensor:
        """Logits from what is left to do (``task - progress``) and the current frame."""
        return self.policy(torch.cat([self.state_encoder(current), task - progress], dim=1))


def kaiming_init(module: nn.Module, generator: torch.Generator) -> None:
    """Kaiming-normal weights and zero biases for every conv and linear layer."""
    for layer in module.modules():
        if isinstance(layer, nn.Conv2d | nn.Linear):
            nn.init.kaiming_normal_(layer.weight, nonlinearity="relu", generator=generator)
            if layer.bias is not None:  # a map kept linear on purpose has none
                nn.init.zeros_(layer.bias)


# Losses.


def triplet_loss(anchor: torch.Tensor, positive: torch.Tensor, margin: float) -> torch.Tensor:
    """Triplet margin loss (L2) whose negative for each sample is the next sample's positive."""
    negative = torch.roll(positive, shifts=-1, dims=0)
    return F.triplet_margin_loss(anchor, positive, negative, margin=margin, p=2)


BATCH_KEYS = ("ref_start", "ref_end", "start", "current", "end", "action")


@register_agent("cpv-full")
class CPVAgent(Agent):
    """CPV-full: cross-entropy plus the pair and compositionality losses."""

    Config = CPVConfig

    def __init__(
        self,
        config: CPVConfig,
        observation_shape: tuple[int, int, int],
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        super().__init__(config, observation_shape, device, seed)
        generator = torch.Generator().manual_seed(seed)
        # Every weight comes from ``generator``; fork_rng keeps the default initialisation that
        # nn.Linear and nn.Conv2d run (and then overwritten) from disturbing the global RNG.
        with torch.random.fork_rng(devices=[]):
            model = CPVNetwork(self.observation_shape, config)
        kaiming_init(model, generator)
        self.model = model.to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.learning_rate)

    # Training side.

    def train_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        missing = [key for key in BATCH_KEYS if key not in batch]
        if missing:
            raise BenchError(f"batch lacks {', '.join(missing)}; a CPV batch has {BATCH_KEYS}")
        config = self.config
        self.model.train()

        # One pass of g over all the frame pairs the losses need.
        pairs = [(batch["ref_start"], batch["ref_end"]), (batch["start"], batch["current"])]
        if config.pair_loss_weight or config.composition_loss_weight:
            pairs.append((batch["start"], batch["end"]))
        if config.composition_loss_weight:
            pairs.append((batch["current"], batch["end"]))
        plans = self.model.plans(pairs)
        reference_plan, progress_plan = plans[0], plans[1]

        logits = self.model.act(reference_plan, progress_plan, batch["current"])
        action_loss = F.cross_entropy(logits, batch["action"])
        total = action_loss
        metrics = {"losses/action": action_loss}
        if config.pair_loss_weight:
            pair_loss = triplet_loss(reference_plan, plans[2], config.margin)
            total = total + config.pair_loss_weight * pair_loss
            metrics["losses/pair"] = pair_loss
        if config.composition_loss_weight:
            composed_plan = progress_plan + plans[3]
            composition_loss = triplet_loss(composed_plan, plans[2], config.margin)
            total = total + config.composition_loss_weight * composition_loss
            metrics["losses/composition"] = composition_loss
        metrics["losses/total"] = total

        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()

        with torch.no_grad():
            metrics["metrics/accuracy"] = (logits.argmax(dim=1) == batch["action"]).float().mean()
            # One device-to-host copy for all the numbers.
            values = torch.stack([value.detach().float() for value in metrics.values()]).tolist()
        return dict(zip(metrics, values, strict=True))

    # Acting side.

    @torch.no_grad()
    def encode_task(self, ref_start: torch.Tensor, ref_end: torch.Tensor) -> torch.Tensor:
        self.model.eval()
        return self.model.plan(ref_start.to(self.device), ref_end.to(self.device))

    @torch.no_grad()
    def action_logits(
        self, task: torch.Tensor, start: torch.Tensor, current: torch.Tensor
    ) -> torch.Tensor:
        self.model.eval()
        current = current.to(self.device)
        progress = self.model.plan(start.to(self.device), current)
        return self.model.act(task.to(self.device), progress, current)


@register_agent("cpv-naive")
class CPVNaiveAgent(CPVAgent):
    """CPV-naive: the CPV network trained on cross-entropy only (the regulariser weights are 0)."""

    Config = CPVNaiveConfig


@register_agent("cpv-additive")
class CPVAdditiveAgent(CPVAgent):
    """CPV-additive (beyond the paper): CPV-full's losses with the difference plan encoder and
    summed features, the learning check's best CPV (README)."""

    Config = CPVAdditiveConfig


__all__ = ["CPVAdditiveAgent", "CPVAdditiveConfig", "CPVAgent", "CPVConfig", "CPVNaiveAgent",
           "CPVNaiveConfig"]
