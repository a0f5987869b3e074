"""The benchmarks run and report what they promise (their numbers are not judged here: speed
targets live in `bench perf`, not in timed tests)."""

from __future__ import annotations

import json

import pytest
import torch

from benchmark.perf_harness import perf_eval, perf_train


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_perf_train_compares_the_harness_with_a_bare_loop(tmp_path, precision):
    output = tmp_path / "train.json"
    report = perf_train(output, quick=True, agents=["cpv-full", "skill-fs"], precision=precision)
    assert json.loads(output.read_text()) == json.loads(json.dumps(report))
    assert report["precision"] == precision
    rows = {(row["agent"], row["observation"]): row for row in report["results"]}
    assert set(rows) == {(a, o) for a in ("cpv-full", "skill-fs") for o in ("symbolic", "image")}
    for row in rows.values():
        assert row["harness_samples_per_second"] > 0 and row["bare_samples_per_second"] > 0
        assert row["ratio"] == pytest.approx(
            row["harness_samples_per_second"] / row["bare_samples_per_second"])


def test_perf_eval_times_the_six_protocols(tmp_path):
    report = perf_eval(tmp_path / "eval.json", quick=True)
    protocols = [row["protocol"] for row in report["results"]]
    assert protocols == ["4-skills", "8-skills", "16-skills", "1,1", "2,2", "4,4", "all six"]
    total = report["results"][-1]
    assert total["episodes"] == sum(row["episodes"] for row in report["results"][:-1])
    assert all(row["episodes_per_second"] > 0 for row in report["results"])
