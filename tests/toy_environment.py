"""A third environment, as small as one can be, to show what adding one takes: this module and
one registration line (``register_environment("line", Line)``).

Line world: an agent on a row of ``CELLS`` cells walks to a goal cell (action 0 left, 1 right,
the other 4 of the agents' 6 actions stay). Its gymnasium environment is registered for real
(``register_gym``); the expert's demonstrations are rolled out in it, and so are the evaluation
episodes. A frame is 3 planes of 4 x CELLS: the agent's column, the goal's column, and the row
of cells itself.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import torch

from benchmark import schema
from benchmark.agents import Agent
from benchmark.errors import BenchError
from benchmark.evaluation import EpisodeSettings, EvalProtocol, choose, lookup_protocol
from benchmark.evaluation import summarise as summarise_episodes
from benchmark.sampling import SplitSampler, label_times
from benchmark.storage import building, hashed_split, split_indices

GYM_ID = "SkillBenchTest/Line-v0"
CELLS = 8
SHAPE = (3, 4, CELLS)
LEFT, RIGHT = 0, 1


PROTOCOLS = {"reach": EvalProtocol("reach", 8)}


class LineWorld(gym.Env):
    """The gymnasium side: observation (4, CELLS, 3) uint8, reward 1 on the goal."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(0, 255, (SHAPE[1], CELLS, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(6)
        self.agent = self.goal = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.agent, self.goal = self.np_random.choice(CELLS, size=2, replace=False)
        return self._picture(), {"agent": int(self.agent), "goal": int(self.goal)}

    def step(self, action: int):
        self.agent = int(np.clip(self.agent + {LEFT: -1, RIGHT: 1}.get(int(action), 0), 0,
                                 CELLS - 1))
        reached = self.agent == self.goal
        return (self._picture(), float(reached), reached, False,
                {"agent": self.agent, "goal": int(self.goal)})

    def _picture(self) -> np.ndarray:
        return (frame(np.array([self.agent]), np.array([self.goal]))[0] * 255).astype(
            np.uint8).transpose(1, 2, 0)


def register_gym() -> None:
    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point=LineWorld)


def frame(agent: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """(N,) agent and goal cells -> (N, 3, 4, CELLS) float32 frames in [0, 1]."""
    frames = np.zeros((len(agent), *SHAPE), np.float32)
    rows = np.arange(len(agent))
    frames[rows, 0, :, agent] = 1.0
    frames[rows, 1, :, goal] = 1.0
    frames[:, 2] = 1.0  # exact in uint8 too: the gymnasium picture is the same frame
    return frames


def expert_action(agent: np.ndarray, goal: np.ndarray) -> np.ndarray:
    return np.where(goal > agent, RIGHT, LEFT)


@dataclass(frozen=True)
class LineConfig:
    num_samples: int = 64
    validation_fraction: float = 0.25
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def digest(self) -> str:
        text = json.dumps({"env": "line-1", **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class LineDataset:
    config: LineConfig
    folder: Path
    start: np.ndarray
    goal: np.ndarray
    validation: np.ndarray

    def split_indices(self, split: str) -> np.ndarray:
        return split_indices(self.validation, split)


def _demonstrations(config: LineConfig) -> tuple[np.ndarray, np.ndarray]:
    """Each sample's (start, goal): one episode of the gymnasium environment, walked by the
    expert to check that it reaches the goal."""
    env = gym.make(GYM_ID)
    starts, goals = [], []
    for index in range(config.num_samples):
        _, info = env.reset(seed=config.seed * 100_003 + index)
        starts.append(info["agent"])
        goals.append(info["goal"])
        done = False
        while not done:
            action = expert_action(np.array([info["agent"]]), np.array([info["goal"]]))[0]
            _, _, done, _, info = env.step(action)
    env.close()
    return np.array(starts), np.array(goals)


class LineSampler(SplitSampler):
    def __init__(self, dataset: LineDataset, split: str, device: torch.device | str) -> None:
        super().__init__(dataset, split)
        self.dataset, self.device = dataset, torch.device(device)

    def batch(self, rng: np.random.Generator, size: int) -> dict[str, torch.Tensor]:
        samples = self.draw_samples(rng, size)
        start, goal = self.dataset.start[samples], self.dataset.goal[samples]
        t = label_times(np.abs(goal - start), rng.random(size))
        current = start + np.sign(goal - start) * t

        def frames(agent: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(frame(agent, goal), device=self.device)

        batch = {"start": frames(start), "current": frames(current), "end": frames(goal)}
        batch["ref_start"], batch["ref_end"] = batch["start"], batch["end"]
        batch["action"] = torch.as_tensor(expert_action(current, goal), device=self.device)
        return batch


@dataclass(frozen=True)
class LineSettings(EpisodeSettings):
    step_cap: int = 3 * CELLS

    label = "line eval settings"
    protocols = PROTOCOLS


LINE_EVAL = {"episode_counts": schema.EpisodeCounts, "episodes_scale": schema.EpisodesScale,
             "step_cap": schema.EpisodeSteps}
"""the bounds of a preset's [eval] here (its counts a TOML table, as in every environment)"""


class Line:
    """The adapter the registry hands out (benchmark.environments.Environment)."""

    name, version = "line", "1"
    protocols: Mapping[str, EvalProtocol] = PROTOCOLS

    def get_protocol(self, name: str) -> EvalProtocol:
        return lookup_protocol(self.protocols, name, "line protocol")

    def data_config(self, values: Mapping[str, Any]) -> LineConfig:
        return LineConfig(**values)

    def load_dataset(self, config: LineConfig, root: Path, progress: bool
                     ) -> tuple[LineDataset, Path, bool]:
        folder = Path(root) / f"line-{config.digest()}"
        reused = folder.is_dir()
        if not reused:
            register_gym()
            with building(folder) as scratch:
                start, goal = _demonstrations(config)
                validation = hashed_split(config.num_samples, config.seed,
                                          config.validation_fraction)
                np.savez(scratch / "line.npz", start=start, goal=goal, validation=validation)
        with np.load(folder / "line.npz") as archive:
            arrays = {key: archive[key] for key in ("start", "goal", "validation")}
        return LineDataset(config, folder, **arrays), folder, reused

    def sampler(self, dataset: LineDataset, split: str, observation: str,
                device: torch.device, partners: bool = False) -> LineSampler:
        return LineSampler(dataset, split, device)

    def observation_shape(self, observation: str, dataset: LineDataset) -> tuple[int, int, int]:
        return SHAPE

    def frame_shape(self, observation: str, config: Any) -> tuple[int, int, int]:
        return SHAPE

    def eval_settings(self, values: Mapping[str, Any]) -> LineSettings:
        return LineSettings.from_mapping(values)

    def preset_tables(self) -> dict[str, type]:
        return {"dataset": schema.table_model(LineConfig),
                "eval": schema.table_model(LineSettings, LINE_EVAL)}

    def with_map_set(self, eval_table: Mapping[str, Any], map_set: Path) -> None:
        return None

    def check(self, protocols: tuple[str, ...], observation: str, settings: LineSettings,
              dataset_config: LineConfig) -> None:
        pass

    @torch.no_grad()
    def run_protocol(self, agent: Agent, dataset: LineDataset, protocol: EvalProtocol,
                     settings: LineSettings, observation: str, progress: bool
                     ) -> pd.DataFrame:
        """Episodes in the gymnasium environment, one at a time (they are a few steps long)."""
        register_gym()
        generator = torch.Generator().manual_seed(settings.seed)
        env, rows = gym.make(GYM_ID, max_episode_steps=settings.step_cap), []
        for episode in range(settings.episodes(protocol)):
            picture, info = env.reset(seed=10_000 + settings.seed * 1_000 + episode)
            start = torch.as_tensor(frame(np.array([info["agent"]]), np.array([info["goal"]])))
            task = agent.encode_task(start, torch.as_tensor(
                frame(np.array([info["goal"]]), np.array([info["goal"]]))))
            length, done, success = 0, False, False
            while not done:
                current = torch.as_tensor(picture.transpose(2, 0, 1) / 255.0,
                                          dtype=torch.float32)[None]
                action = choose(agent.action_logits(task, start, current), settings.greedy,
                                generator)[0]
                picture, _, success, truncated, info = env.step(action)
                length, done = length + 1, success or truncated
            rows.append({"protocol": protocol.name, "episode": episode, "success": success,
                         "length": length})
        env.close()
        return pd.DataFrame(rows)

    def summarise(self, episodes: pd.DataFrame) -> dict[str, float]:
        return summarise_episodes(episodes)

    def validation_scorer(self, dataset: LineDataset, protocols: tuple[str, ...],
                          settings: LineSettings, observation: str, episodes: int
                          ) -> Callable[[Agent], dict[str, float]]:
        raise BenchError("the line world has no validation during training")

    def rollout_episodes(self, agent: Agent, dataset: LineDataset, protocol: EvalProtocol,
                         settings: LineSettings, observation: str, count: int) -> list:
        return []  # no pictures of its own: a unit logs no rollout GIFs

    def supports_analysis(self, agent: Agent) -> bool:
        return False

    def analyse(self, agent: Agent, observation: str, settings: Mapping[str, Any],
                dataset_config: LineConfig) -> None:
        return None

    def key_fields(self) -> dict[str, str]:
        return {"environment": self.name, "env": self.version}
