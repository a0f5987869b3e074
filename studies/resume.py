"""A study resumed from its storage: what it searched, and the trials it holds, checked.

A study compares trials by one objective: the mean validation success of one preset's
training, on one set of protocols and seeds. Resuming it with another preset, protocols or
seeds would rank trials measured differently, so the study records them beside its space
(as user attributes) and a resume that asks for other ones is refused. The trials themselves
are read back as Optuna wrote them: a storage edited by hand (a parameter outside the space, a
value that is no success rate, a record Optuna cannot replay) is refused in one line before
anything is added to it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict
from typing import Any

from benchmark.errors import BenchError
from studies.space import SearchSpace
from studies.storage import open_storage, redact, storage_file

RECORDED = ("space", "preset", "protocols", "seeds")
"""the study's user attributes that a resume must match"""


def study_record(space: SearchSpace, preset: str, protocols: tuple[str, ...],
                 seeds: tuple[int, ...]) -> dict[str, Any]:
    """What defines a study's objective and space, as its user attributes keep it."""
    return {"space": asdict(space), "preset": preset, "protocols": list(protocols),
            "seeds": list(seeds)}


@contextmanager
def storage_read(storage: str) -> Iterator[None]:
    """Optuna's opening of a storage, its failures one line. A journal edited by hand fails in
    Optuna's replay with whatever the bad record raises (a ValueError for an unknown trial
    state, a KeyError for a missing field); other failures (a locked database, a storage that
    needs `optuna storage upgrade`) keep Optuna's whole first line."""
    try:
        yield
    except (BenchError, OSError):  # an OSError is the system's (a full disk): said as such
        raise
    except (ValueError, KeyError, TypeError, IndexError) as error:
        raise BenchError(f"study storage {redact(storage)!r}: a record cannot be read "
                         f"({type(error).__name__}: {_first_line(error)}); name a new "
                         "storage") from None
    except Exception as error:  # the third party's own failure, said as it says it
        raise BenchError(f"study storage {redact(storage)!r}: {type(error).__name__}: "
                         f"{_first_line(error)}") from None


def _first_line(error: BaseException) -> str:
    return (str(error).strip().splitlines() or [""])[0][:400]


def check_resumable(storage: str, study_name: str, record: dict[str, Any]) -> None:
    """Refuse, before anything is written, to resume a study of ``study_name`` whose recorded
    space or objective differs from ``record`` or whose trials do not fit them; a study not
    yet in the storage passes (a storage file not yet there is not made here)."""
    import optuna

    path = storage_file(storage)
    if path is not None and not path.exists():  # not made here: the study makes it
        return
    with storage_read(storage):
        opened = open_storage(storage)
        if study_name not in optuna.get_all_study_names(storage=opened):
            return
        study = optuna.load_study(study_name=study_name, storage=opened)
    check_recorded(study, record)


def check_recorded(study: Any, record: dict[str, Any]) -> None:
    """``study``'s recorded attributes equal ``record``'s where it has them (studies from
    before an attribute was recorded lack it), and its trials fit the space."""
    import optuna

    if study.directions != [optuna.study.StudyDirection.MAXIMIZE]:
        # made by other means under this name: Optuna keeps the stored direction, so the
        # search would minimise success, or fail on a study of several objectives
        shown = ", ".join(direction.name.lower() for direction in study.directions)
        raise BenchError(f"study {study.study_name!r} {shown}s its objective; bench study "
                         "maximises one (validation success): name a new study (--study-name)")
    for key in RECORDED:
        recorded = study.user_attrs.get(key)
        if recorded is not None and recorded != record[key]:
            raise BenchError(f"study {study.study_name!r} was searched with {key} "
                             f"{_shown(recorded)}; this run asks for {_shown(record[key])}. A "
                             "study ranks its trials by one objective: resume it with the same "
                             f"{key}, or name a new study (--study-name)")
    space = SearchSpace(**record["space"])
    for trial in study.trials:
        _check_trial(study.study_name, trial, space)


def _check_trial(study_name: str, trial: Any, space: SearchSpace) -> None:
    import optuna

    where = f"study {study_name!r}: trial {trial.number}"
    stray = sorted(set(trial.params) - {space.field})
    if stray:
        raise BenchError(f"{where} has parameter {stray[0]!r:.80}; the study searches only "
                         f"{space.field!r}")
    drawn = trial.distributions.get(space.field)
    if drawn is not None and drawn != space.distribution():
        # another kind (int, float), scale or range: every new suggestion would then raise
        raise BenchError(f"{where}: {space.field} was drawn from {drawn!r:.200}; the study's "
                         f"space is {space.distribution()!r:.200}")
    value = trial.params.get(space.field)
    if value is not None and not (isinstance(value, int | float)
                                  and space.low <= value <= space.high):
        raise BenchError(f"{where}: {space.field} = {value!r:.40} lies outside the study's "
                         f"space {space.low:g}..{space.high:g}")
    if trial.state == optuna.trial.TrialState.COMPLETE and not _success_rate(trial.value):
        raise BenchError(f"{where}: its value {trial.value!r:.40} is not a validation success "
                         "rate (a number in 0..1)")


def _success_rate(value: Any) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and 0 <= value <= 1


def _shown(value: Any) -> str:
    if isinstance(value, dict) and {"agent", "field", "low", "high"} <= set(value):
        kind = "integers" if value.get("integer") else "numbers"
        scale = ", log scale" if value.get("log") else ""
        return (f"{value['agent']}.{value['field']}: {kind} in {value['low']}..{value['high']}"
                f"{scale}")
    return repr(value)[:200]  # lists as lists: ['1,1', '2,2'], their order matters
