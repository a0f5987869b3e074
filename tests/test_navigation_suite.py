"""The nav suite end to end (smoke preset, MLflow on SQLite), `bench maps`, the inference API and
bad input through the command line: one line on stderr, exit code 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from mlflow.tracking import MlflowClient
from PIL import Image

from benchmark import cli
from benchmark.agents import get_agent, make_config, save_checkpoint
from benchmark.errors import BenchError
from benchmark.navigation.core import distance_fields
from benchmark.navigation.data import NavBatchSampler, NavDataset, NavDatasetConfig, make_dataset
from benchmark.navigation.grid import GridSettings, quantise
from benchmark.navigation.inference import Policy, plan
from benchmark.navigation.maps import FREE, OCCUPIED, load_map
from benchmark.navigation.procedural import procedural_map
from benchmark.training import TrainSettings, train
from tests.readme import readme_command
from tests.test_navigation_maps import MAPS, needs_maps

AGENTS = ["cpv-full", "skill-fs", "skill-fs-dl", "skill-fs-kl", "skill-fs-sl"]


def write_procedural_map(folder: Path, seed: int = 0, name: str = "synthetic") -> Path:
    """A procedural map saved as a map_server PGM + YAML (free 254, wall 0, unknown 205)."""
    occupancy = procedural_map(np.random.default_rng(seed), 20.0)
    pixels = np.choose(occupancy.classes, [254, 0, 205]).astype(np.uint8)
    Image.fromarray(pixels).save(folder / f"{name}.pgm")
    path = folder / f"{name}.yaml"
    path.write_text(f"image: {name}.pgm\nresolution: 0.05\norigin: [-2.0, -3.0, 0.0]\n"
                    "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return path


def _bench(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code: int, err: str, fragment: str) -> None:
    assert code == 2
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert fragment in err, err


@pytest.mark.slow
def test_nav_suite_smoke_end_to_end(tmp_path, tracking_uri, monkeypatch, capsys,
                                    torch_one_thread) -> None:
    monkeypatch.chdir(tmp_path)  # the default map set is ./.bench/maps
    sources = [write_procedural_map(tmp_path)]
    if MAPS.is_dir():
        sources += sorted(MAPS.glob("*.yaml"))
    code, out, _ = _bench(capsys, "maps", "import", *map(str, sources))
    assert code == 0 and out.count("imported") == len(sources)
    code, out, err = _bench(capsys, "run", "--suite", "nav", "--preset", "smoke", "--seeds", "0",
                            "--tracking-uri", tracking_uri, "--no-progress")
    assert code == 0, err
    client = MlflowClient(tracking_uri)
    experiment = client.get_experiment_by_name("skill-bench/nav")
    runs = client.search_runs([experiment.experiment_id])
    units = [r for r in runs if "agent" in r.data.tags]
    assert sorted(r.data.tags["agent"] for r in units) == sorted(AGENTS)
    for run in units:
        assert run.info.status == "FINISHED"
        assert run.data.tags["environment"] == "navigation"
        assert run.data.tags["env_version"] == "v0"
        for protocol in ("procedural", "real-maps"):
            assert 0 <= run.data.metrics[f"eval/{protocol}/success_rate"] <= 1
        assert run.data.params["data.grid_size"] == "24"
        artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
        assert {"episodes.csv", "config.json", "checkpoint.pt"} <= artifacts
        if run.data.tags["agent"].startswith("skill"):  # the disentanglement analysis
            assert "disentanglement.png" in artifacts
            assert run.data.metrics["analysis/reconstruction_ratio_skill_to_knowledge"] > 0
    _analyse_again(units, tracking_uri)
    episodes = client.download_artifacts(units[0].info.run_id, "episodes.csv", str(tmp_path))
    table = pd.read_csv(episodes)
    assert {"protocol", "success", "length", "map", "shortest_length"} <= set(table.columns)
    assert len(table) == 8 + 7  # the smoke preset's episode counts
    parent = next(r for r in runs if r.data.tags.get("skill_bench.kind") == "suite")
    cited = json.loads(Path(client.download_artifacts(
        parent.info.run_id, "reference_results.json", str(tmp_path))).read_text())
    assert cited[0]["success_rate"] == 0.946 and cited[0]["reproduced"] is False
    # A second invocation finds every unit FINISHED and only summarises.
    code, again, _ = _bench(capsys, "run", "--suite", "nav", "--preset", "smoke", "--seeds",
                            "0", "--tracking-uri", tracking_uri, "--no-progress")
    assert "procedural" in again and "real-maps" in again  # the summary table
    assert code == 0 and len(client.search_runs([experiment.experiment_id])) == len(runs)


@pytest.mark.slow
def test_a_run_on_another_map_set_is_reported_with_its_map_set(tmp_path, tracking_uri,
                                                              monkeypatch, capsys,
                                                              torch_one_thread) -> None:
    """`bench run --map-set` puts the map set in the unit keys; `bench report` (the command the
    run prints next) finds those runs, and its rerun command names the map set. Before, it
    said the suite had no runs of its current config."""
    monkeypatch.chdir(tmp_path)
    other = tmp_path / "other maps"
    code, _, err = _bench(capsys, "maps", "import", str(write_procedural_map(tmp_path)),
                          "--map-set", str(other))
    assert code == 0, err
    code, _, err = _bench(capsys, "run", "--suite", "nav", "--preset", "smoke", "--seeds", "0",
                          "--agents", "cpv-full", "--map-set", str(other), "--tracking-uri",
                          tracking_uri, "--no-progress", "--workers", "1", "--threads", "1")
    assert code == 0, err
    code, _, err = _bench(capsys, "report", "--suite", "nav", "--preset", "smoke",
                          "--tracking-uri", tracking_uri, "--out", str(tmp_path / "report"),
                          "--no-mlflow", "--no-progress")
    assert code == 0, err
    command = next(line for line in (tmp_path / "report" / "report.md").read_text().splitlines()
                   if line.startswith("- command:"))
    assert command.endswith(f"--agents cpv-full --seeds 0 --map-set '{other}'"), command


def _analyse_again(units: list, tracking_uri: str) -> None:
    """`bench analyze` asks the registry for a navigation run's analysis: on maps drawn like its
    dataset's (read back from the run), it repeats the metrics the run logged; a CPV run has
    none."""
    from benchmark.analyze import analyse_run
    from benchmark.suites import load_suite, preset_for

    settings = dict(preset_for(load_suite("nav"), "smoke").analysis)
    skill = next(run for run in units if run.data.tags["agent"] == "skill-fs")
    again = analyse_run(skill.info.run_id, tracking_uri, settings)
    assert again and again == pytest.approx(
        {key: skill.data.metrics[key] for key in again}, rel=1e-5)
    cpv = next(run for run in units if run.data.tags["agent"] == "cpv-full")
    with pytest.raises(BenchError, match="needs a SKILL run"):
        analyse_run(cpv.info.run_id, tracking_uri, settings)


def test_nav_suite_without_maps_is_one_line_error(tmp_path, tracking_uri, monkeypatch,
                                                  capsys) -> None:
    monkeypatch.chdir(tmp_path)
    code, _, err = _bench(capsys, "run", "--suite", "nav", "--preset", "smoke",
                          "--tracking-uri", tracking_uri)
    _one_line_error(code, err, "bench maps import")
    code, _, err = _bench(capsys, "run", "--suite", "nav", "--preset", "prototype",
                          "--tracking-uri", tracking_uri)
    _one_line_error(code, err, "unknown preset 'prototype'")
    code, _, err = _bench(capsys, "run", "--suite", "nav", "--preset", "smoke",
                          "--observation", "symbolic", "--tracking-uri", tracking_uri)
    _one_line_error(code, err, "one observation")


def test_maps_import_copies_the_map_and_writes_a_preview(tmp_path, capsys) -> None:
    source = tmp_path / "source"
    source.mkdir()
    original = load_map(write_procedural_map(source, seed=2, name="office"))
    map_set = tmp_path / "set"
    code, out, _ = _bench(capsys, "maps", "import", str(source / "office.yaml"), "--map-set",
                          str(map_set))
    assert code == 0 and "preview" in out
    settings = yaml.safe_load((map_set / "office.yaml").read_text())
    assert settings["image"] == "office.pgm" and settings["origin"] == [-2.0, -3.0, 0.0]
    copied = load_map(map_set / "office.yaml")
    assert np.array_equal(copied.classes, original.classes)
    preview = Image.open(map_set / "office.preview.png")
    assert preview.height == original.shape[0] and preview.width > 2 * original.shape[1]
    code, out, _ = _bench(capsys, "maps", "list", "--map-set", str(map_set))
    assert code == 0 and out.strip() == str(map_set / "office.yaml")


@pytest.mark.parametrize(("yaml_text", "image", "fragment"), [
    ("resolution: 0.05\n", "m.pgm", "missing key 'image'"),
    ("image: m.pgm\n", "m.pgm", "missing key 'resolution'"),
    ("image: gone.pgm\nresolution: 0.05\n", "m.pgm", "does not exist"),
    ("image: m.jpg\nresolution: 0.05\n", "m.jpg", "allowed: PGM, PNG"),
    ("image: m.pgm\nresolution: 0.05\n", "blank", "no free navigation cell"),
])
def test_bad_maps_are_refused(tmp_path, capsys, yaml_text: str, image: str,
                              fragment: str) -> None:
    if image == "blank":  # every pixel unknown grey: nothing to stand on
        Image.fromarray(np.full((40, 40), 205, np.uint8)).save(tmp_path / "m.pgm")
    else:
        Image.fromarray(np.full((40, 40), 254, np.uint8)).save(tmp_path / image)
    (tmp_path / "m.yaml").write_text(yaml_text)
    code, _, err = _bench(capsys, "maps", "import", str(tmp_path / "m.yaml"), "--map-set",
                          str(tmp_path / "set"))
    _one_line_error(code, err, fragment)
    assert not (tmp_path / "set" / "m.yaml").exists()


@pytest.fixture(scope="module")
def trained_policy(tmp_path_factory) -> Policy:
    """CPV-full trained for 200 steps on a small navigation set (about 30 s on one thread)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    config = NavDatasetConfig(num_samples=3000, num_maps=150)
    root = tmp_path_factory.mktemp("policy")
    dataset = NavDataset.load(make_dataset(config, root, progress=False)[0])
    agent = get_agent("cpv-full")(make_config("cpv-full"), (3, 24, 24), "cpu", 0)
    train(agent, NavBatchSampler(dataset, "train"), TrainSettings(steps=200, batch_size=64),
          root / "checkpoint.pt", progress=False)
    torch.set_num_threads(before)
    return Policy(agent, config.cell_size)


def _metres(grid, cell) -> tuple[float, float]:
    return tuple(float(v) for v in grid.cell_to_world(*cell))


@needs_maps
@pytest.mark.slow
def test_inference_moves_toward_the_goal_on_a_real_map(trained_policy: Policy) -> None:
    map_file = MAPS / "willow-full-0.05.yaml"
    grid = quantise(load_map(map_file), GridSettings(largest_region=False))
    rng = np.random.default_rng(0)
    free_cells = np.argwhere(quantise(load_map(map_file)).free)
    toward, trials = 0, 20
    for _ in range(trials):
        robot = free_cells[rng.integers(len(free_cells))]
        near = free_cells[np.abs(free_cells - robot).max(axis=1) <= 8]
        goal = near[rng.integers(len(near))]
        if (goal == robot).all():
            goal = near[(rng.integers(len(near) - 1) + 1) % len(near)]
        result = plan(map_file, _metres(grid, robot), _metres(grid, goal), trained_policy)
        assert result.robot_cell == tuple(robot) and result.goal_cell == tuple(goal)
        assert len(result.shortest_path) - 1 == distance_fields(
            grid.free[None], np.array([goal]))[0][tuple(robot)]
        step = np.array(result.path[1]) - robot
        after = distance_fields(grid.free[None], np.array([result.target_cell]))[0]
        toward += after[tuple(robot + step)] < after[tuple(robot)]
    assert toward >= 0.7 * trials, toward  # moving at random would score about a third


@pytest.fixture
def untrained_checkpoint(tmp_path) -> Path:
    agent = get_agent("cpv-full")(make_config("cpv-full"), (3, 24, 24), "cpu", 0)
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(agent, path)
    return path


def test_plan_command_and_its_bad_input(tmp_path, capsys, untrained_checkpoint) -> None:
    map_file = write_procedural_map(tmp_path)
    occupancy = load_map(map_file)
    grid = quantise(occupancy)
    cells = np.argwhere(grid.free)
    pose, goal = _metres(grid, cells[0]), _metres(grid, cells[-1])
    base = ["maps", "plan", "--map", str(map_file), "--checkpoint", str(untrained_checkpoint)]
    # --pose=X,Y: a negative X would otherwise read as an option
    code, out, err = _bench(capsys, *base, "--pose={},{}".format(*pose),
                            "--goal={},{}".format(*goal), "--picture", str(tmp_path / "plan.png"))
    assert code == 0, err
    assert out.startswith("move: ") and (tmp_path / "plan.png").is_file()
    wall = np.argwhere(occupancy.classes == OCCUPIED)[0]
    wall_xy = occupancy.pixel_to_world(*wall)
    blocked = f"{wall_xy[0]},{wall_xy[1]}"
    # A pose in an obstacle plans from the nearest free cell, and says so.
    code, out, err = _bench(capsys, *base, f"--pose={blocked}", "--goal={},{}".format(*goal))
    assert code == 0, err
    assert out.startswith("pose (") and "planning from the nearest free cell" in out
    # A goal in one is refused, naming the nearest free cell to give instead.
    code, _, err = _bench(capsys, *base, "--pose={},{}".format(*pose), f"--goal={blocked}")
    _one_line_error(code, err, "lies in an obstacle")
    assert "the nearest free cell is at --goal=" in err
    for flag in ("--pose", "--goal"):
        other = "--goal" if flag == "--pose" else "--pose"
        fine = "{},{}".format(*(goal if other == "--goal" else pose))
        code, _, err = _bench(capsys, *base, f"{flag}=500,500", f"{other}={fine}")
        _one_line_error(code, err, "outside the map")
    code, _, err = _bench(capsys, *base, "--pose", "1,2,3,4", "--goal", "1,2")
    _one_line_error(code, err, "X,Y")
    code, _, err = _bench(capsys, *base, "--pose={},{}".format(*pose),
                          "--goal={},{}".format(*goal), "--picture", str(tmp_path / "plan.jpg"))
    _one_line_error(code, err, "does not end in .png: the file written is PNG")
    assert not (tmp_path / "plan.jpg").exists()
    code, _, err = _bench(capsys, "maps", "plan", "--map", str(map_file), "--checkpoint",
                          str(tmp_path / "none.pt"), "--pose", "1,1", "--goal", "2,2")
    _one_line_error(code, err, "no checkpoint file")
    assert occupancy.classes[tuple(np.argwhere(occupancy.classes == FREE)[0])] == FREE


def test_plan_picture_is_drawn_at_the_policy_cell_size(tmp_path, capsys, monkeypatch,
                                                        untrained_checkpoint) -> None:
    """A run's policy brings its own cell size (0.25 m here); the picture is drawn on the map
    at that size, the grid the plan was made on, not at --cell-size (default 0.5 m), in metres
    with a legend: the agent's path beside the shortest."""
    import matplotlib.pyplot as plt

    from benchmark.navigation import inference
    from benchmark.navigation.cli import plan_figure

    map_file = write_procedural_map(tmp_path)
    policy = inference.load_policy(untrained_checkpoint, cell_size=0.25)
    monkeypatch.setattr(inference, "load_run", lambda run_id, uri=None: policy)
    grid = quantise(load_map(map_file), GridSettings(cell_size=0.25))
    cells = np.argwhere(grid.free)
    pose, goal = _metres(grid, cells[0]), _metres(grid, cells[len(cells) // 2])
    code, _, err = _bench(capsys, "maps", "plan", "--map", str(map_file), "--run", "any",
                          "--pose={},{}".format(*pose), "--goal={},{}".format(*goal),
                          "--picture", str(tmp_path / "plan.png"))
    assert code == 0, err
    with Image.open(tmp_path / "plan.png") as picture:
        assert picture.width > 600
    figure = plan_figure(plan(map_file, pose, goal, policy), policy.grid_size)
    axis = figure.axes[0]
    mesh = axis.collections[0]
    labels = [text.get_text() for text in axis.get_legend().get_texts()]
    xs = np.unique(np.round(mesh.get_coordinates()[..., 0], 6))
    plt.close(figure)
    assert (axis.get_xlabel(), axis.get_ylabel()) == ("x (m)", "y (m)")
    assert mesh.get_array().size == policy.grid_size ** 2
    assert np.allclose(np.diff(xs), 0.25)  # cells of the policy's size, in metres
    assert any(label.startswith("shortest path") for label in labels)
    assert any(label.startswith("agent's planned path") for label in labels)


def test_compact_path_writes_a_repeated_cell_once():
    from benchmark.navigation.cli import compact_path

    points = [(1.0, 2.0), (1.5, 2.0)] + [(1.5, 2.5)] * 47
    assert compact_path(points) == "(1.00,2.00) (1.50,2.00) (1.50,2.50) x47"


def test_show_without_a_display_says_where_the_file_is(tmp_path, capsys, monkeypatch) -> None:
    from PIL import Image as PILImage

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    opened = []
    monkeypatch.setattr(PILImage.Image, "show", lambda self, *a, **k: opened.append(1))
    source = write_procedural_map(tmp_path)
    code, out, err = _bench(capsys, "maps", "import", str(source), "--map-set",
                            str(tmp_path / "set"), "--show")
    assert code == 0 and not opened and err == ""
    assert f"the preview is the file {(tmp_path / 'set').resolve()}" in out


@needs_maps
def test_readme_plan_example_runs_as_written(tmp_path, tracking_uri, capsys, monkeypatch,
                                             untrained_checkpoint, isolated_mlflow) -> None:
    """The README's `bench maps plan --map ../shared/maps/willow-full-0.05.yaml --pose=20,15
    --goal=24,18 --run RUN_ID`, read from the README and run word for word (RUN_ID: the id of
    a navigation run in a real MLflow store, its checkpoint untrained: the command's path, not
    the policy's skill, is under test)."""
    from benchmark.tracking import Tracker

    tracker = Tracker(tracking_uri)
    experiment = tracker.experiment("skill-bench/nav")
    with tracker.run(experiment, "cpv-full-seed0", {"environment": "navigation"}) as run_id:
        tracker.log_params(run_id, {"data.cell_size": 0.5})
        tracker.log_artifact(run_id, untrained_checkpoint)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", tracking_uri)
    (tmp_path / "main").mkdir()
    (tmp_path / "shared").symlink_to(MAPS.parent)  # ../shared/maps, as from the checkout
    monkeypatch.chdir(tmp_path / "main")
    argv = [run_id if word == "RUN_ID" else word for word in readme_command("bench maps plan ")]
    code, out, err = _bench(capsys, *argv)
    assert code == 0, err
    assert "move: " in out and "path (x, y m): " in out
