"""`bench perf contention`: do two `bench run` processes on one machine slow each other by more
than the cores they share?

Each scenario runs one `bench run` alone, then two side by side, each in a fresh folder of its
own (fresh store; the dataset copied in from one built here first, so that every run does the
same work), for each OpenMP wait policy asked for. The ratio is the pair's slower wall time over
the lone run's. Two runs that each keep ``workers x threads`` cores busy on ``cores`` cores can
at best take ``max(1, 2 * workers * threads / cores)`` times as long: that is the bound printed
beside it. Spinning OpenMP threads (policy ACTIVE, or libgomp's default spin before sleeping)
burn the cores the other process needs, and the ratio goes far above the bound.

The load average is recorded before and after: on a shared machine the times are not
quiet-machine times, and the ratios of one invocation are what to compare.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from benchmark.errors import BenchError
from benchmark.storage import scratch_directory, write_whole

POLICIES = ("PASSIVE", "ACTIVE")
SCENARIOS = {
    # One unit on two threads, where OpenMP threads wait for each other.
    "unit": ("--agents", "cpv-full", "--seeds", "0", "--threads", "2"),
    # The whole smoke suite: one worker per core, one thread each.
    "suite": (),
}


@dataclass(frozen=True)
class Measurement:
    scenario: str
    policy: str
    alone_seconds: float
    pair_seconds: tuple[float, float]
    ratio: float
    bound: float
    load_before: tuple[float, float, float]
    load_after: tuple[float, float, float]


def _bench_command(folder: Path, suite: str, preset: str, extra: tuple[str, ...]) -> list[str]:
    return [sys.executable, "-m", "benchmark.cli", "run", "--suite", suite, "--preset", preset,
            "--tracking-uri", f"sqlite:///{folder / 'mlflow.db'}",
            "--work-dir", str(folder / "work"), "--no-progress", *extra]


def _fresh_folder(scratch: Path, name: str, dataset_root: Path) -> Path:
    folder = scratch / name
    shutil.copytree(dataset_root, folder / "work" / "data")
    return folder


def _run_together(commands: list[list[str]], policy: str, timeout: float) -> list[float]:
    """Start the commands at once; the wall time of each (they run in their own folders).
    However this ends (a timeout, Ctrl-C, SIGTERM), no run is left behind."""
    env = {**os.environ, "OMP_WAIT_POLICY": policy, "MLFLOW_DISABLE_TELEMETRY": "true"}
    # The benchmark sizes threads itself (bench run's choice): a caller's OMP_NUM_THREADS would
    # hide the very oversubscription it measures.
    env.pop("OMP_NUM_THREADS", None)
    started = time.perf_counter()
    processes = [subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True) for command in commands]
    try:
        return [_wait(process, started, timeout) for process in processes]
    finally:
        for process in processes:
            if process.poll() is None:
                process.kill()
                process.wait()


def _wait(process: subprocess.Popen, started: float, timeout: float) -> float:
    try:
        _, err = process.communicate(timeout=max(1.0, timeout - (time.perf_counter() - started)))
    except subprocess.TimeoutExpired:
        raise BenchError(f"bench perf contention: a run took over {timeout:.0f} s") from None
    if process.returncode != 0:
        last = (err or "").strip().splitlines()[-1:] or ["no output"]
        raise BenchError(f"bench perf contention: a run failed ({last[0]})")
    return time.perf_counter() - started


def _parallelism_of(folder: Path) -> tuple[int, int]:
    """(workers, threads) the lone run chose, from its suite run's params."""
    from benchmark.tracking import KIND_TAG, RunQuery
    from benchmark.tracking.layout import SUITE_KIND

    store = RunQuery(f"sqlite:///{folder / 'mlflow.db'}")
    for run in store.runs_tagged(store.experiment_ids(), {KIND_TAG: SUITE_KIND}):
        if "workers" in run.data.params:
            return int(run.data.params["workers"]), int(run.data.params["threads"])
    raise BenchError("bench perf contention: the lone run logged no workers / threads")


def measure(scenario: str, policy: str, scratch: Path, dataset_root: Path, suite: str,
            preset: str, cores: int, timeout: float) -> Measurement:
    extra = SCENARIOS[scenario]
    load_before = os.getloadavg()
    alone = _fresh_folder(scratch, f"{scenario}-{policy}-alone", dataset_root)
    [alone_seconds] = _run_together([_bench_command(alone, suite, preset, extra)], policy,
                                    timeout)
    # Each phase as it ends: a measurement cut short still leaves what it had.
    print(f"{scenario:5s} {policy:7s} alone {alone_seconds:6.1f} s", flush=True)
    workers, threads = _parallelism_of(alone)
    pair = [_fresh_folder(scratch, f"{scenario}-{policy}-pair-{i}", dataset_root)
            for i in range(2)]
    pair_seconds = _run_together([_bench_command(f, suite, preset, extra) for f in pair],
                                 policy, timeout)
    return Measurement(scenario, policy, alone_seconds, (pair_seconds[0], pair_seconds[1]),
                       max(pair_seconds) / alone_seconds,
                       max(1.0, 2 * workers * threads / cores), load_before, os.getloadavg())


def _build_dataset(root: Path, preset_name: str) -> None:
    from benchmark.data.dataset import DatasetConfig, make_dataset
    from benchmark.suites import load_preset

    make_dataset(DatasetConfig(**load_preset(preset_name).dataset), root, progress=False)


def perf_contention(output: Path | None, scenarios: list[str], policies: list[str],
                    suite: str = "sota", preset: str = "smoke",
                    timeout: float = 3600.0) -> dict:
    """Lone and side-by-side `bench run` wall times per scenario and wait policy."""
    from benchmark.machine import usable_cores

    for name, allowed, given in (("scenario", SCENARIOS, scenarios),
                                 ("policy", POLICIES, policies)):
        bad = [value for value in given if value not in allowed]
        if bad or not given:
            raise BenchError(f"unknown {name} {bad[0] if bad else ''!r}; allowed: "
                             f"{', '.join(allowed)}")
    cores = usable_cores()
    results = []
    with scratch_directory() as scratch_name:
        scratch = Path(scratch_name)
        _build_dataset(scratch / "data", preset)
        for scenario in scenarios:
            for policy in policies:
                result = measure(scenario, policy, scratch, scratch / "data", suite, preset,
                                 cores, timeout)
                results.append(result)
                _print(result)
    report = {"benchmark": "contention", "suite": suite, "preset": preset, "cores": cores,
              "results": [asdict(result) for result in results]}
    passive = [r.ratio for r in results if r.policy == "PASSIVE"]
    if passive:
        report["median_passive_ratio"] = statistics.median(passive)
    if output is not None:
        write_whole(Path(output), lambda scratch: scratch.write_text(json.dumps(report, indent=2)))
    return report


def _print(result: Measurement) -> None:
    load = ", ".join(f"{value:.1f}" for value in (*result.load_before, *result.load_after))
    print(f"{result.scenario:5s} {result.policy:7s} alone {result.alone_seconds:6.1f} s, "
          f"two side by side {result.pair_seconds[0]:6.1f} / {result.pair_seconds[1]:6.1f} s: "
          f"ratio {result.ratio:.2f} (bound {result.bound:.2f}); load before / after "
          f"{load}", flush=True)
