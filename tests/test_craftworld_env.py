"""The gymnasium faces of CraftWorld: registration, checks, batched vs single, seeds, autoreset."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import benchmark
from benchmark.craftworld import core, render, rules
from benchmark.craftworld.core import CraftWorldBatch
from benchmark.craftworld.env import CraftWorldEnv, CraftWorldVectorEnv
from benchmark.envs import CRAFTWORLD_IDS
from benchmark.errors import BenchError

# Every CraftWorld environment this package registers (Minigrid style: walk the registry;
# the navigation ids have their own tests in test_navigation_env.py).
REGISTERED = sorted(
    env_id
    for env_id, spec in gym.registry.items()
    if isinstance(spec.entry_point, str) and spec.entry_point.startswith("benchmark.craftworld.")
)


def test_import_registers_ids() -> None:
    assert benchmark.__version__
    assert set(CRAFTWORLD_IDS) <= set(gym.registry)
    assert set(REGISTERED) == set(CRAFTWORLD_IDS)
    for env_id, kwargs in CRAFTWORLD_IDS.items():
        spec = gym.registry[env_id]
        assert spec.kwargs == kwargs
        assert spec.vector_entry_point is not None
    # Registering again is harmless.
    benchmark.envs.register_envs()
    assert set(REGISTERED) == set(CRAFTWORLD_IDS)


@pytest.mark.parametrize("env_id", REGISTERED)
def test_check_env(env_id: str) -> None:
    env = gym.make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    gym_warnings = [w for w in caught if "gymnasium" in str(w.filename)]
    assert not gym_warnings, [str(w.message) for w in gym_warnings]
    env.close()


@pytest.mark.parametrize("env_id", REGISTERED)
def test_spaces_and_observations(env_id: str) -> None:
    env = gym.make(env_id)
    observation, info = env.reset(seed=1)
    assert env.observation_space.contains(observation)
    assert env.action_space == gym.spaces.Discrete(6)
    assert info["counts"].shape == (8,)
    mode = CRAFTWORLD_IDS[env_id]["observation"]
    assert observation.shape == (render.IMAGE_SHAPE if mode == "image" else render.SYMBOLIC_SHAPE)
    for _ in range(20):
        observation, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(observation)
        assert not terminated and not truncated
        assert info["count_changes"].shape == (8,)
    env.close()


@pytest.mark.parametrize("env_id", REGISTERED)
@pytest.mark.parametrize("num_envs", [1, 5])
def test_make_vec_builds_batched_env(env_id: str, num_envs: int) -> None:
    envs = gym.make_vec(env_id, num_envs=num_envs)
    assert type(envs) is CraftWorldVectorEnv
    assert envs.num_envs == num_envs
    observations, _ = envs.reset(seed=3)
    assert observations.shape == (num_envs, *envs.single_observation_space.shape)
    assert envs.observation_space.contains(observations)
    observations, rewards, terminated, truncated, info = envs.step(envs.action_space.sample())
    assert envs.observation_space.contains(observations)
    assert rewards.shape == terminated.shape == truncated.shape == (num_envs,)
    assert info["count_changes"].shape == (num_envs, 8)
    envs.close()


@pytest.mark.parametrize("env_id", REGISTERED)
def test_batched_and_single_agree_step_for_step(env_id: str) -> None:
    num = 6
    rng = np.random.default_rng(31)
    start = core.random_worlds(rng, num)
    start["holding"][0] = rules.AXE  # start some worlds with tools to make events likely
    start["holding"][1] = rules.HAMMER
    mode = CRAFTWORLD_IDS[env_id]["observation"]

    batch = CraftWorldBatch(num)
    batch.load(start)
    singles = [CraftWorldBatch(1) for _ in range(num)]
    envs = [gym.make(env_id) for _ in range(num)]
    vector = gym.make_vec(env_id, num_envs=num)
    vector.reset(seed=0)
    vector.unwrapped.world.load(start)
    for b in range(num):
        one = {key: value[b : b + 1] for key, value in start.items()}
        singles[b].load(one)
        envs[b].reset(seed=100 + b)
        envs[b].unwrapped.world.load(one)

    events = 0
    for step in range(250):
        actions = rng.integers(0, 6, size=num)
        changes = batch.step(actions)
        vec_obs, _, _, _, vec_info = vector.step(actions)
        np.testing.assert_array_equal(vec_info["count_changes"], changes)
        np.testing.assert_array_equal(vector.unwrapped.world.grid, batch.grid)
        expected_obs = batch.images if mode == "image" else batch.symbolic()
        np.testing.assert_array_equal(vec_obs, expected_obs)
        for b in range(num):
            single_changes = singles[b].step(actions[b : b + 1])
            obs, _, _, _, info = envs[b].step(int(actions[b]))
            message = f"step {step}, world {b}"
            np.testing.assert_array_equal(single_changes[0], changes[b], err_msg=message)
            np.testing.assert_array_equal(info["count_changes"], changes[b], err_msg=message)
            np.testing.assert_array_equal(singles[b].grid[0], batch.grid[b], err_msg=message)
            np.testing.assert_array_equal(singles[b].images[0], batch.images[b], err_msg=message)
            np.testing.assert_array_equal(obs, expected_obs[b], err_msg=message)
            world = envs[b].unwrapped.world
            assert world.agent[0] == batch.agent[b], message
            assert world.holding[0] == batch.holding[b], message
            assert world.hunger[0] == batch.hunger[b], message
            np.testing.assert_array_equal(info["counts"], batch.counts()[b], err_msg=message)
        events += int(np.abs(changes).sum())
    assert events > 0
    vector.close()


def _rollout(env: gym.Env, seed: int, steps: int = 60) -> list[np.ndarray]:
    actions = np.random.default_rng(7).integers(0, 6, size=steps)
    observation, _ = env.reset(seed=seed)
    observations = [observation]
    for action in actions:
        observations.append(env.step(int(action))[0])
    return observations


@pytest.mark.parametrize("env_id", REGISTERED)
def test_single_env_determinism(env_id: str) -> None:
    first = _rollout(gym.make(env_id), seed=5)
    second = _rollout(gym.make(env_id), seed=5)
    other = _rollout(gym.make(env_id), seed=6)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0], other[0])
    # Reseeding the same instance repeats the episode.
    env = gym.make(env_id)
    again_a = _rollout(env, seed=5)
    again_b = _rollout(env, seed=5)
    for a, b in zip(again_a, again_b, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(again_a[-1], first[-1])


def _vector_rollout(env_id: str, seed: int, steps: int = 60, **kwargs: object) -> list:
    envs = gym.make_vec(env_id, num_envs=4, **kwargs)
    actions = np.random.default_rng(8).integers(0, 6, size=(steps, 4))
    observations, _ = envs.reset(seed=seed)
    out = [observations]
    for action in actions:
        out.append(envs.step(action)[0])
    envs.close()
    return out


@pytest.mark.parametrize("env_id", REGISTERED)
def test_vector_env_determinism(env_id: str) -> None:
    first = _vector_rollout(env_id, seed=5, max_episode_steps=25)
    second = _vector_rollout(env_id, seed=5, max_episode_steps=25)
    other = _vector_rollout(env_id, seed=6, max_episode_steps=25)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0], other[0])
    # The worlds of one vector env differ from each other.
    assert not np.array_equal(first[0][0], first[0][1])


def test_vector_truncation_and_next_step_autoreset() -> None:
    limit = 5
    num = 4
    envs = gym.make_vec("SkillBench/CraftWorld-v0", num_envs=num, max_episode_steps=limit)
    assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    observations, _ = envs.reset(seed=12)
    world = envs.unwrapped.world
    # A shadow batch replays the episode to know what the final observation must be.
    shadow = CraftWorldBatch(num)
    shadow.load({"grid": world.grid.copy(), "agent": world.agent.copy(),
                 "holding": world.holding.copy(), "hunger": world.hunger.copy()})
    np.testing.assert_array_equal(observations, shadow.images)
    rng = np.random.default_rng(0)
    for step in range(1, limit + 1):
        actions = rng.integers(0, 6, size=num)
        shadow.step(actions)
        observations, _, terminated, truncated, _ = envs.step(actions)
        assert not terminated.any()
        assert truncated.all() == (step == limit), step
        assert not (truncated.any() and step < limit)
        # The truncating step still returns the episode's own last observation.
        np.testing.assert_array_equal(observations, shadow.images)
    old_grid = world.grid.copy()
    # Next step: every world resets, its action is ignored, nothing is truncated.
    observations, _, terminated, truncated, info = envs.step(np.full(num, 4))
    assert not truncated.any() and not terminated.any()
    assert not info["count_changes"].any()
    assert np.all(world.steps == 0)
    assert not np.array_equal(world.grid, old_grid)
    np.testing.assert_array_equal(
        observations, render.render_images(world.grid, world.agent, world.holding, world.hunger)
    )
    assert not world.holding.any() and np.all(world.hunger == 1.0)  # a fresh world
    # The new episode lasts `limit` steps again.
    for step in range(1, limit + 1):
        _, _, _, truncated, _ = envs.step(rng.integers(0, 6, size=num))
        assert truncated.all() == (step == limit), step
    envs.close()


def test_vector_autoreset_only_touches_truncated_worlds() -> None:
    limit = 4
    envs = gym.make_vec("SkillBench/CraftWorld-v0", num_envs=3, max_episode_steps=limit)
    envs.reset(seed=2)
    world = envs.unwrapped.world
    for _ in range(2):
        envs.step(np.array([1, 1, 1]))
    # Restart world 1's episode by loading a new state into that slot only.
    fresh = core.random_worlds(np.random.default_rng(99), 1)
    world.load(fresh, worlds=np.array([1]))
    truncated = None
    for _ in range(2):
        _, _, _, truncated, _ = envs.step(np.array([3, 3, 3]))
    np.testing.assert_array_equal(truncated, [True, False, True])
    kept = world.grid[1].copy(), int(world.agent[1])
    envs.step(np.array([5, 5, 5]))  # worlds 0 and 2 reset, world 1 acts (drop: a no-op)
    np.testing.assert_array_equal(world.steps, [0, 3, 0])
    np.testing.assert_array_equal(world.grid[1], kept[0])
    assert int(world.agent[1]) == kept[1]
    _, _, _, truncated, _ = envs.step(np.array([0, 0, 0]))
    np.testing.assert_array_equal(truncated, [False, True, False])
    envs.close()


def test_vector_env_without_limit_never_truncates() -> None:
    envs = gym.make_vec("SkillBench/CraftWorldSymbolic-v0", num_envs=2)
    envs.reset(seed=0)
    for _ in range(300):
        _, _, terminated, truncated, _ = envs.step(envs.action_space.sample())
        assert not terminated.any() and not truncated.any()
    envs.close()


def test_reset_options_skills_set_min_obj() -> None:
    skills = ["ChopTree"] * 6 + ["EatBread"] * 4
    minimum = rules.required_counts(rules.parse_skills(skills))
    env = gym.make("SkillBench/CraftWorld-v0")
    for seed in range(10):
        _, info = env.reset(seed=seed, options={"skills": skills})
        assert np.all(info["counts"] >= minimum)
    envs = gym.make_vec("SkillBench/CraftWorld-v0", num_envs=16)
    envs.reset(seed=0, options={"skills": skills})
    assert np.all(envs.unwrapped.world.counts() >= minimum)
    envs.close()
    constructed = gym.make("SkillBench/CraftWorld-v0", skills=["ChopRock"] * 9)
    _, info = constructed.reset(seed=0)
    assert info["counts"][rules.ROCK - 1] >= 9


def test_single_env_reward_counts_skills_in_order() -> None:
    env = CraftWorldEnv(skills=["EatBread"])
    env.reset(seed=0)
    # Load a hand-made world with the same counts (so the skill check's start counts hold):
    # one bread just below the agent, everything else further away.
    world = env.world
    counts = world.counts()[0].astype(int)
    grid = np.zeros(100, dtype=np.int8)
    grid[15] = rules.BREAD
    counts[rules.BREAD - 1] -= 1
    cells = iter(range(40, 100))
    for code in range(1, 9):
        for _ in range(counts[code - 1]):
            grid[next(cells)] = code
    world.load({"grid": grid[None], "agent": np.array([5]),
                "holding": np.zeros(1, dtype=np.int8), "hunger": np.ones(1, np.float32)})
    _, reward, terminated, truncated, info = env.step(rules.LEFT)
    assert reward == 0.0 and info["skills_done"] == 0
    _, reward, _, _, info = env.step(rules.RIGHT)
    _, reward, terminated, truncated, info = env.step(rules.DOWN)
    assert reward == 1.0 and info["skills_done"] == 1
    assert not terminated and not truncated
    _, reward, _, _, info = env.step(rules.LEFT)
    assert reward == 0.0 and info["skills_done"] == 1


# --- bad input ----------------------------------------------------------------------------
def test_unknown_observation_mode() -> None:
    with pytest.raises(BenchError, match="'rgb'"):
        gym.make("SkillBench/CraftWorld-v0", observation="rgb")
    with pytest.raises(BenchError, match="'pixels'"):
        gym.make_vec("SkillBench/CraftWorld-v0", num_envs=2, observation="pixels")
    with pytest.raises(BenchError, match="'depth'"):
        CraftWorldEnv(observation="depth")


@pytest.mark.parametrize("num_envs", [0, -3])
def test_bad_num_envs(num_envs: int) -> None:
    with pytest.raises(BenchError, match=str(num_envs)):
        gym.make_vec("SkillBench/CraftWorld-v0", num_envs=num_envs)


def test_unknown_skill_in_reset_options() -> None:
    env = gym.make("SkillBench/CraftWorld-v0")
    with pytest.raises(BenchError, match="'FlyAway'"):
        env.reset(seed=0, options={"skills": ["ChopTree", "FlyAway"]})
    envs = gym.make_vec("SkillBench/CraftWorld-v0", num_envs=2)
    with pytest.raises(BenchError, match="'Juggle'"):
        envs.reset(seed=0, options={"skills": ["Juggle"]})
    with pytest.raises(BenchError, match="'Swim'"):
        gym.make("SkillBench/CraftWorld-v0", skills=["Swim"])


def test_unknown_render_mode() -> None:
    with pytest.raises(BenchError, match="'human'"):
        CraftWorldEnv(render_mode="human")


def test_step_before_reset_raises() -> None:
    with pytest.raises(RuntimeError):
        CraftWorldEnv().step(0)
