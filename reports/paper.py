"""The SKILL-IL paper's own figures (Tables I, II and III of skill-il.tex), to stand beside ours.

Success and imitation accuracy are in %, episode lengths in steps; None where the paper prints
"--". Tables I and II give one success and length per model without naming a protocol: their
figures sit in the column ``PRIMARY`` stands for (chosen per report, see reports.tables).
"""

from __future__ import annotations

from dataclasses import dataclass, field

PRIMARY = "*"
"""Stands for the one protocol a table without protocol columns is compared on."""


@dataclass(frozen=True)
class PaperRow:
    label: str
    """the model as the paper names it"""
    agent: str | None
    """our registered agent that re-implements it; None for a figure cited, not reproduced"""
    success: dict[str, float | None] = field(default_factory=dict)
    """protocol (or PRIMARY) -> success %"""
    length: dict[str, float | None] = field(default_factory=dict)
    """protocol (or PRIMARY) -> mean episode length"""
    imitation_accuracy: float | None = None
    note: str = ""


@dataclass(frozen=True)
class PaperDisentanglement:
    """Section IV-B of the paper: what its probes and part decoders measured."""

    probe_skill: float | None
    """% of task labels recovered from the skill part (None: not reported)"""
    probe_knowledge: float | None
    reconstruction_ratio: float
    """reconstruction loss from the skill part over that from the knowledge part"""


@dataclass(frozen=True)
class PaperTable:
    name: str
    caption: str
    rows: tuple[PaperRow, ...]
    disentanglement: PaperDisentanglement | None = None

    def row_for(self, agent: str) -> PaperRow | None:
        return next((row for row in self.rows if row.agent == agent), None)


# "99.2 % ... 12.7 %" (6 task labels) and "around 300 times lower" (section IV-B): CraftWorld.
CRAFTWORLD_DISENTANGLEMENT = PaperDisentanglement(99.2, 12.7, 300.0)


def _protocol_row(label: str, agent: str, figures: tuple[float | None, ...]) -> PaperRow:
    protocols = ("4-skills", "8-skills", "16-skills", "1,1", "2,2", "4,4")
    pairs = list(zip(figures[::2], figures[1::2], strict=True))
    return PaperRow(label, agent, {p: s for p, (s, _) in zip(protocols, pairs, strict=True)},
                    {p: n for p, (_, n) in zip(protocols, pairs, strict=True)})


TABLE_III = PaperTable(
    "Table III", "Comparing against SOTA in the craft world environment",
    (
        _protocol_row("CPV-NAÏVE", "cpv-naive",
                      (52.5, 82.3, 29.4, 157.9, 17.5, 328.9, 57.7, 36.0, 0.0, None, 0.0, None)),
        _protocol_row("CPV-FULL", "cpv-full",
                      (71.8, 83.3, 37.3, 142.8, 22.0, 295.8, 73.0, 69.3, 58.0, 270.2, 20.0,
                       379.8)),
        _protocol_row("SKILL", "skill",
                      (61.3, 63.3, 37.5, 132.7, 20.0, 277.8, 80.0, 53.3, 55.0, 103.1, 26.3,
                       198.1)),
    ),
    CRAFTWORLD_DISENTANGLEMENT,
)


def _single_row(label: str, agent: str | None, success: float | None, length: float | None,
                accuracy: float | None = None, note: str = "") -> PaperRow:
    return PaperRow(label, agent, {PRIMARY: success}, {PRIMARY: length}, accuracy, note)


TABLE_I = PaperTable(
    "Table I", "Ablation study (CraftWorld). FS: fixed sampling; DL: dynamic loss weighting",
    (
        _single_row("CPV-FULL", "cpv-full", 65.0, 69.31, 66.42),
        _single_row("SKILL-no O_t", "skill-no-ot", 65.0, 26.95, 64.18),
        _single_row("SKILL", "skill", 84.0, 19.77, 70.61),
        _single_row("SKILL+FS", "skill-fs", 89.0, 19.52, 70.89),
        _single_row("SKILL+FS+DL", "skill-fs-dl", 94.0, 17.88, 70.62),
    ),
    CRAFTWORLD_DISENTANGLEMENT,
)

BEYOND_PAPER = {
    "cpv-additive": "CPV-full's losses with our plan encoder, g(a, b) = h(b) - h(a) with h's "
                    "features summed over the grid (plan vectors add up exactly); not in the "
                    "paper, which has no figure for it",
}
"""Agents of ours that no table of the paper has: the report marks their rows and says why."""


def _agent_label(agent: str) -> str:
    """skill-fs-dl -> SKILL+FS+DL: the paper's name of a SKILL variant."""
    return agent.upper().replace("-", "+")


def _reference_rows(entries: list[dict]) -> tuple[PaperRow, ...]:
    """Paper rows from a suite's ``reference_results`` (fractions there, % here): an entry with
    per-agent figures gives a row per agent; one with a single figure is a row of its own,
    marked "cited, not reproduced" when it was not (a figure no agent here re-implements)."""
    ours, cited = [], []
    for entry in entries:
        success, length = entry.get("success_rate"), entry.get("episode_length")
        if isinstance(success, dict):
            lengths = length if isinstance(length, dict) else {}
            ours += [_single_row(_agent_label(agent), agent, round(100 * rate, 2),
                                 lengths.get(agent)) for agent, rate in success.items()]
        elif success is not None:
            cited.append(_single_row(entry.get("row", entry["label"]), None,
                                     round(100 * success, 2), length,
                                     note="" if entry.get("reproduced") else
                                     "cited, not reproduced"))
    return tuple(ours + cited)


def _suite_references(suite: str) -> list[dict]:
    """The ``reference_results`` of a built-in suite file (read as TOML: no suite loading)."""
    import tomllib
    from importlib import resources

    text = (resources.files("benchmark") / "suites" / f"{suite}.toml").read_text()
    return list(tomllib.loads(text).get("reference_results", []))


# The one copy of Table II's figures is the nav suite file's reference_results, which `bench run`
# also logs with every nav suite run.
TABLE_II = PaperTable(
    "Table II", "Ablation study for the navigation environment. KL: larger knowledge "
    "partition; SL: larger skill partition", _reference_rows(_suite_references("nav")),
    # The paper gives only the ratio for navigation ("around 250 times lower").
    PaperDisentanglement(None, None, 250.0))
