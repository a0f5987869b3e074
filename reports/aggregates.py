"""Intervals and aggregates in plain numpy, every one seeded.

- ``episode_interval``: one table cell (an agent on one protocol). A two-level bootstrap: seeds are
  drawn with replacement, then episodes with replacement within each drawn seed, so the interval
  carries both the spread between training seeds and the evaluation noise of a finite number of
  episodes. One statistic serves success rates and mean episode lengths: a ratio of sums
  (sum(weight * value) / sum(weight)); success is value=success, weight=1, the mean length of
  successes is value=length, weight=success.
- ``success_interval``: a success cell's interval, the bootstrap widened to contain at least the
  95 % Wilson score interval of all its episodes pooled. A bootstrap of a handful of episodes
  that all failed (or all succeeded) has zero width ("0.0 [0.0, 0.0]"); the Wilson interval of
  0 successes in 9 episodes reaches 30 %, which is the uncertainty such a count really leaves.
- ``iqm``, ``optimality_gap`` and ``probability_of_improvement`` across protocols, with
  stratified-bootstrap intervals (seeds redrawn independently within each protocol), as rliable
  computes them but reproducible: rliable draws from numpy's global generator.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from benchmark.protocols import wilson_interval

DEFAULT_REPS = 2000
CONFIDENCE = 0.95
Seed = int | Sequence[int]
"""anything np.random.default_rng takes as entropy: one report seeds each cell with [seed, i]"""


@dataclass(frozen=True)
class Interval:
    """A point estimate and its percentile-bootstrap interval (NaN where there is no value)."""

    estimate: float
    low: float
    high: float

    def contains(self, value: float) -> bool:
        return bool(self.low <= value <= self.high)


NAN_INTERVAL = Interval(float("nan"), float("nan"), float("nan"))


def _percentiles(samples: np.ndarray, confidence: float) -> tuple[float, float]:
    kept = samples[~np.isnan(samples)]
    if not len(kept):
        return (float("nan"), float("nan"))
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(kept, [tail, 100 - tail])
    return (float(low), float(high))


def _ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denominator > 0, numerator / np.where(denominator > 0, denominator, 1),
                        np.nan)


def _two_level_sums(groups: list[np.ndarray], masses: list[np.ndarray],
                    rng: np.random.Generator, reps: int) -> tuple[np.ndarray, np.ndarray]:
    """Per resample: seeds drawn with replacement, each drawn seed's episodes redrawn (as many
    as it has); returns the sums of weight * value and of weight. Seeds of unequal episode
    counts are padded to the widest and the padding weighs nothing."""
    sizes = np.array([len(group) for group in groups])
    width = int(sizes.max())
    values = np.zeros((len(groups), width))
    weights = np.zeros((len(groups), width))
    for row, (group, mass) in enumerate(zip(groups, masses, strict=True)):
        values[row, : len(group)] = group
        weights[row, : len(group)] = mass
    chosen = rng.integers(0, len(groups), size=(reps, len(groups)))
    counts = sizes[chosen][..., None]
    draws = np.minimum((rng.random((reps, len(groups), width)) * counts).astype(np.int64),
                       counts - 1)
    drawn_weights = weights[chosen[..., None], draws] * (np.arange(width) < counts)
    numerator = (values[chosen[..., None], draws] * drawn_weights).sum(axis=(1, 2))
    return numerator, drawn_weights.sum(axis=(1, 2))


def episode_interval(values: Sequence[np.ndarray], weights: Sequence[np.ndarray] | None = None,
                     reps: int = DEFAULT_REPS, seed: Seed = 0,
                     confidence: float = CONFIDENCE) -> Interval:
    """Ratio-of-sums estimate over the episodes of every seed, with a seeds-then-episodes
    bootstrap interval. ``values[s]`` holds seed s's per-episode values."""
    groups = [np.asarray(v, dtype=float) for v in values]
    masses = [np.ones_like(v) if weights is None else np.asarray(w, dtype=float)
              for v, w in zip(groups, weights or groups, strict=True)]
    groups = [g for g in groups if len(g)]
    masses = [m for m in masses if len(m)]
    if not groups:
        return NAN_INTERVAL
    estimate = float(_ratio(np.array(sum((g * m).sum() for g, m in zip(groups, masses,
                                                                     strict=True))),
                            np.array(sum(m.sum() for m in masses))))
    rng = np.random.default_rng(seed)
    numerator, denominator = _two_level_sums(groups, masses, rng, reps)
    low, high = _percentiles(_ratio(numerator, denominator), confidence)
    return Interval(estimate, low, high)


def success_interval(successes: Sequence[np.ndarray], reps: int = DEFAULT_REPS,
                     seed: Seed = 0, confidence: float = CONFIDENCE) -> Interval:
    """Success rate over the episodes of every seed: the seeds-then-episodes bootstrap
    interval, floored by the Wilson interval of the pooled episodes (never narrower)."""
    booted = episode_interval(successes, reps=reps, seed=seed, confidence=confidence)
    pooled = np.concatenate([np.asarray(s, dtype=float) for s in successes] or [np.zeros(0)])
    if not len(pooled) or np.isnan(booted.estimate):
        return booted
    if confidence != CONFIDENCE:
        raise ValueError("the Wilson floor is the 95 % interval")
    low, high = wilson_interval(int(pooled.sum()), len(pooled))
    return Interval(booted.estimate, min(booted.low, low), max(booted.high, high))


def interquartile_mean(scores: np.ndarray) -> np.ndarray:
    """Mean of the middle 50 % of the scores along the last axis (scipy's trim_mean(x, 0.25):
    int(0.25 n) scores cut from each end)."""
    ordered = np.sort(scores, axis=-1)
    cut = int(0.25 * ordered.shape[-1])
    return ordered[..., cut : ordered.shape[-1] - cut].mean(axis=-1)


def optimality_gap(scores: np.ndarray, target: float = 1.0) -> np.ndarray:
    """How far the scores fall short of ``target`` on average (scores above it count as 0)."""
    return np.maximum(target - scores, 0.0).mean(axis=-1)


def _resample_within_protocols(scores: np.ndarray, rng: np.random.Generator,
                               reps: int) -> np.ndarray:
    """(reps, seeds, protocols): each protocol's column redrawn over seeds on its own."""
    seeds, protocols = scores.shape
    rows = rng.integers(0, seeds, size=(reps, seeds, protocols))
    return scores[rows, np.arange(protocols)[None, None, :]]


def stratified_interval(scores: np.ndarray, statistic: Callable[[np.ndarray], np.ndarray],
                        reps: int = DEFAULT_REPS, seed: Seed = 0,
                        confidence: float = CONFIDENCE) -> Interval:
    """``statistic`` of a (seeds, protocols) score matrix, flattened, with a stratified-bootstrap
    interval. ``statistic`` maps (..., n) to (...)."""
    scores = np.asarray(scores, dtype=float)
    if scores.ndim != 2 or not scores.size:
        return NAN_INTERVAL
    estimate = float(statistic(scores.reshape(-1)))
    rng = np.random.default_rng(seed)
    samples = statistic(_resample_within_protocols(scores, rng, reps).reshape(reps, -1))
    return Interval(estimate, *_percentiles(samples, confidence))


def _improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) (ties count half), per protocol and then averaged: x (..., m, P), y (..., n, P)."""
    greater = (x[..., :, None, :] > y[..., None, :, :]).mean(axis=(-3, -2))
    ties = (x[..., :, None, :] == y[..., None, :, :]).mean(axis=(-3, -2))
    return (greater + 0.5 * ties).mean(axis=-1)


def probability_of_improvement(x: np.ndarray, y: np.ndarray, reps: int = DEFAULT_REPS,
                               seed: Seed = 0, confidence: float = CONFIDENCE) -> Interval:
    """P(agent X scores above agent Y on a protocol drawn at random): (seeds, protocols) score
    matrices with the same protocols; seeds of each agent redrawn within each protocol."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1] or not x.size or not y.size:
        return NAN_INTERVAL
    rng = np.random.default_rng(seed)
    samples = _improvement(_resample_within_protocols(x, rng, reps),
                           _resample_within_protocols(y, rng, reps))
    return Interval(float(_improvement(x, y)), *_percentiles(samples, confidence))


__all__ = ["NAN_INTERVAL", "Interval", "episode_interval", "interquartile_mean",
           "optimality_gap", "probability_of_improvement", "stratified_interval",
           "success_interval"]
