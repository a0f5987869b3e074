"""The report's figures: success against the number of skills (interval bands, the paper's
figures as markers), success per protocol (any environment: navigation has no skill counts),
episode length per protocol, per-term training loss curves, the reconstruction grid with its
run named, and how far the episodes got toward their reference's events. Each function
returns a matplotlib figure or None when the data has nothing to draw."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # files only: a report runs on machines without a display

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from benchmark.protocols import PROTOCOLS
from reports.tables import PROGRESS_THRESHOLDS, Report, progress_protocols

LOSS_TERMS = ("losses/action", "losses/pair", "losses/composition", "losses/reconstruction",
              "losses/kl", "losses/similarity")
"""The loss terms drawn, one panel each: agents are compared on one term at a time, never on
losses/total, which sums different terms for different agents."""
KIND_LABEL = {1: "n skills in a row", 2: "two tasks composed (a,a)"}


def _colours(agents: list[str]) -> dict[str, str]:
    return {agent: f"C{index % 10}" for index, agent in enumerate(agents)}


def _paper_markers(axis, report: Report, known: list[str], colours: dict[str, str]) -> None:
    """The paper's success figures per protocol: hollow markers, in the colour of the agent
    that re-implements the paper's model (grey for a model none here does)."""
    paper = report.spec.paper
    for row in paper.rows if paper else ():
        for parts, marker in ((1, "D"), (2, "s")):
            points = sorted((PROTOCOLS[p].total_skills, value) for p, value in
                            row.success.items() if p in known and value is not None
                            and PROTOCOLS[p].parts == parts)
            if points:
                axis.scatter(*zip(*points, strict=True), marker=marker, s=46, zorder=3,
                             facecolors="none", linewidths=1.4,
                             edgecolors=colours.get(row.agent, "grey"),
                             label=f"paper {paper.name}: {row.label}, {KIND_LABEL[parts]}")


def success_by_skills(report: Report):
    """Success % against total skills: one line per agent and protocol kind (n skills, and
    a,a composed), with the 95 % interval as a band, and the paper's figures as markers."""
    known = [p for p in report.protocols if p in PROTOCOLS]
    if not known:
        return None
    figure, axis = plt.subplots(figsize=(8.4, 4.8))
    colours = _colours(report.agents)
    for agent in report.agents:
        colour = colours[agent]
        for parts, style in ((1, "-"), (2, "--")):
            chosen = [p for p in known if PROTOCOLS[p].parts == parts
                      and (agent, p) in report.cells]
            if not chosen:
                continue
            chosen.sort(key=lambda p: PROTOCOLS[p].total_skills)
            skills = [PROTOCOLS[p].total_skills for p in chosen]
            cells = [report.cells[agent, p] for p in chosen]
            axis.plot(skills, [100 * c.success.estimate for c in cells], style, marker="o",
                      color=colour, label=f"{agent}: {KIND_LABEL[parts]}")
            axis.fill_between(skills, [100 * c.success.low for c in cells],
                              [100 * c.success.high for c in cells], color=colour, alpha=0.15)
    axis.set_xscale("log", base=2)
    ticks = sorted({PROTOCOLS[p].total_skills for p in known})
    axis.set_xticks(ticks, [str(t) for t in ticks])
    axis.set_xlabel("skills in the task")
    axis.set_ylabel("success % (95 % interval)")
    axis.set_ylim(-2, 102)
    _paper_markers(axis, report, known, colours)
    axis.set_title(f"{report.spec.suite}: success against number of skills "
                   "(lines: ours, markers: the paper)", fontsize=10)
    axis.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    figure.tight_layout()
    return figure


def success_by_protocol(report: Report):
    """Success % per protocol, one bar per agent with its 95 % interval as whiskers: the
    success figure of any environment (navigation's protocols have no skill counts)."""
    if not report.cells:
        return None
    figure, axis = plt.subplots(figsize=(7.2, 4.2))
    width = 0.8 / max(1, len(report.agents))
    positions = np.arange(len(report.protocols))
    for index, agent in enumerate(report.agents):
        cells = [report.cells.get((agent, p)) for p in report.protocols]
        rates = np.array([100 * c.success.estimate if c else np.nan for c in cells])
        low = np.array([100 * c.success.low if c else np.nan for c in cells])
        high = np.array([100 * c.success.high if c else np.nan for c in cells])
        errors = np.nan_to_num(np.stack([rates - low, high - rates]))
        axis.bar(positions + index * width, np.nan_to_num(rates), width, yerr=errors,
                 capsize=2, label=agent, color=f"C{index % 10}")
    axis.set_xticks(positions + width * (len(report.agents) - 1) / 2, report.protocols)
    axis.set_ylabel("success % (95 % interval)")
    axis.set_ylim(0, 105)
    axis.set_title(f"{report.spec.suite}: success per protocol")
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
    lengths = [c.length.estimate for c in report.cells.values()]
    if not any(value == value for value in lengths):  # every one NaN: nothing succeeded
        axis.set_ylim(0, 1)
        axis.set_yticks([])
        axis.text(0.5, 0.5, "no episode succeeded in any cell:\nno episode length to show",
                  transform=axis.transAxes, ha="center", va="center", fontsize=11)
    else:
        axis.legend(fontsize=7)
    figure.tight_layout()
    return figure


def training_curves(curves: dict[str, pd.DataFrame], agents: list[str]):
    """One panel per loss term (``curves``: term -> agent, seed, step, value): the mean over
    seeds against the step, the seeds' range as a band, for the agents that train that term."""
    terms = [term for term in LOSS_TERMS if term in curves and not curves[term].empty]
    return _curve_panels(curves, terms, agents, {},
                         "training loss per term (mean over seeds; band: range over seeds)")


SEPARATION_TERMS = ("analysis/probe_accuracy_skill", "analysis/probe_accuracy_knowledge",
                    "analysis/reconstruction_ratio_skill_to_knowledge",
                    "metrics/partner_distance_skill_part_to_skill_partner",
                    "metrics/partner_distance_knowledge_part_to_knowledge_partner",
                    "metrics/partner_distance_knowledge_part_to_skill_partner")
"""What shows SKILL's latent split forming: the analysis's probes and reconstruction ratio
(curves where units ran it during training, [analysis] every) and the partner distances that
every SKILL step logs."""
CEILING_OF = {term: term.replace("analysis/", "analysis/ceiling_")
              for term in SEPARATION_TERMS[:3]}
"""the hand-built encoder's value of each analysis term, drawn as its reference line"""


def separation_curves(curves: dict[str, pd.DataFrame], agents: list[str],
                      references: dict[str, float]):
    """The split over training (``curves``: term -> agent, seed, step, value), one panel per
    term that has two steps or more; ``references`` (term -> the hand-built encoder's value)
    as dashed lines. None when no term has a curve."""
    terms = [term for term in SEPARATION_TERMS
             if term in curves and curves[term]["step"].nunique() >= 2]
    return _curve_panels(curves, terms, agents, references,
                         "the latent split over training (mean over seeds; band: range; "
                         "dashed: the hand-built encoder's value)")


def _panel_grid(count: int):
    """A figure of ``count`` panels, three to a row; the grid's spare panels hidden."""
    columns = min(3, count)
    rows = -(-count // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.2 * rows),
                                squeeze=False)
    for axis in list(axes.flat)[count:]:
        axis.set_visible(False)
    return figure, axes


def _curve_panels(curves: dict[str, pd.DataFrame], terms: list[str], agents: list[str],
                  references: dict[str, float], title: str):
    if not terms:
        return None
    figure, axes = _panel_grid(len(terms))
    colours = _colours(agents)
    for axis, term in zip(axes.flat, terms, strict=False):
        table = curves[term]
        for agent in agents:
            own = table[table["agent"] == agent]
            if own.empty:
                continue
            by_step = own.groupby("step")["value"]
            steps = by_step.mean().index.to_numpy()
            axis.plot(steps, by_step.mean().to_numpy(), color=colours[agent], label=agent,
                      marker="o" if len(steps) <= 20 else None, markersize=3)
            axis.fill_between(steps, by_step.min().to_numpy(), by_step.max().to_numpy(),
                              color=colours[agent], alpha=0.15)
        if term in references:
            axis.axhline(references[term], color="grey", linestyle="--", linewidth=1)
        axis.set_title(term, fontsize=9)
        axis.set_xlabel("training step")
        axis.legend(fontsize=7)
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def episode_progress(report: Report):
    """One panel per protocol whose episodes recorded their progress: the share of all
    episodes that matched at least each share of their reference's events, a line per agent
    (the right end is the success rate). None when no cell recorded it (runs stored before
    it, navigation)."""
    protocols = progress_protocols(report)
    if not protocols:
        return None
    figure, axes = _panel_grid(len(protocols))
    colours = _colours(report.agents)
    levels = 100 * np.array(PROGRESS_THRESHOLDS)
    for axis, protocol in zip(axes.flat, protocols, strict=False):
        for agent in report.agents:
            cell = report.progress.get((agent, protocol))
            if cell is not None:
                axis.plot(levels, 100 * np.array(cell.reached), marker="o", markersize=3,
                          color=colours[agent], label=agent)
        axis.set_title(protocol, fontsize=9)
        axis.set_xlabel("reference's events matched, at least (%)")
        axis.set_ylabel("% of episodes")
        axis.set_ylim(0, 105)
        axis.legend(fontsize=7)
    figure.suptitle(f"{report.spec.suite}: how far the episodes got (seeds pooled)")
    figure.tight_layout()
    return figure


def reconstruction(image: np.ndarray, agent: str, seed: int, run_id: str):
    """The reconstruction grid a SKILL run logged, titled with its agent, seed and run, and a
    legend of what its rows show."""
    height, width = image.shape[:2]
    total = height + 120  # pixels at dpi 100: 80 above the grid for the title, 40 below
    across = max(width, 900)  # room for the title and the legend line on a narrow grid
    figure = plt.figure(figsize=(across / 100, total / 100))
    axis = figure.add_axes(((1 - width / across) / 2, 40 / total, width / across,
                            height / total))
    axis.imshow(image)
    axis.axis("off")
    figure.text(0.5, 0.985, f"{agent}, seed {seed} (run {run_id[:12]}): reconstructions of "
                "held-out demonstrations", ha="center", va="top", fontsize=11)
    figure.text(0.5, 0.01, "rows: ground truth; decoded from the full latent; from the "
                "knowledge part only; from the skill part only. Columns: one task each.",
                ha="center", va="bottom", fontsize=9)
    return figure
