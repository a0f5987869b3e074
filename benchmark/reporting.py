"""The summary table printed at the end of `bench run`."""

from __future__ import annotations

import sys

import pandas as pd
from rich.console import Console
from rich.table import Table

from benchmark.protocols import PROTOCOLS


def print_summary(summary: pd.DataFrame, title: str) -> None:
    """Mean success (%) and episode length over seeds, one row per agent."""
    # A log file or pipe gets the whole table instead of rich's 80-column wrap.
    console = Console() if sys.stdout.isatty() else Console(width=200)
    if summary.empty:
        console.print(f"{title}: no finished runs")
        return
    grouped = summary.groupby(["agent", "protocol"], sort=False)
    means = grouped[["success_rate", "episode_length"]].mean()
    seeds = grouped.size()
    order = list(PROTOCOLS)
    # CraftWorld's protocols in registry order; another environment's (navigation) as they come.
    protocols = sorted(dict.fromkeys(summary["protocol"]),
                       key=lambda name: order.index(name) if name in order else len(order))
    table = Table(title=f"{title}: success % / mean episode length (mean over seeds)")
    table.add_column("agent")
    table.add_column("seeds")
    for protocol in protocols:
        table.add_column(protocol, justify="right")
    table.add_column("imitation acc.", justify="right")
    for agent in dict.fromkeys(summary["agent"]):
        cells = []
        for protocol in protocols:
            if (agent, protocol) not in means.index:
                cells.append("-")
                continue
            row = means.loc[(agent, protocol)]
            length = "-" if pd.isna(row["episode_length"]) else f"{row['episode_length']:.1f}"
            cells.append(f"{100 * row['success_rate']:.1f} / {length}")
        accuracy = summary[summary["agent"] == agent]["imitation_accuracy"].mean()
        count = int(seeds.loc[agent].max())
        table.add_row(agent, str(count), *cells, f"{100 * accuracy:.1f}")
    console.print(table)
