"""An accelerated train step computes what the plain one does, on every registered agent.

Tolerances: float32 steps agree to float rounding (losses to 1e-5 relative, each gradient to
1e-3 of its own largest entry): channels-last only reorders memory, so sums may run in another
order. bfloat16 steps round every conv and matmul to 8 bits of mantissa, differently in each
layout, so there the losses agree to 2 % and each gradient to 5 % in norm.
"""

from __future__ import annotations

import pytest
import torch

import benchmark.training
from benchmark.acceleration import ACCELERATIONS, accelerate, to_channels_last
from benchmark.agents import (
    available_agents,
    get_agent,
    load_checkpoint,
    make_config,
    save_checkpoint,
)
from benchmark.data.batches import BatchSampler, observation_shape
from benchmark.data.dataset import CraftDataset
from benchmark.errors import BenchError
from benchmark.training import TrainSettings, step_in_precision, step_rng, train

BATCH = 16
LOSS_RTOL = {"float32": 1e-5, "bfloat16": 2e-2}


@pytest.fixture(scope="module")
def dataset(smoke_dataset) -> CraftDataset:
    return CraftDataset.load(smoke_dataset)


def _agent(name: str, observation: str):
    return get_agent(name)(make_config(name), observation_shape(observation), seed=3)


def _batch(dataset: CraftDataset, observation: str, partners: bool) -> dict[str, torch.Tensor]:
    sampler = BatchSampler(dataset, "train", observation, partners=partners)
    return sampler.batch(step_rng(0, 0), BATCH)


def _step(agent, batch, precision: str) -> dict[str, float]:
    torch.manual_seed(11)  # SKILL samples its latent: the same noise for both agents
    return step_in_precision(agent, batch, precision)


def _assert_gradients_close(plain, fast, precision: str) -> None:
    """Each gradient within its tolerance of the plain one, plus a floor from the model's
    largest gradient: some are 0 in exact maths (the difference encoder's bias) and only
    rounding noise here."""
    grads = [p.grad for p in plain.model.parameters() if p.grad is not None]
    largest = max(grad.abs().max() for grad in grads)
    for (name, expected), actual in zip(plain.model.named_parameters(),
                                        fast.model.parameters(), strict=True):
        if expected.grad is None:
            assert actual.grad is None, name
            continue
        if precision == "float32":
            # A bias gradient sums thousands of terms that partly cancel (h(b) - h(a)), in
            # another order in the channels-last kernels: 1.1e-4 of its largest value measured
            # on an AVX2 EPYC (below 1e-4 on AVX-512 Xeons). A layout bug errs by O(1).
            error = (actual.grad - expected.grad).abs().max()
            assert error <= 1e-3 * expected.grad.abs().max() + 1e-6 * largest, name
        else:
            error = (actual.grad - expected.grad).norm()
            assert error <= 5e-2 * expected.grad.norm() + 1e-3 * largest, name


@pytest.mark.usefixtures("torch_one_thread")
@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
@pytest.mark.parametrize("observation", ["symbolic", "image"])
@pytest.mark.parametrize("name", available_agents())
def test_accelerated_step_gives_the_plain_losses_and_gradients(dataset, name, observation,
                                                               precision):
    plain, fast = _agent(name, observation), _agent(name, observation)
    assert accelerate(fast, "channels-last").applied == "channels-last"
    batch = _batch(dataset, observation, plain.needs_partners)
    expected, actual = _step(plain, batch, precision), _step(fast, batch, precision)
    assert actual.keys() == expected.keys()
    for key, value in expected.items():
        assert actual[key] == pytest.approx(value, rel=LOSS_RTOL[precision], abs=1e-6), key
    _assert_gradients_close(plain, fast, precision)
    # The layout really changed, or this test compared the plain step with itself.
    convs = [p for p in fast.model.parameters() if p.dim() == 4]
    assert convs and all(p.is_contiguous(memory_format=torch.channels_last) for p in convs)


@pytest.mark.usefixtures("torch_one_thread")
def test_accelerated_agent_acts_as_the_plain_one_and_shares_its_checkpoints(dataset, tmp_path):
    plain, fast = _agent("cpv-full", "image"), _agent("cpv-full", "image")
    accelerate(fast, "channels-last")
    batch = _batch(dataset, "image", partners=False)
    for agent in (plain, fast):
        _step(agent, batch, "float32")
    task = plain.encode_task(batch["ref_start"], batch["ref_end"])
    torch.testing.assert_close(fast.encode_task(batch["ref_start"], batch["ref_end"]), task,
                               rtol=1e-5, atol=1e-5)
    logits = plain.action_logits(task, batch["start"], batch["current"])
    torch.testing.assert_close(fast.action_logits(task, batch["start"], batch["current"]),
                               logits, rtol=1e-5, atol=1e-5)
    # A checkpoint of the accelerated agent loads into a plain one and acts the same.
    save_checkpoint(fast, tmp_path / "fast.pt")
    reloaded = _agent("cpv-full", "image")
    load_checkpoint(reloaded, tmp_path / "fast.pt")
    torch.testing.assert_close(reloaded.action_logits(task, batch["start"], batch["current"]),
                               logits, rtol=1e-5, atol=1e-5)


def test_accelerate_is_idempotent_and_refuses_unknown_or_conflicting_values():
    agent = _agent("cpv-naive", "symbolic")
    assert accelerate(agent, "plain").applied == "plain"
    assert accelerate(agent, "plain").applied == "plain"
    with pytest.raises(BenchError, match="already runs acceleration 'plain'"):
        accelerate(agent, "channels-last")
    with pytest.raises(BenchError, match="unknown acceleration 'fast'; allowed: "
                                         + ", ".join(ACCELERATIONS)):
        accelerate(_agent("cpv-naive", "symbolic"), "fast")


@pytest.mark.usefixtures("torch_one_thread")
def test_without_bfloat16_hardware_accelerated_training_falls_back_to_float32(
        dataset, tmp_path, monkeypatch):
    """precision "auto" on a CPU without AMX or AVX-512 BF16 trains the channels-last step in
    float32: the logged losses are the plain float32 run's (float32 tolerance)."""
    monkeypatch.setattr(benchmark.training, "cpu_flags", lambda: frozenset({"avx2", "fma"}))
    sampler = BatchSampler(dataset, "train", "image")

    def logged(precision: str, acceleration: str) -> list[float]:
        losses: list[float] = []
        settings = TrainSettings(steps=3, batch_size=BATCH, checkpoint_every=3, log_every=1,
                                 precision=precision, acceleration=acceleration)
        train(_agent("cpv-full", "image"), sampler, settings,
              tmp_path / f"{precision}-{acceleration}.pt", progress=False,
              log=lambda metrics, _: losses.append(metrics["losses/total"]))
        return losses

    expected = logged("float32", "plain")
    assert logged("auto", "channels-last") == pytest.approx(expected, rel=LOSS_RTOL["float32"])
    assert logged("bfloat16", "channels-last") != pytest.approx(expected,
                                                                 rel=LOSS_RTOL["float32"])


def test_an_unmeasured_device_stays_plain():
    agent = _agent("cpv-full", "symbolic")
    agent.device = torch.device("cuda")  # only the decision is tested: nothing runs there
    done = accelerate(agent, "channels-last")
    assert (done.requested, done.applied) == ("channels-last", "plain")
    assert "train_step" not in vars(agent)
    assert not any(p.is_contiguous(memory_format=torch.channels_last) and not p.is_contiguous()
                   for p in agent.model.parameters())


def test_to_channels_last_reorders_only_image_shaped_tensors():
    batch = {"frames": torch.rand(2, 3, 4, 5), "action": torch.tensor([1, 2])}
    converted = to_channels_last(batch)
    assert converted["frames"].is_contiguous(memory_format=torch.channels_last)
    assert not batch["frames"].is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(converted["frames"], batch["frames"])
    assert converted["action"] is batch["action"]
