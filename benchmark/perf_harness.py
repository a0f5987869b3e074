"""`bench perf train` and `bench perf eval`: the harness against a bare loop, and rollout speed.

The bare loop trains the same network on random tensors of the same shapes, already in memory,
so the ratio measures what the harness (sampling, rendering, logging) costs on top of the maths.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from benchmark.agents import available_agents, get_agent, make_config
from benchmark.data.batches import (
    FRAME_KEYS,
    MODES,
    PARTNER_KEYS,
    BatchSampler,
    observation_shape,
)
from benchmark.data.dataset import CraftDataset, DatasetConfig, make_dataset
from benchmark.protocols import PROTOCOLS, EvalSettings, run_protocol
from benchmark.training import step_in_precision, step_rng

PAPER_PROTOCOLS = [PROTOCOLS[name] for name in ("4-skills", "8-skills", "16-skills", "1,1", "2,2",
                                               "4,4")]


def _median_rate(work, units: int, repeats: int) -> float:
    rates = []
    for _ in range(repeats):
        started = time.perf_counter()
        work()
        rates.append(units / (time.perf_counter() - started))
    return statistics.median(rates)


def _small_dataset(root: Path, samples: int) -> CraftDataset:
    folder, _ = make_dataset(DatasetConfig(num_samples=samples), root, progress=False)
    return CraftDataset.load(folder)


def perf_train(output: Path | None, quick: bool = False,
               agents: list[str] | None = None, precision: str = "float32") -> dict:
    """Training samples/s of every agent (or the listed ones): inside the harness vs a bare
    torch loop, both with their steps in ``precision``."""
    batch_size, steps, repeats = (64, 5, 3) if quick else (256, 20, 5)
    results = []
    with tempfile.TemporaryDirectory() as scratch:
        dataset = _small_dataset(Path(scratch), 2000 if quick else 10_000)
        for observation in ("symbolic", "image"):
            samplers = {partners: BatchSampler(dataset, "train", observation, partners=partners)
                        for partners in (False, True)}
            shape = observation_shape(observation)
            for name in agents or available_agents():
                agent = get_agent(name)(make_config(name), shape)
                sampler = samplers[agent.needs_partners]
                keys = FRAME_KEYS + (PARTNER_KEYS if agent.needs_partners else ())
                fixed = {key: torch.rand(batch_size, *shape) for key in keys}
                fixed["action"] = torch.randint(0, 6, (batch_size,))
                fixed["mode"] = fixed["ref_mode"] = torch.randint(0, len(MODES), (batch_size,))
                counter = iter(range(10**9))

                def harness_steps(agent=agent, sampler=sampler, counter=counter) -> None:
                    for _ in range(steps):
                        batch = sampler.batch(step_rng(0, next(counter)), batch_size)
                        step_in_precision(agent, batch, precision)

                def bare_steps(agent=agent, fixed=fixed) -> None:
                    for _ in range(steps):
                        step_in_precision(agent, fixed, precision)

                bare_steps()  # warm-up
                # Interleave the two so that machine noise hits both alike.
                harness, bare = [], []
                for _ in range(repeats):
                    harness.append(_median_rate(harness_steps, steps * batch_size, 1))
                    bare.append(_median_rate(bare_steps, steps * batch_size, 1))
                row = {"agent": name, "observation": observation, "batch_size": batch_size,
                       "harness_samples_per_second": statistics.median(harness),
                       "bare_samples_per_second": statistics.median(bare)}
                row["ratio"] = row["harness_samples_per_second"] / row["bare_samples_per_second"]
                results.append(row)
    report = {"benchmark": "train", "quick": quick, "torch_threads": torch.get_num_threads(),
              "precision": precision, "results": results}
    _table("bench perf train (medians)", results)
    _save(report, output)
    return report


def perf_eval(output: Path | None, quick: bool = False) -> dict:
    """Episodes/s of the six protocols for one untrained agent (every episode runs to its cap:
    the slowest case)."""
    results = []
    with tempfile.TemporaryDirectory() as scratch:
        dataset = _small_dataset(Path(scratch), 300)
        for observation in ("symbolic",) if quick else ("symbolic", "image"):
            agent = get_agent("cpv-full")(make_config("cpv-full"), observation_shape(observation))
            agent.model.eval()
            settings = EvalSettings(episodes_scale=0.1 if quick else 1.0)
            total_episodes, started = 0, time.perf_counter()
            for protocol in PAPER_PROTOCOLS:
                t0 = time.perf_counter()
                table = run_protocol(agent, dataset, protocol, settings, observation)
                seconds = time.perf_counter() - t0
                total_episodes += len(table)
                results.append({"observation": observation, "protocol": protocol.name,
                                "episodes": len(table), "steps": int(table["length"].sum()),
                                "seconds": seconds, "episodes_per_second": len(table) / seconds})
            seconds = time.perf_counter() - started
            steps = sum(r["steps"] for r in results if r["observation"] == observation)
            results.append({"observation": observation, "protocol": "all six",
                            "episodes": total_episodes, "steps": int(steps), "seconds": seconds,
                            "episodes_per_second": total_episodes / seconds})
    report = {"benchmark": "eval", "quick": quick, "agent": "cpv-full (untrained)",
              "results": results}
    _table("bench perf eval", results)
    _save(report, output)
    return report


def _table(title: str, rows: list[dict]) -> None:
    table = Table(title=title)
    for column in rows[0]:
        table.add_column(column)
    for row in rows:
        table.add_row(*(f"{v:,.2f}" if isinstance(v, float) else str(v) for v in row.values()))
    Console().print(table)


def _save(report: dict, output: Path | None) -> None:
    if output is None:
        return
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2, default=float))


__all__ = ["perf_eval", "perf_train"]
