"""Training one agent: seeded batches, Adam inside the agent, atomic checkpoints, exact resume.

The batch of step k is drawn from ``default_rng([seed, k])`` and torch is reseeded the same way,
so a run resumed from the checkpoint of step k continues with exactly the batches and noise an
uninterrupted run would have used: the final weights and metrics are identical.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from benchmark import schema
from benchmark.acceleration import accelerate
from benchmark.agents import LATER_FIELD, Agent, load_checkpoint, save_checkpoint
from benchmark.data.batches import BatchSampler
from benchmark.errors import BenchError

MetricSink = Callable[[dict[str, float], int], None]
NOT_IN_KEY = "changes_no_result"
"""TrainSettings field metadata: what the field sets is drawn or saved, never computed into a
metric (rollout pictures), so it is never part of a unit key."""


@dataclass(frozen=True)
class TrainSettings(schema.Settings):
    steps: int = 1000
    """optimiser updates"""
    batch_size: int = 256
    checkpoint_every: int = 500
    """steps between checkpoints (one is always written at the end)"""
    log_every: int = 50
    """steps between logged training metrics"""
    seed: int = 0
    lr_schedule: str = "constant"
    """'constant': the agent's learning rate throughout; 'cosine': decayed along a half cosine
    to 0 at ``steps`` (a fixed short budget ends on small, low-noise updates)"""
    warmup_steps: int = 0
    """steps over which the rate rises linearly to the schedule's (step s trains at (s + 1) /
    warmup_steps of it); 0: none. A warm-up is meant to let early updates be large without
    upsetting the freshly initialised network"""

    precision: str = "auto"
    """'float32', 'bfloat16' (each train step under torch.autocast in bfloat16; weights and
    optimiser state stay float32) or 'auto': bfloat16 where the device runs it fast (a CPU with
    AMX or AVX-512 BF16, a GPU with bf16 support), float32 elsewhere (``resolve_precision``).
    bfloat16 gave 1.5-2.1x the samples/s on a CPU with AMX (README); it is slower on a CPU
    without either."""
    acceleration: str = "channels-last"
    """How each train step runs, never what it computes (``benchmark.acceleration``):
    'channels-last' (conv weights and frames in NHWC order, which oneDNN's convolutions use:
    1.1-1.5x the samples/s of 'plain' on this CPU, bench perf train) or 'plain'. Not in unit
    keys, like the thread count: results differ from 'plain' only by float rounding."""
    validate_every: int = field(default=0, metadata={LATER_FIELD: True})
    """steps between evaluations on the validation split during training (val/ metrics, best.pt
    kept beside the last checkpoint); 0: none (``benchmark.validation``)"""
    validation_episodes: int = field(default=32, metadata={LATER_FIELD: True})
    """episodes per validation protocol at each of those evaluations"""
    eval_checkpoint: str = field(default="last", metadata={LATER_FIELD: True})
    """which checkpoint the final test evaluation uses: 'last' (the paper's) or 'best' (the
    best validation success; needs validate_every)"""
    rollout_episodes: int = field(default=2, metadata={NOT_IN_KEY: True})
    """evaluation episodes drawn as animated GIFs per unit (artifacts rollouts/); 0: none"""
    rollout_protocol: str = field(default="", metadata={NOT_IN_KEY: True})
    """the protocol those episodes follow ('': the suite's protocol of the fewest skills)"""

    # What each field may hold and the rule between eval_checkpoint and validate_every:
    # benchmark.schema's [train] table, checked whenever settings are made (schema.Settings).
    table_bounds = schema.TRAIN
    table_rules = (schema.best_needs_validation, schema.warmup_within_steps)
    label = "train settings"


def key_train(values: dict[str, Any]) -> dict[str, Any]:
    """A preset's [train] table as a unit key holds it: without the settings that change no
    result (rollout pictures), and without the validation settings while validation is off
    (they were added after runs were stored; off, they change nothing)."""
    kinds = {item.name: item.metadata for item in dataclasses.fields(TrainSettings)}
    validating = values.get("validate_every", 0) != 0
    return {key: value for key, value in values.items()
            if not kinds.get(key, {}).get(NOT_IN_KEY)
            and (validating or not kinds.get(key, {}).get(LATER_FIELD))}


FAST_BF16_CPU_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})
"""x86 CPU flags (/proc/cpuinfo) of hardware bfloat16 matrix maths: AMX tiles or AVX-512 BF16
dot products. Without one, oneDNN emulates bfloat16 and a step is slower than in float32."""


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none: not Linux)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.partition(":")[2].split())
    return frozenset()


def cuda_bf16_fast(device: torch.device) -> bool:
    """Whether the GPU of ``device`` runs bfloat16 natively (Ampere and later)."""
    with torch.cuda.device(device):
        return torch.cuda.is_bf16_supported(including_emulation=False)


def resolve_precision(requested: str, device: torch.device | str,
                      flags: frozenset[str] | None = None,
                      cuda_bf16: bool | None = None) -> str:
    """The precision train steps use: ``requested`` unless it is 'auto', which picks bfloat16
    where the hardware runs it fast and float32 elsewhere. ``flags`` and ``cuda_bf16`` stand in
    for the machine's own capabilities (tests)."""
    if requested not in schema.PRECISIONS:  # the choices of a preset's [train] precision
        raise BenchError(f"unknown precision {requested!r}; allowed: "
                         f"{', '.join(schema.PRECISIONS)}")
    if requested != "auto":
        return requested
    device = torch.device(device)
    if device.type == "cuda":
        fast = cuda_bf16_fast(device) if cuda_bf16 is None else cuda_bf16
    elif device.type == "cpu":
        fast = bool(FAST_BF16_CPU_FLAGS & (cpu_flags() if flags is None else flags))
    else:  # a device this harness has not measured: the safe choice
        fast = False
    return "bfloat16" if fast else "float32"


def step_in_precision(agent: Agent, batch: dict[str, torch.Tensor],
                      precision: str) -> dict[str, float]:
    """One ``agent.train_step`` in ``precision``: under autocast to bfloat16, or as it is for
    float32 ('auto' is resolved for the agent's device). Around the agent's whole step, so it
    needs nothing from the agent (plugins included); backward ops follow the dtypes of their
    forward ops either way."""
    precision = resolve_precision(precision, agent.device)
    with torch.autocast(agent.device.type, dtype=torch.bfloat16,
                        enabled=precision == "bfloat16"):
        return agent.train_step(batch)


def learning_rate_factor(schedule: str, step: int, steps: int, warmup_steps: int = 0) -> float:
    """The rate of ``step`` as a factor of the agent's configured rate, from the step alone (so
    a resumed run repeats an uninterrupted one): the schedule's factor, times the linear
    warm-up's during the first ``warmup_steps`` steps."""
    factor = 1.0 if schedule == "constant" else 0.5 * (1.0 + math.cos(math.pi * step / steps))
    if step < warmup_steps:
        factor *= (step + 1) / warmup_steps
    return factor


def step_rng(seed: int, step: int) -> np.random.Generator:
    """The batch generator of training step ``step`` (torch reseeded alike): what makes a
    resumed run repeat an uninterrupted one."""
    torch.manual_seed(int(np.random.SeedSequence([seed, step, 1]).generate_state(1)[0]))
    return np.random.default_rng([seed, step])


VALIDATION_SCORE = "val/success"
"""the metric of a validation that picks the best checkpoint"""


@dataclass(frozen=True)
class Validation:
    """Evaluation on the validation split while training: ``score(agent)`` returns the val/
    metrics (``VALIDATION_SCORE`` among them) every ``every`` steps and at the last; the weights
    of the best score so far are kept at ``best_path`` (the earliest of equal scores)."""

    every: int
    score: Callable[[Agent], dict[str, float]]
    best_path: Path


@dataclass(frozen=True)
class MidwayAnalysis:
    """The agent's own analysis (SKILL's disentanglement) every ``every`` steps before the last,
    so that the split's course over training is a curve and not one point: ``run(agent, step)``
    measures and logs it. The unit runs the last one itself, after its evaluation."""

    every: int
    run: Callable[[Agent, int], None]


def _analyse_midway(agent: Agent, analysis: MidwayAnalysis, done: int) -> None:
    """One analysis at step ``done``; the model is put back in training mode. Training goes on
    exactly as without it: every step reseeds torch and draws its batch from its own generator,
    and the analysis trains probes and decoders of its own, never the agent's weights."""
    agent.eval_mode()
    try:
        analysis.run(agent, done)
    finally:
        agent.train_mode()


def _best_so_far(extra: dict[str, Any], validation: Validation | None) -> tuple[float, int]:
    """(score, step) of the best validation that a resumed checkpoint recorded."""
    if (validation is None or not validation.best_path.is_file()
            or extra.get("best_validation") is None):
        return (-math.inf, 0)
    return (float(extra["best_validation"]), int(extra.get("best_step") or 0))


def _validate(agent: Agent, validation: Validation, done: int, samples: int,
              best: tuple[float, int], log: MetricSink | None) -> tuple[float, int]:
    """One validation at step ``done``, after ``samples`` training samples: logged (with
    val/samples, an x axis for MLflow's charts), kept as best.pt when it beats ``best``.
    The model is put back in training mode; nothing the next train step draws is touched
    (every step reseeds torch and draws its batch from its own generator)."""
    agent.eval_mode()
    try:
        metrics = validation.score(agent)
    finally:
        agent.train_mode()
    if log is not None:
        log({**metrics, "val/samples": float(samples)}, done)
    score = float(metrics[VALIDATION_SCORE])
    if score > best[0]:
        save_checkpoint(agent, validation.best_path,
                        extra={"step": done, "validation_success": score})
        return (score, done)
    return best


def train(agent: Agent, sampler: BatchSampler, settings: TrainSettings,
          checkpoint: Path, log: MetricSink | None = None, progress: bool = True,
          stop_after: int | None = None, validation: Validation | None = None,
          analysis: MidwayAnalysis | None = None) -> dict[str, float]:
    """Train to ``settings.steps``, resuming from ``checkpoint`` when it exists; with
    ``validation``, evaluate on the validation split as it says; with ``analysis``, analyse
    the agent as it says.

    ``stop_after`` ends the call early after that many steps (for tests of interruption).
    Returns the last logged metrics plus throughput."""
    precision = resolve_precision(settings.precision, agent.device)
    start_step, extra = 0, {}
    if checkpoint.exists():
        extra = load_checkpoint(agent, checkpoint)
        start_step = int(extra.get("step", 0))
    best = _best_so_far(extra, validation)
    accelerate(agent, settings.acceleration)
    agent.train_mode()
    last: dict[str, float] = {}
    window_samples, window_start = 0, time.perf_counter()
    samples_per_second = float("nan")
    end_step = settings.steps if stop_after is None else min(settings.steps,
                                                             start_step + stop_after)
    with tqdm(total=settings.steps, initial=start_step, desc=f"train {agent.name}",
              unit="step", disable=not progress, leave=False) as bar:
        for step in range(start_step, end_step):
            rng = step_rng(settings.seed, step)
            agent.scale_learning_rate(learning_rate_factor(settings.lr_schedule, step,
                                                           settings.steps,
                                                           settings.warmup_steps))
            metrics = step_in_precision(agent, sampler.batch(rng, settings.batch_size),
                                        precision)
            window_samples += settings.batch_size
            bar.update(1)
            done = step + 1
            if done % settings.log_every == 0 or done == settings.steps:
                elapsed = time.perf_counter() - window_start
                samples_per_second = window_samples / max(elapsed, 1e-9)
                last = {**metrics, "throughput/samples_per_second": samples_per_second}
                if log is not None:
                    log(last, done)
                window_samples, window_start = 0, time.perf_counter()
                bar.set_postfix(loss=f"{metrics.get('losses/total', float('nan')):.3f}")
            if validation is not None and (done % validation.every == 0
                                           or done == settings.steps):
                began = time.perf_counter()
                best = _validate(agent, validation, done, done * settings.batch_size,
                                 best, log)
                window_start += time.perf_counter() - began  # throughput counts training only
            if analysis is not None and done % analysis.every == 0 and done < settings.steps:
                began = time.perf_counter()  # before the checkpoint: a crash redoes it
                _analyse_midway(agent, analysis, done)
                window_start += time.perf_counter() - began
            if done % settings.checkpoint_every == 0 or done == settings.steps:
                record = {"step": done}
                if best[0] > -math.inf:  # the best so far, for a resumed run to go on from
                    record.update(best_validation=best[0], best_step=best[1])
                save_checkpoint(agent, checkpoint, extra=record)
    agent.eval_mode()
    return last
