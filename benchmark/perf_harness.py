"""`bench perf train` and `bench perf eval`: the harness against a bare loop, and rollout speed.

The bare loop trains the same network on one batch of the harness's own, drawn and rendered once
and kept in memory, so the ratio measures what the harness (sampling, rendering, logging) costs
on top of the maths.
"""

from __future__ import annotations

import functools
import json
import os
import statistics
import time
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table
from torch.utils.flop_counter import FlopCounterMode

from benchmark.acceleration import ACTING_METHODS, accelerate
from benchmark.agents import Agent, available_agents, get_agent, make_config
from benchmark.data.batches import BatchSampler, observation_shape
from benchmark.data.dataset import CraftDataset, DatasetConfig, make_dataset
from benchmark.protocols import PAPER_PROTOCOL_NAMES, PROTOCOLS, EvalSettings, run_protocol
from benchmark.storage import scratch_directory, write_whole
from benchmark.training import resolve_precision, step_in_precision, step_rng

PAPER_PROTOCOLS = [PROTOCOLS[name] for name in PAPER_PROTOCOL_NAMES]


def _median_rate(work, units: int, repeats: int) -> float:
    rates = []
    for _ in range(repeats):
        started = time.perf_counter()
        work()
        rates.append(units / (time.perf_counter() - started))
    return statistics.median(rates)


def _small_dataset(root: Path, config: DatasetConfig) -> CraftDataset:
    folder, _ = make_dataset(config, root, progress=False)
    return CraftDataset.load(folder)


TRAIN_PRECISIONS = ("float32", "bfloat16")
PEAK_MATRIX_SIDE = 2048  # large enough that a matmul runs at the cores' GEMM peak


def gemm_peak_gflops(dtype: torch.dtype, side: int = PEAK_MATRIX_SIDE, repeats: int = 5
                     ) -> float:
    """GFLOP/s of a square ``side`` x ``side`` matmul in ``dtype`` (median of ``repeats`` after
    a warm-up): the roofline's ceiling for this machine and thread count."""
    generator = torch.Generator().manual_seed(0)
    left = torch.randn(side, side, generator=generator).to(dtype)
    right = torch.randn(side, side, generator=generator).to(dtype)
    left @ right
    rates = []
    for _ in range(repeats):
        started = time.perf_counter()
        left @ right
        rates.append(2 * side**3 / (time.perf_counter() - started) / 1e9)
    return statistics.median(rates)


def train_step_flops(agent: Agent, batch: dict[str, torch.Tensor]) -> int:
    """FLOPs of one real train step of ``agent`` on ``batch`` (forward, backward and the
    optimiser update), counted by torch's FlopCounterMode (matmuls and convolutions)."""
    with FlopCounterMode(display=False) as counter:
        agent.train_step(batch)
    return counter.get_total_flops()


def _fixed_batch(sampler: BatchSampler, batch_size: int) -> dict[str, torch.Tensor]:
    """One batch of ``sampler``'s, drawn and rendered once and kept in memory: the bare loop
    steps on it again and again, so it times the maths alone. A real batch rather than random
    tensors of guessed keys, so that the bare step runs every loss the harness's does (SKILL's
    similarity loss reads the partner keys, and is skipped where they are missing)."""
    return sampler.batch(step_rng(0, 10**9), batch_size)


def _time_steps(agents: dict[str, Agent], sampler: BatchSampler,
                fixed: dict[str, torch.Tensor], precision: str, sizes: tuple[int, int, int]
                ) -> dict[str, dict[str, float]]:
    """Harness and bare samples/s of each agent (one per acceleration) in ``precision``: every
    repeat times each agent's harness and bare loop in turn, so that machine noise hits all of
    them alike; medians per agent."""
    batch_size, steps, repeats = sizes
    counter = iter(range(10**9))

    def harness_steps(agent: Agent) -> None:
        for _ in range(steps):
            batch = sampler.batch(step_rng(0, next(counter)), batch_size)
            step_in_precision(agent, batch, precision)

    def bare_steps(agent: Agent) -> None:
        for _ in range(steps):
            step_in_precision(agent, fixed, precision)

    rates: dict[str, dict[str, list[float]]] = {}
    for name, agent in agents.items():
        bare_steps(agent)  # warm-up (oneDNN picks and caches its kernels on the first calls)
        rates[name] = {"harness_samples_per_second": [], "bare_samples_per_second": []}
    for _ in range(repeats):
        for name, agent in agents.items():
            for key, loop in (("harness_samples_per_second", harness_steps),
                              ("bare_samples_per_second", bare_steps)):
                rates[name][key].append(
                    _median_rate(functools.partial(loop, agent), steps * batch_size, 1))
    return {name: {key: statistics.median(values) for key, values in by_key.items()}
            for name, by_key in rates.items()}


def _roofline(row: dict, flops_per_sample: int) -> dict:
    """FLOPs per sample and the bare loop's GFLOP/s (its share of the peak is added once the
    peak is known)."""
    return {"mflop_per_sample": flops_per_sample / 1e6,
            "bare_gflops": row["bare_samples_per_second"] * flops_per_sample / 1e9}


def measured_precisions(precision: str, flags: frozenset[str] | None = None
                        ) -> tuple[tuple[str, ...], dict[str, str]]:
    """The precisions ``bench perf train --precision`` measures, and those it leaves out with
    why. "auto" is both where this CPU runs bfloat16 fast and float32 alone elsewhere: without
    AVX-512 BF16 or AMX, bfloat16 matmuls run emulated, about 70x slower than float32 (an AVX2
    EPYC: 1.2 against 81 GFLOP/s), so its rows would take most of the run and say only that.
    ``flags`` stands in for the CPU's own (tests)."""
    if precision == "both":
        return TRAIN_PRECISIONS, {}
    if precision != "auto":
        return (precision,), {}
    if resolve_precision("auto", "cpu", flags=flags) == "bfloat16":
        return TRAIN_PRECISIONS, {}
    return ("float32",), {"bfloat16": "this CPU has no fast bfloat16 (AVX-512 BF16 or AMX); "
                                      "--precision both measures it anyway"}


def perf_train(output: Path | None, quick: bool = False, agents: list[str] | None = None,
               precision: str = "auto",
               accelerations: tuple[str, ...] = ("plain", "channels-last"),
               batch_sizes: tuple[int, ...] | None = None) -> dict:
    """Training samples/s of every agent (or the listed ones) in each precision (see
    ``measured_precisions``), each acceleration and each batch size (default: 256, 32 when
    ``quick``): inside the harness vs a bare torch loop, and the bare loop's GFLOP/s against
    this machine's GEMM peak in the same precision."""
    precisions, left_out = measured_precisions(precision)
    base_batch, base_steps, repeats = (32, 5, 3) if quick else (256, 20, 5)
    batch_sizes = batch_sizes or (base_batch,)
    # The peak is a ceiling: measured before and after the steps, the higher one counts.
    peak_runs = {name: [gemm_peak_gflops(getattr(torch, name))] for name in precisions}
    results = []
    with scratch_directory() as scratch:
        # Training reads no test references (evaluation does): one per skill count, not 20,
        # which were two thirds of the quick run's dataset time.
        dataset = _small_dataset(Path(scratch), DatasetConfig(
            num_samples=2000 if quick else 10_000, test_references_per_skill=1))
        for observation in ("symbolic", "image"):
            samplers = {partners: BatchSampler(dataset, "train", observation, partners=partners)
                        for partners in (False, True)}
            for name in agents or available_agents():
                for batch_size in batch_sizes:
                    sizes = (batch_size, _steps_for(batch_size, base_batch, base_steps), repeats)
                    results += _agent_rows(name, observation, samplers, precisions,
                                           accelerations, sizes)
    for name, runs in peak_runs.items():
        runs.append(gemm_peak_gflops(getattr(torch, name)))
    peaks = {name: max(runs) for name, runs in peak_runs.items()}
    for row in results:
        row["peak_share"] = row["bare_gflops"] / peaks[row["precision"]]
    report = {"benchmark": "train", "quick": quick, "torch_threads": torch.get_num_threads(),
              "precisions": list(precisions), "precisions_left_out": left_out,
              "accelerations": list(accelerations),
              "batch_sizes": list(batch_sizes),
              "gemm_peak_gflops": peaks, "gemm_peak_runs": peak_runs,
              "gemm_peak_matrix_side": PEAK_MATRIX_SIDE,
              "load_average": list(os.getloadavg()), "results": results}
    _print_train_table(report)
    _save(report, output)
    return report


def _steps_for(batch_size: int, base_batch: int, base_steps: int) -> int:
    """Steps per timed repeat at ``batch_size``: as many samples as the default batch's steps
    (at least one step), so that every batch size is timed over about the same work."""
    return max(1, round(base_steps * base_batch / batch_size))


def _agent_rows(name: str, observation: str, samplers: dict[bool, BatchSampler],
                precisions: tuple[str, ...], accelerations: tuple[str, ...],
                sizes: tuple[int, int, int]) -> list[dict]:
    shape = observation_shape(observation)
    batch_size = sizes[0]
    plain = get_agent(name)(make_config(name), shape)
    fixed = _fixed_batch(samplers[plain.needs_partners], batch_size)
    flops_per_sample = train_step_flops(plain, fixed) // batch_size
    agents = {}
    for acceleration in accelerations:
        agents[acceleration] = get_agent(name)(make_config(name), shape)
        accelerate(agents[acceleration], acceleration)
    rows = []
    for chosen in precisions:
        timings = _time_steps(agents, samplers[plain.needs_partners], fixed, chosen, sizes)
        for acceleration, timing in timings.items():
            row = {"agent": name, "observation": observation, "precision": chosen,
                   "acceleration": acceleration, "batch_size": batch_size, **timing}
            row["ratio"] = row["harness_samples_per_second"] / row["bare_samples_per_second"]
            row.update(_roofline(row, flops_per_sample))
            rows.append(row)
    for row in rows:
        base = next(r for r in rows if r["precision"] == row["precision"]
                    and r["acceleration"] == accelerations[0])  # one call: one batch size
        row["speedup"] = row["bare_samples_per_second"] / base["bare_samples_per_second"]
    return rows


class PolicyMeter:
    """Times an agent's acting calls (``encode_task``, ``action_logits``) and counts their
    FLOPs: FlopCounterMode counts each call's FLOPs per row once, on a small batch (every row is
    one episode, computed on its own), and each call adds its rows times that."""

    def __init__(self, agent: Agent, observation: str) -> None:
        self.seconds, self.flops = 0.0, 0
        self.per_row = self._flops_per_row(agent, observation_shape(observation))
        for name in ACTING_METHODS:
            setattr(agent, name, self._timed(name, getattr(agent, name)))

    @staticmethod
    def _flops_per_row(agent: Agent, shape: tuple[int, int, int], rows: int = 4
                       ) -> dict[str, int]:
        frames = torch.zeros(rows, *shape)
        with FlopCounterMode(display=False) as encode:
            task = agent.encode_task(frames, frames)
        with FlopCounterMode(display=False) as act:
            agent.action_logits(task, frames, frames)
        return {"encode_task": encode.get_total_flops() // rows,
                "action_logits": act.get_total_flops() // rows}

    def _timed(self, name: str, method):
        def timed(rows: torch.Tensor, *rest: torch.Tensor) -> torch.Tensor:
            started = time.perf_counter()
            result = method(rows, *rest)
            self.seconds += time.perf_counter() - started
            self.flops += self.per_row[name] * rows.shape[0]
            return result

        return timed


def perf_eval(output: Path | None, quick: bool = False,
              accelerations: tuple[str, ...] = ("plain", "channels-last")) -> dict:
    """Episodes/s of the six protocols for one untrained agent (every episode runs to its cap:
    the slowest case), per acceleration of its acting side, with the policy's share of the
    time (its encode_task and action_logits calls; the rest is the environments, rendering and
    checks) and its GFLOP/s."""
    results = []
    with scratch_directory() as scratch:
        dataset = _small_dataset(Path(scratch), DatasetConfig(num_samples=300))
        for observation in ("symbolic",) if quick else ("symbolic", "image"):
            for acceleration in accelerations:
                results += _eval_rows(dataset, observation, acceleration, quick)
    report = {"benchmark": "eval", "quick": quick, "agent": "cpv-full (untrained)",
              "torch_threads": torch.get_num_threads(), "load_average": list(os.getloadavg()),
              "results": results}
    _table("bench perf eval", results)
    _save(report, output)
    return report


def _eval_rows(dataset: CraftDataset, observation: str, acceleration: str, quick: bool
               ) -> list[dict]:
    agent = get_agent("cpv-full")(make_config("cpv-full"), observation_shape(observation))
    accelerate(agent, acceleration)
    agent.eval_mode()
    meter = PolicyMeter(agent, observation)
    settings = EvalSettings(episodes_scale=0.1 if quick else 1.0)
    rows = []
    for protocol in PAPER_PROTOCOLS:
        seconds_before, flops_before = meter.seconds, meter.flops
        started = time.perf_counter()
        table = run_protocol(agent, dataset, protocol, settings, observation)
        rows.append(_eval_row(observation, acceleration, protocol.name, len(table),
                              int(table["length"].sum()), time.perf_counter() - started,
                              meter.seconds - seconds_before, meter.flops - flops_before))
    rows.append(_eval_row(observation, acceleration, "all six",
                          sum(row["episodes"] for row in rows),
                          sum(row["steps"] for row in rows),
                          sum(row["seconds"] for row in rows), meter.seconds, meter.flops))
    return rows


def _eval_row(observation: str, acceleration: str, protocol: str, episodes: int, steps: int,
              seconds: float, policy_seconds: float, policy_flops: int) -> dict:
    return {"observation": observation, "acceleration": acceleration, "protocol": protocol,
            "episodes": episodes, "steps": steps, "seconds": seconds,
            "episodes_per_second": episodes / seconds, "policy_share": policy_seconds / seconds,
            "policy_gflops": policy_flops / max(policy_seconds, 1e-9) / 1e9}


TRAIN_COLUMNS = (("agent", "agent", "{}"), ("observation", "input", "{}"),
                 ("precision", "precision", "{}"), ("acceleration", "step", "{}"),
                 ("batch_size", "batch", "{}"),
                 ("mflop_per_sample", "MFLOP/sample", "{:.1f}"),
                 ("bare_samples_per_second", "bare samples/s", "{:,.0f}"),
                 ("bare_gflops", "GFLOP/s", "{:.1f}"), ("peak_share", "of peak", "{:.1%}"),
                 ("harness_samples_per_second", "harness samples/s", "{:,.0f}"),
                 ("ratio", "harness/bare", "{:.2f}"), ("speedup", "vs plain", "{:.2f}x"))


TABLE_WIDTH = 160  # every column whole, also where stdout is not a terminal


def _print_train_table(report: dict) -> None:
    peaks = ", ".join(f"{name} {value:,.0f}" for name, value in
                      report["gemm_peak_gflops"].items())
    table = Table(title=f"bench perf train (medians, {report['torch_threads']} threads, load "
                        f"{', '.join(f'{x:.1f}' for x in report['load_average'])}); "
                        f"GEMM peak GFLOP/s: {peaks}")
    for _, heading, _ in TRAIN_COLUMNS:
        table.add_column(heading)
    for row in report["results"]:
        table.add_row(*(form.format(row[key]) for key, _, form in TRAIN_COLUMNS))
    console = Console(width=TABLE_WIDTH)
    console.print(table)
    for name, why in report["precisions_left_out"].items():
        console.print(f"{name} not measured: {why}")


def _table(title: str, rows: list[dict]) -> None:
    table = Table(title=title)
    for column in rows[0]:
        table.add_column(column)
    for row in rows:
        table.add_row(*(f"{v:,.2f}" if isinstance(v, float) else str(v) for v in row.values()))
    Console(width=TABLE_WIDTH).print(table)


def _save(report: dict, output: Path | None) -> None:
    if output is None:
        return
    write_whole(output, lambda scratch: scratch.write_text(json.dumps(report, indent=2,
                                                                       default=float)))


__all__ = ["measured_precisions", "perf_eval", "perf_train"]
