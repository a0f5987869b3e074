"""scripts/unit_runs_table.py reads unit runs from a real MLflow store into markdown rows."""

from mlflow.tracking import MlflowClient

from benchmark.tracking.layout import KIND_TAG, SUITE_KIND, UNIT_KEY_TAG
from tests.script_loader import load_script


def log_run(client: MlflowClient, experiment_id: str, name: str, metrics: dict[str, float],
            params: dict[str, str], status: str = "FINISHED",
            tags: dict[str, str] | None = None) -> None:
    """A run as `bench run` leaves it: a unit run carries its unit key unless ``tags`` says
    otherwise."""
    tags = {UNIT_KEY_TAG: f"key-of-{name}"} if tags is None else tags
    run = client.create_run(experiment_id, run_name=name, tags=tags)
    for key, value in metrics.items():
        client.log_metric(run.info.run_id, key, value)
    for key, value in params.items():
        client.log_param(run.info.run_id, key, value)
    client.set_terminated(run.info.run_id, status)


def test_rows_show_unit_runs_only_and_format_each_cell(tracking_uri):
    table = load_script("unit_runs_table")
    client = MlflowClient(tracking_uri)
    suite = client.create_experiment("skill-bench/trial")
    other = client.create_experiment("skill-bench/other")
    log_run(client, suite, "skill-fs-dl-seed2",
            {"eval/imitation_accuracy": 0.5521, "analysis/probe_accuracy_knowledge": 0.298,
             "analysis/reconstruction_ratio_skill_to_knowledge": 1.8249,
             "eval/1_1/success_rate": 0.25}, {"agent.similarity_weight": "1.0"})
    log_run(client, suite, "cpv-full-seed0", {"eval/imitation_accuracy": 0.68}, {})
    # not a unit, although it carries an imitation accuracy: no unit key
    log_run(client, suite, "suite", {"eval/imitation_accuracy": 0.6}, {},
            tags={KIND_TAG: SUITE_KIND})
    log_run(client, suite, "skill-seed0", {"eval/imitation_accuracy": 0.1}, {}, "FAILED")
    log_run(client, other, "cpv-full-seed1", {"eval/imitation_accuracy": 0.7}, {})

    rows = table.rows(tracking_uri, "trial")

    assert len(rows) == 2
    cpv, skill = rows  # ordered by run name
    cells = [part.strip() for part in skill.strip("|").split("|")]
    columns = ["experiment", "agent", "similarity", "seed", *(c[0] for c in table.COLUMNS)]
    by_column = dict(zip(columns, cells, strict=True))
    assert by_column["agent"] == "skill-fs-dl" and by_column["seed"] == "2"
    assert by_column["similarity"] == "1.0"
    assert by_column["probe u_k %"] == "29.8"
    assert by_column["ratio"] == "1.82"
    assert by_column["imitation %"] == "55.2"
    assert by_column["1,1"] == "25.0"
    assert by_column["probe u_s %"] == "-"
    assert "| cpv-full | - | 0 |" in cpv
    assert len(table.rows(tracking_uri, None)) == 3


def test_curve_rows_give_each_analysis_step_its_own_row(tracking_uri):
    """--curve: a row per step where the probe was measured, each cell the value logged at that
    step (a metric not logged there is "-"), for finished unit runs only."""
    table = load_script("unit_runs_table")
    client = MlflowClient(tracking_uri)
    suite = client.create_experiment("skill-bench/curve")
    run = client.create_run(suite, run_name="skill-fs-dl-seed1",
                            tags={UNIT_KEY_TAG: "key-of-curve"}).info.run_id
    for step, probe, distance in ((600, 0.41, 0.30), (1200, 0.35, 0.29)):
        client.log_metric(run, "analysis/probe_accuracy_knowledge", probe, step=step)
        client.log_metric(run, "metrics/partner_distance_knowledge_part_to_knowledge_partner",
                          distance, step=step)
    client.log_metric(run, "analysis/reconstruction_ratio_skill_to_knowledge", 1.5, step=1200)
    client.log_metric(run, "metrics/accuracy", 0.5, step=900)  # no analysis at 900: no row
    client.set_terminated(run, "FINISHED")
    log_run(client, suite, "skill-fs-dl-seed2", {"analysis/probe_accuracy_knowledge": 0.3}, {},
            "FAILED")

    rows = table.curve_rows(tracking_uri, "curve")

    columns = ["experiment", "agent", "seed", "step", *(c[0] for c in table.CURVE_COLUMNS)]
    cells = [dict(zip(columns, [part.strip() for part in row.strip("|").split("|")],
                      strict=True)) for row in rows]
    assert [(row["seed"], row["step"]) for row in cells] == [("1", "600"), ("1", "1200")]
    assert [row["probe u_k %"] for row in cells] == ["41.0", "35.0"]
    assert [row["ratio"] for row in cells] == ["-", "1.50"]
    assert [row["d(u_k, kp)"] for row in cells] == ["0.30", "0.29"]
    assert [row["train accuracy %"] for row in cells] == ["-", "-"]
