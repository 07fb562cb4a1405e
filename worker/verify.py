"""The worker's verify step: the full value scan of an uploaded dataset, in a bounded child.

The service checks an upload's sha256 and probes its format without reading a value, and
leaves the dataset ``verifying``. A :class:`Verifier` claims it
(``JobStore.claim_verification``: one verifier per dataset, holding a lease), scans every frame
in a bounded child (:mod:`worker.probe_runner`: the same child, limits and "opens only the
dataset's own files" guard as the service's probe), renews the lease while the child runs, and
records the outcome: ``ready`` with the scan's info merged into the dataset's, or ``invalid``
with the reason (which frame, which value), which also fails the jobs queued on it.

A verifier that dies leaves its lease to lapse and the next claim takes the dataset again
(after ``max_attempts`` lapsed claims it is ``invalid``); one that is stopped kills its child
and gives the dataset back. Imports neither NumPy nor the numerical core (the child does).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from worker._protocol import SYSTEM_CLOCK, Clock
from worker.probe_runner import ProbeOutcome, probe_limits, run_probe
from worker.store import Dataset, JobStore, StoreError

__all__ = ["Verifier", "VerifySettings"]

_log = logging.getLogger("icgd.worker.verify")

_WATCH_MAX_S = 1.0
"""The scan's watch (stop? renew?) runs at least this often, and six times per lease."""
_NO_DATA_FILE = "the dataset has no data file on the server; create it again and upload it"


@dataclass(frozen=True)
class VerifySettings:
    """Timing and limits of the value scan (seconds unless said otherwise)."""

    lease_s: float = 60.0
    """A dataset whose verifier does not renew its claim for this long is taken back."""
    poll_s: float = 1.0
    """How often an idle verifier looks for a ``verifying`` dataset."""
    max_attempts: int = 3
    """Lapsed claims after which the dataset is ``invalid`` (its verifiers keep dying)."""
    cpu_s: float | None = None
    """CPU seconds of the scan's child; None: 30 s + 20 s per GiB of the dataset's files."""
    memory_bytes: int | None = None
    """Address space of the scan's child, bytes; None: 2 GiB."""
    wall_s: float | None = None
    """Wall-clock seconds of the scan's child; None: twice its CPU time + 60 s."""

    def __post_init__(self) -> None:
        for name in ("lease_s", "poll_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"VerifySettings.{name} must be > 0 s, got {getattr(self, name)}")
        if self.max_attempts < 1:
            raise ValueError("VerifySettings.max_attempts must be >= 1")


def _data_entry(files: list[dict[str, Any]]) -> Mapping[str, Any] | None:
    """The data file's entry (role ``data``; the first in a record written before roles), as
    ``icgd_core.io.fileset.data_file`` picks it, which the child checks again."""
    for entry in files:
        if entry.get("role") == "data":
            return entry
    if files and not any(entry.get("role") for entry in files):
        return files[0]
    return None


class Verifier:
    """Claims ``verifying`` datasets from ``store`` one at a time and scans their values."""

    def __init__(
        self,
        store: JobStore,
        name: str,
        settings: VerifySettings | None = None,
        *,
        clock: Clock = SYSTEM_CLOCK,
    ) -> None:
        """``name`` starts each claim's verifier id; ``clock`` times the lease renewals and
        the idle polls."""
        self._store = store
        self._name = name
        self._settings = settings or VerifySettings()
        self._clock = clock
        self._claims = 0

    def run(self, stop: threading.Event) -> None:
        """Verify datasets until ``stop`` is set (a running scan is stopped and given back)."""
        while not stop.is_set():
            done: Dataset | None = None
            try:
                done = self.verify_next(stop)
            except StoreError as exc:
                _log.error("job store (verify): %s", exc)
            except Exception:
                _log.exception("verify loop error (continuing)")
            if done is None:
                self._clock.wait(stop, self._settings.poll_s)

    def verify_next(self, stop: threading.Event | None = None) -> Dataset | None:
        """Claim one ``verifying`` dataset, scan its values and record the outcome; the
        dataset as it stands afterwards (``ready``, ``invalid``, or still ``verifying`` when
        the scan was stopped or the claim lost), or None when none waits. Blocks while the
        scan runs."""
        s = self._settings
        self._claims += 1
        verifier_id = f"{self._name}/verify/{self._claims}"
        dataset = self._store.claim_verification(verifier_id, s.lease_s, s.max_attempts)
        if dataset is None:
            return None
        _log.info("dataset %s: value scan, attempt %d", dataset.id, dataset.verify_attempt)
        lost = threading.Event()
        try:
            outcome = self._scan(dataset, self._watch(dataset.id, verifier_id, stop, lost))
        except BaseException:
            self._give_back(dataset.id, verifier_id)
            raise
        if outcome.stopped:
            if not lost.is_set():
                self._give_back(dataset.id, verifier_id)
            return self._store.get_dataset(dataset.id)
        if outcome.info is None:
            reason = outcome.reason or "the file cannot be read; check its format"
            _log.info("dataset %s is invalid: %s", dataset.id, reason)
            return self._store.finish_verification(dataset.id, verifier_id, reason=reason)
        info = {**outcome.info, "values_checked": True}
        return self._store.finish_verification(dataset.id, verifier_id, info=info)

    def _scan(self, dataset: Dataset, watch: Callable[[], bool]) -> ProbeOutcome:
        """The value scan of ``dataset`` in the bounded child, read as its light probe was."""
        entry = _data_entry(dataset.files)
        if entry is None or not entry.get("path"):
            return ProbeOutcome(None, _NO_DATA_FILE)
        s = self._settings
        size = sum(int(e.get("size") or 0) for e in dataset.files)
        limits = probe_limits(size, cpu_s=s.cpu_s, memory_bytes=s.memory_bytes, wall_s=s.wall_s)
        data = (dataset.info or {}).get("data") or dataset.metadata.get("data") or {}
        return run_probe(
            entry["path"],
            str(entry["name"]),
            data,
            values=True,
            limits=limits,
            files=dataset.files,
            watch=watch,
            watch_every_s=min(_WATCH_MAX_S, s.lease_s / 6),
        )

    def _watch(
        self,
        dataset_id: str,
        verifier_id: str,
        stop: threading.Event | None,
        lost: threading.Event,
    ) -> Callable[[], bool]:
        """The child's watch: renew the claim every third of the lease; False (stop the
        child) once ``stop`` is set or the claim is lost (then ``lost`` is set)."""
        lease_s = self._settings.lease_s
        renewed = [self._clock.monotonic()]

        def watch() -> bool:
            if stop is not None and stop.is_set():
                return False
            now = self._clock.monotonic()
            if now - renewed[0] < lease_s / 3:
                return True
            try:
                held = self._store.renew_verification(dataset_id, verifier_id, lease_s)
            except StoreError as exc:  # the lease may still be renewed next time
                _log.warning(
                    "dataset %s: could not renew the value scan's claim: %s", dataset_id, exc
                )
                return True
            renewed[0] = now
            if not held:
                _log.warning("dataset %s: the value scan's claim was lost; stopping", dataset_id)
                lost.set()
            return held

        return watch

    def _give_back(self, dataset_id: str, verifier_id: str) -> None:
        try:
            self._store.release_verification(dataset_id, verifier_id)
            _log.info("dataset %s: value scan stopped, given back", dataset_id)
        except StoreError as exc:  # its lease lapses instead
            _log.warning("dataset %s: could not give the value scan back: %s", dataset_id, exc)
