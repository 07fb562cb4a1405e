"""The progress record of a job: job → stages → iteration, error, message, title, status.

Defined once here, in the standard library only, so that everything that writes or reads a
job's progress agrees on its shape: the worker produces it (`worker.progress`), the store
keeps its JSON (`to_json`), the service returns it under its schema, and the client and the
pages read it back (`from_json`). Times are ISO 8601 UTC strings as the JSON carries them.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["ProgressRecord", "StageMetrics", "StageProgress", "StageStatus"]


class StageStatus(enum.StrEnum):
    """Where a stage is: not started, iterating, or finished."""

    PENDING = "pending"
    RUNNING = "running"
    DONE = "done"


def _fields(kind: type[Any], data: Mapping[str, Any], strict: bool) -> None:
    """Refuse a document that is not a mapping or (`strict`) carries a key `kind` does not
    define."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{kind.__name__} must be a JSON object, got {type(data).__name__}")
    unknown = set(data) - {f.name for f in dataclasses.fields(kind)}
    if strict and unknown:
        raise ValueError(f"{kind.__name__} has no field(s) {sorted(unknown)}")


def _number(field: str, value: Any) -> float | None:
    """A finite float or None (JSON has no NaN/Inf)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{field} must be a number or null, got {value!r}")
    value = float(value)
    return value if math.isfinite(value) else None


def _count(field: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{field} must be an integer >= 0, got {value!r}")
    return value


def _text(field: str, value: Any) -> str | None:
    if value is not None and not isinstance(value, str):
        raise ValueError(f"{field} must be a string or null, got {value!r}")
    return value


@dataclass(frozen=True)
class StageMetrics:
    """The last iteration's metrics of a stage: the error Σ(|Ψ|−√I)²/ΣI and the RMS length
    of its position update in Å (None until the stage reported, or when not finite)."""

    error: float | None = None
    position_update_rms_A: float | None = None

    def to_json(self) -> dict[str, Any]:
        """The metrics as a JSON object."""
        return {"error": self.error, "position_update_rms_A": self.position_update_rms_A}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], *, strict: bool = True) -> StageMetrics:
        """Read `to_json`'s object (missing keys are None); ValueError on a wrong one."""
        _fields(cls, data, strict)
        return cls(
            error=_number("metrics.error", data.get("error")),
            position_update_rms_A=_number(
                "metrics.position_update_rms_A", data.get("position_update_rms_A")
            ),
        )


@dataclass(frozen=True)
class StageProgress:
    """One stage of the run: `iteration` of `iterations_total` done, its human-readable
    `title` (the workflow's, written by the worker), when it started and finished."""

    name: str
    title: str | None = None
    status: StageStatus = StageStatus.PENDING
    iteration: int = 0
    iterations_total: int = 0
    metrics: StageMetrics = StageMetrics()
    started: str | None = None
    finished: str | None = None

    @property
    def label(self) -> str:
        """The title, or the name when the record carries none."""
        return self.title or self.name

    def to_json(self) -> dict[str, Any]:
        """The stage as a JSON object."""
        return {
            "name": self.name,
            "title": self.title,
            "status": self.status.value,
            "iteration": self.iteration,
            "iterations_total": self.iterations_total,
            "metrics": self.metrics.to_json(),
            "started": self.started,
            "finished": self.finished,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any], *, strict: bool = True) -> StageProgress:
        """Read `to_json`'s object (missing keys take their defaults); ValueError on a
        wrong one, or with `strict` on a key this version does not know."""
        _fields(cls, data, strict)
        name = data.get("name")
        if not isinstance(name, str) or not name:
            raise ValueError(f"a stage needs a non-empty name, got {name!r}")
        try:
            status = StageStatus(data.get("status", StageStatus.PENDING))
        except ValueError:
            choices = ", ".join(s.value for s in StageStatus)
            raise ValueError(
                f"stage status must be one of {choices}, got {data.get('status')!r}"
            ) from None
        return cls(
            name=name,
            title=_text("title", data.get("title")),
            status=status,
            iteration=_count("iteration", data.get("iteration", 0)),
            iterations_total=_count("iterations_total", data.get("iterations_total", 0)),
            metrics=StageMetrics.from_json(data.get("metrics") or {}, strict=strict),
            started=_text("started", data.get("started")),
            finished=_text("finished", data.get("finished")),
        )


@dataclass(frozen=True)
class ProgressRecord:
    """A job's progress: the fraction of iterations done (0–1), the current stage, every
    stage of the run, a message for the user, the ETA in s, and the last iteration's
    numbers over the whole run (`iteration` is 0-based; error and RMS update as in
    `StageMetrics`)."""

    progress: float = 0.0
    stage: str | None = None
    stages: tuple[StageProgress, ...] = ()
    message: str | None = None
    eta_s: float | None = None
    iteration: int | None = None
    iterations_total: int | None = None
    error: float | None = None
    position_update_rms_A: float | None = None

    def current(self) -> StageProgress | None:
        """The record of the current stage, if the run reached one."""
        return next((s for s in self.stages if s.name == self.stage), None)

    def with_message(self, message: str) -> ProgressRecord:
        """The same record with another message."""
        return dataclasses.replace(self, message=message)

    def to_json(self) -> dict[str, Any]:
        """The record as the JSON object the store keeps."""
        return {
            "progress": self.progress,
            "stage": self.stage,
            "stages": [s.to_json() for s in self.stages],
            "message": self.message,
            "eta_s": self.eta_s,
            "iteration": self.iteration,
            "iterations_total": self.iterations_total,
            "error": self.error,
            "position_update_rms_A": self.position_update_rms_A,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any] | None, *, strict: bool = True) -> ProgressRecord:
        """Read `to_json`'s object (None or missing keys take their defaults, so records of
        older versions read too); ValueError on wrong types, and with `strict` (the store,
        the service) on keys this version does not know. A reader of another version's
        records (the client) passes `strict=False` to ignore them."""
        if data is None:
            return cls()
        _fields(cls, data, strict)
        stages = data.get("stages") or []
        if not isinstance(stages, list | tuple):
            raise ValueError(f"stages must be a list, got {type(stages).__name__}")
        progress = _number("progress", data.get("progress", 0.0)) or 0.0
        if not 0.0 <= progress <= 1.0:
            raise ValueError(f"progress must be a fraction between 0 and 1, got {progress!r}")
        iteration, total = data.get("iteration"), data.get("iterations_total")
        return cls(
            progress=progress,
            stage=_text("stage", data.get("stage")),
            stages=tuple(StageProgress.from_json(s, strict=strict) for s in stages),
            message=_text("message", data.get("message")),
            eta_s=_number("eta_s", data.get("eta_s")),
            iteration=None if iteration is None else _count("iteration", iteration),
            iterations_total=None if total is None else _count("iterations_total", total),
            error=_number("error", data.get("error")),
            position_update_rms_A=_number(
                "position_update_rms_A", data.get("position_update_rms_A")
            ),
        )
