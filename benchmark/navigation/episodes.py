"""Navigation's episode loop: a batch of episodes on their grids, one policy call per step for
all of those still running, until each reaches its target or its step cap.

One loop serves every place that rolls navigation episodes out: the protocols' evaluation
(``protocols.run_protocol``), validation during training (``benchmark.validation``) and the
rollout pictures (``benchmark.rollouts``), which also keep the cells the agents visited. The
caller seeds the acting side (``acting_generator``) where its own seed stream says, so each of
them keeps its draws.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from benchmark.agents import Agent
from benchmark.evaluation import choose
from benchmark.navigation.core import NUM_ACTIONS, NavigationBatch
from benchmark.navigation.data import FrameRenderer


class Rollout(NamedTuple):
    """What a batch of episodes did: per episode, whether it reached its target and the steps
    it took; the agents' cells after every step when they were recorded (else empty)."""

    reached: np.ndarray
    steps: np.ndarray
    cells: list[np.ndarray]


def acting_generator(agent: Agent, rng: np.random.Generator) -> torch.Generator:
    """The generator of sampled actions, then the agent's own acting seed, drawn from ``rng``
    in that order (the protocols' order, which their stored results depend on)."""
    generator = torch.Generator(device="cpu").manual_seed(int(rng.integers(2**31)))
    agent.seed_acting(int(rng.integers(2**31)))
    return generator


@torch.no_grad()
def roll_out(agent: Agent, free: np.ndarray, start: np.ndarray, target: np.ndarray,
             caps: np.ndarray, greedy: bool, generator: torch.Generator,
             record: bool = False, progress: str | None = None) -> Rollout:
    """Episodes on grids ``free`` (B, H, W) from ``start`` to ``target`` (B, 2) within ``caps``
    (B,) steps. An episode's reference is its own task: its first frame and its goal frame.
    ``record`` keeps the agents' cells after each step; ``progress`` names a progress bar."""
    count = len(free)
    render = FrameRenderer(free, agent.device)
    episodes = np.arange(count)
    task = agent.encode_task(render(episodes, start, target), render(episodes, target, target))
    first = render(episodes, start, target)
    batch = NavigationBatch(free, start, target)
    running = ~batch.reached
    cells = [batch.agent.copy()] if record else []
    for _ in tqdm(range(int(caps.max(initial=0))), desc=progress, leave=False,
                  disable=progress is None):
        live = np.nonzero(running)[0]
        if not len(live):
            break
        current = render(live, batch.agent[live], target[live])
        # The agents score CraftWorld's 6 actions; navigation has the first 4.
        logits = agent.action_logits(task[live], first[live], current)[:, :NUM_ACTIONS]
        actions = np.full(count, -1, dtype=np.int64)
        actions[live] = choose(logits, greedy, generator)
        batch.step(actions)
        running &= ~batch.reached & (batch.steps < caps)
        if record:
            cells.append(batch.agent.copy())
    return Rollout(batch.reached.copy(), batch.steps.copy(), cells)


def navigation_rollout(agent: Agent, free: np.ndarray, start: np.ndarray, target: np.ndarray,
                       caps: np.ndarray, greedy: bool, rng: np.random.Generator,
                       record: bool = False) -> Rollout:
    """``roll_out`` with its acting side seeded from ``rng`` first (a stream of its own)."""
    return roll_out(agent, free, start, target, caps, greedy, acting_generator(agent, rng),
                    record)


__all__ = ["Rollout", "acting_generator", "navigation_rollout", "roll_out"]
