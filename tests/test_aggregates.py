"""The numpy aggregates: seeded and reproducible, and in line with closed forms where there are
some (a binomial proportion's normal interval, scipy's trimmed mean, P(X > Y) of disjoint
samples)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from reports.aggregates import (
    episode_interval,
    interquartile_mean,
    optimality_gap,
    probability_of_improvement,
    stratified_interval,
)


def test_episode_bootstrap_matches_the_normal_interval_of_a_proportion():
    # One seed of 400 episodes, 120 successes: the bootstrap of the mean is the binomial's
    # sampling distribution, whose 95 % interval is p +- 1.96 sqrt(p (1 - p) / n).
    successes = np.r_[np.ones(120), np.zeros(280)]
    interval = episode_interval([successes], reps=20_000, seed=3)
    half = 1.959964 * math.sqrt(0.3 * 0.7 / 400)
    assert interval.estimate == pytest.approx(0.3)
    assert interval.low == pytest.approx(0.3 - half, abs=0.006)
    assert interval.high == pytest.approx(0.3 + half, abs=0.006)


def test_seed_level_bootstrap_matches_the_interval_of_a_mean():
    # 400 seeds of one episode each: the two-level bootstrap is the plain bootstrap of the mean.
    values = np.random.default_rng(0).normal(5.0, 2.0, size=400)
    interval = episode_interval([values[i : i + 1] for i in range(400)], reps=20_000, seed=1)
    half = 1.959964 * values.std() / math.sqrt(400)
    assert interval.low == pytest.approx(values.mean() - half, abs=0.03)
    assert interval.high == pytest.approx(values.mean() + half, abs=0.03)


def test_bootstrap_is_reproducible_under_a_seed():
    # Continuous values: percentiles of 0/1 outcomes can coincide under two seeds.
    groups = [np.random.default_rng(s).normal(size=30) for s in range(3)]
    scores = np.random.default_rng(9).random((3, 6))
    assert episode_interval(groups, seed=5) == episode_interval(groups, seed=5)
    assert episode_interval(groups, seed=5) != episode_interval(groups, seed=6)
    assert (stratified_interval(scores, interquartile_mean, seed=[1, 2])
            == stratified_interval(scores, interquartile_mean, seed=[1, 2]))
    assert (probability_of_improvement(scores, scores[::-1] * 0.9, seed=4)
            == probability_of_improvement(scores, scores[::-1] * 0.9, seed=4))


def test_mean_length_weights_successes_only():
    lengths = [np.array([10.0, 20.0, 90.0]), np.array([30.0, 90.0])]
    won = [np.array([1.0, 1.0, 0.0]), np.array([1.0, 0.0])]
    interval = episode_interval(lengths, won, reps=500)
    assert interval.estimate == pytest.approx(20.0)
    assert 10.0 <= interval.low <= interval.estimate <= interval.high <= 30.0


def test_no_success_gives_no_length():
    interval = episode_interval([np.array([5.0, 6.0])], [np.zeros(2)], reps=200)
    assert math.isnan(interval.estimate) and math.isnan(interval.low)


def test_iqm_is_scipys_trimmed_mean_and_the_gap_is_the_shortfall():
    scores = np.random.default_rng(2).random((5, 6))
    assert interquartile_mean(scores.reshape(-1)) == pytest.approx(
        stats.trim_mean(scores.reshape(-1), 0.25))
    assert optimality_gap(np.array([0.2, 1.0, 1.3])) == pytest.approx(0.8 / 3)
    interval = stratified_interval(scores, interquartile_mean, reps=1000)
    assert interval.low <= interval.estimate <= interval.high


def test_probability_of_improvement_of_disjoint_and_equal_agents():
    low = np.random.default_rng(0).random((3, 4)) * 0.4
    high = low + 0.5
    assert probability_of_improvement(high, low, reps=300).estimate == 1.0
    assert probability_of_improvement(high, low, reps=300).low == 1.0
    assert probability_of_improvement(low, low, reps=300).estimate == pytest.approx(0.5)
