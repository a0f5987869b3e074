"""Gymnasium faces of the batched core: a single environment (a batch of one) and a VectorEnv."""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

from benchmark.craftworld import render
from benchmark.craftworld.core import CraftWorldBatch
from benchmark.craftworld.rules import NUM_ACTIONS, parse_skills, required_counts
from benchmark.craftworld.skills import OrderedSkillCheck
from benchmark.errors import BenchError

ENV_VERSION = "v0"
OBSERVATIONS = ("image", "symbolic")


def observation_space(observation: str) -> gym.spaces.Box:
    if observation == "image":
        return gym.spaces.Box(0, 255, render.IMAGE_SHAPE, dtype=np.uint8)
    if observation == "symbolic":
        return gym.spaces.Box(0, 1, render.SYMBOLIC_SHAPE, dtype=np.uint8)
    raise BenchError(f"unknown observation {observation!r:.40}; allowed: {', '.join(OBSERVATIONS)}")


class _Task:
    """The optional skill list of an episode: sets min_obj and counts skills done in order."""

    def __init__(self, skills: list[str] | list[int] | None) -> None:
        self.skills = parse_skills(skills) if skills else []

    def min_counts(self) -> np.ndarray | None:
        return required_counts(self.skills) if self.skills else None


class CraftWorldEnv(gym.Env):
    """One CraftWorld. The reward is the number of listed skills completed in order this step.

    The environment never ends an episode by itself (time limits belong to the protocols).
    ``options={"skills": [...]}`` at reset sets the task for that episode.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(
        self,
        observation: str = "image",
        skills: list[str] | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.observation_space = observation_space(observation)
        self.action_space = gym.spaces.Discrete(NUM_ACTIONS)
        if render_mode not in (None, "rgb_array"):
            raise BenchError(f"unknown render_mode {render_mode!r}; allowed: rgb_array")
        self.render_mode = render_mode
        self.observation = observation
        self.task = _Task(skills)
        self.world = CraftWorldBatch(1)
        self._check: OrderedSkillCheck | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if options and "skills" in options:
            self.task = _Task(options["skills"])
        self.world.reset(self.np_random, self.task.min_counts())
        self._check = OrderedSkillCheck([self.task.skills], self.world.counts())
        return self._observe(), {"counts": self.world.counts()[0]}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._check is None:
            raise RuntimeError("call reset() before step()")
        done_before = int(self._check.done[0])
        changes = self.world.step(np.array([action]))
        counts = self.world.counts()
        self._check.update(counts)
        reward = float(self._check.done[0] - done_before)
        info = {"count_changes": changes[0], "counts": counts[0],
                "skills_done": int(self._check.done[0])}
        return self._observe(), reward, False, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return render.readable_picture(self.world.images[0])

    def _observe(self) -> np.ndarray:
        if self.observation == "image":
            return self.world.images[0].copy()
        return self.world.symbolic()[0]


class CraftWorldVectorEnv(VectorEnv):
    """B CraftWorlds stepping together on the batched core (what ``gymnasium.make_vec`` builds).

    With ``max_episode_steps`` a world is truncated at that step and reset on the next call
    (next-step autoreset); without it episodes run until the caller resets.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        observation: str = "image",
        skills: list[str] | None = None,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        copy: bool = True,
    ) -> None:
        if num_envs < 1:
            raise BenchError(f"num_envs must be a positive integer, got {num_envs}")
        self.num_envs = num_envs
        self.observation = observation
        self.single_observation_space = observation_space(observation)
        self.single_action_space = gym.spaces.Discrete(NUM_ACTIONS)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        if render_mode not in (None, "rgb_array"):
            raise BenchError(f"unknown render_mode {render_mode!r}; allowed: rgb_array")
        self.render_mode = render_mode
        self.task = _Task(skills)
        self.max_episode_steps = max_episode_steps
        self.copy = copy
        self.world = CraftWorldBatch(num_envs)
        self._needs_reset = np.zeros(num_envs, dtype=bool)
        self._rng = np.random.default_rng()
        self._check = OrderedSkillCheck([self.task.skills] * num_envs, self.world.counts())

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if options and "skills" in options:
            self.task = _Task(options["skills"])
        self.world.reset(self._rng, self.task.min_counts())
        self._needs_reset[:] = False
        self._check = OrderedSkillCheck([self.task.skills] * self.num_envs, self.world.counts())
        return self._observe(), {}

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = np.asarray(actions)
        resetting = np.nonzero(self._needs_reset)[0]
        changes = self.world.step(np.where(self._needs_reset, -1, actions))
        done_before = self._check.done.copy()
        counts = self.world.counts()
        self._check.update(counts)
        rewards = (self._check.done - done_before).astype(np.float32)
        if len(resetting):
            self.world.reset(self._rng, self.task.min_counts(), worlds=resetting)
            changes[resetting] = 0
            rewards[resetting] = 0.0
            self._check.done[resetting] = 0
            self._check.start_counts[resetting] = self.world.counts()[resetting]
            self._needs_reset[:] = False
        truncated = np.zeros(self.num_envs, dtype=bool)
        if self.max_episode_steps is not None:
            truncated = self.world.steps >= self.max_episode_steps
            self._needs_reset = truncated.copy()
        terminated = np.zeros(self.num_envs, dtype=bool)
        return self._observe(), rewards, terminated, truncated, {"count_changes": changes}

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode != "rgb_array":
            return None
        return tuple(render.readable_picture(image) for image in self.world.images)

    def _observe(self) -> np.ndarray:
        if self.observation == "image":
            return self.world.images.copy() if self.copy else self.world.images
        return self.world.symbolic()
