"""Progress of a dataset build: drawings planned / valid, rate and ETA.

On a terminal (``flow run build-dataset``) a rich bar on stderr; always a Prefect progress
artifact (``build-progress``, so a deployment run shows it in the UI), updated at most every
``artifact_every`` seconds and at the end, and a log line at most every ``log_every`` seconds
plus one at the end. The total grows as categories finish their waypoints (their drawing counts
are known only then). An artifact update is a synchronous API call in the flow's loop that hands
out the batches, hence the throttle.
"""

from __future__ import annotations

import sys
import time
from typing import Any


class BuildProgress:
    def __init__(self, logger: Any, log_every: float = 10.0, terminal: bool | None = None,
                 artifact_every: float = 2.0):
        self.logger, self.log_every, self.artifact_every = logger, log_every, artifact_every
        self.total = self.planned = self.valid = 0
        self.t0 = self._last_log = self._last_artifact = time.perf_counter()
        self._artifact_stale = False
        self.bar: Any = None
        self.artifact: Any = None
        if sys.stderr.isatty() if terminal is None else terminal:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(TextColumn("planning"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("{task.fields[valid]} valid, {task.fields[rate]:.1f} drawings/s, ETA"),
                                TimeRemainingColumn(), console=Console(stderr=True), transient=False)
            self.task = self.bar.add_task("planning", total=None, valid=0, rate=0.0)
            self.bar.start()
        from prefect.context import FlowRunContext

        if FlowRunContext.get() is not None:  # inside a flow run: its API holds the artifact
            from prefect.artifacts import create_progress_artifact

            self.artifact = create_progress_artifact(0.0, key="build-progress", description=self._line())

    @property
    def rate(self) -> float:
        return self.planned / max(time.perf_counter() - self.t0, 1e-9)

    def _line(self) -> str:
        eta = (self.total - self.planned) / self.rate if self.planned else float("nan")
        return (f"{self.planned}/{self.total or '?'} drawings planned, {self.valid} valid, {self.rate:.1f} drawings/s"
                + (f", ETA {eta:.0f} s" if self.planned and self.total else ""))

    def add_drawings(self, n: int) -> None:
        self.total += n
        if self.bar:
            self.bar.update(self.task, total=self.total)

    def batch_done(self, drawings: int, valid: int) -> None:
        self.planned += drawings
        self.valid += valid
        if self.bar:
            self.bar.update(self.task, completed=self.planned, valid=self.valid, rate=self.rate)
        now = time.perf_counter()
        self._artifact_stale = True
        if now - self._last_artifact >= self.artifact_every:
            self._update_artifact()
        if now - self._last_log >= self.log_every:
            self._last_log = now
            self.logger.info("progress: %s", self._line())

    def _update_artifact(self) -> None:
        self._last_artifact, self._artifact_stale = time.perf_counter(), False
        if self.artifact is not None:
            from prefect.artifacts import update_progress_artifact

            update_progress_artifact(self.artifact, 100.0 * self.planned / max(self.total, 1), description=self._line())

    def close(self) -> None:
        if self._artifact_stale:
            self._update_artifact()
        if self.bar:
            self.bar.stop()
        self.logger.info("progress: %s in %.1f s", self._line(), time.perf_counter() - self.t0)
