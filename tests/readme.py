"""The README's example commands, read from the README itself, so that a test of an example
fails when the README's line changes rather than testing a copy of it."""

from __future__ import annotations

from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_command(start: str) -> list[str]:
    """The arguments after `bench` of the README's first line that starts with ``start``, its
    trailing `# comment` left out."""
    line = next(text for text in README.read_text().splitlines() if text.startswith(start))
    words = line.split("#")[0].split()
    assert words[0] == "bench", line
    return words[1:]
