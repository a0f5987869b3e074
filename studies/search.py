"""A study's sampler and pruner, made alike by the driver and by every worker or task that
loads the study."""

from __future__ import annotations

import math
import warnings

import numpy as np

from benchmark.errors import BenchError

PRUNERS = ("wilcoxon", "median", "none", "threshold:LOW (LOW a finite number)")


def make_pruner(name: str):
    """wilcoxon (instances compared with the best trial's), median, none, or threshold:LOW
    (prune any trial whose reported success falls below LOW)."""
    import optuna

    if name == "wilcoxon":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.pruners.WilcoxonPruner(p_threshold=0.1)
    if name == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=2)
    if name == "none":
        return optuna.pruners.NopPruner()
    if name.startswith("threshold:"):
        try:
            lower = float(name.split(":", 1)[1])
        except ValueError:
            lower = math.nan
        if math.isfinite(lower):  # a NaN bound would prune nothing, silently
            return optuna.pruners.ThresholdPruner(lower=lower)
    raise BenchError(f"unknown pruner {name!r}; allowed: {', '.join(PRUNERS)}")


def make_sampler(seed: int, worker: int, trials_before: int, workers: int):
    """TPE, seeded per worker and per resumption: the same seed everywhere would make every
    worker (and every resumed run) start from the same random points."""
    import optuna

    entropy = np.random.SeedSequence([seed, worker, trials_before]).generate_state(1)[0]
    return optuna.samplers.TPESampler(seed=int(entropy), constant_liar=workers > 1)
