"""The paper's tables rebuilt from per-episode results: cells with intervals, aggregates across
protocols, and the paper's figures beside ours; rendered as Markdown, LaTeX and CSV.

Everything here is a pure function of the episode and run tables (no tracking store), so that a
golden test can pin the layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from benchmark.protocols import PROTOCOLS
from reports.aggregates import (
    DEFAULT_REPS,
    NAN_INTERVAL,
    Interval,
    episode_interval,
    interquartile_mean,
    optimality_gap,
    probability_of_improvement,
    stratified_interval,
    success_interval,
)
from reports.paper import (
    BEYOND_PAPER,
    PRIMARY,
    TABLE_I,
    TABLE_II,
    TABLE_III,
    PaperRow,
    PaperTable,
)
from reports.store import ANALYSIS_COLUMNS, PARTNER_DISTANCES


@dataclass(frozen=True)
class ReportSpec:
    suite: str
    paper: PaperTable | None
    primary_protocol: str | None = None
    """the protocol the paper's protocol-less figures sit in (None: the report's first)"""
    note: str = ""


SPECS = {
    "sota": ReportSpec("sota", TABLE_III),
    "ablation": ReportSpec(
        "ablation", TABLE_I, "1,1",
        "The paper's Table I names no protocol; its success and episode length stand beside "
        "our 1,1 column (their lengths, 17.9 to 69.3 steps, fit short composed tasks)."),
    "nav": ReportSpec(
        "nav", TABLE_II, None,
        "The paper's Table II names no protocol; its figures stand beside the report's first "
        "protocol. The previous state of the art (94.6 %) is cited, not reproduced."),
}


def spec_for(suite: str) -> ReportSpec:
    """The built-in suites' specs; any other suite is reported without paper figures."""
    return SPECS.get(suite, ReportSpec(suite, None))


@dataclass(frozen=True)
class Cell:
    """One agent on one protocol: success and mean length of successes, each with its 95 %
    interval over seeds and episodes."""

    agent: str
    protocol: str
    success: Interval
    length: Interval
    seeds: int
    episodes: int


@dataclass(frozen=True)
class AgentSummary:
    agent: str
    seeds: int
    imitation_accuracy: Interval
    iqm: Interval
    """interquartile mean of per-seed success rates across protocols"""
    optimality_gap: Interval
    train_seconds: float
    eval_seconds: float
    samples_per_second: float
    analysis: dict[str, Interval] = field(default_factory=dict)
    """the split's ANALYSIS_COLUMNS, mean over the seeds that logged each"""


@dataclass(frozen=True)
class Improvement:
    better: str
    than: str
    probability: Interval


PROGRESS_THRESHOLDS = tuple(k / 10 for k in range(11))
"""shares of the reference's events at which the progress curve is read"""


@dataclass(frozen=True)
class EpisodeProgress:
    """How far one agent's episodes of one protocol got toward success, pooled over seeds:
    the share of its reference's events each episode matched (episodes.csv's events_matched
    of events_required: the inclusion criterion's own count, order-free as the task is)."""

    agent: str
    protocol: str
    reached: tuple[float, ...]
    """share of all episodes that matched at least PROGRESS_THRESHOLDS[i] of their events"""
    failed: int
    """episodes that failed by the run's success criterion"""
    failed_share_matched: float
    """mean share of their reference's events that the failed episodes matched (NaN: none
    failed)"""
    failed_none_matched: float
    """share of the failed episodes that matched none of their events (NaN: none failed)"""


PROGRESS_COLUMNS = ("events_matched", "events_required")
"""episodes.csv's progress columns (CraftWorld runs; absent from runs stored before them)"""


@dataclass
class Report:
    spec: ReportSpec
    preset: str
    agents: list[str]
    protocols: list[str]
    cells: dict[tuple[str, str], Cell]
    summaries: dict[str, AgentSummary]
    improvements: list[Improvement]
    provenance: dict[str, str] = field(default_factory=dict)
    figures: list[str] = field(default_factory=list)
    reps: int = DEFAULT_REPS
    seed: int = 0
    progress: dict[tuple[str, str], EpisodeProgress] = field(default_factory=dict)
    """(agent, protocol) -> how far its episodes got, where every episode recorded it"""

    @property
    def primary_protocol(self) -> str:
        return self.spec.primary_protocol or self.protocols[0]


def protocol_order(names: list[str]) -> list[str]:
    """The harness's protocols in their registry order, then any other (navigation) by name."""
    known = [name for name in PROTOCOLS if name in names]
    return known + sorted(set(names) - set(known))


def _cell(agent: str, protocol: str, episodes: pd.DataFrame, reps: int,
          seed: list[int]) -> Cell:
    by_seed = [group for _, group in episodes.groupby("seed", sort=True)]
    success = [group["success"].to_numpy(float) for group in by_seed]
    lengths = [group["length"].to_numpy(float) for group in by_seed]
    return Cell(agent, protocol,
                success_interval(success, reps=reps, seed=[*seed, 0]),
                episode_interval(lengths, success, reps=reps, seed=[*seed, 1]),
                len(by_seed), len(episodes))


def build_cells(episodes: pd.DataFrame, agents: list[str], protocols: list[str],
                reps: int = DEFAULT_REPS, seed: int = 0) -> dict[tuple[str, str], Cell]:
    """One cell per (agent, protocol) that has episodes."""
    cells = {}
    groups = dict(tuple(episodes.groupby(["agent", "protocol"], sort=False)))
    for a, agent in enumerate(agents):
        for p, protocol in enumerate(protocols):
            if (agent, protocol) in groups:
                cells[agent, protocol] = _cell(agent, protocol, groups[agent, protocol], reps,
                                               [seed, a, p])
    return cells


def _progress(agent: str, protocol: str, episodes: pd.DataFrame) -> EpisodeProgress:
    share = (episodes["events_matched"].to_numpy(float)
             / np.maximum(episodes["events_required"].to_numpy(float), 1))
    reached = tuple(float((share >= level).mean()) for level in PROGRESS_THRESHOLDS)
    failed = ~episodes["success"].to_numpy(bool)
    if not failed.any():
        return EpisodeProgress(agent, protocol, reached, 0, math.nan, math.nan)
    return EpisodeProgress(agent, protocol, reached, int(failed.sum()),
                           float(share[failed].mean()), float((share[failed] == 0).mean()))


def build_progress(episodes: pd.DataFrame, agents: list[str], protocols: list[str]
                   ) -> dict[tuple[str, str], EpisodeProgress]:
    """How far each (agent, protocol)'s episodes got, for the cells whose episodes all
    recorded it (none for runs stored before the columns, or for navigation)."""
    if not set(PROGRESS_COLUMNS) <= set(episodes):
        return {}
    progress = {}
    for (agent, protocol), group in episodes.groupby(["agent", "protocol"], sort=False):
        if agent in agents and protocol in protocols and \
                not group[list(PROGRESS_COLUMNS)].isna().any().any():
            progress[agent, protocol] = _progress(agent, protocol, group)
    return progress


def success_matrix(episodes: pd.DataFrame, agent: str, protocols: list[str]) -> np.ndarray:
    """(seeds, protocols) success rates of an agent's seeds that ran every protocol."""
    rates = (episodes[episodes["agent"] == agent]
             .groupby(["seed", "protocol"])["success"].mean().unstack("protocol"))
    return rates.reindex(columns=protocols).dropna().to_numpy(float)


def _over_seeds(values: pd.Series, reps: int, seed: list[int]) -> Interval:
    """Mean of one number per seed, with a bootstrap interval over the seeds."""
    per_seed = values.dropna().to_numpy(float)
    if not len(per_seed):
        return NAN_INTERVAL
    return episode_interval([per_seed[i : i + 1] for i in range(len(per_seed))], reps=reps,
                            seed=seed)


def _summary(agent: str, index: int, episodes: pd.DataFrame, runs: pd.DataFrame,
             protocols: list[str], reps: int, seed: int) -> AgentSummary:
    scores = success_matrix(episodes, agent, protocols)
    own = runs[runs["agent"] == agent]
    analysis = {column: _over_seeds(own[column], reps, [seed, index, 6, i])
                for i, column in enumerate(ANALYSIS_COLUMNS) if column in own}
    return AgentSummary(
        agent, int(own["seed"].nunique()),
        _over_seeds(own["imitation_accuracy"], reps, [seed, index, 2]),
        stratified_interval(scores, interquartile_mean, reps, [seed, index, 3]),
        stratified_interval(scores, optimality_gap, reps, [seed, index, 4]),
        float(own["train_seconds"].mean()), float(own["eval_seconds"].mean()),
        float(own["samples_per_second"].mean()),
        {column: value for column, value in analysis.items() if not math.isnan(value.estimate)})


def build_report(spec: ReportSpec, preset: str, episodes: pd.DataFrame, runs: pd.DataFrame,
                 agents: list[str] | None = None, reps: int = DEFAULT_REPS,
                 seed: int = 0) -> Report:
    """Cells, per-agent aggregates and each agent's probability of improving on the first."""
    agents = agents or list(dict.fromkeys(episodes["agent"]))
    protocols = protocol_order(list(dict.fromkeys(episodes["protocol"])))
    summaries = {agent: _summary(agent, i, episodes, runs, protocols, reps, seed)
                 for i, agent in enumerate(agents)}
    baseline = agents[0]
    improvements = [
        Improvement(agent, baseline, probability_of_improvement(
            success_matrix(episodes, agent, protocols),
            success_matrix(episodes, baseline, protocols), reps, [seed, i, 5]))
        for i, agent in enumerate(agents) if agent != baseline]
    return Report(spec, preset, agents, protocols,
                  build_cells(episodes, agents, protocols, reps, seed), summaries,
                  improvements, reps=reps, seed=seed,
                  progress=build_progress(episodes, agents, protocols))


# --- formatting ----------------------------------------------------------------------------
def _number(value: float | None, scale: float = 1.0, digits: int = 1) -> str:
    return "-" if value is None or math.isnan(value) else f"{scale * value:.{digits}f}"


def interval_text(interval: Interval, scale: float = 1.0, digits: int = 1) -> str:
    """"estimate [low, high]" at ``scale`` (100: per cent); "-" where there is no estimate."""
    if math.isnan(interval.estimate):
        return "-"
    return (f"{_number(interval.estimate, scale, digits)} [{_number(interval.low, scale, digits)}, "
            f"{_number(interval.high, scale, digits)}]")


def cell_text(cell: Cell | None) -> str:
    if cell is None:
        return "-"
    return (f"{interval_text(cell.success, 100)} / {interval_text(cell.length)} "
            f"({cell.seeds} seeds, {cell.episodes} ep.)")


def _published(value: float | None) -> str:
    """A paper figure as printed there (str keeps 26.95 and 52.5 as they are)."""
    return "-" if value is None else str(value)


def paper_figures(row: PaperRow | None, protocol: str,
                  primary: str) -> tuple[float | None, float | None] | None:
    """(success %, length) the paper gives for this protocol's column, or None. A table without
    protocol columns (PRIMARY) stands beside the report's primary protocol only."""
    if row is None:
        return None
    key = PRIMARY if PRIMARY in row.success else protocol
    if (key == PRIMARY and protocol != primary) or key not in row.success:
        return None
    return row.success[key], row.length.get(key)


def _paper_figure(row: PaperRow, protocol: str, primary: str) -> str:
    figures = paper_figures(row, protocol, primary)
    return "-" if figures is None else f"{_published(figures[0])} / {_published(figures[1])}"


def _paper_label(row: PaperRow) -> str:
    note = f" ({row.note})" if row.note else ""
    return f"paper: {row.label}{note}"


BEYOND_MARK = "†"
"""Marks an agent row that is beyond the paper (reports.paper.BEYOND_PAPER)."""


def agent_label(agent: str) -> str:
    """An agent's name in a table, marked when the paper has no such model."""
    return f"{agent} {BEYOND_MARK}" if agent in BEYOND_PAPER else agent


def beyond_paper_notes(report: Report) -> list[str]:
    """One footnote per marked agent of the report."""
    return [f"{BEYOND_MARK} {agent}: beyond the paper. {BEYOND_PAPER[agent]}."
            for agent in report.agents if agent in BEYOND_PAPER]


def table_rows(report: Report) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the main table: our agents, then the paper's rows."""
    header = ["agent", "imitation acc. %", *report.protocols]
    rows = []
    for agent in report.agents:
        summary = report.summaries[agent]
        rows.append([agent_label(agent),
                     f"{interval_text(summary.imitation_accuracy, 100)} ({summary.seeds} seeds)",
                     *(cell_text(report.cells.get((agent, p))) for p in report.protocols)])
    for row in report.spec.paper.rows if report.spec.paper else ():
        rows.append([_paper_label(row), _published(row.imitation_accuracy),
                     *(_paper_figure(row, p, report.primary_protocol)
                       for p in report.protocols)])
    return header, rows


def aggregate_rows(report: Report) -> tuple[list[str], list[list[str]]]:
    header = ["agent", "seeds", "IQM success %", "optimality gap %", "train s / seed",
              "eval s / seed", "samples/s"]
    rows = [[s.agent, str(s.seeds), interval_text(s.iqm, 100), interval_text(s.optimality_gap, 100),
             f"{s.train_seconds:.1f}", f"{s.eval_seconds:.1f}", f"{s.samples_per_second:.0f}"]
            for s in report.summaries.values()]
    return header, rows


def improvement_rows(report: Report) -> tuple[list[str], list[list[str]]]:
    header = ["agent X", "agent Y", "P(X > Y) %"]
    return header, [[i.better, i.than, interval_text(i.probability, 100)]
                    for i in report.improvements]


def disentanglement_rows(report: Report) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the analysis table: agents that ran it, then the paper's figures."""
    header = ["agent", "seeds", "probe, skill part %", "probe, knowledge part %", "chance %",
              "reconstruction ratio, skill / knowledge", "ratio of a perfect split (ceiling)"]
    rows = []
    for s in report.summaries.values():
        if not s.analysis:
            continue
        part = s.analysis.get
        rows.append([s.agent, str(s.seeds),
                     *(interval_text(part(column, NAN_INTERVAL), 100)
                       for column in ("probe_skill", "probe_knowledge", "probe_chance")),
                     *(interval_text(part(column, NAN_INTERVAL), 1, digits=2)
                       for column in ("reconstruction_ratio", "ratio_ceiling"))])
    paper = report.spec.paper.disentanglement if report.spec.paper else None
    if rows and paper:
        rows.append(["paper (section IV-B)", "-", _published(paper.probe_skill),
                     _published(paper.probe_knowledge), "-",
                     f"about {paper.reconstruction_ratio:.0f}", "-"])
    return header, rows


def separation_rows(report: Report) -> tuple[list[str], list[list[str]]]:
    """(header, rows) beside the analysis table: the probes without per-dimension
    standardisation and the partner distances, for the agents that logged them."""
    probes = ("probe_skill_unstandardised", "probe_knowledge_unstandardised")
    distances = tuple(f"distance_{name}" for name in PARTNER_DISTANCES)
    header = ["agent", "probe unstandardised, skill part %",
              "probe unstandardised, knowledge part %",
              *(name.replace("_part_to_", " part to ").replace("_partner", " partner")
                for name in PARTNER_DISTANCES)]
    rows = []
    for s in report.summaries.values():
        if not any(column in s.analysis for column in (*probes, *distances)):
            continue
        part = s.analysis.get
        rows.append([s.agent,
                     *(interval_text(part(column, NAN_INTERVAL), 100) for column in probes),
                     *(interval_text(part(column, NAN_INTERVAL), 1, digits=2)
                       for column in distances)])
    return header, rows


def progress_protocols(report: Report) -> list[str]:
    """The report's protocols in which some agent's episodes recorded their progress."""
    return [p for p in report.protocols
            if any((agent, p) in report.progress for agent in report.agents)]


def progress_rows(report: Report) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the failed episodes' progress: per agent, per protocol that recorded
    it, the mean share of the reference's events matched and the share that matched none."""
    protocols = progress_protocols(report)
    rows = []
    for agent in report.agents:
        cells = [report.progress.get((agent, p)) for p in protocols]
        if not any(cells):
            continue
        rows.append([agent, *(_progress_text(cell) for cell in cells)])
    return ["agent", *protocols], rows


def _progress_text(cell: EpisodeProgress | None) -> str:
    if cell is None:
        return "-"
    if not cell.failed:
        return "none failed"
    return (f"{_number(cell.failed_share_matched, 100)} / "
            f"{_number(cell.failed_none_matched, 100)} "
            f"({cell.failed})")


def markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    """A Markdown table's lines: the header, its rule, a line per row."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def to_markdown(report: Report) -> str:
    spec = report.spec
    title = f"{spec.paper.name}: " if spec.paper else ""
    lines = [f"# {title}suite {spec.suite} (preset {report.preset})", ""]
    if spec.paper:
        lines += [f"Beside the SKILL-IL paper's {spec.paper.name} ({spec.paper.caption}).", ""]
    lines += [
        "Each cell: success % [95 % interval] / mean episode length of successes [95 % "
        "interval] (seeds, episodes). Intervals: percentile bootstrap over seeds, then over "
        f"episodes within each seed ({report.reps} resamples, seed {report.seed}); a success "
        "interval is widened to at least the Wilson score interval of its episodes pooled, so "
        "a few episodes never give a zero-width interval. Checkpoint: "
        "the last of training. Imitation accuracy: mean over seeds [bootstrap over seeds].", ""]
    if spec.note:
        lines += [spec.note, ""]
    lines += markdown_table(*table_rows(report))
    notes = beyond_paper_notes(report)
    if notes:
        lines += ["", *notes]
    lines += ["", "## Aggregates over protocols", "",
              "IQM and optimality gap of per-seed success rates over the protocols "
              f"{', '.join(report.protocols)}, with stratified-bootstrap intervals (seeds "
              "redrawn within each protocol). Times are means over seeds.", ""]
    lines += markdown_table(*aggregate_rows(report))
    if report.improvements:
        lines += ["", "## Probability of improvement", "",
                  "P(X > Y): the chance that a seed of X beats a seed of Y on a protocol drawn "
                  "at random (ties count half), with a stratified-bootstrap interval.", ""]
        lines += markdown_table(*improvement_rows(report))
    analysis_header, analysis_rows = disentanglement_rows(report)
    if analysis_rows:
        lines += ["", "## Disentanglement", "",
                  "The analysis at the end of every SKILL run (paper section IV-B): with the "
                  "encoder frozen, a probe recovers the task label from each part of the latent "
                  "on held-out embeddings, and a decoder per part reconstructs the frames. A "
                  "ratio above 1 means the knowledge part reconstructs the world better than "
                  "the skill part. The ceiling: the same probes and decoders on a hand-built, "
                  "perfectly split encoder of the same frames (the largest ratio this analysis "
                  "can show). Mean over seeds [bootstrap over seeds].", ""]
        lines += markdown_table(analysis_header, analysis_rows)
    separation_header, separation = separation_rows(report)
    if separation:
        lines += ["", "The same runs: the probes without per-dimension standardisation, and "
                  "the partner distances at the last logged train step (a part's distance "
                  "to the partner over its distance to a random sample, 32 samples: 1 is no "
                  "closer than a stranger; a split has each part near its own partner).", ""]
        lines += markdown_table(separation_header, separation)
    progress_header, progress = progress_rows(report)
    if progress:
        lines += ["", "## How far the failed episodes got", "",
                  "Each cell: of the episodes that failed, the mean share of their reference's "
                  "events matched % / the share that matched none % (failed episodes, seeds "
                  "pooled). An event is one count change of the reference (tree -1, sticks "
                  "+1); success matches them all, in any order. Low shares say an agent fails "
                  "early in a task, high ones that it misses a part; episode-progress.png draws, "
                  "per protocol, the share of all episodes that matched at least each share "
                  "of their events.", ""]
        lines += markdown_table(progress_header, progress)
    if report.provenance:
        lines += ["", "## Provenance", ""]
        lines += [f"- {key}: {value}" for key, value in report.provenance.items()]
    if report.figures:
        lines += ["", "## Figures", ""]
        lines += [f"![{name}]({name})" for name in report.figures]
    return "\n".join(lines) + "\n"


_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#",
                  "_": r"\_", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}",
                  "^": r"\textasciicircum{}", BEYOND_MARK: r"\dag{}"}


def _latex(text: str) -> str:
    return "".join(_LATEX_SPECIAL.get(char, char) for char in text)


def to_latex(report: Report) -> str:
    header, rows = table_rows(report)
    caption = (f"{report.spec.paper.name} rebuilt: suite {report.spec.suite}, preset "
               f"{report.preset}" if report.spec.paper else
               f"Suite {report.spec.suite}, preset {report.preset}")
    lines = [r"\begin{table*}[th]", r"\centering", r"\resizebox{\textwidth}{!}{%",
             r"\begin{tabular}{" + "l" * len(header) + "}", r"\hline",
             " & ".join(_latex(h) for h in header) + r" \\ \hline"]
    lines += [" & ".join(_latex(cell) for cell in row) + r" \\" for row in rows]
    lines += [r"\hline", r"\end{tabular}%", "}",
              r"\caption{" + _latex(caption) + ". Success \\% [95 \\% interval] / episode "
              "length [95 \\% interval] (seeds, episodes)."
              + "".join(" " + _latex(note) for note in beyond_paper_notes(report)) + "}",
              r"\label{tab:skill-bench-" + report.spec.suite + "}", r"\end{table*}"]
    return "\n".join(lines) + "\n"


def cells_frame(report: Report) -> pd.DataFrame:
    """The cells as numbers (success as a fraction), with the paper's figures (%) beside."""
    rows = []
    for (agent, protocol), cell in report.cells.items():
        paper = paper_figures(report.spec.paper.row_for(agent) if report.spec.paper else None,
                              protocol, report.primary_protocol) or (None, None)
        rows.append({
            "agent": agent, "protocol": protocol,
            "success": cell.success.estimate, "success_low": cell.success.low,
            "success_high": cell.success.high, "length": cell.length.estimate,
            "length_low": cell.length.low, "length_high": cell.length.high,
            "seeds": cell.seeds, "episodes": cell.episodes,
            "paper_success_percent": paper[0], "paper_length": paper[1],
            **_progress_columns(report.progress.get((agent, protocol))),
        })
    return pd.DataFrame(rows)


def _progress_columns(cell: EpisodeProgress | None) -> dict[str, float]:
    if cell is None:
        return {"failed_share_matched": math.nan, "failed_none_matched": math.nan}
    return {"failed_share_matched": cell.failed_share_matched,
            "failed_none_matched": cell.failed_none_matched}


def aggregates_frame(report: Report) -> pd.DataFrame:
    rows = []
    for s in report.summaries.values():
        rows.append({"agent": s.agent, "seeds": s.seeds,
                     "imitation_accuracy": s.imitation_accuracy.estimate,
                     "iqm": s.iqm.estimate, "iqm_low": s.iqm.low, "iqm_high": s.iqm.high,
                     "optimality_gap": s.optimality_gap.estimate,
                     "optimality_gap_low": s.optimality_gap.low,
                     "optimality_gap_high": s.optimality_gap.high,
                     "train_seconds": s.train_seconds, "eval_seconds": s.eval_seconds,
                     "samples_per_second": s.samples_per_second,
                     **{column: value.estimate for column, value in s.analysis.items()}})
    return pd.DataFrame(rows)
