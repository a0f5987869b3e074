"""Suite files of one agent and one seed on the 1,1 protocol, at the smoke preset's dataset
(the session's ``smoke_dataset``, so no test builds another), for tests that need a preset of
their own."""

from __future__ import annotations


def tiny_suite(name: str, agent: str, train: str, more: str = "") -> str:
    """The suite file's text: preset ``tiny`` with the [presets.tiny.train] lines ``train``
    and any further tables ``more``."""
    return f"""name = "{name}"
agents = ["{agent}"]
protocols = ["1,1"]
seeds = [0]
preset = "tiny"
[presets.tiny]
observation = "symbolic"
device = "cpu"
imitation_samples = 64
[presets.tiny.dataset]
num_samples = 256
test_references_per_skill = 2
[presets.tiny.eval]
episodes_scale = 0.05
[presets.tiny.train]
{train}{more}"""
