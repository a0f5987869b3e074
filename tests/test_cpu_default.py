"""The CPU default (issue 16): precision "auto" decided from the hardware's capabilities (faked
here), workers and threads chosen for the cores a process may use (affinity, cgroup quota),
the device-agnostic code path, and our CPV-additive as its own, marked, row.

Real parts throughout: a real smoke run in a real SQLite MLflow store checks what is logged;
the capabilities are passed in (flags, a cgroup folder in tmp_path), never patched into torch.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from mlflow.tracking import MlflowClient

from benchmark import cli
from benchmark.agents import available_agents, get_agent, make_config
from benchmark.errors import BenchError
from benchmark.machine import (
    _cgroup_quota,
    check_counts,
    choose_parallelism,
    env_threads,
    usable_cores,
)
from benchmark.runner import Unit, resolve_device, run_suite, torch_threads
from benchmark.suites import load_preset, load_suite
from benchmark.training import (
    FAST_BF16_CPU_FLAGS,
    TrainSettings,
    cpu_flags,
    resolve_precision,
    step_in_precision,
)
from reports.tables import (
    BEYOND_MARK,
    build_report,
    spec_for,
    table_rows,
    to_latex,
    to_markdown,
)

pytestmark = pytest.mark.usefixtures("torch_one_thread", "isolated_mlflow")

SAPPHIRE_RAPIDS = frozenset({"avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"})
COOPER_LAKE = frozenset({"avx2", "avx512f", "avx512_bf16"})
SKYLAKE = frozenset({"avx2", "avx512f", "avx512bw"})
ZEN2 = frozenset({"avx2", "fma"})


# 1. Precision "auto" ---------------------------------------------------------------------------
@pytest.mark.parametrize("flags, expected", [(SAPPHIRE_RAPIDS, "bfloat16"),
                                             (COOPER_LAKE, "bfloat16"),
                                             (SKYLAKE, "float32"), (ZEN2, "float32"),
                                             (frozenset(), "float32")])
def test_auto_picks_bfloat16_only_on_cpus_with_fast_bfloat16(flags, expected):
    assert resolve_precision("auto", "cpu", flags=flags) == expected


@pytest.mark.parametrize("supported, expected", [(True, "bfloat16"), (False, "float32")])
def test_auto_on_a_gpu_follows_its_bf16_support(supported, expected):
    assert resolve_precision("auto", "cuda", cuda_bf16=supported) == expected
    assert resolve_precision("auto", "cuda:1", cuda_bf16=supported) == expected


@pytest.mark.parametrize("requested", ["float32", "bfloat16"])
def test_an_explicit_precision_is_kept_whatever_the_hardware(requested):
    for flags in (SAPPHIRE_RAPIDS, ZEN2):
        assert resolve_precision(requested, "cpu", flags=flags) == requested
    assert resolve_precision(requested, "cuda", cuda_bf16=not requested) == requested


def test_auto_is_the_default_and_unknown_precisions_are_refused():
    assert TrainSettings().precision == "auto"
    for bad in ("float16", "fp32", "", "AUTO"):
        with pytest.raises(BenchError, match=rf"unknown precision '{bad}'; allowed: auto, "):
            resolve_precision(bad, "cpu")
        with pytest.raises(BenchError, match=rf"precision = '{bad}'; allowed: one of 'auto', "):
            TrainSettings(precision=bad)


def test_this_machine_is_read_from_its_cpu_flags():
    flags = cpu_flags()
    if Path("/proc/cpuinfo").exists():
        assert "sse2" in flags or "fp" in flags or "asimd" in flags  # any CPU's basic flags
    fast = bool(FAST_BF16_CPU_FLAGS & flags)
    assert resolve_precision("auto", "cpu") == ("bfloat16" if fast else "float32")


def test_a_step_in_auto_precision_is_the_resolved_one():
    """'auto' in step_in_precision means the resolved precision: the same losses, bit for
    bit, as the resolved precision named outright."""
    name = "cpv-full"
    shape = (3, 10, 11)

    def losses(precision: str) -> dict[str, float]:
        torch.manual_seed(0)
        agent = get_agent(name)(make_config(name, {"embedding_dim": 16, "hidden_dim": 16}),
                                shape, "cpu", 0)
        generator = torch.Generator().manual_seed(1)
        batch = {key: torch.rand(8, *shape, generator=generator)
                 for key in ("ref_start", "ref_end", "start", "current", "end")}
        batch["action"] = torch.randint(0, 6, (8,), generator=generator)
        return step_in_precision(agent, batch, precision)

    assert losses("auto") == losses(resolve_precision("auto", "cpu"))


# 2. Workers and threads ------------------------------------------------------------------------
@pytest.mark.parametrize("units, workers, threads, cores, expected", [
    (12, None, None, 2, (2, 1)),   # the sota suite on 2 cores: 2 workers x 1 thread
    (1, None, None, 2, (1, 1)),    # one unit: still one thread (the count it has among others)
    (3, None, None, 8, (3, 1)),    # fewer units than cores: one thread each, the rest idle
    (12, None, 2, 8, (4, 2)),      # threads given: workers fill the cores
    (12, 1, None, 4, (1, 1)),      # workers given: one thread
    (12, 2, 2, 2, (2, 2)),         # both given: as given
    (0, None, None, 2, (1, 1)),    # nothing left to run
])
def test_workers_and_threads_fill_the_cores(units, workers, threads, cores, expected):
    chosen = choose_parallelism(units, workers, threads, cores)
    assert (chosen.workers, chosen.threads) == expected
    assert chosen.chosen == (workers is None or threads is None)
    assert f"{expected[0]} worker" in chosen.describe()


def write_cgroup(root: Path, v2: str | None = None, v1: tuple[str, str] | None = None) -> Path:
    if v2 is not None:
        (root / "cpu.max").write_text(v2 + "\n")
    if v1 is not None:
        (root / "cpu").mkdir()
        (root / "cpu" / "cpu.cfs_quota_us").write_text(v1[0] + "\n")
        (root / "cpu" / "cpu.cfs_period_us").write_text(v1[1] + "\n")
    return root


@pytest.mark.parametrize("v2, v1, quota", [
    ("200000 100000", None, 2.0), ("150000 100000", None, 1.5), ("max 100000", None, None),
    (None, ("100000", "100000"), 1.0), (None, ("-1", "100000"), None), (None, None, None),
    ("garbage", None, None),
])
def test_cgroup_quota_in_cpus(tmp_path, v2, v1, quota):
    assert _cgroup_quota(write_cgroup(tmp_path, v2, v1)) == quota


def test_usable_cores_are_the_affinity_capped_by_the_quota(tmp_path):
    affinity = len(os.sched_getaffinity(0))
    assert usable_cores(tmp_path) == affinity  # no quota files: the affinity
    assert usable_cores(write_cgroup(tmp_path, "50000 100000")) == 1  # half a CPU: one core
    many = tmp_path / "many"
    many.mkdir()
    assert usable_cores(write_cgroup(many, "6400000 100000")) == affinity  # 64 CPUs: affinity


def test_counts_outside_the_cores_are_refused():
    assert check_counts(2, workers=2, threads=None) == 2
    allowed = "allowed: an integer in 1..2, the CPU cores this process may use"
    with pytest.raises(BenchError, match=rf"^--workers = 0; {allowed}$"):
        check_counts(2, workers=0)
    with pytest.raises(BenchError, match=rf"^--threads = 3; {allowed}$"):
        check_counts(2, workers=1, threads=3)
    with pytest.raises(BenchError, match=rf"^--workers = True; {allowed}$"):  # not a count
        check_counts(2, workers=True)


@pytest.mark.parametrize("value, expected", [("1", 1), ("3", 2), ("64", 2), ("0", None),
                                             ("-1", None), ("two", None), ("", None)])
def test_omp_num_threads_is_the_users_thread_count(monkeypatch, value, expected):
    monkeypatch.setenv("OMP_NUM_THREADS", value)
    assert env_threads(2) == expected
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert env_threads(2) is None


def test_torch_threads_are_put_back_after_a_run():
    before = torch.get_num_threads()
    with torch_threads(before + 1):
        assert torch.get_num_threads() == before + 1
    assert torch.get_num_threads() == before


# 3. The run records its precision and parallelism ----------------------------------------------
@pytest.fixture(scope="module")
def additive_run(tmp_path_factory, migrated_store, smoke_dataset, torch_one_thread):
    """`bench run --suite sota --preset smoke --agents cpv-additive --seeds 0` with neither
    --workers nor --threads, in a store of its own."""
    root = tmp_path_factory.mktemp("additive")
    shutil.copyfile(migrated_store, root / "mlflow.db")
    shutil.copytree(smoke_dataset, root / "work" / "data" / smoke_dataset.name)
    uri = f"sqlite:///{root / 'mlflow.db'}"
    threads_before = torch.get_num_threads()
    args = ["run", "--suite", "sota", "--preset", "smoke", "--agents", "cpv-additive",
            "--seeds", "0", "--tracking-uri", uri, "--work-dir", str(root / "work"),
            "--no-progress"]
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        code = cli.main(args)
    return code, MlflowClient(tracking_uri=uri), threads_before


@pytest.mark.slow
def test_a_run_logs_the_requested_and_the_resolved_precision(additive_run, capsys):
    code, client, threads_before = additive_run
    assert code == 0
    assert torch.get_num_threads() == threads_before  # the run put the test's threads back
    experiment = client.get_experiment_by_name("skill-bench/sota")
    runs = client.search_runs([experiment.experiment_id])
    child = next(run for run in runs if run.data.tags.get("agent") == "cpv-additive")
    parent = next(run for run in runs if "agent" not in run.data.tags)
    resolved = resolve_precision("auto", "cpu")
    assert child.data.params["train.precision"] == resolved
    assert child.data.params["train.precision_requested"] == "auto"
    assert child.data.tags["precision"] == resolved
    assert child.data.params["agent.plan_inputs"] == "difference"
    assert child.data.params["agent.plan_pooling"] == "sum"
    cores = usable_cores()
    assert parent.data.params["precision"] == resolved
    # One unit: one worker on one thread (or OMP_NUM_THREADS when it is set).
    threads = env_threads(cores) or 1
    assert (parent.data.params["workers"], parent.data.params["threads"]) == ("1", str(threads))


@pytest.mark.slow
def test_the_run_prints_the_parallelism_it_chose(tmp_path, tracking_uri, work_dir, capsys):
    args = ["run", "--suite", "sota", "--preset", "smoke", "--agents", "cpv-naive",
            "--seeds", "0", "--tracking-uri", tracking_uri, "--work-dir", str(work_dir),
            "--no-progress", "--workers", "1"]
    assert cli.main(args) == 0
    cores = usable_cores()
    threads = env_threads(cores) or 1
    assert (f"bench run: 1 worker x {threads} thread{'s' * (threads > 1)} (chosen for {cores} "
            "CPU" in capsys.readouterr().out)


def test_unit_keys_hold_the_requested_precision_not_the_resolved_one():
    """The same keys on a machine with or without fast bfloat16 (a report rebuilt elsewhere
    finds its runs); a preset naming no precision asks for 'auto', which differs from the
    float32 that runs stored before 'auto' existed trained in."""
    suite, preset = load_suite("sota"), load_preset("smoke")
    unit = Unit("cpv-full", 0, vars(make_config("cpv-full")))
    assert "precision" not in preset.train

    def key(**train) -> str:
        changed = type(preset)(**{**vars(preset), "train": {**preset.train, **train}})
        return unit.key(suite, changed, "digest")

    assert key() == key(precision="auto")
    assert key() != key(precision="float32") != key(precision="bfloat16")


# 4. Device-agnostic ----------------------------------------------------------------------------
def test_asking_for_a_missing_gpu_is_one_line():
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    for device in ("cuda", "cuda:0"):
        with pytest.raises(BenchError, match=rf"^device '{device}' asked for but no CUDA GPU is "
                                             r"available here \(--device cpu runs on the CPU\)$"):
            resolve_device(device)
    assert resolve_device("cpu") == torch.device("cpu")


def test_a_device_is_what_a_preset_may_name():
    """--device is checked by the type of a preset's device key (schema.Device)."""
    for device in ("tpu", "cuda:x", "CPU"):
        with pytest.raises(BenchError, match=rf"^--device = '{device}'; allowed: cpu, cuda or "
                                             "cuda:N$"):
            resolve_device(device)


def test_the_paper_preset_runs_on_the_cpu_when_told(tmp_path, tracking_uri, work_dir, capsys):
    """Without a GPU the paper preset (device cuda) is refused before anything is written,
    and its device is the one thing `--device cpu` changes."""
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    before = sorted(path.name for path in tmp_path.rglob("*"))
    args = ["run", "--suite", "sota", "--preset", "paper", "--agents", "cpv-full", "--seeds",
            "0", "--tracking-uri", tracking_uri, "--work-dir", str(work_dir), "--no-progress"]
    assert cli.main(args) == 2
    assert capsys.readouterr().err.strip() == ("error: device 'cuda' asked for but no CUDA GPU "
                                               "is available here (--device cpu runs on the CPU)")
    assert sorted(path.name for path in tmp_path.rglob("*")) == before


# 5. CPV-additive: its own agent, its own marked row ----------------------------------------------
def test_cpv_additive_is_registered_with_our_plan_encoder(capsys):
    assert "cpv-additive" in available_agents()
    config = make_config("cpv-additive")
    assert (config.plan_inputs, config.plan_pooling) == ("difference", "sum")
    # The paper's models keep the reference's encoder.
    for paper_agent in ("cpv-full", "cpv-naive"):
        config = make_config(paper_agent)
        assert (config.plan_inputs, config.plan_pooling) == ("stacked", "flatten")
    assert cli.main(["agents"]) == 0
    listing = capsys.readouterr().out
    assert "cpv-additive\n" in listing.splitlines(keepends=True)
    assert "  plan_inputs: str = 'difference'" in listing


def test_cpv_additive_is_in_sota_and_ablation():
    for suite in ("sota", "ablation"):
        assert "cpv-additive" in load_suite(suite).agents


def synthetic(agents: list[str], protocols: list[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    rng = np.random.default_rng(0)
    episodes = [{"agent": agent, "seed": seed, "protocol": protocol, "episode": episode,
                 "success": bool(rng.random() < 0.5), "length": int(rng.integers(5, 50))}
                for agent in agents for seed in range(2) for protocol in protocols
                for episode in range(4)]
    runs = [{"agent": agent, "seed": seed, "imitation_accuracy": 0.5, "train_seconds": 1.0,
             "eval_seconds": 1.0, "samples_per_second": 10.0}
            for agent in agents for seed in range(2)]
    return pd.DataFrame(episodes), pd.DataFrame(runs)


def test_the_report_marks_rows_beyond_the_paper():
    agents = ["cpv-naive", "cpv-full", "cpv-additive"]
    episodes, runs = synthetic(agents, ["4-skills", "1,1"])
    report = build_report(spec_for("sota"), "cpu", episodes, runs, reps=50)
    markdown = to_markdown(report)
    _, rows = table_rows(report)
    assert [row[0] for row in rows[:3]] == ["cpv-naive", "cpv-full",
                                            f"cpv-additive {BEYOND_MARK}"]
    assert f"| cpv-additive {BEYOND_MARK} |" in markdown
    notes = [line for line in markdown.splitlines() if line.startswith(BEYOND_MARK)]
    assert len(notes) == 1 and notes[0].startswith(f"{BEYOND_MARK} cpv-additive: beyond the "
                                                   "paper.")
    assert r"cpv-additive \dag{}" in to_latex(report)
    # A report without such an agent has neither mark nor note.
    episodes, runs = synthetic(agents[:2], ["4-skills"])
    plain = to_markdown(build_report(spec_for("sota"), "cpu", episodes, runs, reps=50))
    assert BEYOND_MARK not in plain


@pytest.mark.slow
def test_run_suite_keeps_the_callers_threads_by_default(tracking_uri, work_dir):
    """The library call (no AUTO) runs in-process on the caller's threads, as before."""
    before = torch.get_num_threads()
    run_suite(load_suite("sota"), load_preset("smoke"), tracking_uri, agents=["cpv-naive"],
              seeds=[1], work_dir=work_dir, progress=False)
    assert torch.get_num_threads() == before
    runs = MlflowClient(tracking_uri=tracking_uri).search_runs(
        [MlflowClient(tracking_uri=tracking_uri).get_experiment_by_name(
            "skill-bench/sota").experiment_id])
    parent = next(run for run in runs if "agent" not in run.data.tags)
    assert (parent.data.params["workers"], parent.data.params["threads"]) == ("1", str(before))


# 6. bench perf contention ----------------------------------------------------------------------
@pytest.mark.parametrize("scenarios, policies, named", [
    (["units"], ["PASSIVE"], "unknown scenario 'units'; allowed: unit, suite"),
    (["unit"], ["SPIN"], "unknown policy 'SPIN'; allowed: PASSIVE, ACTIVE"),
    ([], ["PASSIVE"], "unknown scenario ''"),
])
def test_contention_refuses_unknown_scenarios_and_policies(tmp_path, scenarios, policies, named):
    from benchmark.perf_contention import perf_contention

    with pytest.raises(BenchError, match=f"^{named}"):
        perf_contention(tmp_path / "out.json", scenarios, policies)
    assert not (tmp_path / "out.json").exists()


def test_contention_command_line_refuses_empty_lists(capsys):
    assert cli.main(["perf", "contention", "--scenarios", ""]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "--scenarios" in err and "\n" not in err


def test_contention_leaves_no_run_behind_when_cut_short():
    """A measurement that times out kills the runs it started (a real sleeping process)."""
    import subprocess
    import sys

    from benchmark.perf_contention import _run_together

    command = [sys.executable, "-c", "import os, time; print(os.getpid(), flush=True); "
               "time.sleep(120)"]
    started = []
    real_popen = subprocess.Popen

    def recording_popen(*args, **kwargs):
        process = real_popen(*args, **kwargs)
        started.append(process)
        return process

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(subprocess, "Popen", recording_popen)
        with pytest.raises(BenchError, match="a run took over 1 s"):
            _run_together([command, command], "PASSIVE", timeout=1.0)
    assert len(started) == 2 and all(process.poll() is not None for process in started)


def test_contention_reads_the_lone_runs_parallelism_from_its_suite_run(tmp_path, migrated_store):
    """The (workers, threads) a lone run chose are its suite run's params, read through the
    tracking package from a real store; a unit run's params beside it are not taken for them."""
    import shutil

    from benchmark.perf_contention import _parallelism_of
    from benchmark.tracking import KIND_TAG, Tracker
    from benchmark.tracking.layout import SUITE_KIND

    shutil.copyfile(migrated_store, tmp_path / "mlflow.db")
    tracker = Tracker(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = tracker.experiment("skill-bench/sota")
    with tracker.run(experiment, "sota-smoke", {KIND_TAG: SUITE_KIND}) as suite:
        tracker.log_params(suite, {"workers": 2, "threads": 1})
    # Newer, so listed first: a reader of any run with the params would take this one.
    with tracker.run(experiment, "cpv-full-seed0", {KIND_TAG: "unit"}) as unit:
        tracker.log_params(unit, {"workers": 7, "threads": 7})
    assert _parallelism_of(tmp_path) == (2, 1)
