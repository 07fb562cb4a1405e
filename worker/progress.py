"""The job's progress record (`worker.store.ProgressRecord`): stages, fraction, message, ETA.

The job child updates a `ProgressTracker` once per iteration from the workflow's callback; the
heartbeat thread stores its `record()` with the lease renewal, a new one at most once per
heartbeat interval (`ProgressThrottle` decides which).  Pure bookkeeping: no I/O, injectable
clocks, thread-safe.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from worker._protocol import SYSTEM_CLOCK, Clock
from worker.store import ProgressRecord, StageMetrics, StageProgress, StageStatus

__all__ = ["ProgressThrottle", "ProgressTracker", "StageSpec"]


@dataclass(frozen=True)
class StageSpec:
    """One stage of the run: its name (`Stage.value`), its title (the workflow's, shown to
    people as the record's `title`) and its iteration count."""

    name: str
    title: str
    iterations_total: int


def _finite(value: float | None) -> float | None:
    """JSON has no NaN/Inf: the calibration's error is NaN, for instance."""
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat().replace("+00:00", "Z")


def _earlier(previous: ProgressRecord | Mapping[str, Any] | None) -> ProgressRecord:
    """The record of an earlier attempt; a damaged one costs its history, not the job."""
    if isinstance(previous, ProgressRecord):
        return previous
    try:
        return ProgressRecord.from_json(previous)
    except ValueError:
        return ProgressRecord()


class ProgressTracker:
    """Builds the progress record of one job from the workflow's reports.

    `iterations_total` counts the iterative stages (calibration has weight 0 in `progress`).
    `previous` is the job's stored progress from an earlier attempt (a record or its JSON):
    the stages it finished keep their times and metrics.
    """

    def __init__(
        self,
        stages: Sequence[StageSpec],
        iterations_total: int,
        *,
        previous: ProgressRecord | Mapping[str, Any] | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        self._order = [s.name for s in stages]
        self._total = int(iterations_total)
        self._stages: dict[str, StageProgress] = {
            s.name: StageProgress(name=s.name, title=s.title, iterations_total=s.iterations_total)
            for s in stages
        }
        earlier = _earlier(previous)
        for old in earlier.stages:
            mine = self._stages.get(old.name)
            if mine is not None and old.iterations_total == mine.iterations_total:
                self._stages[old.name] = dataclasses.replace(
                    mine,
                    status=old.status,
                    iteration=old.iteration,
                    metrics=old.metrics,
                    started=old.started,
                    finished=old.finished,
                )
        self._stage: str | None = None
        self._iteration: int | None = None
        self._error: float | None = None
        self._rms: float | None = None
        self._message = "starting"
        self._progress = earlier.progress
        self._eta: float | None = None
        self._rate_origin: tuple[float, int] | None = None  # (time, iteration) of 1st report
        self._version = 0

    @property
    def version(self) -> int:
        """Increments on every change (the heartbeat writes only new records)."""
        with self._lock:
            return self._version

    def set_message(self, message: str) -> None:
        """A free-text line for the user (e.g. 'loading dataset', 'writing results')."""
        with self._lock:
            self._message = message
            self._version += 1

    def report(
        self,
        stage: str,
        stage_iteration: int,
        iteration: int,
        error: float | None,
        position_update_rms_A: float | None,
    ) -> None:
        """One workflow report: `stage_iteration` iterations of `stage` are done."""
        now = self._clock()
        with self._lock:
            if stage not in self._stages:
                raise ValueError(f"unknown stage {stage!r}; expected one of {self._order}")
            position = self._order.index(stage)
            for name in self._order[:position]:
                earlier = self._stages[name]
                if earlier.status is not StageStatus.DONE:
                    self._stages[name] = dataclasses.replace(
                        earlier, status=StageStatus.DONE, finished=earlier.finished or _iso(now)
                    )
            for name in self._order[position + 1 :]:
                self._stages[name] = dataclasses.replace(
                    self._stages[name], status=StageStatus.PENDING, iteration=0, finished=None
                )
            current = self._stages[stage]
            done = int(stage_iteration) >= current.iterations_total
            current = dataclasses.replace(
                current,
                started=current.started or _iso(now),
                iteration=int(stage_iteration),
                metrics=StageMetrics(_finite(error), _finite(position_update_rms_A)),
                status=StageStatus.DONE if done else StageStatus.RUNNING,
                finished=_iso(now) if done else None,
            )
            self._stages[stage] = current
            self._stage = stage
            self._error = _finite(error)
            self._rms = _finite(position_update_rms_A)
            self._message = (
                f"{current.label}: iteration {stage_iteration} of {current.iterations_total}"
            )
            if stage == "calibration":  # not one of the counted iterations
                self._version += 1
                return
            self._iteration = int(iteration)
            finished_iterations = self._iteration + 1
            self._progress = min(1.0, finished_iterations / self._total) if self._total else 1.0
            if self._rate_origin is None:
                self._rate_origin = (now, finished_iterations)
                self._eta = None
            else:
                t0, n0 = self._rate_origin
                if finished_iterations > n0 and now > t0:
                    per_iteration = (now - t0) / (finished_iterations - n0)
                    self._eta = per_iteration * max(0, self._total - finished_iterations)
            self._version += 1

    def complete(self, message: str = "done") -> None:
        """Every stage done, progress 1."""
        now = self._clock()
        with self._lock:
            for name, entry in self._stages.items():
                if entry.status is not StageStatus.DONE:
                    self._stages[name] = dataclasses.replace(
                        entry,
                        status=StageStatus.DONE,
                        started=entry.started or _iso(now),
                        finished=_iso(now),
                    )
            self._progress, self._eta, self._message = 1.0, 0.0, message
            self._version += 1

    def record(self) -> ProgressRecord:
        """The progress record as it stands (immutable)."""
        with self._lock:
            return ProgressRecord(
                progress=self._progress,
                stage=self._stage,
                stages=tuple(self._stages[n] for n in self._order),
                message=self._message,
                eta_s=self._eta,
                iteration=self._iteration,
                iterations_total=self._total,
                error=self._error,
                position_update_rms_A=self._rms,
            )

    def document(self) -> dict[str, Any]:
        """The record's JSON, as the store keeps it (a fresh dict)."""
        return self.record().to_json()


class ProgressThrottle:
    """Which progress records the heartbeat stores: new ones, at most one per `interval_s`.

    On each beat the heartbeat calls `take()`: `(version, record)` when the tracker changed
    since the last stored record and `interval_s` (of `clock`) has passed since that one was
    stored, else None.  Once the store accepted it, the heartbeat calls `stored(version)`; a
    record that could not be written is offered again on the next beat.  `take(force=True)`
    (the last beat of a job) skips the interval, never the "changed" condition.
    """

    def __init__(
        self, tracker: ProgressTracker, interval_s: float, *, clock: Clock = SYSTEM_CLOCK
    ) -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0 s, got {interval_s}")
        self._tracker = tracker
        self._interval = float(interval_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._stored_version: int | None = None
        self._stored_at: float | None = None

    def due_in_s(self) -> float:
        """Seconds until a changed record may be stored (0: now)."""
        with self._lock:
            if self._stored_at is None:
                return 0.0
            return max(0.0, self._stored_at + self._interval - self._clock.monotonic())

    def take(self, *, force: bool = False) -> tuple[int, ProgressRecord] | None:
        """The record to store with this beat, and its version; None: store none."""
        version = self._tracker.version
        with self._lock:
            if version == self._stored_version:
                return None
            recent = self._stored_at is not None and (
                self._clock.monotonic() - self._stored_at < self._interval
            )
            if recent and not force:
                return None
        # The record may be newer than `version` (a report in between): storing it under the
        # older version only means the next beat stores it again.
        return version, self._tracker.record()

    def stored(self, version: int) -> None:
        """The record of `version` (from `take`) is in the store now."""
        with self._lock:
            self._stored_version = version
            self._stored_at = self._clock.monotonic()
