"""`bench analyze disentanglement`: a tracked run's agent rebuilt from its checkpoint artifact,
its environment's analysis of it run and logged into that run."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from benchmark.agents import get_agent
from benchmark.errors import BenchError
from benchmark.evaluate import checked_observation, load_agent, unit_record
from benchmark.planning import Environment, environment
from benchmark.storage import scratch_directory
from benchmark.tracking import Tracker, open_existing_store
from benchmark.tracking.layout import CHECKPOINT_ARTIFACT
from benchmark.tracking.store import quiet_downloads
from benchmark.unit import log_analysis

if TYPE_CHECKING:
    from mlflow.entities import Run

    from benchmark.agents import Agent
    from benchmark.environments import DataConfig
    from benchmark.schema import UnitRecord


def analyse_run(run_id: str, tracking_uri: str | None = None,
                settings: dict[str, Any] | None = None) -> dict[str, float]:
    """`bench analyze disentanglement`: rebuild a tracked run's agent from its checkpoint
    artifact, run its environment's analysis of it (on worlds drawn like those of the run's
    dataset) and log it into that run."""
    tracker = open_existing_store(tracking_uri)
    agent, run, record = _load_run_agent(tracker, run_id)
    env = environment(record.environment)
    if not env.supports_analysis(agent):
        raise BenchError(f"run {run_id} is a {record.agent} run; the disentanglement "
                         "analysis needs a SKILL run (skill, skill-no-ot, skill-fs, ...)")
    settings = {**(settings or {}), "seed": record.seed}
    # At the run's last training step, where the unit logged its own analysis: the latest
    # value of each metric is then this one, even after analyses during training.
    data_config = run_dataset_config(env, run)
    observation = checked_observation(env, run, data_config, agent.observation_shape)
    metrics = log_analysis(tracker, run_id, agent, observation, settings, env, data_config,
                           record.train.steps)
    return metrics or {}


def load_run_agent(tracker: Tracker, run_id: str) -> tuple[Agent, Run]:
    """A tracked unit run's agent on the CPU, holding its checkpoint artifact's weights and
    accelerated as the unit's was (its own analysis embedded so: the same float rounding), and
    the run."""
    agent, run, _ = _load_run_agent(tracker, run_id)
    return agent, run


def _load_run_agent(tracker: Tracker, run_id: str) -> tuple[Agent, Run, UnitRecord]:
    """``load_run_agent``, with the run's checked record (read once)."""
    from mlflow.exceptions import MlflowException

    run = tracker.get_run(run_id)
    if "agent" not in run.data.tags:
        raise BenchError(f"run {run_id} is not an agent run of a suite (no agent tag)")
    record = unit_record(run)  # bad tags and params are refused before any download
    get_agent(record.agent)
    with scratch_directory() as scratch, quiet_downloads():  # a refusal stays one line
        try:
            path = tracker.download_artifact(run_id, CHECKPOINT_ARTIFACT, scratch)
        except (MlflowException, OSError):
            raise BenchError(f"run {run_id} has no {CHECKPOINT_ARTIFACT} artifact") from None
        agent = load_agent(record, Path(path), "cpu")
    return agent, run, record


def run_dataset_config(env: Environment, run: Run) -> DataConfig:
    """The dataset config a tracked run learnt from, as its dataset input recorded it."""
    inputs = run.inputs.dataset_inputs if run.inputs else []
    if not inputs:
        raise BenchError(f"run {run.info.run_id} records no dataset input: its dataset config "
                         "is unknown")
    try:
        values = json.loads(inputs[0].dataset.profile)
    except (TypeError, ValueError):
        raise BenchError(f"run {run.info.run_id}: its dataset input's profile is not the "
                         "dataset config") from None
    return env.data_config(values)
