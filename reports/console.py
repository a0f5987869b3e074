"""The summary `bench run` prints at its end: success % per protocol and agent with a 95 % Wilson
interval over all the cell's episodes (seeds pooled), imitation accuracy, seeds and episodes, in
the suite's order, in plain text that fits the terminal (80 columns unless told otherwise), and
the commands that come next.

The report (`bench report`) gives the stratified intervals; this is a first look, so its
interval is the simplest honest one: a handful of episodes never shows as certain.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import pandas as pd

from benchmark.protocols import wilson_interval

WIDTH = 80
_LABEL = "protocol"
_GAP = 2


def _cell(rows: pd.DataFrame) -> str:
    """'47 [31-63]': success %, Wilson interval of the episodes pooled over seeds."""
    rates = rows["success_rate"].astype(float)
    if "episodes" not in rows or rows["episodes"].isna().any():
        return f"{100 * rates.mean():.0f}" if len(rates) else "-"
    episodes = rows["episodes"].astype(float)
    trials = int(episodes.sum())
    if trials == 0:
        return "-"
    successes = round(float((rates * episodes).sum()))
    low, high = wilson_interval(successes, trials)
    return f"{100 * successes / trials:.0f} [{100 * low:.0f}-{100 * high:.0f}]"


def _columns(summary: pd.DataFrame, agent: str, protocols: Sequence[str]) -> list[str]:
    own = summary[summary["agent"] == agent]
    cells = []
    for protocol in protocols:
        rows = own[own["protocol"] == protocol]
        cells.append(_cell(rows) if len(rows) else "-")
    per_seed = own.drop_duplicates("seed")
    accuracy = per_seed["imitation_accuracy"].astype(float).mean()
    cells.append("-" if math.isnan(accuracy) else f"{100 * accuracy:.1f}")
    episodes = own["episodes"].sum() if "episodes" in own else float("nan")
    cells.append(f"{len(per_seed)} x {int(episodes / max(1, len(own)))}"
                 if episodes == episodes else str(len(per_seed)))
    return cells


def _chunks(agents: list[str], widths: dict[str, int], room: int) -> list[list[str]]:
    """Agents split into groups whose columns fit ``room`` characters side by side."""
    groups: list[list[str]] = [[]]
    used = 0
    for agent in agents:
        need = widths[agent] + _GAP
        if groups[-1] and used + need > room:
            groups.append([])
            used = 0
        groups[-1].append(agent)
        used += need
    return groups


def summary_text(summary: pd.DataFrame, title: str, agents: Sequence[str] | None = None,
                 protocols: Sequence[str] | None = None, width: int = WIDTH) -> str:
    """The summary table as text: a row per protocol, a column per agent (more agents than fit
    in ``width`` go on into a second table)."""
    if summary.empty:
        return f"{title}: no finished runs"
    agents = [a for a in agents or () if a in set(summary["agent"])] or list(
        dict.fromkeys(summary["agent"]))
    protocols = [p for p in protocols or () if p in set(summary["protocol"])] or list(
        dict.fromkeys(summary["protocol"]))
    labels = [*protocols, "imitation acc. %", "seeds x episodes"]
    columns = {agent: _columns(summary, agent, protocols) for agent in agents}
    widths = {agent: max(len(agent), *(len(c) for c in columns[agent])) for agent in agents}
    label_width = max(len(label) for label in [_LABEL, *labels])
    lines = [f"{title}: success % [95 % Wilson interval, episodes of all seeds pooled]"]
    for group in _chunks(agents, widths, width - label_width):
        lines.append("")
        lines.append(_LABEL.ljust(label_width) + "".join(
            " " * _GAP + agent.rjust(widths[agent]) for agent in group))
        lines.append("-" * (label_width + sum(widths[a] + _GAP for a in group)))
        for index, label in enumerate(labels):
            lines.append(label.ljust(label_width) + "".join(
                " " * _GAP + columns[agent][index].rjust(widths[agent]) for agent in group))
    return "\n".join(lines)


def next_commands(suite: str, preset: str, tracking_uri: str | None) -> list[str]:
    """What to run next on these results (the store named when it is not the default)."""
    store = f" --tracking-uri {tracking_uri}" if tracking_uri else ""
    return [f"bench report --suite {suite} --preset {preset}{store}   # tables and figures",
            f"bench ui --suite {suite}{store}   # the runs in the MLflow UI"]


def print_summary(summary: pd.DataFrame, title: str, agents: Sequence[str] | None = None,
                  protocols: Sequence[str] | None = None,
                  commands: Sequence[str] = ()) -> None:
    """Print the summary table and, when given, the next commands."""
    print(summary_text(summary, title, agents, protocols))
    if commands:
        print("\nnext:")
        for command in commands:
            print(f"  {command}")
