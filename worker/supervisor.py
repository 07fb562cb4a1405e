"""The worker supervisor: N slots, each running one claimed job in its own child process.

Loop (every `poll_s`): reap children that ended, watch the running jobs (a cancel request
not honoured within `cancel_grace_s` gets SIGTERM, then SIGKILL after `kill_grace_s`),
sweep expired leases every `reclaim_every_s`, and claim jobs for the free slots.

A child that dies without recording the job's end (`kill -9`, the kernel's OOM killer, a
crash) has its job requeued with the attempt counted (`JobStore.requeue`): the next claim is
attempt + 1 and resumes from the checkpoint on disk; on the last allowed attempt the job
fails as `worker_lost`, naming the signal or exit code.  A child stopped by us has its job
released (the attempt is given back).  `stop()` (SIGTERM/SIGINT under `python -m worker`)
asks every child to checkpoint and stop, SIGKILLs those still running after
`shutdown_grace_s`, and releases their jobs back to the queue.

While a child lives, the supervisor renews its lease too (the child may be importing, loading
a large dataset or inside one long iteration); an expired lease therefore means the host or
the supervisor is gone.  The supervisor imports neither NumPy nor the numerical core.

Beside the job slots, one thread verifies uploads (`worker.verify.Verifier`): it claims the
`verifying` datasets one at a time and scans their values in a bounded child; the jobs queued
on such a dataset are not claimed until it is ready.  `stop()` stops that scan too.  The
verifier keeps its own time (the system clock): the injected clock drives the job loop only.

Every interval (polling, sweeps, lease renewal, grace periods) is measured on an injectable
`worker._protocol.Clock`, the real one by default.  The job's message and error never carry
server paths: the attempt's log file is named in the server's own log only.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from worker._protocol import SPEC_ENV, SYSTEM_CLOCK, ChildExit, ChildSpec, Clock
from worker.store import ErrorKind, Job, JobStatus, JobStore, StoreError, open_store
from worker.store.layout import Layout
from worker.verify import Verifier, VerifySettings

__all__ = ["Supervisor", "WorkerSettings", "describe_exit", "serve", "verify_settings"]

_log = logging.getLogger("icgd.worker")

_SHUTDOWN_POLL_S = 0.05
"""How often `stop()` looks whether the children have exited, while they checkpoint."""
_VERIFY_POLL_MIN_S = 0.25
"""The verifier looks for `verifying` datasets at most this often (it writes to the store)."""


@dataclass(frozen=True)
class WorkerSettings:
    """Timing of the supervisor and its children (seconds unless said otherwise)."""

    lease_s: float = 60.0
    """A job whose lease is not renewed for this long is taken back (worker presumed dead)."""
    heartbeat_s: float = 1.0
    """Progress is written, and the lease renewed, at most this often."""
    poll_s: float = 1.0
    """How often the supervisor looks for jobs and watches its children."""
    reclaim_every_s: float = 15.0
    """How often expired leases are swept (requeued, or failed as worker_lost)."""
    checkpoint_every: int = 50
    """Iterations between checkpoints on disk (0: only when asked to stop)."""
    cancel_grace_s: float = 30.0
    """After a cancel request, how long the child may take before it gets SIGTERM."""
    kill_grace_s: float = 10.0
    """After SIGTERM, how long before SIGKILL."""
    shutdown_grace_s: float = 60.0
    """On stop(), how long children may take to checkpoint before SIGKILL."""

    def __post_init__(self) -> None:
        for name in ("lease_s", "heartbeat_s", "poll_s", "reclaim_every_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"WorkerSettings.{name} must be > 0 s, got {getattr(self, name)}")
        for name in ("cancel_grace_s", "kill_grace_s", "shutdown_grace_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"WorkerSettings.{name} must be >= 0 s")
        if self.checkpoint_every < 0:
            raise ValueError("WorkerSettings.checkpoint_every must be >= 0 iterations")
        if self.heartbeat_s > self.lease_s / 2:
            raise ValueError(
                f"WorkerSettings.heartbeat_s ({self.heartbeat_s}) must be at most half of"
                f" lease_s ({self.lease_s}), or leases expire between heartbeats"
            )


_SEE_LOG = "; the worker's log of this attempt has the details"
"""Where the user is pointed for more (the log's path is a server path: logged, never shown)."""


def describe_exit(returncode: int) -> str:
    """Why a child ended without recording the job's end (the job's message or error).

    User-facing text: it names the attempt's log in neutral terms and never its server path.
    """
    if returncode < 0:
        number = -returncode
        try:
            name = signal.Signals(number).name
        except ValueError:
            name = f"signal {number}"
        hint = (
            " (the kernel's out-of-memory killer sends SIGKILL when a job needs more memory"
            " than the host has: bin or crop the detector, or use a larger worker)"
            if number == signal.SIGKILL
            else ""
        )
        return f"the job process was killed by {name} ({number}){hint}{_SEE_LOG}"
    return f"the job process exited with code {returncode} without recording a result{_SEE_LOG}"


@dataclass
class _Slot:
    """A running child (mutable bookkeeping of the supervisor)."""

    job_id: str
    worker_id: str
    process: subprocess.Popen[bytes]
    log_path: Path
    log: IO[bytes]
    renewed: float
    cancel_seen: float | None = None
    term_sent: float | None = None
    kill_sent: float | None = None
    gone_seen: float | None = None


class Supervisor:
    """Claims jobs from the store at `store_url` and runs each in a child process."""

    def __init__(
        self,
        store_url: str,
        storage_dir: str | os.PathLike[str],
        slots: int = 1,
        settings: WorkerSettings | None = None,
        *,
        name: str | None = None,
        python: str = sys.executable,
        clock: Clock = SYSTEM_CLOCK,
        verify: VerifySettings | None = None,
    ) -> None:
        """`python`: the interpreter that runs `-m worker.child`; `clock`: the time source of
        every interval in `settings` (polling, sweeps, lease renewal, grace periods);
        `verify`: the value scan's settings (default: `settings`' lease, its poll interval but
        at least a quarter second, the default limits)."""
        if isinstance(slots, bool) or not isinstance(slots, int) or slots < 1:
            raise ValueError(f"slots must be an integer >= 1, got {slots!r}")
        self._url = store_url
        self._storage = Path(storage_dir).resolve()
        self._layout = Layout(self._storage)
        self._n_slots = slots
        self._settings = settings or WorkerSettings()
        self._name = name or f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(3)}"
        self._python = python
        self._clock = clock
        self._stop = threading.Event()
        self._slots: dict[str, _Slot] = {}
        self._lock = threading.Lock()
        self._claims = 0
        self._stopping = False
        self._verify = verify or verify_settings(self._settings)

    @property
    def name(self) -> str:
        """This supervisor's name; each claim's worker id starts with it."""
        return self._name

    def running(self) -> dict[str, int]:
        """Job id → child pid of the jobs running now."""
        with self._lock:
            return {job_id: slot.process.pid for job_id, slot in self._slots.items()}

    def stop(self) -> None:
        """Ask `run()` to checkpoint the running jobs, release them and return."""
        self._stop.set()

    # -- main loop ------------------------------------------------------------------------
    def run(self) -> None:
        """Serve until `stop()`; the running jobs are released on the way out."""
        self._layout.jobs.mkdir(parents=True, exist_ok=True)
        store = open_store(self._url)
        _log.info("worker %s: %d slot(s), storage %s", self._name, self._n_slots, self._storage)
        last_sweep = -float("inf")
        verifier = threading.Thread(
            target=self._verify_uploads, name=f"icgd-verify-{self._name}", daemon=True
        )
        verifier.start()
        try:
            while not self._stop.is_set():
                try:
                    self._reap(store)
                    self._watch(store)
                    if self._clock.monotonic() - last_sweep >= self._settings.reclaim_every_s:
                        for job_id in store.reclaim_expired():
                            _log.warning("job %s: lease expired, taken back", job_id)
                        last_sweep = self._clock.monotonic()
                    self._fill(store)
                except StoreError as exc:
                    _log.error("job store: %s", exc)
                except Exception:
                    _log.exception("worker loop error (continuing)")
                self._clock.wait(self._stop, self._settings.poll_s)
        finally:
            self._stop.set()  # the verifier stops (and gives back) its scan too
            self._shutdown(store)
            verifier.join()
            store.close()
            _log.info("worker %s stopped", self._name)

    def _verify_uploads(self) -> None:
        """The verifier thread: value scans of `verifying` datasets until `stop()`."""
        try:
            store = open_store(self._url)
        except StoreError as exc:
            _log.error("worker %s: no value scans, the job store failed: %s", self._name, exc)
            return
        try:
            Verifier(store, self._name, self._verify).run(self._stop)
        finally:
            store.close()

    def _fill(self, store: JobStore) -> None:
        while len(self._slots) < self._n_slots and not self._stop.is_set():
            self._claims += 1
            worker_id = f"{self._name}/{self._claims}"
            job = store.claim(worker_id, self._settings.lease_s)
            if job is None:
                return
            try:
                self._spawn(job, worker_id)
            except Exception:  # the exception may name server paths: it goes to the log only
                _log.exception("job %s: could not start its process", job.id)
                store.fail(
                    job.id,
                    worker_id,
                    ErrorKind.SYSTEM_ERROR,
                    "the worker could not start the job process; the worker's log has the details",
                )

    def _spawn(self, job: Job, worker_id: str) -> None:
        log_path = self._layout.log_file(job.id, job.attempt)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        spec = ChildSpec(
            store_url=self._url,
            storage_dir=str(self._storage),
            job_id=job.id,
            worker_id=worker_id,
            lease_s=self._settings.lease_s,
            heartbeat_s=self._settings.heartbeat_s,
            checkpoint_every=self._settings.checkpoint_every,
            supervisor_pid=os.getpid(),
        )
        log = open(log_path, "ab")  # noqa: SIM115 - closed when the child is reaped
        try:
            process = subprocess.Popen(
                [self._python, "-m", "worker.child"],
                env={**os.environ, SPEC_ENV: spec.to_json()},
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # terminal signals go to the supervisor only
            )
        except BaseException:
            log.close()
            raise
        with self._lock:
            self._slots[job.id] = _Slot(
                job.id, worker_id, process, log_path, log, renewed=self._clock.monotonic()
            )
        _log.info("job %s: attempt %d started (pid %d)", job.id, job.attempt, process.pid)

    def _watch(self, store: JobStore) -> None:
        now = self._clock.monotonic()
        s = self._settings
        for slot in list(self._slots.values()):
            if slot.process.poll() is not None:
                continue
            found = store.get_job(slot.job_id)
            # The job's record while this worker still holds it, else None.
            job = found if found is not None and found.worker_id == slot.worker_id else None
            if job is not None and job.status == JobStatus.RUNNING and (
                now - slot.renewed >= s.lease_s / 3
            ):
                # Renew the lease while the child lives: it may still be starting (imports,
                # dataset loading) or busy in one long iteration. Its own heartbeats carry
                # the progress; an expired lease then means this host is gone.
                store.heartbeat(slot.job_id, slot.worker_id, s.lease_s)
                slot.renewed = now
            if job is None or job.status != JobStatus.RUNNING:
                # Settled by the child (it is exiting) or taken by another worker.
                slot.gone_seen = slot.gone_seen or now
                if job is None and slot.term_sent is None:
                    self._signal(slot, signal.SIGTERM, "the job is no longer held by it")
                elif now - slot.gone_seen > s.kill_grace_s and slot.term_sent is None:
                    self._signal(slot, signal.SIGTERM, "it did not exit after ending the job")
            elif job.cancel_requested:
                slot.cancel_seen = slot.cancel_seen or now
                if slot.term_sent is None and now - slot.cancel_seen >= s.cancel_grace_s:
                    self._signal(slot, signal.SIGTERM, "cancel not honoured in time")
            if (
                slot.term_sent is not None
                and slot.kill_sent is None
                and now - slot.term_sent >= s.kill_grace_s
            ):
                self._signal(slot, signal.SIGKILL, "no exit after SIGTERM")

    def _signal(self, slot: _Slot, sig: signal.Signals, why: str) -> None:
        _log.warning("job %s: %s to pid %d: %s", slot.job_id, sig.name, slot.process.pid, why)
        now = self._clock.monotonic()
        if sig == signal.SIGTERM:
            slot.term_sent = now
        else:
            slot.kill_sent = now
        with contextlib.suppress(ProcessLookupError):
            slot.process.send_signal(sig)

    def _reap(self, store: JobStore) -> None:
        for slot in list(self._slots.values()):
            returncode = slot.process.poll()
            if returncode is None:
                continue
            slot.log.close()
            with self._lock:
                del self._slots[slot.job_id]
            self._settle(store, slot, returncode)

    def _settle(self, store: JobStore, slot: _Slot, returncode: int) -> None:
        """Record the end of a job whose child exited without recording it."""
        job = store.get_job(slot.job_id)
        if job is None or job.status != JobStatus.RUNNING or job.worker_id != slot.worker_id:
            _log.info("job %s: child exited (%d)", slot.job_id, returncode)
            return
        try:
            if (
                returncode == ChildExit.STOPPED
                or slot.term_sent is not None
                or job.cancel_requested
                or self._stopping
            ):
                ended = store.release(slot.job_id, slot.worker_id)
                _log.info("job %s: released (%s)", slot.job_id, ended.status)
            elif returncode == ChildExit.BAD_SPEC:  # retrying cannot help
                detail = (
                    f"the job process refused the spec the worker gave it (exit {returncode}):"
                    f" the worker and worker.child differ in version{_SEE_LOG}"
                )
                store.fail(slot.job_id, slot.worker_id, ErrorKind.SYSTEM_ERROR, detail)
                _log.error("job %s: %s (log: %s)", slot.job_id, detail, slot.log_path)
            else:
                _log.warning(
                    "job %s: its process ended with %d; its log: %s",
                    slot.job_id,
                    returncode,
                    slot.log_path,
                )
                self._requeue(store, slot, describe_exit(returncode))
        except StoreError as exc:  # e.g. the lease was taken over meanwhile
            _log.warning("job %s: could not settle: %s", slot.job_id, exc)

    @staticmethod
    def _requeue(store: JobStore, slot: _Slot, detail: str) -> None:
        """The child died unexpectedly: queue the job again, or fail it on its last attempt."""
        ended = store.requeue(slot.job_id, slot.worker_id, detail)
        if ended.status == JobStatus.QUEUED:
            _log.warning(
                "job %s: attempt %d of %d lost (%s); requeued to resume from its checkpoint",
                slot.job_id,
                ended.attempt,
                ended.max_attempts,
                detail,
            )
        elif ended.status == JobStatus.FAILED:
            _log.error("job %s: %s", slot.job_id, ended.error.detail if ended.error else detail)
        elif ended.status == JobStatus.CANCELLED:
            _log.info("job %s: cancelled (its process died: %s)", slot.job_id, detail)
        else:
            raise AssertionError(f"requeue left job {slot.job_id} {ended.status}")

    def _shutdown(self, store: JobStore) -> None:
        self._stopping = True
        for slot in list(self._slots.values()):
            if slot.process.poll() is None:
                self._signal(slot, signal.SIGTERM, "the worker is stopping")
        deadline = self._clock.monotonic() + self._settings.shutdown_grace_s
        while any(slot.process.poll() is None for slot in self._slots.values()):
            left = deadline - self._clock.monotonic()
            if left <= 0:
                break
            self._clock.sleep(min(_SHUTDOWN_POLL_S, left))
        for slot in list(self._slots.values()):
            if slot.process.poll() is None:
                self._signal(slot, signal.SIGKILL, "no checkpoint in time")
                slot.process.wait()
        try:
            self._reap(store)
        except Exception:
            _log.exception("could not release the running jobs; their leases will expire")
            for slot in list(self._slots.values()):
                slot.log.close()
            self._slots.clear()


def verify_settings(
    settings: WorkerSettings,
    *,
    cpu_s: float | None = None,
    memory_bytes: int | None = None,
    wall_s: float | None = None,
) -> VerifySettings:
    """The value scan's settings of a supervisor run with ``settings``: its lease, its poll
    interval but at least a quarter second, and the scan child's limits (None: the defaults of
    :class:`~worker.verify.VerifySettings`)."""
    return VerifySettings(
        lease_s=settings.lease_s,
        poll_s=max(settings.poll_s, _VERIFY_POLL_MIN_S),
        cpu_s=cpu_s,
        memory_bytes=memory_bytes,
        wall_s=wall_s,
    )


def serve(
    store_url: str,
    storage_dir: str | os.PathLike[str],
    slots: int = 1,
    settings: WorkerSettings | None = None,
    verify: VerifySettings | None = None,
) -> int:
    """Run a supervisor until SIGTERM/SIGINT (handlers installed from the main thread)."""
    supervisor = Supervisor(store_url, storage_dir, slots, settings, verify=verify)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda _n, _f: supervisor.stop())
    supervisor.run()
    return 0
