"""The report's figures: success against the number of skills (interval bands), episode length
per protocol, training curves. Each function returns a matplotlib figure or None when the data
has nothing to draw (a navigation suite has no skill counts)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # files only: a report runs on machines without a display

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from benchmark.protocols import PROTOCOLS
from reports.tables import Report


def success_by_skills(report: Report):
    """Success % against total skills: one line per agent and protocol kind (n skills, and
    a,a composed), with the 95 % interval as a band."""
    known = [p for p in report.protocols if p in PROTOCOLS]
    if not known:
        return None
    figure, axis = plt.subplots(figsize=(6.4, 4.2))
    for index, agent in enumerate(report.agents):
        colour = f"C{index % 10}"
        for parts, style in ((1, "-"), (2, "--")):
            chosen = [p for p in known if PROTOCOLS[p].parts == parts
                      and (agent, p) in report.cells]
            if not chosen:
                continue
            chosen.sort(key=lambda p: PROTOCOLS[p].total_skills)
            skills = [PROTOCOLS[p].total_skills for p in chosen]
            cells = [report.cells[agent, p] for p in chosen]
            axis.plot(skills, [100 * c.success.estimate for c in cells], style, marker="o",
                      color=colour, label=f"{agent} ({'n skills' if parts == 1 else 'a,a'})")
            axis.fill_between(skills, [100 * c.success.low for c in cells],
                              [100 * c.success.high for c in cells], color=colour, alpha=0.15)
    axis.set_xscale("log", base=2)
    ticks = sorted({PROTOCOLS[p].total_skills for p in known})
    axis.set_xticks(ticks, [str(t) for t in ticks])
    axis.set_xlabel("skills in the task")
    axis.set_ylabel("success % (95 % interval)")
    axis.set_ylim(-2, 102)
    axis.set_title(f"{report.spec.suite}: success against number of skills")
    axis.legend(fontsize=7)
    figure.tight_layout()
    return figure


def episode_lengths(report: Report):
    """Mean episode length of successes per protocol, one bar per agent, interval whiskers."""
    figure, axis = plt.subplots(figsize=(7.2, 4.2))
    width = 0.8 / max(1, len(report.agents))
    positions = np.arange(len(report.protocols))
    for index, agent in enumerate(report.agents):
        cells = [report.cells.get((agent, p)) for p in report.protocols]
        means = np.array([c.length.estimate if c else np.nan for c in cells])
        low = np.array([c.length.low if c else np.nan for c in cells])
        high = np.array([c.length.high if c else np.nan for c in cells])
        errors = np.nan_to_num(np.stack([means - low, high - means]))
        axis.bar(positions + index * width, np.nan_to_num(means), width, yerr=errors,
                 capsize=2, label=agent, color=f"C{index % 10}")
    axis.set_xticks(positions + width * (len(report.agents) - 1) / 2, report.protocols)
    axis.set_ylabel("mean episode length of successes (steps)")
    axis.set_title(f"{report.spec.suite}: episode length (no bar: no success)")
    axis.legend(fontsize=7)
    figure.tight_layout()
    return figure


def training_curves(curves: pd.DataFrame, agents: list[str], metric: str):
    """Mean over seeds of a training metric against the step, the seeds' range as a band."""
    if curves.empty:
        return None
    figure, axis = plt.subplots(figsize=(6.4, 4.2))
    for index, agent in enumerate(agents):
        own = curves[curves["agent"] == agent]
        if own.empty:
            continue
        by_step = own.groupby("step")["value"]
        steps = by_step.mean().index.to_numpy()
        colour = f"C{index % 10}"
        axis.plot(steps, by_step.mean().to_numpy(), color=colour, label=agent)
        axis.fill_between(steps, by_step.min().to_numpy(), by_step.max().to_numpy(),
                          color=colour, alpha=0.15)
    axis.set_xlabel("training step")
    axis.set_ylabel(metric)
    axis.set_title(f"training curves ({metric}; band: range over seeds)")
    axis.legend(fontsize=7)
    figure.tight_layout()
    return figure
