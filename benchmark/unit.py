"""One unit, run by any process on any machine: ``run_unit(job, sink) -> UnitResult``.

A ``UnitJob`` is a small, picklable value holding everything the unit needs (its identity,
the suite and preset, device and threads, the work folder with the dataset cache and
checkpoints, and where its run goes in the tracking store); nothing is read from the process
that planned it. The ``UnitSink`` is the tracking side: the store it logs into and the heartbeat
that keeps its run alive. The runner's worker processes, the cluster executors and studies all
train and evaluate through this module.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from benchmark.agents import (
    checkpoint_extra,
    get_agent,
    load_checkpoint,
    make_config,
    save_checkpoint,
)
from benchmark.environments import DataConfig
from benchmark.errors import BenchError
from benchmark.planning import Environment, Unit, environment
from benchmark.protocols import imitation_accuracy
from benchmark.storage import scratch_directory, write_whole
from benchmark.suites import Preset, Suite
from benchmark.tracking import UnitSink
from benchmark.tracking.layout import (
    CHECKPOINT_ARTIFACT,
    CONFIG_ARTIFACT,
    EPISODES_ARTIFACT,
    EVAL_SECONDS,
    IMITATION_ACCURACY,
    TRAIN_SECONDS,
    UNIT_KEY_TAG,
    eval_metric_key,
    flatten,
)
from benchmark.tracking.records import log_dataset_input
from benchmark.training import (
    MidwayAnalysis,
    TrainSettings,
    Validation,
    resolve_precision,
    train,
)
from benchmark.unit_evaluation import UnitExtras

CHECKPOINT_POINTER = ".pt.txt"
"""suffix of the note that replaces a finished unit's work-folder checkpoint"""


@dataclass(frozen=True)
class UnitJob:
    """Everything one unit needs, in plain picklable values (sent to worker processes and to
    other machines). ``work_dir`` must be a folder the running process can see: the dataset
    cache (data/, built by the planner) and the unit's checkpoint (checkpoints/KEY.pt)."""

    unit: Unit
    key: str
    suite: Suite
    preset: Preset
    tracking_uri: str
    experiment_id: str
    parent_id: str
    work_dir: Path
    device: str = "cpu"
    threads: int = 1
    tags: dict[str, str] = field(default_factory=dict)
    """tags of the invocation (suite, preset, git commit...) that every unit run carries"""
    force: bool = False
    progress: bool = False

    @property
    def checkpoint(self) -> Path:
        return Path(self.work_dir) / "checkpoints" / f"{self.key}.pt"

    @property
    def run_name(self) -> str:
        return f"{self.unit.agent}-seed{self.unit.seed}"


@dataclass(frozen=True)
class UnitResult:
    """What a unit's process reports back: its run (None when the unit was finished, or held,
    by another process meanwhile) and the metrics it logged at the end of training."""

    key: str
    run_id: str | None
    metrics: dict[str, float] = field(default_factory=dict)

    @property
    def ran(self) -> bool:
        return self.run_id is not None


@dataclass
class Prepared:
    """A process's loaded dataset and batch samplers, reused by its units of one preset."""

    env: Environment
    dataset: Any
    samplers: dict[str, Any]


_PREPARED: dict[tuple, Prepared] = {}
"""this process's loaded inputs (a cache: a unit builds what it misses from its job)"""


def prepared_inputs(job: UnitJob) -> Prepared:
    """The job's environment, dataset (from the work folder's cache, built there if it is not
    yet) and samplers, loaded once per process and preset."""
    agent_class = get_agent(job.unit.agent)
    cache_key = (job.suite.environment, json.dumps(job.preset.dataset, sort_keys=True),
                 str(Path(job.work_dir).resolve()), job.preset.observation, job.device,
                 agent_class.needs_partners)
    if cache_key not in _PREPARED:
        env = environment(job.suite.environment)
        dataset, _, _ = env.load_dataset(env.data_config(job.preset.dataset),
                                         Path(job.work_dir) / "data", False)
        device = torch.device(job.device)
        observation = job.preset.observation
        samplers = {"train": env.sampler(dataset, "train", observation, device,
                                         partners=agent_class.needs_partners),
                    "validation": env.sampler(dataset, "validation", observation, device)}
        _PREPARED.clear()  # one preset's inputs at a time: a process holds one dataset
        _PREPARED[cache_key] = Prepared(env, dataset, samplers)
    return _PREPARED[cache_key]


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """This process's torch threads set to ``threads`` for the block, then put back (a caller
    in the same process, a test or a notebook, keeps its own setting)."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def run_unit(job: UnitJob, sink: UnitSink | None = None) -> UnitResult:
    """Train and evaluate the job's unit into its own run (a child of ``job.parent_id``),
    resuming from its checkpoint; a unit finished or held by another live process is skipped.
    Without a ``sink`` the job's tracking store is opened, with a heartbeat of its own."""
    if sink is None:
        with UnitSink.opened(job.tracking_uri) as own:
            return run_unit(job, own)
    with torch_threads(job.threads):
        return _run(job, sink, prepared_inputs(job))


def build_agent(unit: Unit, shape: tuple[int, int, int], device: torch.device | str):
    """The unit's agent, freshly initialised from its seed."""
    return get_agent(unit.agent)(make_config(unit.agent, unit.config), shape, device, unit.seed)


def train_settings(preset: Preset, seed: int, device: torch.device | str) -> TrainSettings:
    """The preset's training settings for one seed, its precision resolved for ``device``."""
    precision = resolve_precision(TrainSettings(**preset.train).precision, device)
    return TrainSettings(**{**preset.train, "seed": seed, "precision": precision})


def train_agent(agent, sampler, settings: TrainSettings, checkpoint: Path,
                log: Callable[[dict[str, float], int], None] | None = None,
                progress: bool = False, validation: Validation | None = None,
                analysis: MidwayAnalysis | None = None) -> float:
    """The harness's training loop (resuming from ``checkpoint``; validating as
    ``validation`` says, analysing as ``analysis`` says); returns its seconds, those of the
    midway analyses included."""
    started = time.perf_counter()
    train(agent, sampler, settings, checkpoint, log=log, progress=progress,
          validation=validation, analysis=analysis)
    return time.perf_counter() - started


def evaluate(env: Environment, agent, dataset: Any, protocols: tuple[str, ...], settings: Any,
             observation: str, progress: bool = False
             ) -> tuple[pd.DataFrame, dict[str, dict[str, float]]]:
    """Every protocol's episodes (one table) and summary, by protocol name."""
    episodes, results = [], {}
    for name in protocols:
        table = env.run_protocol(agent, dataset, env.get_protocol(name), settings, observation,
                                 progress)
        episodes.append(table)
        results[name] = env.summarise(table)
    return pd.concat(episodes), results


def _run(job: UnitJob, sink: UnitSink, inputs: Prepared) -> UnitResult:
    env, dataset, samplers = inputs.env, inputs.dataset, inputs.samplers
    unit, preset, device = job.unit, job.preset, torch.device(job.device)
    agent = build_agent(unit, env.observation_shape(preset.observation, dataset), device)
    settings = train_settings(preset, unit.seed, device)
    unit_eval = dataclasses.replace(env.eval_settings(preset.eval), seed=unit.seed)
    checkpoint = job.checkpoint
    run_tags = {**job.tags, "agent": unit.agent, "seed": str(unit.seed), UNIT_KEY_TAG: job.key,
                "device": str(device), "precision": settings.precision}
    tracker = sink.tracker
    with tracker.unit_run(job.experiment_id, job.run_name, run_tags, job.key, job.parent_id,
                          sink.heartbeat, job.force) as run_id:
        if run_id is None:
            return UnitResult(job.key, None)  # finished, or being run, by another process
        if job.force:
            checkpoint.unlink(missing_ok=True)  # --force trains again, it does not resume
        # Validation while training, best.pt and rollout pictures (benchmark.unit_evaluation).
        extras = UnitExtras.plan(env, dataset, job.suite.protocols, settings, unit_eval,
                                 preset.observation, checkpoint, job.force)
        # A unit resumed after a crash keeps the training record its earlier runs logged.
        tracker.copy_training_history(job.experiment_id, job.key, run_id,
                                      checkpoint_step(checkpoint))
        params = {**flatten("agent", unit.config), **flatten("train", settings.to_dict()),
                  **flatten("eval", unit_eval.to_dict()),
                  **flatten("data", dataset.config.to_dict()),
                  "train.precision_requested": TrainSettings(**preset.train).precision,
                  "observation": preset.observation, "protocols": list(job.suite.protocols),
                  **extras.params()}
        tracker.log_params(run_id, params)
        log_dataset_input(tracker, run_id, getattr(dataset, "folder", job.work_dir / "data"),
                          dataset.config.digest(), dataset.config.to_dict())
        analysis_settings = {**preset.analysis, "seed": unit.seed}
        midway = midway_analysis(tracker, run_id, agent, preset.observation,
                                 analysis_settings, env, dataset.config)
        train_seconds = train_agent(agent, samplers["train"], settings, checkpoint,
                                    lambda metrics, step: tracker.log_metrics(run_id, metrics,
                                                                              step),
                                    job.progress, extras.validation, midway)
        started = time.perf_counter()
        evaluated = extras.evaluation_agent(agent, unit.seed)  # the last weights, or the best
        episodes, results = evaluate(env, evaluated, dataset, job.suite.protocols, unit_eval,
                                     preset.observation, job.progress)
        accuracy = imitation_accuracy(evaluated, samplers["validation"],
                                      preset.imitation_samples, unit.seed)
        metrics = {eval_metric_key(env.get_protocol(name).slug, k): v
                   for name, r in results.items() for k, v in r.items()}
        metrics.update({IMITATION_ACCURACY: accuracy, TRAIN_SECONDS: train_seconds,
                        EVAL_SECONDS: time.perf_counter() - started})
        tracker.log_metrics(run_id, metrics, settings.steps)
        _log_artifacts(tracker, run_id, agent, unit, params, episodes)
        log_analysis(tracker, run_id, agent, preset.observation, analysis_settings, env,
                     dataset.config, settings.steps)
        extras.log(tracker, run_id, evaluated, dataset)
    keep_checkpoint_once(checkpoint, run_id)
    extras.finished(run_id)
    return UnitResult(job.key, run_id, metrics)


def check_checkpoint(unit: Unit, path: Path, preset: Preset, shape: tuple[int, int, int]
                     ) -> None:
    """The checkpoint a unit would resume from loads into its agent: a foreign, altered or
    pickled-object file is a one-line error before any run is opened, not a failed run."""
    if not path.exists():
        return
    agent = build_agent(unit, shape, "cpu")
    try:
        # Its metadata (schema.CheckpointExtra), the step within the preset's steps.
        checkpoint_extra(load_checkpoint(agent, path), path, TrainSettings(**preset.train).steps)
    except BenchError as error:
        reason = str(error).replace(f"checkpoint {path}: ", "").replace(str(path), "it")
        raise BenchError(f"checkpoint {path} of {unit.agent} seed {unit.seed}: {reason} "
                         "(--force trains afresh)") from None


def checkpoint_step(path: Path) -> int:
    """The training step a checkpoint holds (0 when there is none or it is unreadable: training
    then reports the problem itself)."""
    if not path.is_file():
        return 0
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        return checkpoint_extra(state.get("extra", {}), path).get("step", 0)
    except Exception:  # training reports an unreadable checkpoint itself
        return 0


def keep_checkpoint_once(checkpoint: Path, run_id: str) -> None:
    """Once a unit's run is FINISHED its checkpoint lives in the artifact store only (the run's
    checkpoint.pt): the work-folder copy, kept until then for resuming, becomes a one-line
    pointer. A finished unit is never resumed (a rerun skips it, --force trains afresh), so
    nothing reads that copy again; an unfinished one keeps its copy and resumes from it."""
    if not checkpoint.is_file():
        return
    pointer = checkpoint.with_suffix(CHECKPOINT_POINTER)
    text = (f"the checkpoint of this finished unit is artifact checkpoint.pt of MLflow run "
            f"{run_id}\n")
    write_whole(pointer, lambda scratch: scratch.write_text(text))
    checkpoint.unlink()


def log_analysis(tracker, run_id: str, agent, observation: str, settings: dict[str, Any],
                 env: Environment, dataset_config: DataConfig, step: int,
                 figures: bool = True) -> dict[str, float] | None:
    """Run the agent's analysis in its environment (if it has one there), on worlds drawn like
    those of ``dataset_config``, logged into the run at training step ``step`` (its figures
    too, unless ``figures`` is false)."""
    result = env.analyse(agent, observation, settings, dataset_config)
    if result is None:
        return None
    import matplotlib.pyplot as plt  # here: agents without an analysis never load it

    metrics, drawn = result
    tracker.log_metrics(run_id, metrics, step)
    for name, figure in drawn.items():
        if figures:
            tracker.log_figure(run_id, figure, name)
        plt.close(figure)
    return metrics


def midway_analysis(tracker, run_id: str, agent, observation: str, settings: dict[str, Any],
                    env: Environment, dataset_config: DataConfig) -> MidwayAnalysis | None:
    """The analyses during training that ``[analysis] every`` asks for (None when it is 0 or
    the agent has no analysis): their metrics are logged at their step, so MLflow draws the
    split's curve; the figures are the last analysis's only."""
    every = int(settings.get("every", 0))
    if not every or not env.supports_analysis(agent):
        return None
    return MidwayAnalysis(every, lambda trained, step: log_analysis(
        tracker, run_id, trained, observation, settings, env, dataset_config, step,
        figures=False))


def _log_artifacts(tracker, run_id: str, agent, unit: Unit, params: dict,
                   episodes: pd.DataFrame) -> None:
    with scratch_directory() as scratch:  # one a SIGKILL leaves is removed by the next run
        folder = Path(scratch)
        (folder / CONFIG_ARTIFACT).write_text(json.dumps(params, indent=2, sort_keys=True,
                                                         default=str))
        episodes.assign(agent=unit.agent, seed=unit.seed).to_csv(folder / EPISODES_ARTIFACT,
                                                                 index=False)
        save_checkpoint(agent, folder / CHECKPOINT_ARTIFACT)
        for name in (CONFIG_ARTIFACT, EPISODES_ARTIFACT, CHECKPOINT_ARTIFACT):
            tracker.log_artifact(run_id, folder / name)
