"""The evaluation protocols of spec section 8, rolled out in batch.

All episodes of a protocol step together in one CraftWorldBatch with one policy call per step.
Every episode runs in a fresh random world (never the reference's), holding what the skill list
needs (min_obj). ``n-skills`` gives one n-skill reference per episode; ``a,a`` sums the plan
vectors of two a-skill references and merges their events.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from benchmark.agents import Agent
from benchmark.craftworld.core import CraftWorldBatch, random_worlds
from benchmark.craftworld.rules import required_counts
from benchmark.craftworld.skills import EventInclusionCheck, OrderedSkillCheck
from benchmark.data.batches import BatchSampler, TorchRenderer
from benchmark.data.dataset import CraftDataset
from benchmark.data.replay import replay_final
from benchmark.errors import BenchError

# The reference's step caps, keyed by the total number of skills of an episode.
STEP_CAPS = {1: 90, 2: 90, 4: 160, 8: 280, 16: 550}
CRITERIA = ("inclusion", "ordered")


@dataclass(frozen=True)
class Protocol:
    name: str
    parts: int
    """1 for 'n skills'; 2 for 'a,a' (two references composed)"""
    skills_per_part: int
    episodes: int
    """the reference's episode count"""

    @property
    def total_skills(self) -> int:
        return self.parts * self.skills_per_part

    @property
    def slug(self) -> str:
        """The name as MLflow accepts it in metric keys (no commas): '1,1' -> '1_1'."""
        return slug(self.name)


def slug(name: str) -> str:
    """A protocol name (of any environment) as MLflow accepts it in metric keys: '1,1' -> '1_1'."""
    return name.replace(",", "_")


PROTOCOLS: dict[str, Protocol] = {
    p.name: p
    for p in (
        # Not in the paper's tables; the prototype's learning check reports 1 and 2 skills.
        Protocol("1-skills", 1, 1, 20),
        Protocol("2-skills", 1, 2, 40),
        Protocol("4-skills", 1, 4, 80),
        Protocol("8-skills", 1, 8, 160),
        Protocol("16-skills", 1, 16, 320),
        Protocol("1,1", 2, 1, 20),
        Protocol("2,2", 2, 2, 40),
        Protocol("4,4", 2, 4, 80),
    )
}


def get_protocol(name: str) -> Protocol:
    """A protocol by name ('4-skills', '1,1') or by metric slug ('1_1')."""
    name = {p.slug: p.name for p in PROTOCOLS.values()}.get(name, name)
    if name not in PROTOCOLS:
        raise BenchError(f"unknown protocol {name!r}; allowed: {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]


@dataclass(frozen=True)
class EvalSettings:
    """How episodes are run; recorded with every result."""

    episodes_scale: float = 1.0
    """multiplies the reference's episode counts (at least 1 episode each)"""
    greedy: bool = False
    """argmax actions instead of sampling from the softmax (the reference samples)"""
    criterion: str = "inclusion"
    """which success criterion ends an episode: 'inclusion' (reference events) or 'ordered'"""
    step_caps: tuple[tuple[int, int], ...] = tuple(STEP_CAPS.items())
    """(total skills, step cap) pairs"""
    episode_counts: tuple[tuple[str, int], ...] = ()
    """(protocol, episodes) pairs that replace the scaled reference counts"""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.criterion not in CRITERIA:
            raise BenchError(f"unknown criterion {self.criterion!r}; allowed: "
                             f"{', '.join(CRITERIA)}")
        if self.episodes_scale <= 0:
            raise BenchError(f"episodes_scale must be positive, got {self.episodes_scale}")

    def cap(self, total_skills: int) -> int:
        caps = dict(self.step_caps)
        if total_skills not in caps:
            raise BenchError(f"no step cap for {total_skills} skills; caps given for "
                             f"{sorted(caps)}")
        return caps[total_skills]

    def episodes(self, protocol: Protocol) -> int:
        fixed = dict(self.episode_counts)
        if protocol.name in fixed:
            return int(fixed[protocol.name])
        return max(1, round(protocol.episodes * self.episodes_scale))

    @classmethod
    def from_mapping(cls, values: dict) -> EvalSettings:
        """From a preset's [eval] table, where caps and counts are TOML tables."""
        values = dict(values)
        if isinstance(values.get("step_caps"), dict):
            values["step_caps"] = tuple((int(k), int(v)) for k, v in values["step_caps"].items())
        if isinstance(values.get("episode_counts"), dict):
            for name in values["episode_counts"]:
                get_protocol(name)
            values["episode_counts"] = tuple(values["episode_counts"].items())
        try:
            return cls(**values)
        except TypeError as error:
            raise BenchError(f"bad eval settings: {error}") from None

    def to_dict(self) -> dict:
        values = asdict(self)
        values["step_caps"] = {str(k): v for k, v in self.step_caps}
        values["episode_counts"] = dict(self.episode_counts)
        return values


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if trials == 0:
        return (math.nan, math.nan)
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    # At 0 or n successes the bound is exactly 0 or 1; rounding would put it off by 1e-16.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return (low, high)


def _episode_references(dataset: CraftDataset, protocol: Protocol, count: int,
                        rng: np.random.Generator) -> np.ndarray:
    """(episodes, parts) rows of the test references: one rollout per reference, the
    partner of a composed episode drawn from a seeded permutation."""
    available = len(dataset.test_references[protocol.skills_per_part].initial)
    first = np.arange(count) % available
    columns = [first]
    for _ in range(protocol.parts - 1):
        # A shift of 1..available-1: the partner is always another reference.
        shift = rng.integers(1, available, size=count) if available > 1 else 0
        columns.append((first + shift) % available)
    return np.stack(columns, axis=1)


@torch.no_grad()
def run_protocol(agent: Agent, dataset: CraftDataset, protocol: Protocol,
                 settings: EvalSettings, observation: str, progress: bool = False
                 ) -> pd.DataFrame:
    """Roll out every episode of one protocol; one row per episode."""
    if protocol.skills_per_part not in dataset.test_references:
        raise BenchError(f"dataset has no {protocol.skills_per_part}-skill test references "
                         f"(protocol {protocol.name})")
    rng = np.random.default_rng([settings.seed, sum(map(ord, protocol.name))])
    torch_rng = torch.Generator(device="cpu").manual_seed(int(rng.integers(2**31)))
    agent.seed_acting(int(rng.integers(2**31)))
    device = agent.device
    render = TorchRenderer(observation, device)
    count = settings.episodes(protocol)
    references = _episode_references(dataset, protocol, count, rng)
    block = dataset.test_references[protocol.skills_per_part]
    finals = replay_final(block)

    task = 0
    for part in range(protocol.parts):
        rows = references[:, part]
        task = task + agent.encode_task(render(block.initial[rows]), render(finals[rows]))
    skill_lists = [[int(s) for row in refs for s in block.skills[row] if s >= 0]
                   for refs in references]
    required = block.events[references].sum(axis=1)

    world = CraftWorldBatch(count, keep_images=False)
    world.load(random_worlds(rng, count, np.stack([required_counts(s) for s in skill_lists])))
    start = render(world.pack())
    inclusion = EventInclusionCheck(required)
    ordered = OrderedSkillCheck(skill_lists, world.counts())
    cap = settings.cap(protocol.total_skills)
    length = np.full(count, cap, dtype=np.int32)
    active = np.ones(count, dtype=bool)
    ever_inclusion = np.zeros(count, dtype=bool)
    ever_ordered = np.zeros(count, dtype=bool)
    for step in tqdm(range(cap), desc=protocol.name, leave=False, disable=not progress):
        live = np.nonzero(active)[0]
        if not len(live):
            break
        logits = agent.action_logits(task[live], start[live], render(world.pack()[live]))
        actions = np.full(count, -1, dtype=np.int16)
        actions[live] = choose(logits, settings.greedy, torch_rng)
        changes = world.step(actions)
        ever_inclusion |= inclusion.update(changes) & active
        ever_ordered |= ordered.update(world.counts()) & active
        finished = active & (ever_inclusion if settings.criterion == "inclusion"
                             else ever_ordered)
        length[finished] = step + 1
        active &= ~finished
    return pd.DataFrame({
        "protocol": protocol.name,
        "episode": np.arange(count),
        "references": [",".join(map(str, refs)) for refs in references],
        "skills": [" ".join(map(str, s)) for s in skill_lists],
        "success": ever_inclusion if settings.criterion == "inclusion" else ever_ordered,
        "success_inclusion": ever_inclusion,
        "success_ordered": ever_ordered,
        "length": length,
        "step_cap": cap,
    })


def choose(logits: torch.Tensor, greedy: bool, generator: torch.Generator) -> np.ndarray:
    """One action per row of ``logits``: the argmax, or sampled from the softmax."""
    if greedy:
        return logits.argmax(dim=1).cpu().numpy()
    probabilities = torch.softmax(logits.float().cpu(), dim=1)
    return torch.multinomial(probabilities, 1, generator=generator)[:, 0].numpy()


def summarise(episodes: pd.DataFrame) -> dict[str, float]:
    """Success rate with its 95 % interval, mean length over successes, for one protocol."""
    trials = len(episodes)
    successes = int(episodes["success"].sum())
    low, high = wilson_interval(successes, trials)
    won = episodes[episodes["success"]]
    return {
        "success_rate": successes / trials if trials else math.nan,
        "success_low": low,
        "success_high": high,
        "success_ordered_rate": float(episodes["success_ordered"].mean()),
        "success_inclusion_rate": float(episodes["success_inclusion"].mean()),
        "episode_length": float(won["length"].mean()) if len(won) else math.nan,
        "episodes": trials,
    }


@torch.no_grad()
def imitation_accuracy(agent: Agent, sampler: BatchSampler, samples: int = 2048,
                       seed: int = 0, batch_size: int = 512) -> float:
    """Share of held-out expert actions that the policy's argmax reproduces."""
    rng = np.random.default_rng([seed, 7])
    agent.seed_acting(seed)
    if samples < 1 or len(sampler) == 0:
        raise BenchError(f"imitation accuracy needs held-out samples (asked {samples}, "
                         f"split holds {len(sampler)})")
    correct = 0
    for start in range(0, samples, batch_size):
        batch = sampler.batch(rng, min(batch_size, samples - start))
        task = agent.encode_task(batch["ref_start"], batch["ref_end"])
        logits = agent.action_logits(task, batch["start"], batch["current"])
        correct += int((logits.argmax(dim=1) == batch["action"]).sum())
    return correct / samples


__all__ = ["PROTOCOLS", "EvalSettings", "Protocol", "get_protocol", "imitation_accuracy",
           "run_protocol", "summarise", "wilson_interval"]
