"""Every registered agent, tested through the registry (a new agent needs no new test)."""

from __future__ import annotations

import hashlib
import json
import math
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from benchmark import agents
from benchmark.agents import (
    Agent,
    agent_config_fields,
    available_agents,
    get_agent,
    load_checkpoint,
    make_config,
    register_agent,
    save_checkpoint,
)
from benchmark.craftworld.env import ENV_VERSION
from benchmark.data.batches import FRAME_KEYS as BATCH_FRAME_KEYS
from benchmark.data.batches import MODES, PARTNER_KEYS
from benchmark.errors import BenchError

IMAGE_SHAPE = (3, 33, 30)
SYMBOLIC_SHAPE = (9, 11, 10)
SHAPES = [IMAGE_SHAPE, SYMBOLIC_SHAPE]
# Every key a training batch can carry: agents that need no partners ignore the partner targets.
FRAME_KEYS = BATCH_FRAME_KEYS + PARTNER_KEYS
AGENT_NAMES = available_agents()


def random_batch(shape: tuple[int, int, int], size: int = 8, seed: int = 0) -> dict:
    generator = torch.Generator().manual_seed(seed)
    batch = {key: torch.rand((size, *shape), generator=generator) for key in FRAME_KEYS}
    batch["action"] = torch.randint(0, agents.NUM_ACTIONS, (size,), generator=generator)
    batch["mode"] = torch.randint(0, len(MODES), (size,), generator=generator)
    batch["ref_mode"] = torch.randint(0, len(MODES), (size,), generator=generator)
    return batch


def build(name: str, shape=IMAGE_SHAPE, seed: int = 0, **overrides) -> Agent:
    return get_agent(name)(make_config(name, overrides), shape, device="cpu", seed=seed)


def logits_of(agent: Agent, batch: dict) -> torch.Tensor:
    agent.seed_acting(0)  # what a protocol does before its rollouts
    task = agent.encode_task(batch["ref_start"], batch["ref_end"])
    return agent.action_logits(task, batch["start"], batch["current"])


def test_builtin_agents_are_registered():
    assert {"cpv-full", "cpv-naive"} <= set(AGENT_NAMES)
    assert sorted(AGENT_NAMES) == AGENT_NAMES


@pytest.mark.parametrize("shape", SHAPES, ids=["image", "symbolic"])
@pytest.mark.parametrize("name", AGENT_NAMES)
def test_train_steps_change_weights_with_finite_losses(name, shape):
    agent = build(name, shape)
    before = [parameter.detach().clone() for parameter in agent.model.parameters()]
    batch = random_batch(shape)
    for _ in range(3):
        metrics = agent.train_step(batch)
        assert {"losses/total", "losses/action", "metrics/accuracy"} <= set(metrics)
        assert all(isinstance(value, float) and math.isfinite(value) for value in metrics.values())
        assert all(key.split("/")[0] in {"losses", "metrics"} for key in metrics)
    after = list(agent.model.parameters())
    assert any(not torch.equal(old, new) for old, new in zip(before, after, strict=True))


@pytest.mark.parametrize("shape", SHAPES, ids=["image", "symbolic"])
@pytest.mark.parametrize("name", AGENT_NAMES)
def test_acting_side_shapes(name, shape):
    agent = build(name, shape)
    batch = random_batch(shape, size=5)
    task = agent.encode_task(batch["ref_start"], batch["ref_end"])
    assert task.ndim == 2 and task.shape[0] == 5
    assert not task.requires_grad
    # The harness composes two tasks by summing their plan vectors.
    composed = task + agent.encode_task(batch["start"], batch["end"])
    logits = agent.action_logits(composed, batch["start"], batch["current"])
    assert logits.shape == (5, agents.NUM_ACTIONS)
    assert torch.isfinite(logits).all() and not logits.requires_grad


@pytest.mark.parametrize("name", AGENT_NAMES)
def test_same_seed_gives_same_initial_logits(name):
    batch = random_batch(IMAGE_SHAPE)
    first = logits_of(build(name, seed=3), batch)
    assert torch.equal(first, logits_of(build(name, seed=3), batch))
    assert not torch.equal(first, logits_of(build(name, seed=4), batch))


@pytest.mark.parametrize("shape", SHAPES, ids=["image", "symbolic"])
@pytest.mark.parametrize("name", AGENT_NAMES)
def test_checkpoint_round_trip_resumes_exactly(name, shape, tmp_path):
    batch = random_batch(shape)
    agent = build(name, shape, seed=0)
    for _ in range(2):
        agent.train_step(batch)
    path = tmp_path / "checkpoints" / "agent.pt"
    save_checkpoint(agent, path, extra={"step": 2})
    assert [file.name for file in path.parent.iterdir()] == ["agent.pt"]

    restored = build(name, shape, seed=1)
    assert load_checkpoint(restored, path) == {"step": 2}
    assert torch.equal(logits_of(agent, batch), logits_of(restored, batch))
    # The optimiser state came back too: one more step stays identical (the training loop seeds
    # torch before every step, which fixes the latent noise of sampling agents).
    torch.manual_seed(5)
    after_original = agent.train_step(batch)
    torch.manual_seed(5)
    assert after_original == restored.train_step(batch)
    assert torch.equal(logits_of(agent, batch), logits_of(restored, batch))


@pytest.mark.parametrize("name", AGENT_NAMES)
def test_checkpoint_refuses_another_agent(name, tmp_path):
    others = [other for other in AGENT_NAMES if other != name]
    if not others:
        pytest.skip("only one agent registered")
    path = tmp_path / "agent.pt"
    save_checkpoint(build(others[0]), path)
    with pytest.raises(BenchError, match=f"for agent '{others[0]}', not '{name}'"):
        load_checkpoint(build(name), path)


@pytest.mark.parametrize("name", AGENT_NAMES)
def test_checkpoint_refuses_another_config_or_shape(name, tmp_path):
    numeric = [(field, kind, default) for field, kind, default in agent_config_fields(name)]
    field, kind, default = next(item for item in numeric if item[1] in {"float", "int"})
    changed = default * 2 if kind == "float" and default else default + 1
    path = tmp_path / "agent.pt"
    save_checkpoint(build(name, **{field: changed}), path)
    with pytest.raises(BenchError, match=f"differs in {field} ") as caught:
        load_checkpoint(build(name), path)
    assert "\n" not in str(caught.value)

    save_checkpoint(build(name, SYMBOLIC_SHAPE), path)
    with pytest.raises(BenchError, match="shape"):
        load_checkpoint(build(name, IMAGE_SHAPE), path)


@pytest.mark.parametrize("name", [name for name in AGENT_NAMES
                                  if agents.later_field_defaults(get_agent(name).Config)])
def test_checkpoint_from_before_a_later_field_loads_at_its_default(name, tmp_path):
    """A checkpoint written before a LATER_FIELD existed has no entry for it and ran its
    default: it loads into an agent at that default (bench eval and bench analyze of stored
    runs) and is refused by one set otherwise."""
    later = agents.later_field_defaults(get_agent(name).Config)
    path = tmp_path / "agent.pt"
    save_checkpoint(build(name, SYMBOLIC_SHAPE), path)
    state = torch.load(path, weights_only=True)
    state["config"] = {key: value for key, value in state["config"].items() if key not in later}
    torch.save(state, path)
    load_checkpoint(build(name, SYMBOLIC_SHAPE), path)
    counts = [(key, value) for key, value in later.items()
              if isinstance(value, int) and not isinstance(value, bool)]
    if not counts:  # no later field whose other values the test can name
        return
    field, default = counts[0]
    with pytest.raises(BenchError, match=f"differs in {field} \\(checkpoint {default}, "):
        load_checkpoint(build(name, SYMBOLIC_SHAPE, **{field: default + 1}), path)


def test_load_checkpoint_reports_missing_and_broken_files(tmp_path):
    agent = build("cpv-full")
    with pytest.raises(BenchError, match="no checkpoint file"):
        load_checkpoint(agent, tmp_path / "absent.pt")
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    with pytest.raises(BenchError, match="cannot read checkpoint"):
        load_checkpoint(agent, broken)
    with pytest.raises(BenchError, match="not an agent checkpoint"):
        agent.load_state_dict({"weights": torch.zeros(1)})


def test_unknown_agent_lists_the_available_ones():
    with pytest.raises(BenchError, match="unknown agent 'no-such-agent'") as caught:
        get_agent("no-such-agent")
    assert all(name in str(caught.value) for name in AGENT_NAMES)


def test_duplicate_registration_is_refused():
    with pytest.raises(ValueError, match="already registered"):

        @register_agent("cpv-full")
        class Duplicate(get_agent("cpv-full")):
            pass

    assert get_agent("cpv-full").__name__ != "Duplicate"


def test_make_config_rejects_unknown_fields_and_wrong_types():
    with pytest.raises(BenchError, match=r"'learning_rat'.*allowed: learning_rate"):
        make_config("cpv-full", {"learning_rat": 0.1})
    assert make_config("cpv-full", {"margin": 2}).margin == 2.0  # an integer is a number
    assert isinstance(make_config("cpv-full", {"margin": 2}).margin, float)
    for field, value in (("embedding_dim", "64"), ("embedding_dim", 64.5),
                         ("embedding_dim", True), ("learning_rate", "0.1"),
                         ("learning_rate", float("nan")), ("learning_rate", float("inf"))):
        with pytest.raises(BenchError, match=f"{field} = "):
            make_config("cpv-full", {field: value})


@pytest.mark.parametrize("field, value, allowed", [
    ("hidden_dim", 10**9, r"1\.\.8192 \(limit MAX_NETWORK_WIDTH\)"),
    ("embedding_dim", 0, r"1\.\.8192"),
    ("learning_rate", -1, r"\(0, 10\] \(limit MAX_LEARNING_RATE\)"),
    ("margin", -0.5, r"\[0, 1000000\] \(limit MAX_LOSS_WEIGHT\)"),
    ("plan_pooling", "max", "one of 'flatten', 'sum'"),
])
def test_config_fields_out_of_range_are_refused_naming_the_limit(field, value, allowed):
    with pytest.raises(BenchError, match=f"{field} = .*allowed: .*{allowed}"):
        make_config("cpv-full", {field: value})


def test_make_config_from_text_reads_numbers_and_checks_their_range():
    config = make_config("cpv-full", {"pair_loss_weight": "0.5", "embedding_dim": "64"},
                         from_text=True)
    assert config.pair_loss_weight == 0.5 and isinstance(config.pair_loss_weight, float)
    assert config.embedding_dim == 64 and isinstance(config.embedding_dim, int)
    with pytest.raises(BenchError, match="embedding_dim = 'wide'"):
        make_config("cpv-full", {"embedding_dim": "wide"}, from_text=True)
    with pytest.raises(BenchError, match="learning_rate = '-1'"):
        make_config("cpv-full", {"learning_rate": "-1"}, from_text=True)


def test_skill_configs_keep_their_bounds_and_their_rule_between_fields():
    with pytest.raises(BenchError, match=r"skill_ratio = 1\.5.*\(0, 1\)"):
        make_config("skill", {"skill_ratio": 1.5})
    with pytest.raises(BenchError, match="leaves a part empty"):
        make_config("skill", {"latent_dim": 2, "skill_ratio": 0.1})
    with pytest.raises(BenchError, match="decoder_channels = 100000"):
        make_config("skill-fs", {"decoder_channels": 100_000})


def test_cpv_naive_trains_on_cross_entropy_only():
    naive = dict((field, default) for field, _, default in agent_config_fields("cpv-naive"))
    assert naive["pair_loss_weight"] == naive["composition_loss_weight"] == 0.0
    metrics = build("cpv-naive").train_step(random_batch(IMAGE_SHAPE))
    assert metrics["losses/total"] == pytest.approx(metrics["losses/action"])
    full_metrics = build("cpv-full").train_step(random_batch(IMAGE_SHAPE))
    assert {"losses/pair", "losses/composition"} <= set(full_metrics)


@pytest.mark.parametrize("plan_inputs", ["stacked", "difference"])
@pytest.mark.slow
def test_cpv_full_overfits_a_tiny_batch(plan_inputs):
    agent = build("cpv-full", IMAGE_SHAPE, seed=0, plan_inputs=plan_inputs)
    batch = random_batch(IMAGE_SHAPE, size=32, seed=1)
    first = agent.train_step(batch)["losses/action"]
    for _ in range(149):
        last = agent.train_step(batch)
    assert last["losses/action"] < 0.5 * first, (first, last)


def _change_at(cells: list[tuple[int, int]], shape=SYMBOLIC_SHAPE) -> tuple[torch.Tensor, ...]:
    """A (first, last) one-hot pair on an empty grid: a tree that became sticks at each cell."""
    first, last = torch.zeros((1, *shape)), torch.zeros((1, *shape))
    for row, col in cells:
        first[0, 2, row, col] = 1.0  # tree plane
        last[0, 5, row, col] = 1.0  # sticks plane
    return first, last


@pytest.mark.parametrize("pooling", ["sum", "flatten"])
def test_summed_plan_vectors_add_up_wherever_the_change_happens(pooling):
    """Why plan_pooling="sum" exists: the same change in another place (the reference's world
    against the agent's) gives the same plan vector. Both poolings add up separate changes;
    only the sum does not care where they are."""
    agent = build("cpv-full", SYMBOLIC_SHAPE, seed=3, plan_pooling=pooling)
    with torch.no_grad():
        def plan(cells):
            return agent.model.plan(*_change_at(cells))[0]
        # Inside the grid by the encoder's reach (3 cells), so no border is in view.
        here, there = plan([(3, 3)]), plan([(7, 6)])
        # More than the 7 x 7 receptive field apart, so no conv output sees both changes.
        near, far, both, none = plan([(1, 0)]), plan([(9, 8)]), plan([(1, 0), (9, 8)]), plan([])
    same_place = torch.allclose(here, there, atol=1e-4)
    additive = torch.allclose(both - none, (near - none) + (far - none), atol=1e-4)
    assert additive
    assert same_place == (pooling == "sum")


def test_plan_pooling_must_be_known():
    with pytest.raises(BenchError, match="plan_pooling = 'max'; allowed: one of 'flatten', 'sum'"):
        make_config("cpv-full", {"plan_pooling": "max"})


@pytest.mark.parametrize("inputs", ["difference", "stacked"])
def test_difference_plan_vectors_add_up_exactly_along_a_trajectory(inputs):
    """Why plan_inputs="difference" exists: g(a, b) + g(b, c) = g(a, c) for any three frames,
    so the to-do vector g(ref) - g(s_0, s_t) is exactly a plan; stacked frames do not give it."""
    agent = build("cpv-full", SYMBOLIC_SHAPE, seed=4, plan_inputs=inputs, plan_pooling="sum")
    generator = torch.Generator().manual_seed(0)
    a, b, c = (torch.rand((3, *SYMBOLIC_SHAPE), generator=generator) for _ in range(3))
    with torch.no_grad():
        first, second, whole, still = agent.model.plans([(a, b), (b, c), (a, c), (a, a)])
        alone = agent.model.plan(b, c)
    assert torch.allclose(alone, second, atol=1e-5)  # one pass or several: the same plan
    exact = torch.allclose(first + second, whole, atol=1e-4)
    assert exact == (inputs == "difference")
    assert torch.allclose(still, torch.zeros_like(still)) == (inputs == "difference")


def test_plan_inputs_must_be_known():
    with pytest.raises(BenchError, match="plan_inputs = 'sum'; allowed: one of 'stacked', "
                                         "'difference'"):
        make_config("cpv-full", {"plan_inputs": "sum"})


def test_a_later_field_at_its_default_leaves_the_unit_key_as_it_was():
    """plan_pooling and plan_inputs came after runs were stored: at their defaults the key is
    the one those runs carry (computed here without them); any other value is another config."""
    from benchmark.runner import Unit
    from benchmark.suites import load_preset, load_suite

    suite, preset = load_suite("sota"), load_preset("smoke")
    values = vars(make_config("cpv-full"))
    before = {key: value for key, value in values.items()
              if key not in ("plan_pooling", "plan_inputs")}
    # The preset as keys hold it since precision "auto": the requested precision spelt out.
    keyed_preset = {**preset.to_dict(), "train": {**preset.train, "precision": "auto"}}
    stored = hashlib.sha256(json.dumps(
        {"agent": "cpv-full", "seed": 0, "config": before, "preset": keyed_preset,
         "protocols": list(suite.protocols), "dataset": "d", "env": ENV_VERSION},
        sort_keys=True).encode()).hexdigest()[:20]
    assert Unit("cpv-full", 0, values).key(suite, preset, "d") == stored
    for later in ({"plan_pooling": "sum"}, {"plan_inputs": "difference"}):
        assert Unit("cpv-full", 0, {**values, **later}).key(suite, preset, "d") != stored


PLUGIN_MODULE = "skill_bench_test_plugin"
BROKEN_MODULE = "skill_bench_test_broken_plugin"


@pytest.fixture
def plugin_on_path(tmp_path, monkeypatch):
    """A fake installed distribution with one working and one broken agent plugin."""
    available_agents()  # register the built-in agents before copying the registry
    monkeypatch.setattr(agents, "_REGISTRY", dict(agents._REGISTRY))
    monkeypatch.setattr(agents, "_discovered", False)
    (tmp_path / f"{PLUGIN_MODULE}.py").write_text(
        textwrap.dedent(
            """
            from dataclasses import dataclass

            import torch

            from benchmark.agents import Agent, register_agent


            @dataclass
            class PluginConfig:
                use_bias: bool = True
                \"\"\"Whether the linear layer has a bias.\"\"\"
                scale: float = 1.0
                \"\"\"Nothing.\"\"\"


            @register_agent("plugin-test-agent")
            class PluginAgent(Agent):
                Config = PluginConfig

                def __init__(self, config, observation_shape, device="cpu", seed=0):
                    super().__init__(config, observation_shape, device, seed)
                    self.model = torch.nn.Linear(4, 6, bias=config.use_bias)
                    self.optimizer = torch.optim.Adam(self.model.parameters())

                def train_step(self, batch):
                    return {"losses/total": 0.0}

                def encode_task(self, ref_start, ref_end):
                    return torch.zeros(ref_start.shape[0], 4)

                def action_logits(self, task, start, current):
                    return self.model(task)
            """
        )
    )
    (tmp_path / f"{BROKEN_MODULE}.py").write_text("raise RuntimeError('plugin is broken')\n")
    dist_info = tmp_path / "skill_bench_test_plugin-0.1.dist-info"
    dist_info.mkdir()
    (dist_info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: skill-bench-test-plugin\nVersion: 0.1\n"
    )
    (dist_info / "entry_points.txt").write_text(
        f"[skill_bench.agents]\nplugin = {PLUGIN_MODULE}\nbroken = {BROKEN_MODULE}\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    for module in (PLUGIN_MODULE, BROKEN_MODULE):
        sys.modules.pop(module, None)


def test_entry_point_plugins_are_discovered(plugin_on_path: Path):
    with pytest.warns(RuntimeWarning, match=r"skipping agent plugin 'broken'.*plugin is broken"):
        names = available_agents()
    assert "plugin-test-agent" in names
    assert set(AGENT_NAMES) <= set(names)
    config = make_config("plugin-test-agent", {"use_bias": "false", "scale": "3"},
                         from_text=True)
    assert config.use_bias is False and config.scale == 3.0
    assert agent_config_fields("plugin-test-agent") == [
        ("use_bias", "bool", True),
        ("scale", "float", 1.0),
    ]
    agent = get_agent("plugin-test-agent")(config, SYMBOLIC_SHAPE)
    assert agent.model.bias is None


def test_plugin_is_gone_after_its_test():
    assert "plugin-test-agent" not in available_agents()
