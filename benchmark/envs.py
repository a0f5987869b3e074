"""Gymnasium registration of every SkillBench environment (variants are registry kwargs)."""

from __future__ import annotations

import gymnasium as gym

CRAFTWORLD_IDS: dict[str, dict[str, object]] = {
    "SkillBench/CraftWorld-v0": {"observation": "image"},
    "SkillBench/CraftWorldSymbolic-v0": {"observation": "symbolic"},
}
NAVIGATION_IDS: dict[str, dict[str, object]] = {
    "SkillBench/Navigation-v0": {},
}


def register_envs() -> None:
    """Register once; importing ``benchmark`` calls this."""
    for env_id, kwargs in CRAFTWORLD_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="benchmark.craftworld.env:CraftWorldEnv",
            vector_entry_point="benchmark.craftworld.env:CraftWorldVectorEnv",
            kwargs=dict(kwargs),
        )
    for env_id, kwargs in NAVIGATION_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="benchmark.navigation.env:NavigationEnv",
            vector_entry_point="benchmark.navigation.env:NavigationVectorEnv",
            kwargs=dict(kwargs),
        )
