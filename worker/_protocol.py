"""What the supervisor and a job child agree on: the child's spec, its exit codes, a clock.

Kept free of the numerical core so that the supervisor (which may run inside the service
process) never imports NumPy or the workflow.
"""

from __future__ import annotations

import enum
import json
import threading
import time
from dataclasses import asdict, dataclass
from typing import Protocol

__all__ = ["SPEC_ENV", "SYSTEM_CLOCK", "ChildExit", "ChildSpec", "Clock", "SystemClock"]


class Clock(Protocol):
    """The time source of the worker's timing decisions (injectable: tests pass a fake one).

    `monotonic()` is in seconds from an arbitrary origin; `sleep(s)` and `wait(event, s)`
    block for `s` seconds of this clock (`wait` returns early, True, once `event` is set).
    """

    def monotonic(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...

    def wait(self, event: threading.Event, seconds: float) -> bool: ...


class SystemClock:
    """The real clock: `time.monotonic`, `time.sleep`, `threading.Event.wait`."""

    def monotonic(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        time.sleep(max(0.0, seconds))

    def wait(self, event: threading.Event, seconds: float) -> bool:
        return event.wait(max(0.0, seconds))


SYSTEM_CLOCK: Clock = SystemClock()
"""The default clock (stateless: sharing one instance is safe)."""

SPEC_ENV = "ICGD_WORKER_CHILD_SPEC"
"""Environment variable carrying the child's spec as JSON (the store URL may hold a password,
so it is not put on the command line)."""


class ChildExit(enum.IntEnum):
    """Exit status of `python -m worker.child`."""

    SETTLED = 0
    """The child recorded the job's end itself (succeeded, failed or cancelled)."""
    STOPPED = 75
    """Stopped on request (SIGTERM) after saving a checkpoint; the job was released."""
    LEASE_LOST = 76
    """Another worker holds the job now; the child wrote nothing."""
    BAD_SPEC = 78
    """The spec in the environment was missing or malformed."""


@dataclass(frozen=True)
class ChildSpec:
    """One claimed job handed to a child process.

    `lease_s`: lease length renewed by each heartbeat; `heartbeat_s`: at most one progress
    write per this many seconds; `checkpoint_every`: iterations between checkpoints on disk
    (0: only when asked to stop); `supervisor_pid`: the parent the child must not outlive.
    """

    store_url: str
    storage_dir: str
    job_id: str
    worker_id: str
    lease_s: float
    heartbeat_s: float
    checkpoint_every: int
    supervisor_pid: int | None = None
    """The supervisor that started the child; the child winds down once its parent is another
    process (the supervisor died, even before the child got going). None: the parent at the
    time the heartbeat starts (a child run in-process by tests)."""

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> ChildSpec:
        """Parse a spec; raises ValueError naming what is wrong."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"the child spec is not JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise ValueError("the child spec must be a JSON object")
        try:
            spec = cls(**data)
        except TypeError as exc:
            raise ValueError(f"the child spec has wrong fields: {exc}") from exc
        if not (spec.lease_s > 0 and spec.heartbeat_s > 0 and spec.checkpoint_every >= 0):
            raise ValueError("lease_s and heartbeat_s must be > 0, checkpoint_every >= 0")
        return spec
