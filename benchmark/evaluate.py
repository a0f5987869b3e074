"""`bench eval`: evaluate a tracked unit's weights again, on chosen protocols and episode
counts, without retraining.

The unit's run says everything else: its agent and seed (tags), its dataset (``data.*``
params), its evaluation settings (``eval.*``) and observation; its weights are the run's
``checkpoint.pt`` artifact (the last), ``best.pt`` (the best validated, when it validated
during training) or a checkpoint file of the same agent. The evaluation is logged as a CHILD run
of the evaluated run (tag ``mlflow.parentRunId``, same experiment, ``skill_bench.kind = eval``)
with the unit's own metric keys (``eval/<protocol>/success_rate`` ...) and episodes.csv, and
params naming the weights and the episodes. It carries no unit key: reports and reruns count
the unit once. The same protocol, episode count and seed give the unit's own numbers.

Bad input (no such store or run, a run that is not a unit, no checkpoint, an unknown protocol,
a bad count) is one line and exit code 2, before anything is written.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from benchmark import schema
from benchmark.agents import get_agent, make_config, read_checkpoint, restore_checkpoint
from benchmark.errors import BenchError
from benchmark.runner import environment, git_commit
from benchmark.storage import scratch_directory
from benchmark.tracking import UNIT_KEY_TAG, Tracker, flatten, open_existing_store
from benchmark.tracking.layout import KIND_TAG
from benchmark.tracking.store import quiet_downloads
from benchmark.validation import BEST_ARTIFACT

EVAL_KIND = "eval"
EVALUATED_RUN_TAG = "skill_bench.evaluated_run"
CHECKPOINTS = {"last": "checkpoint.pt", "best": BEST_ARTIFACT}
"""--checkpoint words -> the unit run's artifact"""
NOT_SETTINGS = frozenset({"checkpoint", "source_run", "episodes"})
"""eval.* params that name what was evaluated, not how episodes run"""


@dataclass(frozen=True)
class EpisodeRequest:
    """--episodes: one count for every protocol, and counts for named ones (which win)."""

    every: int | None = None
    by_protocol: tuple[tuple[str, int], ...] = ()

    @classmethod
    def parse(cls, items: list[str] | None) -> EpisodeRequest:
        """From ['N'] and/or ['NAME=N', ...] (a name may hold commas: '1,1=20')."""
        every, named = None, []
        for item in items or ():
            name, equals, count = item.rpartition("=")
            if equals and not name.strip():  # '=5' meant every protocol, silently
                raise BenchError(f"--episodes {item!r:.80}: give N for every protocol or "
                                 "PROTOCOL=N for one")
            # the bound of a preset's episode counts, and its message, come from the schema
            value = schema.flag(f"--episodes {name}" if name else "--episodes", count,
                                schema.Episodes)
            given = [known for known, _ in named] + (["every protocol"] if every else [])
            if (name or "every protocol") in given:  # the last would win, silently
                raise BenchError(f"--episodes gives {name or 'N'} twice; give each once")
            if name:
                named.append((name, value))
            else:
                every = value
        return cls(every, tuple(named))


MAX_OVERRIDES = 100
"""--set items at most (the schema bounds each value; this bounds their number)"""


@dataclass(frozen=True)
class SettingOverrides:
    """--set: evaluation settings that replace the run's own, KEY=VALUE (an entry of a table as
    KEY.NAME=VALUE: step_caps.16=1100). VALUE is read as a TOML value (true, 3, 0.5), else as
    text (ordered); the result is checked by the environment's [eval] schema, as a preset is."""

    items: tuple[tuple[tuple[str, ...], Any], ...] = ()

    @classmethod
    def parse(cls, items: list[str] | None) -> SettingOverrides:
        items = list(items or ())
        if len(items) > MAX_OVERRIDES:
            raise BenchError(f"--set gives {len(items)} settings; allowed: at most "
                             f"{MAX_OVERRIDES}")
        parsed: list[tuple[tuple[str, ...], Any]] = []
        for item in items:
            key, equals, text = item.partition("=")
            path = tuple(part.strip() for part in key.split("."))
            if not equals or not all(path):
                raise BenchError(f"--set {item!r:.80}: give KEY=VALUE (an entry of a table as "
                                 "KEY.NAME=VALUE, as step_caps.16=1100)")
            if path[0] == "episode_counts":  # two ways to one setting: --episodes is the one
                raise BenchError("--set episode_counts: give episode counts with --episodes")
            if any(path == known for known, _ in parsed):
                raise BenchError(f"--set gives {key!r:.80} twice; give each once")
            parsed.append((path, _setting_value(text)))
        return cls(tuple(parsed))

    def apply(self, values: dict[str, Any]) -> dict[str, Any]:
        """``values`` (the run's [eval] table, as a fresh dict) with the overrides set."""
        for path, value in self.items:
            table = values
            for part in path[:-1]:
                table = table.setdefault(part, {})
                if not isinstance(table, dict):
                    raise BenchError(f"--set {'.'.join(path)!r:.80}: {part!r:.40} is not a "
                                     "table of the eval settings")
            table[path[-1]] = value
        return values


def _setting_value(text: str) -> Any:
    """A --set value: TOML's reading of it where it has one (true, 3, 0.5, "a b"), else the
    text as it is (so that criterion=ordered needs no quotes)."""
    try:
        return tomllib.loads(f"value = {text}")["value"]
    except tomllib.TOMLDecodeError:
        return text.strip()


@dataclass(frozen=True)
class EvalResult:
    run_id: str
    """the child run holding this evaluation"""
    source_run: str
    results: dict[str, dict[str, float]]
    """protocol name -> its summary (success_rate, success_low, success_high, episodes, ...)"""
    episodes: pd.DataFrame


def unit_run(tracker: Tracker, source: str) -> tuple[Any, Path | None]:
    """The unit run ``source`` names, and the checkpoint file it was named by: a run id, or a
    work-folder checkpoint ``<unit key>.pt`` (the run: the newest of that unit)."""

    path = Path(source)
    if path.suffix == ".pt" or path.is_file():
        schema.check_readable_file(path, "checkpoint file")
        return _run_of_key(tracker, path.stem, path), path
    run = tracker.get_run(source)
    if UNIT_KEY_TAG not in run.data.tags or "agent" not in run.data.tags:
        raise BenchError(f"run {source} is not a unit run of a suite (bench eval evaluates the "
                         "agent runs that `bench run` made)")
    return run, None


def unit_record(run: Any) -> schema.UnitRecord:
    """The run's tags and params that the evaluation reads, checked (schema.UnitRecord)."""
    tags, params = run.data.tags, run.data.params
    values: dict[str, Any] = {key: tags[key] for key in ("agent", "seed", "environment")
                              if key in tags}
    values["train"] = {key: _param_value(params[f"train.{key}"])
                       for key in ("steps", "acceleration") if f"train.{key}" in params}
    values.update({key: _param_value(params[key]) for key in ("protocols", "observation")
                   if key in params})
    return schema.validated(schema.UnitRecord, values, f"run {run.info.run_id}")


def _run_of_key(tracker: Tracker, key: str, path: Path) -> Any:
    runs = tracker.runs_tagged(tracker.experiment_ids(), {UNIT_KEY_TAG: key}, max_results=1)
    if not runs:
        raise BenchError(f"checkpoint file {path}: no unit run in {tracker.uri} has key "
                         f"{key!r} (its name); give the run: bench eval RUN_ID --checkpoint "
                         f"{path}")
    return runs[0]


def _param_value(text: str) -> Any:
    """A param as tracking.log_params wrote it: JSON for everything but strings."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def unflatten(params: dict[str, str], prefix: str) -> dict[str, Any]:
    """The settings a run logged under ``prefix.`` (tracking.flatten), as nested tables."""
    values: dict[str, Any] = {}
    for key, text in params.items():
        if not key.startswith(f"{prefix}."):
            continue
        *parents, leaf = key[len(prefix) + 1:].split(".")
        table = values
        for part in parents:
            table = table.setdefault(part, {})
        table[leaf] = _param_value(text)
    return values


def eval_settings(env: Any, params: dict[str, str], protocols: list[Any],
                  request: EpisodeRequest, overrides: SettingOverrides | None = None) -> Any:
    """The run's evaluation settings with the requested episode counts and overrides."""
    values = {k: v for k, v in unflatten(params, "eval").items() if k not in NOT_SETTINGS}
    values = (overrides or SettingOverrides()).apply(values)
    counts = {env.get_protocol(name).name: count
              for name, count in (values.get("episode_counts") or {}).items()}
    if request.every is not None:
        counts.update({protocol.name: request.every for protocol in protocols})
    named = {env.get_protocol(name).name: count for name, count in request.by_protocol}
    chosen = {protocol.name for protocol in protocols}
    stray = sorted(set(named) - chosen)
    if stray:
        raise BenchError(f"--episodes names protocol {stray[0]!r}, which is not evaluated here "
                         f"(--protocols: {', '.join(sorted(chosen))})")
    counts.update(named)
    return env.eval_settings({**values, "episode_counts": counts})


def chosen_protocols(env: Any, names: list[str] | None, record: schema.UnitRecord
                     ) -> list[Any]:
    """The --protocols (default: the run's own), each checked against the run's environment."""
    repeated = next((name for name in names or () if list(names).count(name) > 1), None)
    if repeated is not None:  # one evaluation a protocol: a repeat is a typo, not a request
        raise BenchError(f"--protocols names {repeated!r:.80} more than once; name each once")
    names = names or record.protocols
    if not names:
        raise BenchError("no protocols to evaluate (the run names none; give --protocols)")
    return list(dict.fromkeys(env.get_protocol(name) for name in names))


def load_agent(record: schema.UnitRecord, checkpoint: Path, device: str) -> Any:
    """The agent of the run whose checked ``record`` is given, holding the checkpoint's
    weights, accelerated as the unit's was (its evaluation ran so: the same float rounding,
    the same sampled actions)."""
    from benchmark.acceleration import accelerate

    state = read_checkpoint(checkpoint)  # checked whole before an agent is built from it
    config, shape = dict(state["config"]), tuple(state["observation_shape"])
    agent = get_agent(record.agent)(make_config(record.agent, config), shape, device,
                                    record.seed)
    restore_checkpoint(agent, state, checkpoint)
    accelerate(agent, record.train.acceleration)
    agent.eval_mode()
    return agent


def checked_observation(env: Any, run: Any, data_config: Any, trained_on: tuple[int, ...]
                        ) -> str:
    """The run's ``observation`` param (read by ``unit_record``), refused in one line unless
    its environment has it and its frames have the shape the weights were trained on (a store
    edited by hand, or weights from another unit, would otherwise fail deep in a
    convolution)."""
    observation = run.data.params.get("observation", "image")  # unit_record checked its name
    where = f"run {run.info.run_id}: param observation"
    try:
        shape = tuple(env.frame_shape(observation, data_config))
    except BenchError as error:
        raise BenchError(f"{where}: {error}") from None
    if shape != tuple(trained_on):
        raise BenchError(f"{where} = {observation!r} gives frames of shape {shape}; the "
                         f"weights are for {tuple(trained_on)}")
    return observation


@contextmanager
def weights(tracker: Tracker, run: Any, checkpoint: str, named_by: Path | None
            ) -> Iterator[tuple[Path, str]]:
    """(file, what it is) of the weights to evaluate: an artifact of the run or a file."""
    if named_by is not None and checkpoint == "last":
        yield named_by, str(named_by)
        return
    if checkpoint not in CHECKPOINTS:
        path = Path(checkpoint)
        if not path.is_file():
            raise BenchError(f"--checkpoint {checkpoint!r}: no such file; allowed: last, best "
                             "or a checkpoint file")
        yield path, str(path)
        return
    from mlflow.exceptions import MlflowException

    artifact = CHECKPOINTS[checkpoint]
    if artifact not in tracker.artifact_names(run.info.run_id):
        extra = (" (best.pt exists only for units validated during training: "
                 "[train] validate_every)" if checkpoint == "best" else "")
        raise BenchError(f"run {run.info.run_id} has no {artifact} artifact{extra}")
    with scratch_directory() as scratch, quiet_downloads():
        try:
            path = tracker.download_artifact(run.info.run_id, artifact, scratch)
        except (MlflowException, OSError) as error:
            raise BenchError(f"run {run.info.run_id}: cannot download {artifact} "
                             f"({str(error).splitlines()[0][:120]})") from None
        yield Path(path), f"{checkpoint} (artifact {artifact})"



def evaluate_run(source: str, tracking_uri: str | None = None, checkpoint: str = "last",
                 protocols: list[str] | None = None, episodes: EpisodeRequest | None = None,
                 work_dir: Path = Path(".bench"), device: str = "cpu",
                 progress: bool = False, overrides: SettingOverrides | None = None
                 ) -> EvalResult:
    """Evaluate a unit run's weights (see the module) and log a child run; returns it."""
    tracker = open_existing_store(tracking_uri)
    run, named_by = unit_run(tracker, source)
    params, record = run.data.params, unit_record(run)
    tracker.fail_stale_runs(run.info.experiment_id)  # an eval a SIGKILL left RUNNING, say
    env = environment(record.environment)
    chosen = chosen_protocols(env, protocols, record)
    settings = eval_settings(env, params, chosen, episodes or EpisodeRequest(), overrides)
    with weights(tracker, run, checkpoint, named_by) as (path, described):
        agent = load_agent(record, path, device)
    data_config = env.data_config(unflatten(params, "data"))
    observation = checked_observation(env, run, data_config, agent.observation_shape)
    dataset, _, _ = env.load_dataset(data_config, Path(work_dir) / "data", progress)
    tables, results = [], {}
    for protocol in chosen:
        table = env.run_protocol(agent, dataset, protocol, settings, observation, progress)
        tables.append(table)
        results[protocol.name] = env.summarise(table)
    episodes_table = pd.concat(tables, ignore_index=True)
    child = _log_child(tracker, env, Evaluation(run, record, chosen, settings, described,
                                                observation, results, episodes_table))
    return EvalResult(child, run.info.run_id, results, episodes_table)


@dataclass(frozen=True)
class Evaluation:
    """One evaluation of a unit run's weights, as its child run records it."""

    run: Any
    record: schema.UnitRecord
    protocols: list[Any]
    settings: Any
    weights: str
    """the weights evaluated, described (an artifact of the run, or a file)"""
    observation: str
    results: dict[str, dict[str, float]]
    episodes: pd.DataFrame


def _log_child(tracker: Tracker, env: Any, evaluation: Evaluation) -> str:
    run, record, settings = evaluation.run, evaluation.record, evaluation.settings
    tags = run.data.tags
    child_tags = {key: tags[key] for key in ("agent", "seed", "suite", "preset", "environment",
                                             "env_version", "device") if key in tags}
    child_tags.update({KIND_TAG: EVAL_KIND, EVALUATED_RUN_TAG: run.info.run_id,
                       "git_commit": git_commit()})
    name = f"eval-{record.agent}-seed{record.seed}"
    with tracker.run(run.info.experiment_id, name, child_tags, parent_id=run.info.run_id
                     ) as child:
        tracker.log_params(child, {
            **flatten("eval", settings.to_dict()), "eval.source_run": run.info.run_id,
            "eval.checkpoint": evaluation.weights,
            **{f"eval.episodes.{protocol.slug}": settings.episodes(protocol)
               for protocol in evaluation.protocols},
            "protocols": [protocol.name for protocol in evaluation.protocols],
            "observation": evaluation.observation})
        tracker.log_metrics(child, {f"eval/{env.get_protocol(name).slug}/{key}": value
                                    for name, summary in evaluation.results.items()
                                    for key, value in summary.items()}, record.train.steps)
        with scratch_directory() as scratch:
            path = Path(scratch) / "episodes.csv"
            evaluation.episodes.assign(agent=record.agent, seed=record.seed).to_csv(
                path, index=False)
            tracker.log_artifact(child, path)
    return child


def finished_eval_children(query: Any, run: Any) -> list:
    """The FINISHED `bench eval` children of the unit ``run`` (newest first): what a reader
    of other evaluations of a unit starts from."""
    children = query.runs_tagged(run.info.experiment_id, {
        EVALUATED_RUN_TAG: run.info.run_id, KIND_TAG: EVAL_KIND})
    return [child for child in children if child.info.status == "FINISHED"]


def summary_lines(result: EvalResult) -> list[str]:
    """The evaluation as the terminal shows it: one line per protocol, then the run."""
    lines = [f"{'protocol':<12} {'success':>8}  {'95 % interval':<15} episodes"]
    for name, summary in result.results.items():
        interval = f"[{summary['success_low']:.2f}, {summary['success_high']:.2f}]"
        lines.append(f"{name:<12} {summary['success_rate']:>8.3f}  {interval:<15} "
                     f"{int(summary['episodes'])}")
    lines.append(f"logged as run {result.run_id}, a child of run {result.source_run}")
    return lines


__all__ = ["EVAL_KIND", "EpisodeRequest", "EvalResult", "evaluate_run", "summary_lines",
           "unflatten"]
