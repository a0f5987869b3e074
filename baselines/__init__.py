"""The CPV baselines; importing the package registers the agents cpv-naive, cpv-full and
cpv-additive."""

from baselines import cpv

__all__ = ["cpv"]
