"""The CPV baselines; importing the package registers the agents cpv-naive and cpv-full."""

from baselines import cpv

__all__ = ["cpv"]
