"""Figures and intervals a reviewer accepts: success intervals never narrower than Wilson's,
the paper's figures as labelled markers, readable legends, an episode-length figure that says
when nothing succeeded, a success figure for any environment, loss curves compared one term at
a time, and a reconstruction grid that names its run and seed."""

from __future__ import annotations

import dataclasses

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from benchmark.protocols import wilson_interval
from reports import figures
from reports.aggregates import episode_interval, success_interval
from reports.tables import build_report, cells_frame, spec_for, to_markdown
from tests.test_reports import golden_report, synthetic


def test_few_failed_episodes_keep_the_wilson_width():
    failures = [np.zeros(3), np.zeros(3), np.zeros(3)]
    booted = episode_interval(failures, reps=500)
    floored = success_interval(failures, reps=500)
    assert (booted.low, booted.high) == (0.0, 0.0)  # what the bare bootstrap claims
    assert floored.estimate == 0.0 and floored.low == 0.0
    assert floored.high == pytest.approx(wilson_interval(0, 9)[1]) and floored.high > 0.29


def test_wide_bootstrap_is_kept():
    spread = [np.ones(20), np.zeros(20)]  # seeds disagree: wider than the pooled Wilson
    floored = success_interval(spread, reps=500)
    booted = episode_interval(spread, reps=500)
    assert (floored.low, floored.high) == (booted.low, booted.high)


def _labels(figure) -> list[str]:
    return [text.get_text() for axis in figure.axes if axis.get_legend()
            for text in axis.get_legend().get_texts()]


def test_success_vs_skills_draws_the_paper_with_readable_legend():
    figure = figures.success_by_skills(golden_report())
    labels = _labels(figure)
    plt.close(figure)
    assert "cpv-naive: two tasks composed (a,a)" in labels
    assert "paper Table III: CPV-FULL, n skills in a row" in labels
    assert "paper Table III: SKILL, two tasks composed (a,a)" in labels
    assert not any(label.endswith(" (a,a)") and ":" not in label for label in labels)


def _failed_report():
    episodes, runs = synthetic(["cpv-naive"], ["4-skills", "1,1"])
    episodes = episodes.assign(success=False)
    return build_report(spec_for("sota"), "smoke", episodes, runs, reps=200, seed=0)


def test_episode_length_figure_says_nothing_succeeded():
    figure = figures.episode_lengths(_failed_report())
    texts = [text.get_text() for text in figure.axes[0].texts]
    plt.close(figure)
    assert any("no episode succeeded" in text for text in texts)


def test_success_per_protocol_for_navigation():
    report = _failed_report()
    nav = dataclasses.replace(report, protocols=["nav-a", "nav-b"], cells={
        ("cpv-naive", "nav-a"): report.cells["cpv-naive", "4-skills"],
        ("cpv-naive", "nav-b"): dataclasses.replace(report.cells["cpv-naive", "1,1"],
                                                    protocol="nav-b")})
    assert figures.success_by_skills(nav) is None  # no skill counts to draw against
    figure = figures.success_by_protocol(nav)
    ticks = [tick.get_text() for tick in figure.axes[0].get_xticklabels()]
    bars = figure.axes[0].patches
    plt.close(figure)
    assert ticks == ["nav-a", "nav-b"] and len(bars) == 2


def test_training_curves_compare_one_term_at_a_time():
    def curve(agent, scale):
        return pd.DataFrame({"agent": agent, "seed": 0, "step": [1, 2, 3],
                             "value": scale * np.array([3.0, 2.0, 1.0])})

    curves = {"losses/action": pd.concat([curve("cpv-full", 1), curve("skill", 2)]),
              "losses/reconstruction": curve("skill", 5),
              "losses/total": pd.concat([curve("cpv-full", 9), curve("skill", 9)])}
    figure = figures.training_curves(curves, ["cpv-full", "skill"])
    shown = [axis for axis in figure.axes if axis.get_visible()]
    titles = [axis.get_title() for axis in shown]
    per_panel = [len(axis.get_lines()) for axis in shown]
    plt.close(figure)
    assert titles == ["losses/action", "losses/reconstruction"]  # never losses/total
    assert per_panel == [2, 1]


def test_separation_curves_draw_the_terms_that_have_a_curve():
    """A term analysed at two steps or more is a panel, with its ceiling dashed; one analysed
    once (a unit without [analysis] every) is not; nothing to draw is None."""
    def points(steps, agent="skill-fs-dl"):
        return pd.DataFrame({"agent": agent, "seed": 0, "step": steps,
                             "value": np.linspace(0.6, 0.3, len(steps))})

    ratio = "analysis/reconstruction_ratio_skill_to_knowledge"
    curves = {"analysis/probe_accuracy_knowledge": points([600, 1200, 1800]),
              ratio: points([600, 1200, 1800]),
              "analysis/probe_accuracy_skill": points([2400])}
    figure = figures.separation_curves(curves, ["skill-fs-dl"], {ratio: 2.9})
    shown = [axis for axis in figure.axes if axis.get_visible()]
    titles = [axis.get_title() for axis in shown]
    dashed = [[line.get_linestyle() for line in axis.get_lines()].count("--") for axis in shown]
    plt.close(figure)
    assert titles == ["analysis/probe_accuracy_knowledge", ratio]
    assert dashed == [0, 1]
    assert figures.separation_curves({"analysis/probe_accuracy_skill": points([2400])},
                                     ["skill-fs-dl"], {}) is None


def test_reconstruction_names_agent_seed_and_rows():
    figure = figures.reconstruction(np.zeros((300, 500, 3)), "skill", 2, "abcdef0123456789")
    texts = " ".join(text.get_text() for text in figure.texts)
    plt.close(figure)
    assert "skill, seed 2 (run abcdef012345)" in texts
    assert "knowledge part only" in texts and "skill part only" in texts


def _progress_report():
    """cpv-naive's 4-skills episodes with known progress (one success, four failures), and
    1,1 episodes stored before the progress columns existed (NaN)."""
    episodes = pd.DataFrame({
        "agent": "cpv-naive", "seed": [0, 0, 0, 0, 0, 1, 1],
        "protocol": ["4-skills"] * 5 + ["1,1"] * 2,
        "episode": [0, 1, 2, 3, 4, 0, 1],
        "success": [True, False, False, False, False, True, False],
        "length": [40, 120, 120, 120, 120, 30, 90],
        "events_matched": [8, 0, 2, 5, 0, np.nan, np.nan],
        "events_required": [8, 8, 8, 10, 4, np.nan, np.nan]})
    runs = pd.DataFrame({"agent": ["cpv-naive"] * 2, "seed": [0, 1],
                         "imitation_accuracy": 0.6, "train_seconds": 1.0, "eval_seconds": 1.0,
                         "samples_per_second": 1.0})
    return build_report(spec_for("sota"), "smoke", episodes, runs, reps=50, seed=0)


def test_failed_episodes_progress_is_counted_from_the_episodes():
    report = _progress_report()
    assert set(report.progress) == {("cpv-naive", "4-skills")}  # 1,1 recorded none
    cell = report.progress["cpv-naive", "4-skills"]
    # Shares matched: 1, 0, 0.25, 0.5, 0.
    expected = [1.0, 0.6, 0.6, 0.4, 0.4, 0.4, 0.2, 0.2, 0.2, 0.2, 0.2]
    assert cell.reached == pytest.approx(expected)
    assert cell.failed == 4
    assert cell.failed_share_matched == pytest.approx((0 + 0.25 + 0.5 + 0) / 4)
    assert cell.failed_none_matched == pytest.approx(0.5)
    markdown = to_markdown(report)
    assert "## How far the failed episodes got" in markdown
    assert "| cpv-naive | 18.8 / 50.0 (4) |" in markdown
    cells = cells_frame(report).set_index("protocol")
    assert cells.loc["4-skills", "failed_share_matched"] == pytest.approx(0.1875)
    assert np.isnan(cells.loc["1,1", "failed_none_matched"])
    figure = figures.episode_progress(report)
    line = figure.axes[0].get_lines()[0]
    plt.close(figure)
    assert list(line.get_xdata()) == pytest.approx([10 * k for k in range(11)])
    assert list(line.get_ydata()) == pytest.approx([100 * v for v in expected])


def test_no_progress_figure_without_the_columns():
    assert figures.episode_progress(golden_report()) is None
    assert "How far the failed" not in to_markdown(golden_report())
