"""The claims manager: which process runs a unit. A unit is claimed by opening its run and
looking second (the oldest live run of a key wins); runs of processes that are gone are failed
as stale; a resumed unit gets its earlier runs' training record."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager

from benchmark.claims import OWNER_TAG, STALE_TAG, Heartbeat, is_live, machine
from benchmark.tracking.layout import PARENT_TAG
from benchmark.tracking.query import tag_equals
from benchmark.tracking.runs import _METRICS_PER_CALL, RunWriter


class UnitClaims(RunWriter):
    """Claims units and fails stale runs (on top of reading and writing runs)."""

    def fail_stale_runs(self, experiment_id: str) -> int:
        """Mark FAILED every RUNNING run of the experiment whose owner is gone (a process
        killed with SIGKILL); returns how many."""
        running = self.client.search_runs([experiment_id],
                                          filter_string="attributes.status = 'RUNNING'",
                                          max_results=10_000)
        stale = [run for run in running if not is_live(run.data.tags)]
        for run in stale:
            self._mark_stale(run)
        return len(stale)

    def unfinished_runs_of(self, experiment_id: str, parent_id: str, pid: int) -> list[str]:
        """"NAME (run ID, STATUS)" of each child run of ``parent_id`` that process ``pid`` of this
        machine opened and did not finish: what a failed worker process was doing."""
        mine = f"{machine()}/{pid}/"
        children = self._search_all(experiment_id, tag_equals(PARENT_TAG, parent_id),
                                    ["attributes.start_time ASC"])
        return [f"{run.info.run_name} (run {run.info.run_id}, {run.info.status})"
                for run in children if run.info.status != "FINISHED"
                and run.data.tags.get(OWNER_TAG, "").startswith(mine)]

    def _mark_stale(self, run) -> None:
        gone = run.data.tags.get(OWNER_TAG, "an unknown owner")
        self.client.set_tag(run.info.run_id, STALE_TAG, f"{gone} is gone")
        self.client.set_terminated(run.info.run_id, "FAILED")

    def unit_taken(self, experiment_id: str, key: str, mine: str | None = None,
                   force: bool = False, parent_id: str | None = None) -> bool:
        """Whether unit ``key`` is done (with ``force``: done under parent run ``parent_id``),
        or held by a live run older than run ``mine``.

        Claims are made by creating a run first and looking second: of the live runs of a key
        the oldest (start time, then id) wins, so processes that start one unit at once, on
        one machine or several, agree which of them runs it. Stale runs met here are failed."""
        order = None
        rivals = []
        for run in self.unit_runs(experiment_id, key):
            if run.info.run_id == mine:
                order = (run.info.start_time, run.info.run_id)
            elif run.info.status == "FINISHED" and (
                    not force or run.data.tags.get(PARENT_TAG) == parent_id):
                return True
            elif run.info.status == "RUNNING":
                if is_live(run.data.tags):
                    rivals.append((run.info.start_time, run.info.run_id))
                else:
                    self._mark_stale(run)
        return any(order is None or rival < order for rival in rivals)

    @contextmanager
    def unit_run(self, experiment_id: str, name: str, tags: Mapping[str, str], key: str,
                 parent_id: str, heartbeat: Heartbeat | None = None,
                 force: bool = False) -> Iterator[str | None]:
        """The child run of unit ``key``, or None when the unit is done or another live
        process holds it (see ``unit_taken``); a lost claim's run is deleted."""
        if self.unit_taken(experiment_id, key, force=force, parent_id=parent_id):
            yield None
            return
        run_id = self._create(experiment_id, name, tags, parent_id)
        if self.unit_taken(experiment_id, key, run_id, force, parent_id):
            self.client.delete_run(run_id)
            yield None
            return
        with self.ending(run_id, heartbeat):
            yield run_id

    def copy_training_history(self, experiment_id: str, key: str, run_id: str,
                              up_to_step: int) -> int:
        """Copy the training metrics (steps 1..up_to_step) of earlier runs of unit ``key`` into
        ``run_id``: a unit resumed from its step-``up_to_step`` checkpoint then holds the whole
        training record, as an uninterrupted run would. Training is exactly reproducible, so
        any earlier run's value at a step is the value. Returns the points copied."""
        if up_to_step < 1:
            return 0
        points = {}
        earlier = [r for r in self.unit_runs(experiment_id, key) if r.info.run_id != run_id]
        for run in sorted(earlier, key=lambda r: r.info.start_time):
            for name in run.data.metrics:
                if name.startswith(("eval/", "time/")):
                    continue  # measured after training: this run measures them itself
                for point in self.client.get_metric_history(run.info.run_id, name):
                    if 1 <= point.step <= up_to_step:
                        points[name, point.step] = point
        items = list(points.values())
        for start in range(0, len(items), _METRICS_PER_CALL):
            self.client.log_batch(run_id, metrics=items[start : start + _METRICS_PER_CALL])
        return len(items)

    def run_status(self, run_id: str) -> str:
        """RUNNING, FINISHED, FAILED or KILLED."""
        return self.client.get_run(run_id).info.status
