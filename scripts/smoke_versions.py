"""The smoke suite's wall time at two commits, run side by side on one machine.

Each round starts `bench run --suite sota --preset smoke --workers 1 --threads 1` at both
commits at the same moment, each in a git worktree of its own, with a fresh store and a fresh
work folder (so each builds its dataset too). Running the pair together, one core each, puts
whatever else the machine does on both alike; rounds repeat the pair. The wall times, their
medians and the ratio head / base are printed as one JSON line, beside the load average.

    .venv/bin/python scripts/smoke_versions.py --base 643448f --rounds 1

`--run-args` replaces the smoke suite's options (after `bench run`), e.g. one unit of the main
job: `--run-args="--suite sota --preset cpu --agents cpv-naive --seeds 0 --workers 1
--threads 1 --no-progress"`.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SMOKE = "--suite sota --preset smoke --workers 1 --threads 1 --no-progress"


def worktree(revision: str, into: Path) -> Path:
    """A detached checkout of ``revision`` under ``into`` (removed by ``drop_worktree``)."""
    subprocess.run(["git", "worktree", "add", "--detach", "-q", str(into), revision],
                   cwd=ROOT, check=True)
    return into


def drop_worktree(path: Path) -> None:
    subprocess.run(["git", "worktree", "remove", "--force", str(path)], cwd=ROOT, check=False)


def start(code: Path, scratch: Path, run_args: list[str]) -> subprocess.Popen:
    """One `bench run` of the checkout ``code``, its store and work folder in ``scratch``."""
    scratch.mkdir(parents=True)
    command = [sys.executable, "-m", "benchmark.cli", "run", *run_args,
               "--work-dir", str(scratch / "work"),
               "--tracking-uri", f"sqlite:///{scratch / 'mlflow.db'}"]
    # PYTHONPATH first, so the checkout's packages win over the editable install's.
    env = {**os.environ, "PYTHONPATH": str(code), "MLFLOW_DISABLE_TELEMETRY": "true",
           "OMP_NUM_THREADS": "1"}
    log = (scratch / "run.log").open("w")
    return subprocess.Popen(command, cwd=code, env=env, stdout=log, stderr=subprocess.STDOUT)


def one_round(codes: dict[str, Path], scratch: Path, run_args: list[str]) -> dict[str, float]:
    started = time.monotonic()
    running = {name: start(code, scratch / name, run_args) for name, code in codes.items()}
    seconds: dict[str, float] = {}
    while len(seconds) < len(running):
        # Polled, not waited in turn: each run's own end is timed, whichever ends first.
        for name, process in running.items():
            if name in seconds or process.poll() is None:
                continue
            if process.returncode != 0:
                raise SystemExit(f"{name} failed; see {scratch / name / 'run.log'}")
            seconds[name] = time.monotonic() - started
        time.sleep(0.1)
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the commit to compare against")
    parser.add_argument("--head", default="HEAD", help="the commit measured (default HEAD)")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--run-args", default=SMOKE,
                        help=f"bench run's options (default: {SMOKE!r})")
    options = parser.parse_args()
    times: dict[str, list[float]] = {"base": [], "head": []}
    loads = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as folder:
        scratch = Path(folder)
        codes = {"base": worktree(options.base, scratch / "base-code"),
                 "head": worktree(options.head, scratch / "head-code")}
        try:
            for round_ in range(options.rounds):
                rounds = one_round(codes, scratch / f"round-{round_}", options.run_args.split())
                for name, seconds in rounds.items():
                    times[name].append(round(seconds, 1))
                loads.append(os.getloadavg()[0])
        finally:
            for code in codes.values():
                drop_worktree(code)
    medians = {name: statistics.median(values) for name, values in times.items()}
    print(json.dumps({"base": options.base, "head": options.head, "run_args": options.run_args,
                      "seconds": times,
                      "medians": medians, "ratio_head_to_base": round(medians["head"]
                                                                     / medians["base"], 3),
                      "load_average": loads}))


if __name__ == "__main__":
    main()
