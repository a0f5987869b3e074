"""`bench report --suite sota|ablation|nav`: a suite's table rebuilt from the tracking store,
written as Markdown, LaTeX, CSV and figures to a folder and logged to MLflow as a report run.
"""

from __future__ import annotations

import os
import platform
import shlex
import shutil
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib.pyplot as plt

from benchmark import schema
from benchmark.cli_values import unwritable
from benchmark.errors import BenchError
from benchmark.protocols import slug
from benchmark.storage import check_placeable, place_files, scratch_directory
from benchmark.tracking import Tracker
from benchmark.tracking.layout import report_experiment_name
from benchmark.tracking.records import REPORT_RUN_TAG
from reports import figures
from reports.aggregates import DEFAULT_REPS
from reports.store import (
    SuiteResults,
    load_results,
    open_store,
    reconstruction_grid,
    training_curves,
)
from reports.tables import (
    Report,
    aggregates_frame,
    build_report,
    cells_frame,
    spec_for,
    to_latex,
    to_markdown,
)

if TYPE_CHECKING:
    from benchmark.suites import Suite

REPORT_KIND = "report"
MARKDOWN, LATEX, CELLS, AGGREGATES = "report.md", "table.tex", "cells.csv", "aggregates.csv"
RECONSTRUCTION = "reconstruction.png"
PLOTS = ("success-vs-skills.png", "success.png", "episode-length.png", "training-curves.png",
         "separation-curves.png", "episode-progress.png")
# Every name a report may write: a new report removes those it does not write, so that no
# figure of an older report stays beside the new tables.
OUTPUTS = (MARKDOWN, LATEX, CELLS, AGGREGATES, *PLOTS, RECONSTRUCTION)


def _suite_definition(suite: str) -> Suite | None:
    """The suite's definition when it is built in or given as a file; None for a suite known
    only from its runs in the store."""
    from benchmark.suites import has_definition, load_suite

    return load_suite(suite) if has_definition(suite) else None


def _duration(seconds: float) -> str:
    minutes, rest = divmod(round(seconds), 60)
    return f"{minutes} min {rest:02d} s"


def rerun_command(results: SuiteResults, definition: Suite | None) -> str:
    """The `bench run` line that trains the reported units again: the suite and preset, and
    the agents, seeds, observation, device and map set where the runs' are not those of the suite's
    ``definition`` (a run of some seeds, a command-line override, or a suite file changed
    since), so that rerunning it gives the same table."""
    command = f"bench run --suite {shlex.quote(results.suite)} --preset {results.preset}"
    runs = results.runs_table
    agents = list(dict.fromkeys(runs["agent"]))
    seeds = sorted({int(seed) for seed in runs["seed"]})
    if definition is None or set(agents) != set(definition.agents):
        command += f" --agents {','.join(agents)}"
    if definition is None or set(seeds) != set(definition.seeds):
        command += f" --seeds {','.join(map(str, seeds))}"
    defaults = _preset_defaults(definition, results.preset)
    for column in ("observation", "device", "map_set"):
        # One value for all runs is one flag; runs that differ need more than one command,
        # and the provenance's device and runs lines show them.
        used = set(runs[column]) - {""}
        if len(used) == 1 and used != {defaults.get(column)}:
            command += f" --{column.replace('_', '-')} {shlex.quote(used.pop())}"
    return command


def _preset_defaults(definition: Suite | None, preset: str) -> dict[str, str]:
    """The observation, device and map set a run of ``definition`` at ``preset`` gets without
    flags; empty where that cannot be known (no definition, or a preset since removed)."""
    from benchmark.environments import get_environment
    from benchmark.suites import preset_for

    if definition is None:
        return {}
    try:
        chosen = preset_for(definition, preset)
    except BenchError:
        return {}
    # The map set as the runs' param names it: the preset's eval settings' (navigation's
    # default folder where the preset names none; no key where the environment reads none).
    evaluation = get_environment(definition.environment).eval_settings(chosen.eval).to_dict()
    return {"observation": chosen.observation, "device": chosen.device,
            "map_set": evaluation.get("map_set")}


def provenance(results: SuiteResults, definition: Suite | None) -> dict[str, str]:
    """What the scoreboard states beside its numbers: command, commit, machine, wall time."""
    runs = results.runs_table
    wall = sum((parent.info.end_time - parent.info.start_time) / 1000
               for parent in results.parents if parent.info.end_time)
    return {
        "command": rerun_command(results, definition),
        "commit": ", ".join(sorted(set(runs["git_commit"]) - {""})) or "unknown",
        "runs": f"{len(runs)} (agent, seed) units, latest FINISHED run of each",
        "device": ", ".join(sorted(set(runs["device"]) - {""})) or "unknown",
        # Runs stored before precision "auto" carry no tag: they trained in float32.
        "train precision": ", ".join(sorted({tag or "float32" for tag in runs["precision"]})),
        "test evaluation weights": evaluated_weights(results.runs),
        "wall time of the suite runs": _duration(wall),
        "training time, all units": _duration(float(runs["train_seconds"].sum())),
        "report made on": f"{platform.platform()}, {os.cpu_count()} CPUs, "
                          f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC",
    }


WEIGHTS = {"last": "the last checkpoint (the paper's)",
           "best": "the best checkpoint on the validation split (eval_checkpoint = best)"}


def evaluated_weights(runs: list) -> str:
    """Which weights the reported runs' test evaluation used (param eval.checkpoint; runs
    stored before it existed evaluated their last weights)."""
    used = sorted({run.data.params.get("eval.checkpoint", "last") for run in runs})
    return "; ".join(WEIGHTS.get(choice, choice) for choice in used)


def _save_figures(report: Report, tracker: Tracker, results: SuiteResults,
                  folder: Path) -> list[str]:
    curves = {term: training_curves(tracker, results, term) for term in figures.LOSS_TERMS}
    split = {term: training_curves(tracker, results, term) for term in figures.SEPARATION_TERMS}
    drawn = dict(zip(PLOTS, (figures.success_by_skills(report),
                             figures.success_by_protocol(report),
                             figures.episode_lengths(report),
                             figures.training_curves(curves, report.agents),
                             figures.separation_curves(split, report.agents,
                                                       separation_references(results)),
                             figures.episode_progress(report)),
                     strict=True))
    names = []
    for name, figure in drawn.items():
        if figure is None:
            continue
        figure.savefig(folder / name, dpi=120)
        plt.close(figure)
        names.append(name)
    found = reconstruction_grid(tracker, results, folder / "downloads")
    if found is not None:
        path, run = found
        figure = figures.reconstruction(plt.imread(path), run.data.tags["agent"],
                                        int(run.data.tags["seed"]), run.info.run_id)
        figure.savefig(folder / RECONSTRUCTION, dpi=100)
        plt.close(figure)
        names.append(RECONSTRUCTION)
    shutil.rmtree(folder / "downloads", ignore_errors=True)
    return names


def separation_references(results: SuiteResults) -> dict[str, float]:
    """The dashed lines of the separation curves: each analysis term's hand-built ceiling
    (the mean over the reported runs that logged it)."""
    references = {}
    for term, ceiling in figures.CEILING_OF.items():
        values = [run.data.metrics[ceiling] for run in results.runs
                  if ceiling in run.data.metrics]
        if values:
            references[term] = sum(values) / len(values)
    return references


def write_report(report: Report, folder: Path) -> list[Path]:
    """The text outputs (figures are already in ``folder``)."""
    (folder / MARKDOWN).write_text(to_markdown(report))
    (folder / LATEX).write_text(to_latex(report))
    cells_frame(report).to_csv(folder / CELLS, index=False)
    aggregates_frame(report).to_csv(folder / AGGREGATES, index=False)
    return [folder / name for name in (MARKDOWN, LATEX, CELLS, AGGREGATES)]


def _log_report_run(tracker: Tracker, report: Report, folder: Path, parents: list,
                    place: Callable[[], list[Path]]) -> tuple[str, list[Path]]:
    """The report's run, ended once ``place`` has put the files in the output folder: a kill
    while they are placed leaves the run RUNNING (the next report fails it), not FINISHED
    beside a folder that may not hold them all."""
    experiment = tracker.experiment(report_experiment_name(report.spec.suite))
    tracker.fail_stale_runs(experiment)  # a report killed by SIGKILL: FAILED, not RUNNING
    tags = {"skill_bench.kind": REPORT_KIND, "suite": report.spec.suite,
            "preset": report.preset,
            "skill_bench.suite_runs": ",".join(p.info.run_id for p in parents)}
    with tracker.run(experiment, f"report-{report.spec.suite}-{report.preset}", tags) as run_id:
        tracker.log_params(run_id, {"reps": report.reps, "seed": report.seed,
                                    "agents": report.agents, "protocols": report.protocols})
        tracker.log_metrics(run_id, {
            f"report/{agent}/{slug(cell.protocol)}/success_rate":
                cell.success.estimate for (agent, _), cell in report.cells.items()})
        for path in sorted(folder.iterdir()):
            tracker.log_artifact(run_id, path)
        written = place()
    _link_suite_runs(tracker, parents, run_id, folder)
    return run_id, written


def _link_suite_runs(tracker: Tracker, parents: list, report_run: str, folder: Path) -> None:
    """Each suite run the report read carries the report (under ``report/``) and the report
    run's id, so that the suite's own experiment page leads to its results."""
    for parent in parents:
        tracker.set_tag(parent.info.run_id, REPORT_RUN_TAG, report_run)
        for path in sorted(folder.iterdir()):
            tracker.log_artifact(parent.info.run_id, path, "report")


def make_report(suite: str, out: Path, tracking_uri: str | None = None,
                preset: str | None = None, reps: int = DEFAULT_REPS, seed: int = 0,
                log_run: bool = True, progress: bool = True
                ) -> tuple[Report, list[Path], str | None]:
    """Build, write and (by default) log the report; returns it, the files written and the
    report run's id."""
    schema.flag("--reps", reps, schema.BootstrapReps)
    schema.flag("--seed", seed, schema.Seed)
    reason = unwritable(Path(out), folder=True)
    if reason:  # before anything is read or logged: a report run without its folder misleads
        raise BenchError(f"--out {out} cannot be written: {reason}")
    check_placeable(Path(out), OUTPUTS)
    tracker = open_store(tracking_uri)
    definition = _suite_definition(suite)
    # The suite file's agent order when it has one (a store may hold others).
    order = list(definition.agents) if definition else []
    results = load_results(tracker, suite, preset, order, progress)
    agents = list(dict.fromkeys(results.runs_table["agent"]))
    from benchmark.suites import suite_name

    report = build_report(spec_for(suite_name(suite)), results.preset, results.episodes,
                          results.runs_table, agents, reps, seed)
    report.provenance = provenance(results, definition)
    out = Path(out)
    # Built in a scratch folder and placed at the end as one set: a failure or a kill leaves
    # the folder as it was, and a finished report leaves no file of an older one beside it.
    with scratch_directory() as scratch:
        folder = Path(scratch)
        report.figures = _save_figures(report, tracker, results, folder)
        write_report(report, folder)
        def place() -> list[Path]:
            return place_files(sorted(folder.iterdir()), out, OUTPUTS)

        run_id, written = (_log_report_run(tracker, report, folder, results.parents, place)
                           if log_run else (None, place()))
    return report, written, run_id
