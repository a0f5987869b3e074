"""The smoke suite's wall time under each executor of `bench run`, interleaved on one machine.

Each round runs the same 2 units (sota's cpv-full, seeds 0 and 1, preset smoke, one thread each)
with --executor local (2 worker processes), ray (a Ray cluster of this machine's cores, started
by the run) and slurm --slurm-cluster local (submitit's local executor), each into a fresh store,
on a dataset built once beforehand. Ray's start-up (printed by the run) is reported apart from
the rest of its wall time, as the issue asks. Rounds interleave the executors so that a change
of the machine's load falls on all of them alike; the medians and ratios are printed as one JSON
line, beside the load average.

    .venv/bin/python scripts/cluster_overhead.py --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXECUTORS = {"local": ["--executor", "local", "--workers", "2"],
             "ray": ["--executor", "ray"],
             "slurm-local": ["--executor", "slurm", "--slurm-cluster", "local"]}
STARTUP = re.compile(r"Ray cluster \S+ \(started here in ([0-9.]+) s\)")


def bench(args: list[str], work: Path, db: Path) -> tuple[float, str]:
    command = [sys.executable, "-m", "benchmark.cli", "run", "--suite", "sota", "--preset",
               "smoke", "--agents", "cpv-full", "--seeds", "0,1", "--threads", "1",
               "--no-progress", "--work-dir", str(work), "--tracking-uri", f"sqlite:///{db}",
               *args]
    env = {**os.environ, "MLFLOW_DISABLE_TELEMETRY": "true", "OMP_NUM_THREADS": "1"}
    started = time.monotonic()
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    seconds = time.monotonic() - started
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed: {done.stderr[-2000:]}")
    return seconds, done.stderr


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--executors", default=",".join(EXECUTORS))
    options = parser.parse_args()
    chosen = options.executors.split(",")
    times: dict[str, list[float]] = {name: [] for name in chosen}
    startups: list[float] = []
    loads = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as scratch:
        work = Path(scratch) / "work"
        bench(["--executor", "local"], work, Path(scratch) / "warm.db")  # builds the dataset
        for round_ in range(options.rounds):
            for name in chosen:
                seconds, err = bench(EXECUTORS[name], work, Path(scratch) / f"{name}{round_}.db")
                found = STARTUP.search(err)
                startup = float(found.group(1)) if found else 0.0
                if found:
                    startups.append(startup)
                times[name].append(seconds - startup)
                loads.append(os.getloadavg()[0])
                print(f"round {round_} {name}: {seconds:.1f} s (start-up {startup:.1f} s)",
                      file=sys.stderr, flush=True)
    medians = {name: statistics.median(values) for name, values in times.items()}
    result = {"seconds": times, "median_seconds": medians,
              "ratio_to_local": {name: medians[name] / medians["local"] for name in medians}
              if "local" in medians else {},
              "ray_startup_seconds": startups, "load_average_1min": loads}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
