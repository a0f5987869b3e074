"""Reading a suite's results back from the tracking store: the latest FINISHED run of every
(agent, seed) at one preset and the suite's current config, its per-episode table, imitation
accuracy, run times and training curves. Whatever agents and seeds the runs hold is reported.

Which runs are current is decided by their unit key (``UNIT_KEY_TAG``), computed as ``bench run``
computes it (``Unit.key``: agent config, preset, protocols, seed, dataset digest): after a change
to a preset or an agent's config, runs of the old config stay in the store but out of the report.
A suite whose file is not at hand (not built in) cannot have its keys computed; its report takes
the key set of the newest suite run (``bench run`` invocation) at the preset instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from benchmark import schema
from benchmark.errors import BenchError
from benchmark.storage import scratch_directory
from benchmark.tracking import Tracker, open_existing_store
from benchmark.tracking.layout import (
    EPISODES_ARTIFACT,
    EVAL_SECONDS,
    IMITATION_ACCURACY,
    PARENT_TAG,
    TRAIN_SECONDS,
    UNIT_KEY_TAG,
    experiment_name,
)
from benchmark.tracking.store import quiet_downloads

RECONSTRUCTION_ARTIFACT = "disentanglement.png"
NEEDED_COLUMNS = ("protocol", "success", "length")
CURVE_METRIC = "losses/total"


@dataclass
class SuiteResults:
    suite: str
    preset: str
    runs: list
    """the MLflow runs reported, one per (agent, seed), in agent order then seed"""
    episodes: pd.DataFrame
    """every episode: agent, seed, protocol, success, length (and what else the table holds)"""
    runs_table: pd.DataFrame
    """one row per run: agent, seed, run_id, device, precision, observation, imitation_accuracy,
    train/eval seconds, samples/s"""
    parents: list
    """the suite runs (``bench run`` invocations) that the reported runs belong to"""


def open_store(tracking_uri: str | None) -> Tracker:
    """The tracker of an existing store."""
    return open_existing_store(tracking_uri)


def _agent_runs(tracker: Tracker, suite: str) -> list:
    experiment_id = tracker.find_experiment(experiment_name(suite))
    if experiment_id is None:
        return []
    return [_checked_tags(run) for run in tracker.finished_runs(experiment_id)
            if "agent" in run.data.tags and "seed" in run.data.tags]


def _checked_tags(run):
    """``run``, refused in one line naming it when the tags a report reads are not of their
    kind (a store edited by hand, or by another tool): a seed, a plain agent name."""
    where = f"run {run.info.run_id}: tag"
    schema.flag(f"{where} seed", run.data.tags["seed"], schema.Seed)
    schema.plain_name(run.data.tags["agent"], f"{where} agent")
    return run


def current_key_sets(suite: str, preset: str, runs: list) -> list[set[str]] | None:
    """The unit keys of the suite at ``preset`` and its current config, one set per observation
    a run may have used (the suite's, then each ``--observation`` override), for every agent and
    seed of the suite or of ``runs``; None when the suite cannot be loaded by that name. The
    keys are computed as ``bench run`` computes them; no dataset is built (only its digest)."""
    from benchmark.agents import get_agent
    from benchmark.planning import environment, plan_units
    from benchmark.suites import (
        OBSERVATIONS,
        has_definition,
        load_suite,
        preset_for,
        preset_on_map_set,
    )

    if not has_definition(suite):
        return None
    definition = load_suite(suite)
    env = environment(definition.environment)
    agents = list(definition.agents)
    for run in runs:
        name = run.data.tags["agent"]
        if name not in agents:
            try:
                get_agent(name)
            except BenchError:  # an agent since removed from the harness: never current
                continue
            agents.append(name)
    seeds = sorted({*definition.seeds, *(int(run.data.tags["seed"]) for run in runs)})
    units = plan_units(definition, agents, seeds)
    map_sets = [value for value in dict.fromkeys(run.data.params.get(MAP_SET_PARAM)
                                                 for run in runs) if value]
    key_sets = []
    for observation in dict.fromkeys((None, *OBSERVATIONS)):
        try:
            chosen = preset_for(definition, preset, observation)
        except BenchError:  # a preset since removed: no current config to compare with
            return None
        digest = env.data_config(chosen.dataset).digest()
        # A run on another map set (bench run --map-set) has that map set in its unit key;
        # an environment that reads none keeps the preset.
        variants = [chosen, *(preset_on_map_set(definition.environment, chosen, Path(map_set))
                              or chosen for map_set in map_sets)]
        for variant in variants:
            keys = {unit.key(definition, variant, digest) for unit in units}
            if keys not in key_sets:
                key_sets.append(keys)
    return key_sets


MAP_SET_PARAM = "eval.map_set"
"""the param of the map set a unit was evaluated on (navigation; `bench run --map-set`)"""


def _newest_key_set(runs: list) -> set[str]:
    """The unit keys of the newest suite run's (parent run's) units: the fallback when the
    suite's current keys cannot be computed."""
    for run in runs:  # newest first
        parent = run.data.tags.get(PARENT_TAG)
        if parent:
            return {r.data.tags[UNIT_KEY_TAG] for r in runs
                    if r.data.tags.get(PARENT_TAG) == parent
                    and UNIT_KEY_TAG in r.data.tags}
    return set()


def _latest_per_unit(runs: list, preset: str, key_sets: list[set[str]] | None = None) -> list:
    """The newest run of each (agent, seed) at the preset among the current units: those of the
    key set (of ``key_sets``) holding the newest run, or, without key sets, of the newest suite
    run. A --force rerun replaces its unit; runs of an older config stay out."""
    at_preset = [run for run in runs if run.data.tags.get("preset") == preset
                 and UNIT_KEY_TAG in run.data.tags]
    if key_sets is None:
        current = _newest_key_set(at_preset)
    else:
        current = next((keys for run in at_preset for keys in key_sets
                        if run.data.tags[UNIT_KEY_TAG] in keys), set())
    latest: dict[tuple[str, int], object] = {}
    for run in at_preset:  # newest first
        tags = run.data.tags
        if tags[UNIT_KEY_TAG] in current:
            latest.setdefault((tags["agent"], int(tags["seed"])), run)
    return list(latest.values())



def read_episodes(tracker: Tracker, run, scratch: Path) -> pd.DataFrame:
    """The run's episodes.csv (downloaded into ``scratch``), checked, with its agent and
    seed."""
    run_id = run.info.run_id
    try:
        path = tracker.download_artifact(run_id, EPISODES_ARTIFACT, scratch / run_id)
    except Exception:
        raise BenchError(f"run {run_id} ({run.data.tags['agent']}, seed "
                         f"{run.data.tags['seed']}) has no {EPISODES_ARTIFACT} artifact") from None
    try:
        table = pd.read_csv(path, dtype={"protocol": str})
    except (pd.errors.EmptyDataError, pd.errors.ParserError, UnicodeDecodeError,
            ValueError) as error:  # an artifact replaced or damaged after the run
        first = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise BenchError(f"run {run_id}: {EPISODES_ARTIFACT} is not a readable table "
                         f"({first:.120})") from None
    missing = [column for column in NEEDED_COLUMNS if column not in table]
    if missing:
        raise BenchError(f"run {run_id}: {EPISODES_ARTIFACT} lacks column {missing[0]!r}")
    table["success"] = table["success"].astype(str).str.lower().isin(("true", "1", "1.0"))
    return table.assign(agent=run.data.tags["agent"], seed=int(run.data.tags["seed"]))


PARTNER_DISTANCES = tuple(f"{part}_part_to_{partner}_partner" for part in ("skill", "knowledge")
                          for partner in ("skill", "knowledge"))
"""the partner distances a SKILL step logs (metrics/partner_distance_NAME), in table order"""

ANALYSIS_COLUMNS = {
    "probe_skill": "analysis/probe_accuracy_skill",
    "probe_knowledge": "analysis/probe_accuracy_knowledge",
    "probe_chance": "analysis/chance_accuracy",
    "reconstruction_ratio": "analysis/reconstruction_ratio_skill_to_knowledge",
    # Appended, so that the columns above keep their bootstrap streams (reports.tables).
    "probe_skill_unstandardised": "analysis/probe_accuracy_skill_unstandardised",
    "probe_knowledge_unstandardised": "analysis/probe_accuracy_knowledge_unstandardised",
    "ratio_ceiling": "analysis/ceiling_reconstruction_ratio_skill_to_knowledge",
    **{f"distance_{name}": f"metrics/partner_distance_{name}" for name in PARTNER_DISTANCES},
}
"""runs-table column -> the run's measure of its split (SKILL runs only): the analysis's
metrics, its hand-built ceiling, and the partner distances at the last logged train step."""

METRIC_COLUMNS = {
    "imitation_accuracy": IMITATION_ACCURACY,
    "train_seconds": TRAIN_SECONDS,
    "eval_seconds": EVAL_SECONDS,
    "samples_per_second": "throughput/samples_per_second",
    **ANALYSIS_COLUMNS,
}
"""runs-table column -> the run's metric (NaN where the run did not log it)."""


def _run_row(run) -> dict:
    metrics = run.data.metrics
    return {"agent": run.data.tags["agent"], "seed": int(run.data.tags["seed"]),
            "run_id": run.info.run_id, "git_commit": run.data.tags.get("git_commit", ""),
            "device": run.data.tags.get("device", ""),
            "precision": run.data.tags.get("precision", ""),
            "observation": run.data.params.get("observation", ""),
            "map_set": run.data.params.get(MAP_SET_PARAM, ""),
            **{column: metrics.get(key, float("nan")) for column, key in METRIC_COLUMNS.items()}}


def suite_agents(suite: str) -> list[str]:
    """The suite's agents in its own order (a report's rows) where it is built in or given as
    a file; empty for a suite known only from its runs."""
    from benchmark.suites import has_definition, load_suite

    return list(load_suite(suite).agents) if has_definition(suite) else []


def load_results(tracker: Tracker, suite: str, preset: str | None = None,
                 agent_order: list[str] | None = None, progress: bool = True) -> SuiteResults:
    """The suite's results at ``preset`` (default: the preset of its newest finished run);
    ``suite`` is a name or a suite file's path."""
    from benchmark.suites import suite_name

    name = suite_name(suite)
    runs = _agent_runs(tracker, name)
    if not runs:
        raise BenchError(f"suite {suite!r} has no finished runs in {tracker.uri} "
                         f"(experiment {experiment_name(name)}); run `bench run --suite {suite}` "
                         "first")
    chosen = preset or runs[0].data.tags.get("preset", "")
    at_preset = [run for run in runs if run.data.tags.get("preset") == chosen]
    if not at_preset:
        presets = sorted({run.data.tags.get("preset", "?") for run in runs})
        raise BenchError(f"suite {suite!r} has no finished runs at preset {chosen!r}; "
                         f"presets with runs: {', '.join(presets)}")
    picked = _latest_per_unit(at_preset, chosen, current_key_sets(suite, chosen, at_preset))
    if not picked:
        raise BenchError(f"suite {suite!r} has finished runs at preset {chosen!r}, but none "
                         "of its current config (the suite, its agents' configs or the preset "
                         f"changed since); run `bench run --suite {suite} --preset {chosen}`")
    order = {name: index for index, name in enumerate(agent_order or [])}
    picked.sort(key=lambda run: (order.get(run.data.tags["agent"], len(order)),
                                 run.data.tags["agent"], int(run.data.tags["seed"])))
    with scratch_directory() as scratch, quiet_downloads():
        tables = [read_episodes(tracker, run, Path(scratch))
                  for run in tqdm(picked, desc="episode tables", disable=not progress)]
    parent_ids = dict.fromkeys(run.data.tags.get(PARENT_TAG) for run in picked)
    parents = [tracker.get_run(run_id) for run_id in parent_ids if run_id]
    return SuiteResults(suite, chosen, picked, pd.concat(tables, ignore_index=True),
                        pd.DataFrame([_run_row(run) for run in picked]), parents)


def training_curves(tracker: Tracker, results: SuiteResults,
                    metric: str = CURVE_METRIC) -> pd.DataFrame:
    """agent, seed, step, value of ``metric`` over training for every reported run."""
    rows = []
    for run in results.runs:
        for point in tracker.metric_history(run.info.run_id, metric):
            rows.append({"agent": run.data.tags["agent"], "seed": int(run.data.tags["seed"]),
                         "step": point.step, "value": point.value})
    return pd.DataFrame(rows, columns=["agent", "seed", "step", "value"])


def reconstruction_grid(tracker: Tracker, results: SuiteResults,
                        folder: Path) -> tuple[Path, object] | None:
    """The reconstruction figure of the first reported run that logged one, downloaded into
    ``folder`` (SKILL runs log it from their disentanglement analysis), and that run."""
    for run in results.runs:
        if RECONSTRUCTION_ARTIFACT in tracker.artifact_names(run.info.run_id):
            with quiet_downloads():
                return Path(tracker.download_artifact(
                    run.info.run_id, RECONSTRUCTION_ARTIFACT, str(folder))), run
    return None
