"""MLflow as the source of truth, behind one small interface (the training maths never calls it).

One experiment per suite, a parent run per ``bench run`` invocation, a child run per
(agent, seed) unit. A unit is identified by a key hashed from everything that decides its
result; a FINISHED child run with that key means the unit is done.

The package in its roles, each module building on the one before:
- ``layout``: the names (experiments, tags, metric, param and artifact keys), spelled once;
- ``store``: opening a store (URI checks, a fresh SQLite store made whole, retries);
- ``query``: the read side (``RunQuery``: experiments, runs, metrics, artifacts, summaries);
- ``runs``: the write side (``RunWriter``: runs opened and always ended, batched logging);
- ``claiming``: the claims manager (``UnitClaims``: who runs a unit, stale runs, resumption);
- ``records``: what the MLflow UI shows of a suite (experiment description, dataset inputs,
  the suite run's aggregates).
``Tracker`` is all of them on one store; ``UnitSink`` is what a unit logs through. Nothing
outside this package calls MLflow's client.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from benchmark.claims import Heartbeat
from benchmark.errors import BenchError
from benchmark.tracking.claiming import UnitClaims
from benchmark.tracking.layout import (
    EVAL_PREFIX,
    EXPERIMENT_PREFIX,
    KIND_TAG,
    PARENT_TAG,
    STUDY_EXPERIMENT,
    UNIT_KEY_TAG,
    eval_metric_key,
    experiment_name,
    flatten,
    key_part,
    parse_eval_metric_key,
)
from benchmark.tracking.query import RunQuery
from benchmark.tracking.runs import RunWriter
from benchmark.tracking.store import (
    DEFAULT_TRACKING_URI,
    KNOWN_SCHEMES,
    _redact,
    prepare_sqlite_store,
    resolve_tracking_uri,
)


class Tracker(UnitClaims):
    """One tracking store in every role: read (RunQuery), write (RunWriter), claim units
    (UnitClaims), with explicit run ids."""


def existing_store_uri(tracking_uri: str | None) -> str:
    """The resolved URI of a store that exists: a command that only reads runs (report, eval,
    analyze, maps plan, ui) never creates an empty SQLite store as a side effect, even when it
    refuses (a refused `bench analyze` left a new 1 MB store behind)."""
    uri = resolve_tracking_uri(tracking_uri)
    if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///"):]).expanduser().is_file():
        raise BenchError(f"no tracking store at {uri} (bench run makes one; --tracking-uri "
                         "names another)")
    return uri


def open_existing_store(tracking_uri: str | None) -> Tracker:
    """The tracker of a store that exists (existing_store_uri)."""
    return Tracker(existing_store_uri(tracking_uri))


@dataclass
class UnitSink:
    """The tracking side of a unit (``benchmark.unit.run_unit``): the store its run is logged
    into and the heartbeat that keeps that run visibly alive while it is open."""

    tracker: Tracker
    heartbeat: Heartbeat | None = None

    @classmethod
    @contextmanager
    def opened(cls, uri: str, watch: tuple[int, str | None] | None = None
               ) -> Iterator[UnitSink]:
        """A sink on store ``uri`` with a heartbeat of this process's own (``watch``: a
        process whose death ends this one, see ``Heartbeat``)."""
        tracker = Tracker(uri)
        with Heartbeat(tracker.set_tag, watch=watch) as heartbeat:
            yield cls(tracker, heartbeat)


__all__ = ["DEFAULT_TRACKING_URI", "EVAL_PREFIX", "EXPERIMENT_PREFIX", "KIND_TAG",
           "KNOWN_SCHEMES", "PARENT_TAG", "STUDY_EXPERIMENT", "UNIT_KEY_TAG", "RunQuery",
           "RunWriter", "Tracker", "UnitClaims", "UnitSink", "_redact", "eval_metric_key",
           "existing_store_uri", "experiment_name", "flatten", "key_part", "open_existing_store",
           "parse_eval_metric_key",
           "prepare_sqlite_store", "resolve_tracking_uri"]
