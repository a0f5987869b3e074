"""`bench run`: train and evaluate every (agent, seed) unit of a suite, tracked in MLflow.

A unit is a pure function of its config (agent config, preset, protocols, seed, dataset), so a
rerun skips units already FINISHED, and an interrupted unit resumes from its checkpoint.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import pandas as pd
import torch

import benchmark
from benchmark.agents import (
    get_agent,
    key_config,
    load_checkpoint,
    make_config,
    save_checkpoint,
)
from benchmark.claims import Heartbeat, logged, process_token, run_to_the_end, worker_failures
from benchmark.craftworld.env import ENV_VERSION
from benchmark.data.batches import BatchSampler, observation_shape
from benchmark.data.dataset import CraftDataset, DatasetConfig, make_dataset
from benchmark.errors import BenchError, WorkerFailed
from benchmark.machine import (
    Parallelism,
    check_count,
    choose_parallelism,
    env_threads,
    usable_cores,
)
from benchmark.protocols import (
    EvalSettings,
    get_protocol,
    imitation_accuracy,
    run_protocol,
    summarise,
)
from benchmark.run_records import (
    describe_experiment,
    log_dataset_input,
    log_suite_results,
    source_tags,
)
from benchmark.storage import remove_abandoned, scratch_directory
from benchmark.suites import DEFAULT_ENVIRONMENT, Preset, Suite
from benchmark.tracking import UNIT_KEY_TAG, Tracker, flatten
from benchmark.training import TrainSettings, resolve_precision, train

DEFAULT_WORK_DIR = Path(".bench")
AUTO = "auto"
"""``workers`` / ``threads`` of run_suite: chosen for the machine's cores (machine.py)."""


class Environment(Protocol):
    """What the runner needs from an environment (a suite's ``environment``): its data, batches,
    protocols and analysis. The tracking layout around them is the same for every one."""

    name: str
    version: str

    def data_config(self, values: dict[str, Any]) -> Any: ...
    def load_dataset(self, config: Any, root: Path, progress: bool) -> tuple[Any, Path, bool]: ...
    def sampler(self, dataset: Any, split: str, observation: str, device: torch.device,
                partners: bool = False) -> Any: ...
    def observation_shape(self, observation: str, dataset: Any) -> tuple[int, int, int]: ...
    def get_protocol(self, name: str) -> Any: ...
    def eval_settings(self, values: dict[str, Any]) -> Any: ...
    def check(self, protocols: tuple[str, ...], observation: str, settings: Any,
              dataset_config: Any) -> None: ...
    def run_protocol(self, agent, dataset: Any, protocol: Any, settings: Any, observation: str,
                     progress: bool) -> pd.DataFrame: ...
    def summarise(self, episodes: pd.DataFrame) -> dict[str, float]: ...
    def analyse(self, agent, observation: str, settings: dict[str, Any]) -> Any: ...


class CraftWorld:
    """The CraftWorld environment of the harness (module functions looked up at call time, so a
    test may patch ``runner.run_protocol``)."""

    name, version = "craftworld", ENV_VERSION

    def data_config(self, values: dict[str, Any]) -> DatasetConfig:
        return DatasetConfig.from_dict(values, "the preset's [dataset]")

    def load_dataset(self, config: DatasetConfig, root: Path, progress: bool
                     ) -> tuple[CraftDataset, Path, bool]:
        folder, reused = make_dataset(config, root, progress=progress)
        return CraftDataset.load(folder), folder, reused

    def sampler(self, dataset, split, observation, device, partners=False) -> BatchSampler:
        return BatchSampler(dataset, split, observation, device, partners=partners)

    def observation_shape(self, observation: str, dataset) -> tuple[int, int, int]:
        return observation_shape(observation)

    def get_protocol(self, name: str):
        return get_protocol(name)

    def eval_settings(self, values: dict[str, Any]) -> EvalSettings:
        return EvalSettings.from_mapping(values)

    def check(self, protocols, observation, settings, dataset_config) -> None:
        pass  # the suite and preset loaders have checked everything CraftWorld needs

    def run_protocol(self, agent, dataset, protocol, settings, observation, progress):
        return run_protocol(agent, dataset, protocol, settings, observation, progress)

    def summarise(self, episodes: pd.DataFrame) -> dict[str, float]:
        return summarise(episodes)

    def analyse(self, agent, observation: str, settings: dict[str, Any]):
        return agent.analyse(observation, settings)


def environment(name: str) -> Environment:
    """The environment a suite names (suites.ENVIRONMENTS lists them)."""
    if name == "navigation":
        from benchmark.navigation.harness import Navigation

        return Navigation()
    if name != DEFAULT_ENVIRONMENT:
        raise BenchError(f"unknown environment {name!r}; allowed: craftworld, navigation")
    return CraftWorld()


@dataclass(frozen=True)
class Unit:
    agent: str
    seed: int
    config: dict[str, Any]

    def key(self, suite: Suite, preset: Preset, dataset_hash: str) -> str:
        identity = {"agent": self.agent, "seed": self.seed,
                    "config": key_config(self.agent, self.config),
                    "preset": _key_preset(preset), "protocols": list(suite.protocols),
                    "dataset": dataset_hash, "env": ENV_VERSION}
        if suite.environment != DEFAULT_ENVIRONMENT:  # CraftWorld keys stay what they were
            identity.update(environment=suite.environment,
                            env=environment(suite.environment).version)
        return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:20]


def _key_preset(preset: Preset) -> dict[str, Any]:
    """The preset as a unit key holds it: the precision it asks for spelt out (a preset that
    names none asks for the default, 'auto'; before 'auto' existed that meant float32, so
    those stored runs are not taken for today's). The resolved precision is a param and a tag,
    not part of the key: a machine without fast bfloat16 computes the same keys."""
    values = preset.to_dict()
    train = values["train"]
    values["train"] = {**train, "precision": train.get("precision",
                                                       TrainSettings.precision)}
    return values


def resolve_device(requested: str) -> torch.device:
    """cpu, cuda or cuda:N; a GPU asked for where none is present is refused (the paper
    preset names cuda: `--device cpu` runs it on the CPU, at its GPU-sized budget)."""
    if requested != "cpu" and requested != "cuda" and not (
            requested.startswith("cuda:") and requested[5:].isdigit()):
        raise BenchError(f"unknown device {requested!r}; allowed: cpu, cuda, cuda:N")
    if requested.startswith("cuda") and not torch.cuda.is_available():
        raise BenchError(f"device {requested!r} asked for but no CUDA GPU is available here "
                         "(--device cpu runs on the CPU)")
    if requested.startswith("cuda:") and int(requested[5:]) >= torch.cuda.device_count():
        raise BenchError(f"device {requested}: only {torch.cuda.device_count()} GPU(s) here")
    return torch.device(requested)


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def plan_units(suite: Suite, agents: list[str] | None, seeds: list[int] | None) -> list[Unit]:
    chosen = agents or list(suite.agents)
    bad_seeds = [seed for seed in seeds or () if seed < 0]
    if bad_seeds:
        raise BenchError(f"seed {bad_seeds[0]} is negative; seeds are non-negative integers")
    units = []
    for name in chosen:
        get_agent(name)  # unknown agent: one-line error before anything starts
        config = make_config(name, suite.agent_config.get(name, {}))
        for seed in seeds or suite.seeds:
            units.append(Unit(name, seed, asdict(config)))
    return units


@dataclass(frozen=True)
class UnitJob:
    """What a process needs to run units of one invocation (picklable: sent to workers)."""

    suite: Suite
    preset: Preset
    tracking_uri: str
    work_dir: Path
    device: str
    experiment_id: str
    parent_id: str
    todo: tuple[tuple[Unit, str], ...]
    tags: dict[str, str]
    force: bool
    progress: bool
    threads: int


def run_suite(suite: Suite, preset: Preset, tracking_uri: str | None = None,
              agents: list[str] | None = None, seeds: list[int] | None = None,
              work_dir: Path = DEFAULT_WORK_DIR, force: bool = False,
              device: str | None = None, progress: bool = True,
              workers: int | Literal["auto"] = 1,
              threads: int | Literal["auto"] | None = None) -> pd.DataFrame:
    """Run a suite; returns the summary table (one row per unit and protocol).

    ``workers`` > 1 runs units in that many processes on the one store; the store and the
    dataset are made here first, so that workers never race to create either. ``threads``:
    torch threads per process (None: as torch is set now). AUTO picks either for the cores
    this process may use and the units left to run (threads: OMP_NUM_THREADS when set), and
    prints what it chose."""
    cores = _check_parallelism(workers, threads)
    env = environment(suite.environment)
    units = plan_units(suite, agents, seeds)
    for protocol in suite.protocols:
        env.get_protocol(protocol)
    torch_device = resolve_device(device or preset.device)
    eval_settings = env.eval_settings(preset.eval)
    precision = resolve_precision(TrainSettings(**preset.train).precision, torch_device)
    data_config = env.data_config(preset.dataset)
    if data_config.validation_fraction <= 0:  # every environment's imitation accuracy needs it
        raise BenchError("the preset's dataset needs a validation split "
                         "(validation_fraction > 0) for imitation accuracy")
    env.check(suite.protocols, preset.observation, eval_settings, data_config)
    tracker = Tracker(tracking_uri, create=False)  # a fresh store is made once input is good
    experiment = f"skill-bench/{suite.name}"
    dataset, folder, reused = env.load_dataset(data_config, Path(work_dir) / "data", progress)
    # Bad input (a dataset or checkpoint) is refused before this invocation writes to the store.
    found = tracker.find_experiment(experiment)
    done = {} if force or found is None else tracker.finished_units(found)
    # The summary covers the whole suite at this preset (not only a --agents/--seeds subset),
    # and nothing of other presets or configs that share the experiment.
    digest = data_config.digest()
    keys = {u.key(suite, preset, digest) for u in units + plan_units(suite, None, None)}
    todo = [(u, key) for u in units if (key := u.key(suite, preset, digest)) not in done]
    remove_abandoned(Path(work_dir) / "checkpoints")  # scratch of writers SIGKILLed
    if not force:
        _check_checkpoints(todo, env, preset, dataset, Path(work_dir))
    experiment_id = found or tracker.experiment(experiment)
    tracker.fail_stale_runs(experiment_id)  # runs of a killed invocation: FAILED, not RUNNING
    commit = git_commit()
    tags = {"suite": suite.name, "preset": preset.name, "git_commit": commit,
            "environment": env.name, "env_version": env.version,
            "package_version": benchmark.__version__, **source_tags(commit)}
    describe_experiment(tracker, experiment_id, suite.name, suite.description, env.name,
                        preset.name, list(suite.agents),
                        [env.get_protocol(name).slug for name in suite.protocols])
    if len(todo) < len(units):
        print(f"bench run: {len(units) - len(todo)} of {len(units)} units already finished, "
              "skipped (--force runs them again)", file=sys.stderr, flush=True)
    if not todo:
        return _summary_from_store(tracker, experiment_id, keys, env)
    parallelism = _parallelism(len(todo), workers, threads, cores)
    with (torch_threads(parallelism.threads),
          Heartbeat(tracker.set_tag) as heartbeat,
          tracker.run(experiment_id, f"{suite.name}-{preset.name}",
                      {**tags, "skill_bench.kind": "suite"}, heartbeat=heartbeat) as parent_id):
        tracker.log_params(parent_id, {"agents": list(dict.fromkeys(u.agent for u in units)),
                                       "seeds": sorted({u.seed for u in units}),
                                       "protocols": list(suite.protocols),
                                       "dataset.folder": str(folder),
                                       "dataset.reused": reused,
                                       "workers": parallelism.workers,
                                       "threads": parallelism.threads,
                                       "precision": precision})
        _log_reference_results(tracker, parent_id, suite)
        log_dataset_input(tracker, parent_id, folder, digest, data_config.to_dict())
        job = UnitJob(suite, preset, tracker.uri, Path(work_dir), str(torch_device),
                      experiment_id, parent_id, tuple(todo), tags, force, progress,
                      parallelism.threads)
        if parallelism.workers > 1 and len(todo) > 1:
            _run_in_processes(job, min(parallelism.workers, len(todo)), tracker)
        else:
            _run_units(job, tracker, env, dataset, heartbeat)
        summary = _summary_from_store(tracker, experiment_id, keys, env)
        log_suite_results(tracker, parent_id, summary, lambda p: env.get_protocol(p).slug)
    return summary


def _check_parallelism(workers: int | str, threads: int | str | None) -> int:
    """Given --workers / --threads within 1 .. the usable cores (before anything is written);
    returns those cores."""
    cores = usable_cores()
    for flag, value in (("--workers", workers), ("--threads", threads)):
        if value is None or value == AUTO:
            continue
        if isinstance(value, bool) or not isinstance(value, int):
            raise BenchError(f"{flag} must be a positive integer or {AUTO!r}, got {value!r}")
        check_count(flag, value, cores)
    return cores


def _parallelism(units: int, workers: int | str, threads: int | str | None,
                 cores: int) -> Parallelism:
    """The workers and threads of this invocation (printed when any was chosen here)."""
    from_env = env_threads(cores) if threads == AUTO else None
    given_threads = (torch.get_num_threads() if threads is None
                     else from_env if threads == AUTO else int(threads))
    chosen = choose_parallelism(units, None if workers == AUTO else int(workers),
                                given_threads, cores)
    if AUTO in (workers, threads):
        chosen = dataclasses.replace(chosen, chosen=True)
        note = "; threads as OMP_NUM_THREADS says" if from_env else ""
        print(f"bench run: {chosen.describe()}{note}", flush=True)
    return chosen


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


def _run_units(job: UnitJob, tracker: Tracker, env: Environment, dataset: Any,
               heartbeat: Heartbeat, first: int = 0, announce: bool = True) -> None:
    """Run the job's units, starting at index ``first`` and wrapping round; a unit that
    another process has finished or holds meanwhile is skipped. With ``announce``, a line
    on stderr as each unit starts: unit k/n, elapsed time, ETA."""
    device = torch.device(job.device)
    partners = any(get_agent(unit.agent).needs_partners for unit, _ in job.todo)
    observation = job.preset.observation
    samplers = {"train": env.sampler(dataset, "train", observation, device, partners=partners),
                "validation": env.sampler(dataset, "validation", observation, device)}
    eval_settings = env.eval_settings(job.preset.eval)
    started = time.monotonic()
    for index, (unit, key) in enumerate(job.todo[first:] + job.todo[:first]):
        if announce:
            print(progress_line(index, len(job.todo), unit, time.monotonic() - started),
                  file=sys.stderr, flush=True)
        _run_unit(tracker, job.experiment_id, job.parent_id, unit, key, job.suite, job.preset,
                  dataset, samplers, eval_settings, device, job.tags, job.work_dir,
                  job.progress, job.force, env, heartbeat)


def _clock(seconds: float) -> str:
    minutes, rest = divmod(int(seconds), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{rest:02d}"


def progress_line(done: int, total: int, unit: Unit, elapsed: float) -> str:
    """'unit 3/6: skill seed 0; elapsed 0:01:10, ETA 0:01:10': the ETA assumes the units left
    take as long on average as those done (none done: unknown)."""
    eta = _clock(elapsed / done * (total - done)) if done else "unknown"
    return (f"unit {done + 1}/{total}: {unit.agent} seed {unit.seed}; elapsed "
            f"{_clock(elapsed)}, ETA {eta}")


def _run_in_processes(job: UnitJob, workers: int, tracker: Tracker) -> None:
    # A fork server, not fork: forking a process whose torch threads hold a lock can hang.
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["torch", "mlflow", "benchmark.runner"])
    me = (os.getpid(), process_token(os.getpid()))
    logs = {f"bench-worker-{index}": job.work_dir / "logs" / f"{job.parent_id}-worker-{index}.log"
            for index in range(workers)}
    processes = [context.Process(target=logged, name=name,
                                 args=(str(log), _worker, job, index * len(job.todo) // workers,
                                       me))
                 for index, (name, log) in enumerate(logs.items())]
    failed = run_to_the_end(processes)
    if failed:
        # A worker killed by a signal could not end its unit's run: it is stale now, FAILED.
        tracker.fail_stale_runs(job.experiment_id)

        def opened(pid: int) -> list[str]:
            return tracker.unfinished_runs_of(job.experiment_id, job.parent_id, pid)

        raise WorkerFailed(f"{worker_failures(failed, workers, logs, opened)}; the next "
                           "`bench run` runs every unit not FINISHED")


def _worker(job: UnitJob, first: int, parent: tuple[int, str | None]) -> None:
    """One worker process: load the parent's dataset (reused from its cache), run units."""
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    torch.set_num_threads(job.threads)
    tracker = Tracker(job.tracking_uri)
    env = environment(job.suite.environment)
    data_config = env.data_config(job.preset.dataset)
    dataset, _, _ = env.load_dataset(data_config, job.work_dir / "data", False)
    with Heartbeat(tracker.set_tag, watch=parent) as heartbeat:
        _run_units(dataclasses.replace(job, progress=False), tracker, env, dataset, heartbeat,
                   first, announce=False)


def _exit_on_sigterm(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)  # unwinds like Ctrl-C: the unit's run ends KILLED


def _check_checkpoints(todo: list[tuple[Unit, str]], env: Environment, preset: Preset,
                       dataset: Any, work_dir: Path) -> None:
    """Every checkpoint a unit would resume from loads into its agent: a foreign, altered or
    pickled-object file is a one-line error before any run is opened, not a failed run."""
    shape = env.observation_shape(preset.observation, dataset)
    for unit, key in todo:
        path = work_dir / "checkpoints" / f"{key}.pt"
        if not path.exists():
            continue
        agent = get_agent(unit.agent)(make_config(unit.agent, unit.config), shape, "cpu",
                                      unit.seed)
        try:
            step = load_checkpoint(agent, path).get("step", 0)
            steps = TrainSettings(**preset.train).steps
            # A stored step the preset could not have written (the key holds the preset).
            if not isinstance(step, int) or isinstance(step, bool) or not 0 <= step <= steps:
                raise BenchError(f"it holds step {step!r}; allowed: 0..{steps}, the preset's "
                                 "steps")
        except BenchError as error:
            raise BenchError(f"checkpoint {path} of {unit.agent} seed {unit.seed}: "
                             f"{str(error).replace(str(path), 'it')} (--force trains afresh)"
                             ) from None


def _checkpoint_step(path: Path) -> int:
    """The training step a checkpoint holds (0 when there is none or it is unreadable: training
    then reports the problem itself)."""
    if not path.is_file():
        return 0
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        return int(state.get("extra", {}).get("step", 0))
    except Exception:  # training reports an unreadable checkpoint itself
        return 0


def _log_reference_results(tracker: Tracker, run_id: str, suite: Suite) -> None:
    """Figures a suite carries from the literature (cited, not reproduced) go with its run."""
    if not suite.reference_results:
        return
    with scratch_directory() as scratch:  # one a SIGKILL leaves is removed by the next run
        path = Path(scratch) / "reference_results.json"
        path.write_text(json.dumps(list(suite.reference_results), indent=2))
        tracker.log_artifact(run_id, path)


def _run_unit(tracker: Tracker, experiment_id: str, parent_id: str, unit: Unit, key: str,
              suite: Suite, preset: Preset, dataset: CraftDataset,
              samplers: dict[str, BatchSampler], eval_settings: EvalSettings,
              device: torch.device, tags: dict[str, str], work_dir: Path,
              progress: bool, force: bool, env: Environment | None = None,
              heartbeat: Heartbeat | None = None) -> None:
    env = env or CraftWorld()
    agent_class = get_agent(unit.agent)
    config = make_config(unit.agent, unit.config)
    agent = agent_class(config, env.observation_shape(preset.observation, dataset), device,
                        unit.seed)
    requested = TrainSettings(**preset.train).precision
    precision = resolve_precision(requested, device)
    settings = TrainSettings(**{**preset.train, "seed": unit.seed, "precision": precision})
    unit_eval = dataclasses.replace(eval_settings, seed=unit.seed)
    checkpoint = work_dir / "checkpoints" / f"{key}.pt"
    run_tags = {**tags, "agent": unit.agent, "seed": str(unit.seed), UNIT_KEY_TAG: key,
                "device": str(device), "precision": precision}
    with tracker.unit_run(experiment_id, f"{unit.agent}-seed{unit.seed}", run_tags, key,
                          parent_id, heartbeat, force) as run_id:
        if run_id is None:
            return  # finished, or being run, by another process meanwhile
        if force:
            checkpoint.unlink(missing_ok=True)  # --force trains again, it does not resume
        # A unit resumed after a crash keeps the training record its earlier runs logged.
        tracker.copy_training_history(experiment_id, key, run_id, _checkpoint_step(checkpoint))
        params = {**flatten("agent", unit.config), **flatten("train", settings.to_dict()),
                  **flatten("eval", unit_eval.to_dict()),
                  **flatten("data", dataset.config.to_dict()),
                  "train.precision_requested": requested,
                  "observation": preset.observation, "protocols": list(suite.protocols)}
        tracker.log_params(run_id, params)
        log_dataset_input(tracker, run_id, getattr(dataset, "folder", work_dir / "data"),
                          dataset.config.digest(), dataset.config.to_dict())
        started = time.perf_counter()
        train(agent, samplers["train"], settings, checkpoint,
              log=lambda metrics, step: tracker.log_metrics(run_id, metrics, step),
              progress=progress)
        train_seconds = time.perf_counter() - started
        episodes, results = [], {}
        for name in suite.protocols:
            table = env.run_protocol(agent, dataset, env.get_protocol(name), unit_eval,
                                     preset.observation, progress)
            episodes.append(table)
            results[name] = env.summarise(table)
        accuracy = imitation_accuracy(agent, samplers["validation"], preset.imitation_samples,
                                      unit.seed)
        metrics = {f"eval/{env.get_protocol(name).slug}/{k}": v
                   for name, r in results.items() for k, v in r.items()}
        metrics.update({"eval/imitation_accuracy": accuracy,
                        "time/train_seconds": train_seconds,
                        "time/eval_seconds": time.perf_counter() - started - train_seconds})
        tracker.log_metrics(run_id, metrics, settings.steps)
        _log_artifacts(tracker, run_id, agent, unit, params, pd.concat(episodes))
        log_analysis(tracker, run_id, agent, preset.observation,
                     {**preset.analysis, "seed": unit.seed}, env)
    _keep_checkpoint_once(checkpoint, run_id)


CHECKPOINT_POINTER = ".pt.txt"
"""suffix of the note that replaces a finished unit's work-folder checkpoint"""


def _keep_checkpoint_once(checkpoint: Path, run_id: str) -> None:
    """Once a unit's run is FINISHED its checkpoint lives in the artifact store only (the run's
    checkpoint.pt): the work-folder copy, kept until then for resuming, becomes a one-line
    pointer. A finished unit is never resumed (a rerun skips it, --force trains afresh), so
    nothing reads that copy again; an unfinished one keeps its copy and resumes from it."""
    if not checkpoint.is_file():
        return
    pointer = checkpoint.with_suffix(CHECKPOINT_POINTER)
    pointer.write_text(f"the checkpoint of this finished unit is artifact checkpoint.pt of "
                       f"MLflow run {run_id}\n")
    checkpoint.unlink()


def log_analysis(tracker: Tracker, run_id: str, agent, observation: str,
                 settings: dict[str, Any], env: Environment | None = None
                 ) -> dict[str, float] | None:
    """Run the agent's own analysis in its environment (if it has one), logged into the run."""
    result = (env or CraftWorld()).analyse(agent, observation, settings)
    if result is None:
        return None
    metrics, figures = result
    tracker.log_metrics(run_id, metrics)
    for name, figure in figures.items():
        tracker.client.log_figure(run_id, figure, name)
        import matplotlib.pyplot as plt

        plt.close(figure)
    return metrics


def _log_artifacts(tracker: Tracker, run_id: str, agent, unit: Unit, params: dict,
                   episodes: pd.DataFrame) -> None:
    with scratch_directory() as scratch:  # one a SIGKILL leaves is removed by the next run
        folder = Path(scratch)
        (folder / "config.json").write_text(json.dumps(params, indent=2, sort_keys=True,
                                                       default=str))
        episodes.assign(agent=unit.agent, seed=unit.seed).to_csv(folder / "episodes.csv",
                                                                 index=False)
        save_checkpoint(agent, folder / "checkpoint.pt")
        for name in ("config.json", "episodes.csv", "checkpoint.pt"):
            tracker.log_artifact(run_id, folder / name)


def _summary_from_store(tracker: Tracker, experiment_id: str, keys: set[str],
                        env: Environment | None = None) -> pd.DataFrame:
    """One row per (unit, protocol) of this invocation's units, from the latest FINISHED run
    of each, read back from MLflow (a --force rerun replaces its unit, it does not add a seed;
    runs of other presets or configs in the same experiment stay out)."""
    env = env or CraftWorld()
    runs = tracker.finished_runs(experiment_id)
    rows, seen = [], set()
    for run in runs:
        key = run.data.tags.get(UNIT_KEY_TAG)
        if key is None or key in seen or key not in keys:
            continue
        seen.add(key)
        metrics = run.data.metrics
        protocols = {k.split("/")[1] for k in metrics if k.startswith("eval/") and
                     k.count("/") == 2}
        for protocol in protocols:
            rows.append({"agent": run.data.tags.get("agent"), "seed": run.data.tags.get("seed"),
                         "protocol": env.get_protocol(protocol).name,
                         "success_rate": metrics.get(f"eval/{protocol}/success_rate"),
                         "episode_length": metrics.get(f"eval/{protocol}/episode_length"),
                         "imitation_accuracy": metrics.get("eval/imitation_accuracy"),
                         "episodes": metrics.get(f"eval/{protocol}/episodes")})
    return pd.DataFrame(rows)


def analyse_run(run_id: str, tracking_uri: str | None = None,
                settings: dict[str, Any] | None = None) -> dict[str, float]:
    """`bench analyze disentanglement`: rebuild a tracked run's agent from its checkpoint
    artifact, run the agent's analysis and log it into that run."""
    from mlflow.exceptions import MlflowException

    from benchmark.agents import Agent

    tracker = Tracker(tracking_uri)
    try:
        run = tracker.client.get_run(run_id)
    except MlflowException:
        raise BenchError(f"no run {run_id!r} in {tracker.uri}") from None
    name = run.data.tags.get("agent")
    if name is None:
        raise BenchError(f"run {run_id} is not an agent run of a suite (no agent tag)")
    if run.data.tags.get("environment", DEFAULT_ENVIRONMENT) != DEFAULT_ENVIRONMENT:
        raise BenchError(f"run {run_id} is a {run.data.tags['environment']} run; the "
                         "disentanglement analysis reads CraftWorld runs")
    agent_class = get_agent(name)
    if agent_class.analyse is Agent.analyse:
        raise BenchError(f"run {run_id} is a {name} run; the disentanglement analysis needs a "
                         "SKILL run (skill, skill-no-ot, skill-fs, ...)")
    with tempfile.TemporaryDirectory() as scratch:
        try:
            path = tracker.client.download_artifacts(run_id, "checkpoint.pt", scratch)
        except (MlflowException, OSError):
            raise BenchError(f"run {run_id} has no checkpoint.pt artifact") from None
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            config, shape = state["config"], tuple(state["observation_shape"])
        except Exception as error:
            raise BenchError(f"run {run_id}: unreadable checkpoint ({error!r:.120})") from None
        agent = agent_class(make_config(name, config), shape, "cpu")
        load_checkpoint(agent, path)
    observation = run.data.params.get("observation", "image")
    settings = {**(settings or {}), "seed": int(run.data.tags.get("seed", 0))}
    metrics = log_analysis(tracker, run_id, agent, observation, settings)
    return metrics or {}
