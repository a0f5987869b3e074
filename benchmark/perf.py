"""Throughput of CraftWorld, the expert and the dataset build, next to the reference's figures.

``perf_env(output, quick)`` measures, prints a table and returns (and optionally saves) a JSON
report. Every timing is the median of several repeats, because the machines this runs on are
shared; the per-repeat values are kept in the report. The ratio column is throughput
ours / reference, so above 1 means faster than the reference implementation.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np

import benchmark  # noqa: F401  (registers the gymnasium ids)
from benchmark.craftworld.core import CraftWorldBatch
from benchmark.data.dataset import DatasetConfig, build_dataset
from benchmark.data.generate import ROLES
from benchmark.data.stats import (
    EXPERT_LENGTHS,
    expert_statistics,
    format_table,
    pool_expert_statistics,
)
from benchmark.storage import scratch_directory, write_whole

ENV_ID = "SkillBench/CraftWorld-v0"
BATCH_SIZES = (1, 4, 16, 64, 256, 1024, 4096)
VECTOR_ENVS = 4096
EXPERT_TIMED_LENGTHS = (1, 4, 16)
EXPERT_STYLES = ("reference", "clean")
QUICK_DATASET_SAMPLES = 2_000
DATASET_WORKERS = 2

# The reference implementation's figures (cdevin/cpv, measured on its authors' setup).
REFERENCE_STEPS_PER_SECOND = 6_857  # one environment, rendering every step
REFERENCE_RESETS_PER_SECOND = 7_121
REFERENCE_EXPERT_DEMOS_PER_SECOND = {1: 309, 4: 93, 16: 8}  # successful demonstrations
REFERENCE_DATASET_SECONDS = 16 * 60  # about 16 minutes for 50,000 CPV pairs
REFERENCE_DATASET_SAMPLES = 50_000


def _median_rate(work: Callable[[], int], repeats: int) -> tuple[float, list[float]]:
    """Run ``work`` (which returns how many items it did) ``repeats`` times after one warm-up
    call; items per second, median and every repeat."""
    work()
    rates = []
    for _ in range(repeats):
        started = time.perf_counter()
        items = work()
        rates.append(items / (time.perf_counter() - started))
    return float(np.median(rates)), rates


def _row(name: str, value: float | None, unit: str, reference: float | None,
         repeats: list[float] | None = None, note: str = "") -> dict:
    return {
        "name": name,
        "value": value,
        "unit": unit,
        "reference": reference,
        "ratio": value / reference if value is not None and reference else None,
        "repeats": repeats or [],
        "note": note,
    }


def _single_env_steps(steps: int, repeats: int) -> dict:
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 6, size=steps).tolist()

    def work() -> int:
        for action in actions:
            env.step(action)
        return steps

    median, rates = _median_rate(work, repeats)
    env.close()
    return _row("single env steps/s (rendering)", median, "steps/s",
                REFERENCE_STEPS_PER_SECOND, rates, "gym.make step loop, random actions")


def _batch_steps(batch: int, steps: int, repeats: int) -> dict:
    rng = np.random.default_rng(batch)
    world = CraftWorldBatch(batch)
    world.reset(rng)
    actions = rng.integers(0, 6, size=(steps, batch))

    def work() -> int:
        for step_actions in actions:
            world.step(step_actions)
        return batch * steps

    median, rates = _median_rate(work, repeats)
    return _row(f"CraftWorldBatch({batch}).step", median, "steps/s",
                REFERENCE_STEPS_PER_SECOND, rates, "images kept current")


def _vector_steps(copy: bool, steps: int, repeats: int) -> dict:
    envs = gym.make_vec(ENV_ID, num_envs=VECTOR_ENVS, vectorization_mode="vector_entry_point",
                        copy=copy)
    envs.reset(seed=0)
    actions = np.random.default_rng(1).integers(0, 6, size=(steps, VECTOR_ENVS))

    def work() -> int:
        for step_actions in actions:
            envs.step(step_actions)
        return VECTOR_ENVS * steps

    median, rates = _median_rate(work, repeats)
    envs.close()
    return _row(f"make_vec({VECTOR_ENVS}, copy={copy}).step", median, "steps/s",
                REFERENCE_STEPS_PER_SECOND, rates)


def _single_env_resets(resets: int, repeats: int) -> dict:
    env = gym.make(ENV_ID)
    env.reset(seed=0)

    def work() -> int:
        for _ in range(resets):
            env.reset()
        return resets

    median, rates = _median_rate(work, repeats)
    env.close()
    return _row("single env resets/s", median, "resets/s", REFERENCE_RESETS_PER_SECOND, rates)


def _batch_resets(rounds: int, repeats: int) -> dict:
    rng = np.random.default_rng(2)
    world = CraftWorldBatch(VECTOR_ENVS)

    def work() -> int:
        for _ in range(rounds):
            world.reset(rng)
        return VECTOR_ENVS * rounds

    median, rates = _median_rate(work, repeats)
    return _row(f"CraftWorldBatch({VECTOR_ENVS}).reset", median, "resets/s",
                REFERENCE_RESETS_PER_SECOND, rates, "rendering included")


def _expert(episodes: int, repeats: int) -> tuple[list[dict], dict[str, list[dict]]]:
    """Timings at 1/4/16 skills and the statistics table, both from expert_statistics runs
    with seeds 0..repeats-1 (the table pools their episodes)."""
    table, rows = {}, []
    for style in EXPERT_STYLES:
        runs = [expert_statistics(style, EXPERT_LENGTHS, episodes, seed)
                for seed in range(repeats)]
        table[style] = pool_expert_statistics(runs)
        for pooled, *per_run in zip(table[style], *runs, strict=True):
            if pooled["skills"] in EXPERT_TIMED_LENGTHS:
                rows.append(_row(
                    f"expert ({style}) {pooled['skills']} skills", pooled["demos_per_second"],
                    "demos/s", REFERENCE_EXPERT_DEMOS_PER_SECOND[pooled["skills"]],
                    [run["demos_per_second"] for run in per_run],
                    "successful demonstrations, world generation included"))
    return rows, table


def _peak_rss_mib(who: int) -> float:
    # ru_maxrss is in KiB on Linux and in bytes on macOS.
    scale = 1 / 1024 if sys.platform != "darwin" else 1 / 1024**2
    return resource.getrusage(who).ru_maxrss * scale


def _dataset_build(num_samples: int) -> tuple[dict, dict]:
    config = DatasetConfig(num_samples=num_samples)
    rss_before = _peak_rss_mib(resource.RUSAGE_SELF)
    with scratch_directory() as scratch:
        started = time.perf_counter()
        folder = build_dataset(config, Path(scratch) / "dataset", workers=DATASET_WORKERS,
                               progress=False)
        seconds = time.perf_counter() - started
        size = sum(file.stat().st_size for file in folder.iterdir())
        manifest = json.loads((folder / "manifest.json").read_text())
    details = {
        "samples": num_samples,
        "workers": DATASET_WORKERS,
        "seconds": seconds,
        "samples_per_second": num_samples / seconds,
        "demonstrations": num_samples * len(ROLES),
        "frames": manifest["counts"]["frames"],
        "test_references": manifest["counts"]["test_references"],
        "size_mib": size / 1024**2,
        "peak_rss_self_mib_before": rss_before,
        "peak_rss_self_mib": _peak_rss_mib(resource.RUSAGE_SELF),
        "peak_rss_children_mib": _peak_rss_mib(resource.RUSAGE_CHILDREN),
    }
    reference_rate = REFERENCE_DATASET_SAMPLES / REFERENCE_DATASET_SECONDS
    label = "full default" if num_samples == REFERENCE_DATASET_SAMPLES else "QUICK, not default"
    row = _row(f"dataset build, {num_samples:,} samples ({label})", num_samples / seconds,
               "samples/s", reference_rate, [num_samples / seconds],
               f"{seconds:.1f} s with {DATASET_WORKERS} workers; a sample is 6 demos, "
               "a reference CPV pair 2")
    return row, details


def _machine() -> dict:
    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gymnasium": gym.__version__,
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def perf_env(output: Path | None, quick: bool = False) -> dict:
    """Measure everything, print the tables, return the report (and save it to ``output``)."""
    started = time.perf_counter()
    repeats = 3 if quick else 5
    step_budget = 10_000 if quick else 50_000  # world-steps per repeat of a batched timing
    measurements = [_single_env_steps(1_000 if quick else 3_000, repeats)]
    for batch in BATCH_SIZES:
        steps = max(5 if quick else 20, step_budget // batch)
        measurements.append(_batch_steps(batch, steps, repeats))
    vector_steps = 5 if quick else 20
    measurements += [_vector_steps(copy, vector_steps, repeats) for copy in (False, True)]
    measurements.append(_single_env_resets(500 if quick else 2_000, repeats))
    measurements.append(_batch_resets(2 if quick else 5, repeats))
    expert_rows, expert_table = _expert(100 if quick else 500, repeats)
    measurements += expert_rows
    dataset_row, dataset = _dataset_build(
        QUICK_DATASET_SAMPLES if quick else REFERENCE_DATASET_SAMPLES)
    measurements.append(dataset_row)
    report = {
        "quick": quick,
        "machine": _machine(),
        "measurements": measurements,
        "expert_statistics": expert_table,
        "dataset_build": dataset,
        "seconds": time.perf_counter() - started,
    }
    print(format_report(report))
    if output is not None:
        write_whole(Path(output), lambda scratch: scratch.write_text(json.dumps(report, indent=2)))
    return report


def format_report(report: dict) -> str:
    """The report's tables as text."""
    throughput = format_table(
        ["measurement", "ours (median)", "unit", "reference", "ours/ref", "repeats"],
        [[row["name"], row["value"], row["unit"], row["reference"], row["ratio"],
          len(row["repeats"])] for row in report["measurements"]],
        title="throughput" + (" (quick)" if report["quick"] else ""),
    )
    expert_rows = [
        [style, row["skills"], row["episodes"], row["success_rate"], row["mean_frames"],
         row["incidental_rate"], row["demos_per_second"]]
        for style, rows in report["expert_statistics"].items() for row in rows
    ]
    expert = format_table(
        ["style", "skills", "episodes", "success", "mean frames", "incidental", "demos/s"],
        expert_rows, title="expert (reference impl.: success 0.99/0.98/0.94/0.78/0.30, "
                           "frames 14.6/25.0/47.4/84.8/170.8)",
    )
    build = report["dataset_build"]
    memory = (f"dataset build: {build['samples']:,} samples in {build['seconds']:.1f} s, "
              f"{build['size_mib']:.1f} MiB on disk; peak RSS self "
              f"{build['peak_rss_self_mib']:.0f} MiB (before the build "
              f"{build['peak_rss_self_mib_before']:.0f}), children "
              f"{build['peak_rss_children_mib']:.0f} MiB")
    machine = report["machine"]
    footer = (f"{machine['cpus']} CPUs, load {machine['load_average']}, python "
              f"{machine['python']}, numpy {machine['numpy']}; took {report['seconds']:.1f} s")
    return "\n\n".join([throughput, expert, memory, footer])
