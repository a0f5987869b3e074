"""How far a suite's episodes got through their skill lists, for a store whose unit runs were
made before episodes.csv recorded it (columns skills_done, skills_total): each reported unit's
newest FINISHED `bench eval` child supplies the columns. Such a child, with the unit's own
protocols, episode counts and thread count, replays the unit's episodes; this script checks
that it did, episode by episode (protocol, episode, references, success), and refuses
otherwise.

    bench eval RUN_ID --threads 1          # for each unit run of the suite, then:
    .venv/bin/python scripts/failure_progress.py sqlite:///mlflow.db --suite sota --out DIR

Writes DIR/progress.md: the table `bench report` prints for newer runs, and below it each
skill's completion rate (of the times an episode had it next in its list, in order, the share
that completed it; pooled over protocols and seeds), which says which skill stops the agents.
And DIR/skill-progress.png. Used for docs/cpu-default.md's failure modes of the committed
scoreboard.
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

from benchmark.craftworld.rules import SKILL_NAMES
from benchmark.errors import BenchError
from benchmark.evaluate import EVAL_KIND, EVALUATED_RUN_TAG
from benchmark.tracking.layout import EPISODES_ARTIFACT
from benchmark.tracking.store import quiet_downloads
from reports import figures
from reports.store import load_results, open_store
from reports.tables import PROGRESS_COLUMNS, build_report, progress_rows, spec_for

SAME_EPISODE = ["protocol", "episode", "references", "success"]
"""what an eval child's episode must share with the unit's for its progress to be the unit's"""


def replayed_episodes(tracker, run, folder: Path) -> pd.DataFrame:
    """The unit run's episodes with the progress columns of its newest eval child."""
    own = read_episodes(tracker, run.info.run_id, folder / "own")
    children = tracker.runs_tagged(run.info.experiment_id, {
        EVALUATED_RUN_TAG: run.info.run_id, "skill_bench.kind": EVAL_KIND})
    for child in children:
        if child.info.status != "FINISHED":
            continue
        replay = read_episodes(tracker, child.info.run_id, folder / child.info.run_id)
        if not set(PROGRESS_COLUMNS) <= set(replay):
            continue
        if not own[SAME_EPISODE].equals(replay[SAME_EPISODE]):
            raise BenchError(f"eval run {child.info.run_id} of {run.info.run_name} did not "
                             "replay its episodes (protocols, counts or threads differ)")
        # A unit newer than the columns has its own: the replay's are the same numbers.
        return own.drop(columns=list(PROGRESS_COLUMNS), errors="ignore").join(
            replay[list(PROGRESS_COLUMNS)])
    raise BenchError(f"unit run {run.info.run_name} ({run.info.run_id}) has no finished "
                     f"`bench eval` child with progress columns; run bench eval "
                     f"{run.info.run_id} --threads 1")


def skill_completion(episodes: pd.DataFrame) -> pd.DataFrame:
    """agent x skill name: the share of attempts that completed the skill, and the attempts.
    An attempt is a skill an episode had next in its list: those it completed (positions
    before skills_done) and, where the episode failed, the one it stopped at."""
    counts: dict[tuple[str, int], list[int]] = {}
    for row in episodes.itertuples():
        skills = [int(s) for s in str(row.skills).split()]
        done = int(row.skills_done)
        attempted = skills[:done] + ([] if row.success or done >= len(skills)
                                     else [skills[done]])
        for position, skill in enumerate(attempted):
            tally = counts.setdefault((row.agent, skill), [0, 0])
            tally[0] += position < done
            tally[1] += 1
    table = pd.DataFrame([{"agent": agent, "skill": SKILL_NAMES[skill], "completed": done,
                           "attempts": tries} for (agent, skill), (done, tries) in counts.items()])
    return table.assign(rate=table["completed"] / table["attempts"])


def completion_lines(table: pd.DataFrame, agents: list[str]) -> list[str]:
    skills = [name for name in SKILL_NAMES if name in set(table["skill"])]
    lines = ["| agent | " + " | ".join(skills) + " |", "|" + "---|" * (len(skills) + 1)]
    for agent in agents:
        own = table[table["agent"] == agent].set_index("skill")
        cells = [f"{100 * own.loc[name, 'rate']:.1f} ({own.loc[name, 'attempts']})"
                 if name in own.index else "-" for name in skills]
        lines.append(f"| {agent} | " + " | ".join(cells) + " |")
    return lines


def read_episodes(tracker, run_id: str, folder: Path) -> pd.DataFrame:
    with quiet_downloads():
        path = tracker.download_artifact(run_id, EPISODES_ARTIFACT, folder)
    table = pd.read_csv(path, dtype={"protocol": str, "references": str,
                                            "skills": str})
    table["success"] = table["success"].astype(str).str.lower().isin(("true", "1"))
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tracking_uri")
    parser.add_argument("--suite", required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        tracker = open_store(args.tracking_uri)
        results = load_results(tracker, args.suite, progress=False)
        with tempfile.TemporaryDirectory() as scratch:
            tables = [replayed_episodes(tracker, run, Path(scratch) / run.info.run_id)
                      .assign(agent=run.data.tags["agent"], seed=int(run.data.tags["seed"]))
                      for run in results.runs]
    except BenchError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    agents = list(dict.fromkeys(results.runs_table["agent"]))
    episodes = pd.concat(tables, ignore_index=True)
    report = build_report(spec_for(results.suite), results.preset, episodes,
                          results.runs_table, agents)
    header, rows = progress_rows(report)
    args.out.mkdir(parents=True, exist_ok=True)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
             *("| " + " | ".join(row) + " |" for row in rows)]
    lines += ["", "Each skill's completion: % of the attempts (attempts), pooled over "
              "protocols and seeds.", "", *completion_lines(skill_completion(episodes), agents)]
    (args.out / "progress.md").write_text("\n".join(lines) + "\n")
    figure = figures.skill_progress(report)
    figure.savefig(args.out / "skill-progress.png", dpi=120)
    plt.close(figure)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
