"""How far a suite's episodes got toward success, for a store whose unit runs were made
before episodes.csv recorded it (columns events_matched, events_required, events_missed):
each reported unit's newest FINISHED `bench eval` child that replayed its episodes supplies
the columns. A child with the unit's own protocols, episode counts, settings and thread count
replays them; this script checks which did, episode by episode (protocol, episode,
references, success, length), passes over the others and refuses a unit that has none.

    bench eval RUN_ID --threads 1          # for each unit run of the suite, then:
    .venv/bin/python scripts/failure_progress.py sqlite:///mlflow.db --suite sota --out DIR

Writes DIR/progress.md: the table `bench report` prints for newer runs, and below it which
of the reference's events the failed episodes missed (per event kind, the share of failed
episodes that missed at least one; pooled over protocols and seeds), which says what part of
the tasks stops the agents. And DIR/episode-progress.png. Used for docs/cpu-default.md's
failure modes of the committed scoreboard.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

import matplotlib.pyplot as plt
import pandas as pd

from benchmark.errors import BenchError
from benchmark.evaluate import finished_eval_children
from benchmark.tracking.store import quiet_downloads
from reports import figures
from reports.store import load_results, open_store, read_episodes, suite_agents
from reports.tables import (
    PROGRESS_COLUMNS,
    build_report,
    markdown_table,
    progress_protocols,
    progress_rows,
    spec_for,
)

SAME_EPISODE = ["protocol", "episode", "references", "success", "length"]
"""what an eval child's episode must share with the unit's for its progress to be the unit's"""


def replayed_episodes(tracker, run, folder: Path) -> pd.DataFrame:
    """The unit run's episodes with the progress columns of its newest eval child that
    replayed them: evaluations at other settings (``--set``, ``--episodes``) are passed over,
    whenever they ran."""
    with quiet_downloads():
        own = read_episodes(tracker, run, folder / "own")
        others = 0
        for child in finished_eval_children(tracker, run):
            replay = read_episodes(tracker, child, folder / child.info.run_id)
            if not {*PROGRESS_COLUMNS, MISSED} <= set(replay):
                continue
            if not own[SAME_EPISODE].equals(replay[SAME_EPISODE]):
                others += 1
                continue
            # A unit newer than the columns has its own: the replay's are the same numbers.
            columns = [*PROGRESS_COLUMNS, MISSED]
            return own.drop(columns=columns, errors="ignore").join(replay[columns])
    did_not = (f"; its {others} with them did not replay its episodes (other protocols, "
               "counts, settings or threads)" if others else "")
    raise BenchError(f"unit run {run.info.run_name} ({run.info.run_id}) has no finished "
                     f"`bench eval` child that replayed it with progress columns{did_not}; "
                     f"run bench eval {run.info.run_id} --threads 1")


MISSED = "events_missed"


def missed_events(episodes: pd.DataFrame) -> pd.DataFrame:
    """agent x event name: the share of the agent's failed episodes that missed at least one
    such event of their reference, and the failed episodes."""
    failed = episodes[~episodes["success"]]
    rows = []
    for agent, own in failed.groupby("agent", sort=False):
        names = own[MISSED].fillna("").str.split()
        for event in sorted({name for missed in names for name in missed}):
            rows.append({"agent": agent, "event": event, "failed": len(own),
                         "share": float(names.map(lambda missed, e=event: e in missed).mean())})
    return pd.DataFrame(rows, columns=["agent", "event", "failed", "share"])


def missed_lines(table: pd.DataFrame, agents: list[str]) -> list[str]:
    # Most missed first; ties by name, so that the order does not follow set iteration
    # (which string hashing changes from one process to the next).
    events = sorted(set(table["event"]), key=lambda name: (
        -table[table["event"] == name]["share"].mean(), name))
    rows = []
    for agent in agents:
        own = table[table["agent"] == agent].set_index("event")
        if own.empty:
            continue
        cells = [f"{100 * own.loc[name, 'share']:.1f}" if name in own.index else "0.0"
                 for name in events]
        rows.append([f"{agent} ({own['failed'].iloc[0]})", *cells])
    return markdown_table(["agent (failed episodes)", *events], rows)


REACHED_SHOWN = (5, 8, 9, 10)
"""the PROGRESS_THRESHOLDS shown in the reached table: 50, 80, 90 and 100 %"""


def reached_lines(report) -> list[str]:
    protocols = progress_protocols(report)
    rows = [[agent, *(" / ".join(f"{100 * cell.reached[i]:.1f}" for i in REACHED_SHOWN)
                      if cell else "-"
                      for cell in (report.progress.get((agent, p)) for p in protocols))]
            for agent in report.agents]
    return markdown_table(["agent", *protocols], rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tracking_uri")
    parser.add_argument("--suite", required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        tracker = open_store(args.tracking_uri)
        results = load_results(tracker, args.suite, progress=False,
                               agent_order=suite_agents(args.suite))
        with tempfile.TemporaryDirectory() as scratch:
            tables = [replayed_episodes(tracker, run, Path(scratch) / run.info.run_id)
                      for run in results.runs]
    except BenchError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    agents = list(dict.fromkeys(results.runs_table["agent"]))
    episodes = pd.concat(tables, ignore_index=True)
    report = build_report(spec_for(results.suite), results.preset, episodes,
                          results.runs_table, agents)
    args.out.mkdir(parents=True, exist_ok=True)
    lines = markdown_table(*progress_rows(report))
    lines += ["", "All episodes: % that matched at least 50 / 80 / 90 / 100 % of their "
              "reference's events (the last is the success rate).", "",
              *reached_lines(report)]
    lines += ["", "Events the failed episodes missed: % of an agent's failed episodes that "
              "missed at least one such event of their reference (protocols and seeds "
              "pooled), most missed first.", "", *missed_lines(missed_events(episodes), agents)]
    (args.out / "progress.md").write_text("\n".join(lines) + "\n")
    figure = figures.episode_progress(report)
    figure.savefig(args.out / "episode-progress.png", dpi=120)
    plt.close(figure)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
