"""One Optuna trial: train the agent with the suggested value through the harness's own training
loop, evaluate it with the harness's protocol rollouts on validation references and worlds, and
record it as a nested MLflow run of the study.

The objective is the mean validation success over every (training seed, protocol) instance.
Each instance is reported to Optuna as one step (its index in the canonical order), visited in
an order shuffled per trial, as WilcoxonPruner expects; a pruned trial ends its MLflow run
KILLED with the tag ``optuna.trial_state = PRUNED``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmark.claims import owner
from benchmark.errors import BenchError
from benchmark.storage import scratch_directory
from benchmark.suites import DEFAULT_ENVIRONMENT
from benchmark.tracking.layout import KIND_TAG, flatten
from studies.space import SearchSpace

MLFLOW_RUN_ATTR = "mlflow_run_id"
"""the trial's user attribute that holds the id of its MLflow run"""
OBJECTIVE_NAME = "mean validation success"
"""the objective's name in Optuna (study.set_metric_names): the dashboard's axis label"""
STUDY_NAME_TAG, TRIAL_NUMBER_TAG, TRIAL_STATE_TAG = (
    "optuna.study_name", "optuna.trial_number", "optuna.trial_state")
OWNER_ATTR = "bench_owner"
"""the user attribute naming the process that runs the trial (``claims.owner``), set before
anything else: a trial killed before its MLflow run was opened is known dead by it"""
FAIL_REASON_ATTR = "fail_reason"
"""the user attribute (and MLflow tag optuna.fail_reason) of a trial failed for its value"""
RUN_STATUS_OF_STATE = {"COMPLETE": "FINISHED", "PRUNED": "KILLED", "FAIL": "FAILED"}
"""the MLflow status a trial's run ends in, by the trial's final Optuna state"""


@dataclass(frozen=True)
class StudySettings:
    """Everything a worker process needs (plain, picklable values)."""

    space: SearchSpace
    preset: str
    protocols: tuple[str, ...]
    seeds: tuple[int, ...]
    storage: str
    study_name: str
    tracking_uri: str
    experiment_id: str
    dataset_folder: Path
    pruner: str = "wilcoxon"
    sampler_seed: int = 0
    threads: int = 1
    progress: bool = False


class _NotANumber(Exception):
    """The trial's objective is NaN, a value Optuna fails the trial for: raised through
    ``trial_run`` so that its run ends FAILED, then NaN is handed to Optuna, which records the
    trial FAIL and goes on with the next (an exception would stop the whole study)."""


class _Pruned(SystemExit):
    """A pruned trial carried through ``Tracker.run``, which ends a run KILLED on SystemExit
    (FAILED on any other error); ``trial_run`` raises the TrialPruned again outside it."""


@contextmanager
def trial_run(tracker, settings: StudySettings, parent_id: str, trial,
              heartbeat=None) -> Iterator[str]:
    """The trial's nested run, opened by the harness's ``Tracker.run`` (owner and heartbeat
    tags: a killed study's runs are found stale and failed). It ends FINISHED, KILLED when the
    trial is pruned or interrupted, FAILED on an error; its trial-state tag says which."""
    import optuna

    tags = {STUDY_NAME_TAG: settings.study_name, TRIAL_NUMBER_TAG: str(trial.number),
            KIND_TAG: "trial", "agent": settings.space.agent,
            "preset": settings.preset}
    try:
        with tracker.run(settings.experiment_id, f"trial-{trial.number}", tags, parent_id,
                         heartbeat) as run_id:
            try:
                yield run_id
            except optuna.TrialPruned as pruned:
                tracker.set_tags(run_id, {TRIAL_STATE_TAG: "PRUNED"})
                raise _Pruned() from pruned
            except BaseException:
                tracker.set_tags(run_id, {TRIAL_STATE_TAG: "FAIL"})
                raise
            tracker.set_tags(run_id, {TRIAL_STATE_TAG: "COMPLETE"})
    except _Pruned as carried:
        raise carried.__cause__ from None


class Objective:
    """Callable by Optuna; loads the dataset and validation references once per process."""

    def __init__(self, settings: StudySettings, parent_id: str, heartbeat=None) -> None:
        self.settings = settings
        self.parent_id = parent_id
        self.heartbeat = heartbeat
        """the process's ``benchmark.claims.Heartbeat``, which keeps trial runs alive"""
        self._loaded = None

    def _load(self):
        if self._loaded is None:
            from benchmark.data.batches import BatchSampler
            from benchmark.data.dataset import CraftDataset
            from benchmark.protocols import EvalSettings, get_protocol
            from benchmark.suites import load_preset
            from benchmark.tracking import Tracker
            from studies.validation import validation_dataset

            preset = load_preset(self.settings.preset)
            dataset = CraftDataset.load(self.settings.dataset_folder)
            protocols = [get_protocol(name) for name in self.settings.protocols]
            validation = validation_dataset(dataset, [p.skills_per_part for p in protocols])
            partners = _agent_class(self.settings.space.agent).needs_partners
            sampler = BatchSampler(dataset, "train", preset.observation, "cpu",
                                   partners=partners)
            self._loaded = (preset, validation, protocols, sampler,
                            EvalSettings.from_mapping(preset.eval),
                            Tracker(self.settings.tracking_uri))
        return self._loaded

    def __call__(self, trial) -> float:
        trial.set_user_attr(OWNER_ATTR, owner())
        preset, validation, protocols, sampler, eval_settings, tracker = self._load()
        value = self.settings.space.suggest(trial)
        try:
            return self._run(trial, value, tracker, preset, validation, protocols, sampler,
                             eval_settings)
        except _NotANumber as failed:
            trial.set_user_attr(FAIL_REASON_ATTR, str(failed))
            return float("nan")

    def _run(self, trial, value: float, tracker, preset, validation, protocols, sampler,
             eval_settings) -> float:
        import optuna

        space = self.settings.space
        with trial_run(tracker, self.settings, self.parent_id, trial, self.heartbeat) as run_id:
            # optuna-dashboard shows user attributes beside each trial: its MLflow run.
            trial.set_user_attr(MLFLOW_RUN_ATTR, run_id)
            config = dataclasses.asdict(_config(space, value))
            tracker.log_params(run_id, {space.field: value, "agent": space.agent,
                                        "protocols": list(self.settings.protocols),
                                        "seeds": list(self.settings.seeds),
                                        **flatten("agent", config)})
            order = np.random.default_rng([self.settings.sampler_seed, trial.number])
            scores = []
            for seed_index in order.permutation(len(self.settings.seeds)):
                seed = self.settings.seeds[seed_index]
                agent = _trained_agent(space, value, seed, preset, sampler, self.settings)
                for protocol_index in order.permutation(len(protocols)):
                    protocol = protocols[protocol_index]
                    rate = _validation_success(agent, validation, protocol, eval_settings,
                                               seed, preset.observation)
                    scores.append(rate)
                    step = int(seed_index * len(protocols) + protocol_index)
                    trial.report(rate, step)
                    tracker.log_metrics(run_id, {
                        f"validation/{protocol.slug}/seed{seed}/success_rate": rate}, step)
                    if trial.should_prune():
                        tracker.log_metrics(run_id, {"value_so_far": float(np.mean(scores))})
                        raise optuna.TrialPruned()
            objective = float(np.mean(scores))
            tracker.log_metrics(run_id, {"value": objective})  # NaN is not logged
            if math.isnan(objective):
                reason = f"the objective is NaN (validation success rates {scores})"
                tracker.set_tags(run_id, {"optuna.fail_reason": reason})
                raise _NotANumber(reason)
        return objective

    def record_state(self, study, trial) -> None:
        """Optuna's callback after each trial: the trial's MLflow run carries the state Optuna
        gave the trial and ends in the status that state means (RUN_STATUS_OF_STATE), whatever
        the objective returned: Optuna may fail a value the objective did not refuse."""
        run_id = trial.user_attrs.get(MLFLOW_RUN_ATTR)
        if run_id is None:
            return
        from benchmark.tracking import Tracker

        tracker = self._loaded[-1] if self._loaded else Tracker(self.settings.tracking_uri)
        tracker.set_tags(run_id, {TRIAL_STATE_TAG: trial.state.name})
        status = RUN_STATUS_OF_STATE.get(trial.state.name)
        if status is not None and tracker.run_status(run_id) != status:
            tracker.end_run(run_id, status)


def _config(space: SearchSpace, value: float):
    from benchmark.agents import make_config

    return make_config(space.agent, {space.field: value})


def _agent_class(name: str):
    from benchmark.agents import get_agent

    return get_agent(name)


def _trained_agent(space: SearchSpace, value: float, seed: int, preset, sampler,
                   settings: StudySettings):
    """The harness's training loop on the preset's budget, from scratch (no checkpoint reuse
    across trials: each trial's value differs)."""
    from benchmark.planning import Unit, environment
    from benchmark.unit import build_agent, train_agent, train_settings

    unit = Unit(space.agent, seed, dataclasses.asdict(_config(space, value)))
    shape = environment(DEFAULT_ENVIRONMENT).observation_shape(preset.observation, None)
    agent = build_agent(unit, shape, "cpu")
    with scratch_directory() as scratch:
        train_agent(agent, sampler, train_settings(preset, seed, "cpu"),
                    Path(scratch) / "checkpoint.pt", progress=settings.progress)
    return agent


def _validation_success(agent, validation, protocol, eval_settings, seed: int,
                        observation: str) -> float:
    from benchmark.planning import environment
    from benchmark.unit import evaluate
    from studies.validation import VALIDATION_EVAL_SEED

    settings = dataclasses.replace(eval_settings, seed=VALIDATION_EVAL_SEED + seed)
    _, results = evaluate(environment(DEFAULT_ENVIRONMENT), agent, validation,
                          (protocol.name,), settings, observation)
    rate = results[protocol.name]
    if rate["episodes"] < 1:
        raise BenchError(f"protocol {protocol.name} ran no validation episode")
    return float(rate["success_rate"])
