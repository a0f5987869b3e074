"""SKILL-Bench: a benchmark suite for multi-task imitation learning.

Importing the package registers its gymnasium environments under versioned ids.
"""

from benchmark.envs import register_envs

__version__ = "0.1.0"

register_envs()
