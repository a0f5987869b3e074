"""What a unit does around its final evaluation beyond the paper's protocol: validation during
training with its best checkpoint (``benchmark.validation``), the choice of weights for the test
evaluation, and rollout pictures (``benchmark.rollouts``). One object, so that the unit's own
code (benchmark/unit.py) calls it at a few fixed points and holds none of this logic:

    extras = UnitExtras.plan(env, dataset, protocols, settings, unit_eval, observation,
                             checkpoint, force)
    params.update(extras.params())
    train(..., validation=extras.validation)
    evaluated = extras.evaluation_agent(agent, seed)     # evaluate this one
    extras.log(tracker, run_id, evaluated, dataset)      # inside the run: best.pt, rollouts/
    extras.finished(run_id)                              # after the run is FINISHED
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmark.agents import Agent
from benchmark.rollouts import draw_rollouts
from benchmark.storage import scratch_directory
from benchmark.training import TrainSettings, Validation
from benchmark.validation import (
    best_checkpoint,
    evaluation_agent,
    keep_best_once,
    log_best,
    make_validation,
)

ROLLOUT_FOLDER = "rollouts"


@dataclass
class UnitExtras:
    env: Any
    protocols: tuple[str, ...]
    settings: TrainSettings
    eval_settings: Any
    observation: str
    checkpoint: Path
    validation: Validation | None

    @classmethod
    def plan(cls, env: Any, dataset: Any, protocols: tuple[str, ...],
             settings: TrainSettings, eval_settings: Any, observation: str, checkpoint: Path,
             force: bool = False) -> UnitExtras:
        """The unit's extras; with ``force`` (training afresh) a best.pt left from before is
        removed, as the runner removes the checkpoint."""
        if force:
            best_checkpoint(checkpoint).unlink(missing_ok=True)
        validation = make_validation(env, dataset, protocols, settings, eval_settings,
                                     observation, checkpoint)
        return cls(env, protocols, settings, eval_settings, observation, checkpoint,
                   validation)

    def params(self) -> dict[str, str]:
        """Which weights the test evaluation uses: 'last' (the paper's) or 'best'."""
        return {"eval.checkpoint": self.settings.eval_checkpoint}

    def evaluation_agent(self, agent: Agent, seed: int) -> Agent:
        return evaluation_agent(agent, self.settings, self.validation, seed)

    def rollout_protocol(self) -> Any | None:
        """The protocol the pictured episodes follow: the setting's, else the suite's protocol
        of the fewest skills (the shortest episodes: cheapest to roll out and to watch)."""
        if not self.settings.rollout_episodes or not self.protocols:
            return None
        if self.settings.rollout_protocol:
            return self.env.get_protocol(self.settings.rollout_protocol)
        chosen = [self.env.get_protocol(name) for name in self.protocols]
        return min(chosen, key=lambda protocol: getattr(protocol, "total_skills", 0))

    def log(self, tracker: Any, run_id: str, agent: Agent, dataset: Any) -> None:
        """Inside the unit's run, after its evaluation: best.pt (when it validated) and the
        rollout GIFs under rollouts/, with the seconds they took (time/rollout_seconds)."""
        log_best(tracker, run_id, self.validation, self.settings.steps)
        protocol = self.rollout_protocol()
        if protocol is None:
            return
        started = time.perf_counter()
        with scratch_directory() as scratch:
            for path in draw_rollouts(self.env.name, agent, dataset, protocol,
                                      self.eval_settings, self.observation,
                                      self.settings.rollout_episodes, Path(scratch)):
                tracker.log_artifact(run_id, path, ROLLOUT_FOLDER)
        tracker.log_metrics(run_id, {"time/rollout_seconds": time.perf_counter() - started},
                            self.settings.steps)

    def finished(self, run_id: str) -> None:
        keep_best_once(self.checkpoint, run_id)


def check_rollout_protocol(env: Any, settings: TrainSettings) -> None:
    """A preset's rollout_protocol names a protocol of the suite's environment (checked
    before any run starts, not after a unit has trained)."""
    if settings.rollout_episodes and settings.rollout_protocol:
        env.get_protocol(settings.rollout_protocol)


__all__ = ["ROLLOUT_FOLDER", "UnitExtras", "check_rollout_protocol"]
