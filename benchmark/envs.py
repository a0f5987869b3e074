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
# ids -> (single env class, vector env class), as "module:name" so importing is lazy
_ENTRY_POINTS = (
    (CRAFTWORLD_IDS, "benchmark.craftworld.env:CraftWorldEnv",
     "benchmark.craftworld.env:CraftWorldVectorEnv"),
    (NAVIGATION_IDS, "benchmark.navigation.env:NavigationEnv",
     "benchmark.navigation.env:NavigationVectorEnv"),
)


def register_envs() -> None:
    """Register once; importing ``benchmark`` calls this."""
    for ids, entry_point, vector_entry_point in _ENTRY_POINTS:
        for env_id, kwargs in ids.items():
            if env_id in gym.registry:
                continue
            gym.register(id=env_id, entry_point=entry_point,
                         vector_entry_point=vector_entry_point, kwargs=dict(kwargs))
