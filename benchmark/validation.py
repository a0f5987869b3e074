"""Evaluation during training on the validation split, and the best checkpoint it keeps.

With a preset's ``[train] validate_every = N`` a unit evaluates every N steps (and at its last)
on episodes built from its dataset's VALIDATION split, never from the test references:

- CraftWorld: the suite's protocols whose skills per part the training lists hold (``1,1`` and
  ``2,2`` of the sota suite with lists of 1..3 skills; ``1-skills`` when none does), rolled out
  by the protocols' own code with the validation samples' reference demonstrations in place of
  the test references, in fresh random worlds;
- navigation: the validation samples' own tasks (map, start, target) on their training maps,
  capped like the protocols (a multiple of the shortest path, with a floor).

The episodes have their own seed (``validation_seed``), so they are the same at every step and
never the test evaluation's; the training trajectory is the same with validation on or off
(``training._validate``). Metrics: ``val/success`` (all validation episodes), per protocol
``val/<slug>/success_rate``, and ``val/samples`` (training samples seen) at the step, so MLflow
draws success against steps or samples. The best ``val/success`` so far keeps its weights in
``<key>.best.pt`` beside the unit's checkpoint; the final test evaluation uses the last weights
(the paper's) unless ``eval_checkpoint = "best"``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from benchmark.agents import Agent, load_checkpoint
from benchmark.data.generate import DemoBlock
from benchmark.errors import BenchError
from benchmark.navigation.core import step_cap
from benchmark.navigation.episodes import navigation_rollout
from benchmark.storage import scratch_directory, write_whole
from benchmark.training import VALIDATION_SCORE, TrainSettings, Validation

VALIDATION_PURPOSE = 3
"""seed stream of validation episodes (beside a unit's eval seed)"""
BEST_SUFFIX = ".best.pt"
BEST_ARTIFACT = "best.pt"


def validation_seed(seed: int) -> int:
    """The eval seed of a unit's validation episodes: a stream of its own, never the test
    evaluation's (which uses ``seed`` itself)."""
    return int(np.random.SeedSequence([seed, VALIDATION_PURPOSE]).generate_state(1)[0])


def best_checkpoint(checkpoint: Path) -> Path:
    """Where a unit keeps its best validated weights: beside its checkpoint."""
    return checkpoint.with_name(checkpoint.name.removesuffix(".pt") + BEST_SUFFIX)


def make_validation(env: Any, dataset: Any, protocols: tuple[str, ...],
                    settings: TrainSettings, eval_settings: Any, observation: str,
                    checkpoint: Path) -> Validation | None:
    """The unit's validation (None when ``settings.validate_every`` is 0), scored as its
    environment says (``Environment.validation_scorer``: CraftWorld's and navigation's below)."""
    if not settings.validate_every:
        return None
    score = env.validation_scorer(dataset, protocols, eval_settings, observation,
                                  settings.validation_episodes)
    return Validation(settings.validate_every, score, best_checkpoint(checkpoint))


def validation_references(dataset: Any) -> dict[int, DemoBlock]:
    """The validation samples' reference demonstrations, by number of skills."""
    block = dataset.roles["reference"]
    rows = dataset.split_indices("validation")
    if not len(rows):
        raise BenchError("validation during training needs a validation split "
                         "(validation_fraction > 0) holding samples")
    lengths = (block.skills[rows] >= 0).sum(axis=1)
    return {int(n): block.take(rows[lengths == n]) for n in np.unique(lengths)}


def validation_protocols(env: Any, protocols: tuple[str, ...], lengths: set[int]) -> list:
    """The suite's protocols that validation references of ``lengths`` skills can serve; the
    shortest n-skills protocol they serve when none of the suite's can."""
    chosen = [p for p in map(env.get_protocol, protocols) if p.skills_per_part in lengths]
    if chosen:
        return chosen
    for n in sorted(lengths):
        try:
            return [env.get_protocol(f"{n}-skills")]
        except BenchError:
            continue
    raise BenchError(f"no protocol for validation references of {sorted(lengths)} skills")


def craftworld_scorer(env: Any, dataset: Any, protocols: tuple[str, ...], eval_settings: Any,
                      observation: str, episodes: int) -> Callable[[Agent], dict[str, float]]:
    """Validation on CraftWorld: the protocols' rollouts with validation references."""
    references = validation_references(dataset)
    view = dataclasses.replace(dataset, test_references=references)
    chosen = validation_protocols(env, protocols, set(references))
    settings = dataclasses.replace(
        eval_settings, seed=validation_seed(eval_settings.seed),
        episode_counts=tuple((protocol.name, episodes) for protocol in chosen))

    def score(agent: Agent) -> dict[str, float]:
        tables = [env.run_protocol(agent, view, protocol, settings, observation, False)
                  for protocol in chosen]
        metrics = {f"val/{protocol.slug}/success_rate": float(table["success"].mean())
                   for protocol, table in zip(chosen, tables, strict=True)}
        metrics[VALIDATION_SCORE] = float(pd.concat(tables)["success"].mean())
        return metrics

    return score


def navigation_scorer(dataset: Any, eval_settings: Any, episodes: int
                      ) -> Callable[[Agent], dict[str, float]]:
    """Validation on navigation: validation samples' own tasks on their training maps."""
    rows = dataset.split_indices("validation")
    if not len(rows):
        raise BenchError("validation during training needs a validation split "
                         "(validation_fraction > 0) holding samples")
    seed = validation_seed(eval_settings.seed)
    picked = rows[np.random.default_rng(seed).permutation(len(rows))[np.arange(episodes)
                                                                     % len(rows)]]
    demos = dataset.roles["demonstration"]
    free = dataset.maps[demos.map_index[picked]]
    start, target = demos.start[picked].astype(np.int64), demos.target[picked].astype(np.int64)
    caps = step_cap(demos.lengths()[picked], eval_settings.step_cap_factor,
                    eval_settings.step_cap_floor)

    def score(agent: Agent) -> dict[str, float]:
        reached, _, _ = navigation_rollout(agent, free, start, target, caps,
                                           eval_settings.greedy, np.random.default_rng(seed))
        return {VALIDATION_SCORE: float(reached.mean())}

    return score


def evaluation_agent(agent: Agent, settings: TrainSettings, validation: Validation | None,
                     seed: int) -> Agent:
    """The agent the final test evaluation uses: ``agent`` itself (its last weights), or with
    ``eval_checkpoint = "best"`` a copy holding the best validated weights (``agent`` keeps
    the last ones: its checkpoint artifact and its analysis stay the paper's)."""
    if settings.eval_checkpoint != "best" or validation is None:
        return agent
    best = agent.fresh_copy(seed)
    load_checkpoint(best, validation.best_path)
    from benchmark.acceleration import accelerate

    accelerate(best, settings.acceleration)
    best.eval_mode()
    return best


def log_best(tracker: Any, run_id: str, validation: Validation | None, step: int) -> None:
    """The best validated weights as artifact best.pt, and their step and score as metrics."""
    if validation is None or not validation.best_path.is_file():
        return
    extra = load_checkpoint_extra(validation.best_path)
    tracker.log_metrics(run_id, {"val/best_step": float(extra.get("step", 0)),
                                 "val/best_success": float(extra.get("validation_success")
                                                           or 0.0)},
                        step)
    import shutil

    with scratch_directory() as scratch:
        copy = Path(scratch) / BEST_ARTIFACT
        shutil.copyfile(validation.best_path, copy)
        tracker.log_artifact(run_id, copy)


def load_checkpoint_extra(path: Path) -> dict[str, Any]:
    import torch

    return dict(torch.load(path, map_location="cpu", weights_only=True).get("extra", {}))


def keep_best_once(checkpoint: Path, run_id: str) -> None:
    """Once the unit's run is FINISHED its best weights live in the artifact store only (as
    its last ones do, runner._keep_checkpoint_once): the work-folder copy becomes a pointer."""
    best = best_checkpoint(checkpoint)
    if not best.is_file():
        return
    text = (f"the best validated weights of this finished unit are artifact {BEST_ARTIFACT} "
            f"of MLflow run {run_id}\n")
    write_whole(best.with_suffix(".pt.txt"), lambda scratch: scratch.write_text(text))
    best.unlink()


__all__ = ["BEST_ARTIFACT", "best_checkpoint", "craftworld_scorer", "evaluation_agent",
           "keep_best_once", "log_best", "make_validation", "navigation_scorer",
           "validation_protocols", "validation_references", "validation_seed"]
