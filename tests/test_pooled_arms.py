"""scripts/pooled_arms.py pools an agent's seeds over real MLflow stores and suites into arms."""

import shutil

import pytest
from mlflow.tracking import MlflowClient

from tests.script_loader import load_script
from tests.test_unit_runs_table import log_run

PROTOCOLS = ("4-skills", "8-skills", "16-skills", "1_1", "2_2", "4_4")


def log_unit(client: MlflowClient, experiment: str, agent: str, seed: int,
             success: float) -> None:
    metrics = {f"eval/{name}/success_rate": success for name in PROTOCOLS}
    log_run(client, experiment, f"{agent}-seed{seed}",
            {**metrics, "eval/imitation_accuracy": 0.5 + success / 10}, {})
    run = client.search_runs([experiment], f"attributes.run_name = '{agent}-seed{seed}'")[0]
    client.set_tag(run.info.run_id, "agent", agent)
    client.set_tag(run.info.run_id, "seed", str(seed))


def test_an_arm_pools_its_seeds_over_stores(tracking_uri, tmp_path, migrated_store, capsys):
    script = load_script("pooled_arms")
    other = tmp_path / "other.db"
    shutil.copyfile(migrated_store, other)
    first, second = MlflowClient(tracking_uri), MlflowClient(f"sqlite:///{other}")
    base = first.create_experiment("skill-bench/base")
    log_unit(first, base, "cpv-additive", 0, 0.2)
    log_unit(first, base, "cpv-additive", 1, 0.4)
    log_unit(first, base, "cpv-full", 2, 0.9)  # another agent: not in the arm
    more = second.create_experiment("skill-bench/base")
    log_unit(second, more, "cpv-additive", 2, 0.6)
    faster = second.create_experiment("skill-bench/faster")
    for seed in (0, 1, 2):
        log_unit(second, faster, "cpv-additive", seed, 0.8)
    arms = ["--agent", "cpv-additive", "--arm", f"base={tracking_uri}:base",
            "--arm", f"base=sqlite:///{other}:base", "--arm", f"fast=sqlite:///{other}:faster"]
    assert script.main(arms) == 0
    lines = capsys.readouterr().out.splitlines()
    base_row = [cell.strip() for cell in lines[2].strip("|").split("|")]
    fast_row = [cell.strip() for cell in lines[3].strip("|").split("|")]
    assert base_row[:3] == ["base", "0,1,2", "40.0"]  # (20 + 40 + 60) / 3
    assert base_row[8] == "54.0"  # imitation: (52 + 54 + 56) / 3
    assert base_row[-1].startswith("50.0")  # an arm against itself
    assert fast_row[:3] == ["fast", "0,1,2", "80.0"]
    assert fast_row[-1].startswith("100.0")  # every seed of it beats every seed of base
    # The same seed from two sources is refused, not counted twice.
    twice = ["--agent", "cpv-additive", "--arm", f"a=sqlite:///{other}:faster",
             "--arm", f"a=sqlite:///{other}:faster"]
    assert script.main(twice) == 2
    assert "of cpv-additive twice in one arm" in capsys.readouterr().err


@pytest.mark.parametrize("arm", ["nothing", "=sqlite:///x.db:s", "a=:suite"])
def test_a_malformed_arm_is_one_line(arm, capsys):
    assert load_script("pooled_arms").main(["--agent", "cpv-full", "--arm", arm]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --arm") and err.count("\n") == 1
