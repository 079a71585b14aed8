"""The build's per-category pipeline: download (an HTTP source) -> ingest (with waypoints) ->
planning batches, pipelined so that a category's batches start planning as soon as its
waypoints exist, while later categories are still parsing.

Flow control (local pool only): at most 2 batches per process in flight, so threads stay free
for the next categories' preparation. Preparation runs in threads of the flow's process, where
concurrent categories only slow each other down (the GIL, and the 2 cores are computing): one
category until the first batches exist, then one per process (one more when the batches are
about to run dry). The last batches of the build are cut into pieces, so no process idles at
the end; the others stay whole (cutting every batch was not faster: 4 interleaved rounds,
docs/operations.md "Orchestration and scale-out").
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from prefect import get_run_logger
from prefect.futures import as_completed

from flows.progress import BuildProgress
from flows.settling import error_message, settle
from tasks.caching import OUTPUTS_KEY
from tasks.ingest import download_raw, ingest_category
from tasks.trajectories import plan_validate_batch
from trajectory_lib.sketches.quickdraw import is_remote

SubmitTask = Callable[[Any, dict[str, Any]], Any]  # (task, kwargs) -> its future


class CategoryPipeline:
    """One build's download, ingest and planning task runs, submitted through ``submit_task``.
    :meth:`run` returns per category the ingest stats and waypoint paths, the batch results,
    each task's final state name and the failures (category -> message)."""

    def __init__(self, submit_task: SubmitTask, source: str, fmt: str, categories: list[str], ingest: dict[str, Any],
                 canvas: dict[str, Any], pen: dict[str, Any], trajectory_config: dict[str, Any], batch_size: int,
                 processes: int, data_root: str, result_storage: str, piece_size: int = 32,
                 slots: int | None = None):
        storage = dict(result_storage=Path(result_storage))
        self.tasks = {"download": download_raw.with_options(**storage), "ingest": ingest_category.with_options(**storage),
                      "plan": plan_validate_batch.with_options(**storage)}
        self.submit_task, self.source, self.fmt, self.categories = submit_task, source, fmt, categories
        self.ingest, self.canvas, self.pen, self.trajectory_config = ingest, canvas, pen, trajectory_config
        self.batch_size, self.processes, self.data_root, self.piece_size = batch_size, processes, data_root, piece_size
        self.out: dict[str, Any] = {"ingest": {}, "waypoints": {}, "batches": [], "states": {}, "failures": {}}
        self.pending: dict[Any, tuple[str, str, Any, dict[str, Any]]] = {}
        # batches computing at once, for the flow control: the pool's processes, 1 in this process
        # (workers 0: the batches take turns), unbounded on a Dask cluster (None)
        self.slots = slots
        self.plan_limit = 2 * self.slots if self.slots else 10**9
        self.todo: deque[str] = deque(categories)
        self.plans: deque[tuple[str, dict[str, Any]]] = deque()
        self.in_prep = self.in_plan = self.n_batches = 0
        self.progress: BuildProgress | None = None

    def run(self) -> dict[str, Any]:
        self.progress = BuildProgress(get_run_logger())
        self._top_up()
        while self.pending:
            future = next(iter(as_completed(list(self.pending))))
            future.wait()  # as_completed can yield before the future holds its final state
            stage, name, task, kwargs = self.pending.pop(future)
            future = settle(task, kwargs, future)
            self.out["states"][f"{stage}[{name}]"] = future.state.name
            if stage == "plan":
                self.in_plan -= 1
            elif stage == "ingest" or not future.state.is_completed():
                self.in_prep -= 1
            if not future.state.is_completed():
                self.out["failures"].setdefault(kwargs["category"], (f"batch {kwargs['batch']}: " if stage == "plan"
                                                                     else "") + error_message(future))
            else:
                self._completed(stage, kwargs["category"], future.result())
            self._top_up()
        self.progress.close()
        get_run_logger().info("%d categories, %d planning batches of up to %d drawings", len(self.categories),
                              self.n_batches, self.batch_size)
        return self.out

    def _completed(self, stage: str, category: str, result: dict[str, Any]) -> None:
        assert self.progress is not None
        if stage == "download":
            self._submit("ingest", category, self._ingest_kwargs(category, raw_path=result["path"]))
        elif stage == "ingest":
            self.out["ingest"][category] = result
            self._add_batches(category, result["waypoints"], result[OUTPUTS_KEY][result["waypoints"]])
        else:
            self.out["batches"].append(result)
            self.progress.batch_done(result["drawings"], result["valid"])

    def _add_batches(self, category: str, waypoints: str, digest: str) -> None:
        """The category's planning batches, queued (``digest``: checked by settle() on a cache hit)."""
        assert self.progress is not None
        self.out["waypoints"][category] = waypoints
        n_drawings = count_drawings(waypoints)
        self.progress.add_drawings(n_drawings)
        for b in range(-(-n_drawings // self.batch_size)):
            self.plans.append((f"{category}#{b}", dict(
                waypoints_path=waypoints, waypoints_sha256=digest, fmt=self.fmt, category=category, batch=b,
                start=b * self.batch_size, stop=(b + 1) * self.batch_size, trajectory_config=self.trajectory_config,
                data_root=self.data_root, processes=self.processes)))
            self.n_batches += 1

    def _prep_limit(self) -> int:
        if not self.slots:
            return 10**9
        if self.n_batches == 0:
            return 1
        return self.slots if len(self.plans) + self.in_plan >= self.plan_limit else self.slots + 1

    def _submit(self, stage: str, name: str, kwargs: dict[str, Any]) -> None:
        self.pending[self.submit_task(self.tasks[stage], kwargs)] = (stage, name, self.tasks[stage], kwargs)

    def _top_up(self) -> None:
        while self.plans and self.in_plan < self.plan_limit:
            name, kwargs = self.plans.popleft()
            last = self.processes > 0 and not self.todo and self.in_prep == 0 and len(self.plans) < self.processes
            self._submit("plan", name, {**kwargs, "piece_size": self.piece_size if last else self.batch_size})
            self.in_plan += 1
        while self.todo and self.in_prep < self._prep_limit():
            c = self.todo.popleft()
            if is_remote(self.source):
                self._submit("download", c, dict(source=self.source, fmt=self.fmt, category=c, data_root=self.data_root))
            else:  # a local file: the ingest copies it (no download task run on the critical path)
                self._submit("ingest", c, self._ingest_kwargs(c, raw_path=None, source=self.source))
            self.in_prep += 1

    def _ingest_kwargs(self, category: str, raw_path: str | None, source: str | None = None) -> dict[str, Any]:
        return dict(raw_path=raw_path, fmt=self.fmt, category=category, ingest=self.ingest,
                    label=self.categories.index(category), canvas=self.canvas, pen=self.pen, data_root=self.data_root,
                    source=source)


def count_drawings(waypoints_path: str) -> int:
    import numpy as np

    with np.load(waypoints_path) as z:
        return int(len(z["offsets"]) - 1)
