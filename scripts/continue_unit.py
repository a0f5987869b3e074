"""Continue a finished unit's training to a larger step budget, without redoing its steps.

    python scripts/continue_unit.py --tracking-uri sqlite:///mlflow.db --run RUN_ID \
        --suite longer.toml --seed 0 --work-dir .bench
    bench run --suite longer.toml --seeds 0 ...      # resumes at the finished run's last step

With a constant learning rate a run's first N steps do not depend on how many steps it will
take (every batch is drawn from (seed, step) alone, the agents count no steps), so the
checkpoint a finished N-step unit logged (weights and Adam state) is the step-N checkpoint of
the same unit at a larger budget. This script checks that the two units are the same agent,
config, seed, dataset and constant schedule, and places that checkpoint where `bench run`
resumes the larger unit from. The larger unit's MLflow run then holds steps N+1 onwards only;
the earlier ones are the finished run's. A measurement tool (issue 15's longer runs), not part
of the `bench` command line.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from benchmark.agents import get_agent, make_config, save_checkpoint
from benchmark.errors import BenchError
from benchmark.planning import environment, plan_units
from benchmark.storage import scratch_directory
from benchmark.suites import load_suite, preset_for
from benchmark.tracking import Tracker
from benchmark.tracking.layout import CHECKPOINT_ARTIFACT
from benchmark.tracking.store import quiet_downloads
from benchmark.training import TrainSettings


def continued_checkpoint(tracking_uri: str, run_id: str, suite_path: str, seed: int,
                         work_dir: Path) -> Path:
    """Write the finished run's checkpoint as the step-N checkpoint of ``suite_path``'s unit of
    the same agent at ``seed``; returns its path."""
    tracker = Tracker(tracking_uri, create=False)
    run = tracker.get_run(run_id)
    if run.info.status != "FINISHED":
        raise BenchError(f"run {run_id} is {run.info.status}, not FINISHED")
    agent, params = run.data.tags.get("agent"), run.data.params
    suite = load_suite(suite_path)
    preset = preset_for(suite, None, None)
    settings = TrainSettings(**preset.train)
    done = int(params.get("train.steps", "0"))
    if {params.get("train.lr_schedule"), settings.lr_schedule} != {"constant"}:
        raise BenchError("both units need lr_schedule 'constant': another schedule makes the "
                         "first steps depend on the budget")
    if int(params.get("train.warmup_steps", "0")) != settings.warmup_steps:
        raise BenchError(f"the run warmed up over {params.get('train.warmup_steps', '0')} "
                         f"steps, the suite's preset over {settings.warmup_steps}: the first "
                         "steps would differ")
    if not done < settings.steps:
        raise BenchError(f"the run trained {done} steps; the suite's preset asks for "
                         f"{settings.steps}: nothing to continue")
    env = environment(suite.environment)
    digest = env.data_config(preset.dataset).digest()
    if run.data.tags.get("seed") != str(seed):
        raise BenchError(f"run {run_id} is seed {run.data.tags.get('seed')}, not {seed}")
    unit = plan_units(suite, [agent], [seed])[0]
    learnt_from = [item.dataset.digest for item in run.inputs.dataset_inputs]
    if learnt_from != [digest]:
        raise BenchError(f"run {run_id} learnt from dataset {learnt_from}, the suite's is "
                         f"{digest}")
    target = work_dir / "checkpoints" / f"{unit.key(suite, preset, digest)}.pt"
    if target.exists():
        raise BenchError(f"{target} exists: the unit has a checkpoint of its own")
    with scratch_directory() as scratch:
        with quiet_downloads():  # a refusal below stays one line on stderr
            path = tracker.download_artifact(run_id, CHECKPOINT_ARTIFACT, scratch)
        state = torch.load(path, map_location="cpu", weights_only=True)
        # Into the suite's own agent, whose load_state_dict is the config check (the one bench
        # eval and a resume use: a field the checkpoint predates counts at its default), and
        # out through the harness's atomic checkpoint writer, with the step a resumed unit
        # starts from.
        continued = get_agent(agent)(make_config(agent, unit.config),
                                     tuple(state["observation_shape"]), "cpu", seed)
        continued.load_state_dict(state)
    save_checkpoint(continued, target, extra={"step": done})
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tracking-uri", required=True)
    parser.add_argument("--run", required=True, help="the finished unit run to continue")
    parser.add_argument("--suite", required=True, help="the suite file of the larger budget")
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--work-dir", type=Path, default=Path(".bench"))
    args = parser.parse_args(argv)
    try:
        target = continued_checkpoint(args.tracking_uri, args.run, args.suite, args.seed,
                                      args.work_dir)
    except BenchError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(target)
    return 0


if __name__ == "__main__":
    sys.exit(main())
