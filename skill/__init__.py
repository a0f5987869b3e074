"""SKILL and its variants; importing the package registers the agents."""

from skill import agent

__all__ = ["agent"]
