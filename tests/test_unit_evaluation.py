"""A smoke unit with validation during training and rollout pictures, end to end: `bench run`
of a suite whose own smoke preset turns them on, into an SQLite MLflow store in a tmp folder.

What it shows: val/ curves against steps and samples, best.pt beside checkpoint.pt, the test
evaluation on the weights the preset names (and the report saying which), GIF artifacts that open
with PIL, and a training trajectory that validation leaves unchanged.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import mlflow
import pytest
from mlflow.tracking import MlflowClient
from PIL import Image

from benchmark import cli
from benchmark.tracking import UNIT_KEY_TAG
from reports.report import evaluated_weights

pytestmark = pytest.mark.usefixtures("torch_one_thread", "isolated_mlflow")

SUITE = """
name = "{name}"
agents = ["cpv-full"]
protocols = ["4-skills", "1,1"]
seeds = [0]
preset = "smoke"
[presets.smoke]
observation = "symbolic"
device = "cpu"
imitation_samples = 256
[presets.smoke.dataset]
num_samples = 256
test_references_per_skill = 2
[presets.smoke.train]
steps = 20
batch_size = 32
checkpoint_every = 10
log_every = 5
{train}
[presets.smoke.eval]
episodes_scale = 0.05
"""
VALIDATED = 'validate_every = 5\nvalidation_episodes = 4\neval_checkpoint = "best"'


@dataclass
class Ran:
    uri: str
    work: Path
    run: object
    code: int

    @property
    def client(self) -> MlflowClient:
        return MlflowClient(self.uri)

    def history(self, key: str) -> list[tuple[int, float]]:
        return [(m.step, m.value) for m in self.client.get_metric_history(self.run.info.run_id,
                                                                          key)]


def bench_run(folder: Path, migrated_store: Path, smoke_dataset: Path, name: str,
              train: str) -> Ran:
    folder.mkdir(parents=True, exist_ok=True)
    store = folder / "mlflow.db"
    shutil.copyfile(migrated_store, store)
    uri, work = f"sqlite:///{store}", folder / "work"
    shutil.copytree(smoke_dataset, work / "data" / smoke_dataset.name)
    suite = folder / f"{name}.toml"
    suite.write_text(SUITE.format(name=name, train=train))
    code = cli.main(["run", "--suite", str(suite), "--preset", "smoke", "--tracking-uri", uri,
                     "--work-dir", str(work), "--no-progress", "--threads", "1",
                     "--workers", "1"])
    mlflow.set_tracking_uri(None)
    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name(f"skill-bench/{name}")
    runs = [] if experiment is None else [
        r for r in client.search_runs([experiment.experiment_id]) if UNIT_KEY_TAG in r.data.tags]
    return Ran(uri, work, runs[0] if runs else None, code)


@pytest.fixture(scope="module")
def validated(tmp_path_factory, migrated_store, smoke_dataset, torch_one_thread) -> Ran:
    return bench_run(tmp_path_factory.mktemp("validated"), migrated_store, smoke_dataset,
                     "validated", VALIDATED)


@pytest.fixture(scope="module")
def plain(tmp_path_factory, migrated_store, smoke_dataset, torch_one_thread) -> Ran:
    return bench_run(tmp_path_factory.mktemp("plain"), migrated_store, smoke_dataset, "plain",
                     "rollout_episodes = 0")


@pytest.mark.slow
def test_validation_curves_and_best_checkpoint(validated):
    assert validated.code == 0
    run, params = validated.run, validated.run.data.params
    curve = validated.history("val/success")
    assert [step for step, _ in curve] == [5, 10, 15, 20]
    assert [value for _, value in validated.history("val/samples")] == [160, 320, 480, 640]
    assert [step for step, _ in validated.history("val/1_1/success_rate")] == [5, 10, 15, 20]
    best = max(value for _, value in curve)
    assert run.data.metrics["val/best_success"] == best
    assert run.data.metrics["val/best_step"] == next(s for s, v in curve if v == best)
    assert params["eval.checkpoint"] == "best" and params["train.validate_every"] == "5"
    artifacts = {item.path for item in validated.client.list_artifacts(run.info.run_id)}
    assert {"best.pt", "checkpoint.pt"} <= artifacts
    checkpoints = validated.work / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == sorted(
        f"{run.data.tags[UNIT_KEY_TAG]}{suffix}" for suffix in (".best.pt.txt", ".pt.txt"))
    assert evaluated_weights([run]).startswith("the best checkpoint on the validation split")


@pytest.mark.slow
def test_the_test_evaluation_used_the_best_weights(validated, capsys):
    """bench eval of best.pt repeats the unit's own test evaluation exactly."""
    code = cli.main(["eval", validated.run.info.run_id, "--checkpoint", "best",
                     "--tracking-uri", validated.uri, "--work-dir", str(validated.work),
                     "--threads", "1", "--no-progress"])
    assert code == 0, capsys.readouterr().err
    mlflow.set_tracking_uri(None)
    child = next(r for r in validated.client.search_runs([validated.run.info.experiment_id])
                 if r.data.tags.get("mlflow.parentRunId") == validated.run.info.run_id)
    own = {k: v for k, v in validated.run.data.metrics.items()
           if k.startswith("eval/") and k != "eval/imitation_accuracy"}
    assert {k: child.data.metrics[k] for k in own} == own


@pytest.mark.slow
def test_validation_leaves_the_units_training_unchanged(validated, plain):
    assert plain.code == 0
    for key in ("losses/total", "losses/action"):
        assert validated.history(key) == plain.history(key) != []
    assert plain.run.data.params["eval.checkpoint"] == "last"
    assert not any(key.startswith("val/") for key in plain.run.data.metrics)
    assert validated.run.data.tags[UNIT_KEY_TAG] != plain.run.data.tags[UNIT_KEY_TAG]
    assert evaluated_weights([plain.run]) == "the last checkpoint (the paper's)"


@pytest.mark.slow
def test_a_unit_logs_rollout_gifs(validated, plain, tmp_path):
    """Two GIFs of the suite's protocol of the fewest skills (1,1 here) by default; none with
    rollout_episodes = 0."""
    run_id = validated.run.info.run_id
    names = sorted(item.path for item in validated.client.list_artifacts(run_id, "rollouts"))
    assert names == ["rollouts/1_1-0.gif", "rollouts/1_1-1.gif"]
    for name in names:
        path = Path(validated.client.download_artifacts(run_id, name, str(tmp_path)))
        assert path.stat().st_size > 0
        with Image.open(path) as gif:
            assert gif.format == "GIF" and gif.n_frames > 1
    assert validated.run.data.metrics["time/rollout_seconds"] > 0
    assert not plain.client.list_artifacts(plain.run.info.run_id, "rollouts")
    assert "time/rollout_seconds" not in plain.run.data.metrics


@pytest.mark.slow
def test_unknown_rollout_protocol_is_refused_before_any_run(tmp_path, migrated_store,
                                                            smoke_dataset, capsys):
    ran = bench_run(tmp_path, migrated_store, smoke_dataset, "badroll",
                    'rollout_protocol = "5-skills"')
    err = capsys.readouterr().err
    assert ran.code == 2 and ran.run is None
    assert "unknown protocol '5-skills'" in err and err.strip().count("\n") == 0, err
