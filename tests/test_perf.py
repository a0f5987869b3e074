"""The benchmarks run and report what they promise (their numbers are not judged here: speed
targets live in `bench perf`, not in timed tests)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmark import perf_harness
from benchmark.agents import get_agent, make_config
from benchmark.data.batches import FRAME_KEYS, BatchSampler, observation_shape
from benchmark.data.dataset import CraftDataset
from benchmark.perf_harness import (
    PolicyMeter,
    measured_precisions,
    perf_eval,
    perf_train,
    train_step_flops,
)
from benchmark.training import resolve_precision


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.slow
def test_perf_train_compares_the_harness_with_a_bare_loop_against_the_gemm_peak(tmp_path):
    output = tmp_path / "train.json"
    report = perf_train(output, quick=True, agents=["cpv-full", "skill-fs"])
    assert json.loads(output.read_text()) == json.loads(json.dumps(report))
    # Both side by side by default (issue 16) where bfloat16 is fast; float32 alone elsewhere.
    fast = resolve_precision("auto", "cpu") == "bfloat16"
    expected = ("float32", "bfloat16") if fast else ("float32",)
    assert report["precisions"] == list(expected)
    assert set(report["precisions_left_out"]) == ({"bfloat16"} - set(expected))
    assert set(report["gemm_peak_gflops"]) == set(expected)
    for precision, peak in report["gemm_peak_gflops"].items():
        assert peak == max(report["gemm_peak_runs"][precision]) > 0
        assert len(report["gemm_peak_runs"][precision]) == 2  # before and after the steps
    rows = {(row["agent"], row["observation"], row["precision"], row["acceleration"]): row
            for row in report["results"]}
    assert set(rows) == {(a, o, p, s) for a in ("cpv-full", "skill-fs")
                         for o in ("symbolic", "image") for p in expected
                         for s in ("plain", "channels-last")}
    for (_, _, precision, acceleration), row in rows.items():
        assert row["harness_samples_per_second"] > 0 and row["bare_samples_per_second"] > 0
        assert row["ratio"] == pytest.approx(
            row["harness_samples_per_second"] / row["bare_samples_per_second"])
        assert row["bare_gflops"] == pytest.approx(
            row["bare_samples_per_second"] * row["mflop_per_sample"] / 1e3)
        assert row["peak_share"] == pytest.approx(
            row["bare_gflops"] / report["gemm_peak_gflops"][precision])
        if acceleration == "plain":
            assert row["speedup"] == 1.0
    # FLOPs are counted per agent and input, the same for every precision and step.
    for agent in ("cpv-full", "skill-fs"):
        for observation in ("symbolic", "image"):
            counts = {row["mflop_per_sample"] for key, row in rows.items()
                      if key[:2] == (agent, observation)}
            assert len(counts) == 1 and counts.pop() > 1


@pytest.mark.slow
def test_perf_train_times_each_batch_size_over_the_same_samples(tmp_path):
    report = perf_train(None, quick=True, agents=["cpv-full"], precision="float32",
                        accelerations=("plain",), batch_sizes=(32, 64))
    assert report["batch_sizes"] == [32, 64]
    rows = {(row["observation"], row["batch_size"]): row for row in report["results"]}
    assert set(rows) == {(o, b) for o in ("symbolic", "image") for b in (32, 64)}
    for observation in ("symbolic", "image"):
        # FLOPs are per sample, so the batch size does not change them.
        assert rows[observation, 32]["mflop_per_sample"] == pytest.approx(
            rows[observation, 64]["mflop_per_sample"])
        assert all(rows[observation, b]["bare_samples_per_second"] > 0 for b in (32, 64))
    assert perf_harness._steps_for(128, 256, 20) == 40
    assert perf_harness._steps_for(4096, 256, 20) == 1


@pytest.mark.parametrize("flags, expected", [
    (frozenset({"avx2", "avx512f", "avx512_bf16"}), ("float32", "bfloat16")),
    (frozenset({"avx2", "amx_bf16", "amx_tile"}), ("float32", "bfloat16")),
    (frozenset({"avx2", "fma"}), ("float32",))])
def test_perf_train_measures_bfloat16_by_default_only_where_it_is_fast(flags, expected):
    precisions, left_out = measured_precisions("auto", flags=flags)
    assert precisions == expected
    assert set(left_out) == {"bfloat16"} - set(expected)
    assert "--precision both" in left_out.get("bfloat16", "--precision both")
    # Asked for by name, a precision is measured whatever the CPU.
    assert measured_precisions("both", flags=flags) == (("float32", "bfloat16"), {})
    assert measured_precisions("bfloat16", flags=flags) == (("bfloat16",), {})


def test_flop_count_of_a_train_step_counts_forward_and_backward():
    agent = get_agent("cpv-naive")(make_config("cpv-naive"), observation_shape("symbolic"))
    batch = {key: torch.rand(8, *observation_shape("symbolic")) for key in FRAME_KEYS}
    batch["action"] = torch.randint(0, 6, (8,))
    with torch.no_grad(), FlopCounterMode(display=False) as forward_only:
        agent.model.act(agent.model.plan(batch["ref_start"], batch["ref_end"]),
                        agent.model.plan(batch["start"], batch["current"]),
                        batch["current"])
    # Backward costs about twice the forward (input and weight gradients).
    assert 2.5 < train_step_flops(agent, batch) / forward_only.get_total_flops() < 3.5


def test_the_bare_loop_runs_every_loss_of_the_harness_step(smoke_dataset):
    # The bare loop's batch is one of the harness's own: a SKILL step on it trains the
    # partner similarity loss (it did not when the bare batch was random tensors of FRAME_KEYS
    # and PARTNER_KEYS alone, so its SKILL rows timed a cheaper step).
    sampler = BatchSampler(CraftDataset.load(smoke_dataset), "train", "symbolic", partners=True)
    fixed = perf_harness._fixed_batch(sampler, 16)
    assert set(fixed) == set(sampler.batch(np.random.default_rng(1), 16))
    agent = get_agent("skill-fs-dl")(make_config("skill-fs-dl"), observation_shape("symbolic"))
    assert agent.config.similarity_weight > 0
    assert "losses/similarity" in agent.losses(fixed)


@pytest.mark.slow
def test_perf_eval_times_the_six_protocols_and_the_policy_in_them(tmp_path):
    report = perf_eval(tmp_path / "eval.json", quick=True)
    for acceleration in ("plain", "channels-last"):
        rows = [row for row in report["results"] if row["acceleration"] == acceleration]
        assert [row["protocol"] for row in rows] == [
            "4-skills", "8-skills", "16-skills", "1,1", "2,2", "4,4", "all six"]
        total = rows[-1]
        assert total["episodes"] == sum(row["episodes"] for row in rows[:-1])
        assert all(row["episodes_per_second"] > 0 for row in rows)
        assert all(0 < row["policy_share"] < 1 and row["policy_gflops"] > 0 for row in rows)


@pytest.mark.parametrize("observation", ["symbolic", "image"])
def test_policy_meter_counts_what_flop_counter_counts_on_each_call(observation):
    shape = observation_shape(observation)
    agent = get_agent("skill")(make_config("skill"), shape)
    meter = PolicyMeter(agent, observation)
    frames = torch.rand(7, *shape)
    with FlopCounterMode(display=False) as counter:
        task = agent.encode_task(frames, frames)
        agent.action_logits(task, frames, frames)
    assert meter.flops == counter.get_total_flops() > 0
    assert meter.seconds > 0
