"""CraftWorld: the crafting grid world of the CPV and SKILL-IL papers, batched in numpy."""

from benchmark.craftworld.core import CraftWorldBatch
from benchmark.craftworld.env import ENV_VERSION, CraftWorldEnv, CraftWorldVectorEnv

__all__ = ["ENV_VERSION", "CraftWorldBatch", "CraftWorldEnv", "CraftWorldVectorEnv"]
