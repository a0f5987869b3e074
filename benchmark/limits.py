"""The largest inputs the harness accepts, named in one place.

Each is checked before anything is allocated or written, and each refusal names its limit. They
are far above every built-in preset (the paper's datasets hold 50,000 samples and 2,000 maps);
what they stop is a typo or a hostile file that would ask for terabytes.
"""

from __future__ import annotations

import math
from typing import Any

from benchmark.errors import BenchError

MAX_DATASET_SAMPLES = 10_000_000
"""training samples of a dataset (200 x the paper's 50,000)"""
MAX_TEST_REFERENCES = 10_000
"""test references per skill of a CraftWorld dataset (the paper: 20)"""
MAX_MAPS = 1_000_000
"""procedural maps of a navigation dataset (the paper's scale: 2,000)"""
MAX_GRID_CELLS = 512
"""cells per side of a navigation world (the observation is that many pixels a side)"""
MAX_SEED = 2**63 - 1
"""seeds: numpy, torch and the hashed split all take 64-bit seeds"""


def integer(name: str, value: Any, low: int, high: int) -> int:
    """``value`` if it is an integer (not a bool) in ``low..high``; otherwise a one-line error
    naming the setting, the value and the range allowed."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise BenchError(f"{name} must be an integer in {low}..{high}, got {value!r:.60}")
    return value


def fraction(name: str, value: Any, low: float = 0.0, high: float = 1.0) -> float:
    """``value`` if it is a finite number in ``[low, high)``."""
    if (isinstance(value, bool) or not isinstance(value, int | float)
            or not math.isfinite(value) or not low <= value < high):
        raise BenchError(f"{name} must be a number in [{low}, {high}), got {value!r:.60}")
    return float(value)


def positive(name: str, value: Any) -> float:
    """``value`` if it is a finite number above 0."""
    if (isinstance(value, bool) or not isinstance(value, int | float)
            or not math.isfinite(value) or value <= 0):
        raise BenchError(f"{name} must be a finite number above 0, got {value!r:.60}")
    return float(value)


def known_keys(what: str, values: Any, allowed: set[str] | frozenset[str]) -> dict[str, Any]:
    """``values`` as a dict if it is a table whose keys are all ``allowed``."""
    if not isinstance(values, dict):
        raise BenchError(f"{what} must be a table of settings, got {values!r:.60}")
    unknown = sorted(set(values) - set(allowed))
    if unknown:
        raise BenchError(f"{what}: unknown setting {unknown[0]!r:.60}; allowed: "
                         f"{', '.join(sorted(allowed))}")
    return dict(values)
