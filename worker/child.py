"""The job child: runs one claimed job to its end, in its own process (`python -m worker.child`).

The supervisor starts one child per claimed job so that a job can be hard-killed and its
memory returned.  The child loads the dataset, validates the config and runs the workflow; a
heartbeat thread renews the lease and stores the progress document at most once per
`heartbeat_s`, and learns about cancellation.  The workflow's callback raises to stop it:

- cancel requested → the partial results are written, `mark_cancelled`;
- SIGTERM / SIGINT (or the supervisor vanished) → a checkpoint is saved, `release`;
- lease lost → stop at once and write nothing (another worker owns the job now).

Before loading, the child probes the file and checks the config's geometry and the job's
memory estimate against this machine (`icgd_core.memory`, the limit from
`ICGD_MAX_JOB_MEMORY_BYTES` or 75 % of the memory); while loading, the loader's `on_block`
callback honours cancel, stop and a lost lease after each block.

User errors (`DatasetError`, an invalid config, a `ConfigError`, a `CalibrationError` about
the data, a file no reader can parse) fail the job as `user_error`, anything else as
`system_error`, whose detail names only a reference to the log record with the traceback.
Where it writes is `worker.store.layout.Layout`: the results store (atomic), the previews and
the report; a checkpoint every `checkpoint_every` iterations, used on a later attempt.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import pydantic

from icgd_core.calibration import CalibrationError
from icgd_core.checkpoint import Checkpoint
from icgd_core.config import ConfigError, ReconstructionConfig, check_geometry
from icgd_core.io import DatasetError, check_fileset, data_file, load_dataset, probe_file
from icgd_core.memory import check_job_memory, default_memory_limit_bytes
from icgd_core.results import write_results
from icgd_core.workflow import ReconstructionStopped, Stage, reconstruct, stage_plan
from worker._protocol import SPEC_ENV, ChildExit, ChildSpec
from worker.previews import write_previews
from worker.progress import ProgressTracker, StageSpec
from worker.store import Dataset, ErrorKind, JobStatus, JobStore, StoreError, open_store
from worker.store.layout import Layout, path_names, scrub_paths

__all__ = ["main", "run_job", "stage_specs"]

_log = logging.getLogger("icgd.worker.child")

MEMORY_LIMIT_ENV = "ICGD_MAX_JOB_MEMORY_BYTES"
"""Environment variable with the largest job memory estimate a child accepts (bytes); unset =
75 % of this machine's memory (the service's `max_job_memory_bytes` reads the same name)."""
# What a reader raises on a file it cannot parse (a garbage header, a truncated structure):
# the user's file, not the server's fault.
_UNREADABLE = (ValueError, SyntaxError, EOFError, OverflowError, KeyError, OSError)


class _Cancelled(Exception):
    """The user asked to cancel the job."""


class _Stop(Exception):
    """The worker is shutting down: checkpoint and give the job back."""


class _LeaseLost(Exception):
    """The lease is gone: another worker may be running this job."""


class _Flags:
    """Signals between the heartbeat thread, signal handlers and the workflow callback."""

    def __init__(self, stop: threading.Event | None = None) -> None:
        self.cancel = threading.Event()
        self.stop = stop if stop is not None else threading.Event()
        self.lease_lost = threading.Event()

    def check(self) -> None:
        """Raise what the run must stop for (lease first: then nothing may be written)."""
        if self.lease_lost.is_set():
            raise _LeaseLost()
        if self.cancel.is_set():
            raise _Cancelled()


def stage_specs(config: ReconstructionConfig) -> tuple[list[StageSpec], int]:
    """The stages a run of `config` goes through, and its number of iterations."""
    specs = []
    if config.calibration.enabled:
        specs.append(StageSpec(Stage.CALIBRATION.value, Stage.CALIBRATION.display_title, 1))
    plan = stage_plan(config)
    specs += [StageSpec(s.value, s.title_in(config.mode), end - first) for s, first, end in plan]
    return specs, (plan[-1][2] if plan else 0)


def _user_error(exc: BaseException) -> str | None:
    """The user-facing detail when `exc` is the user's fault, else None."""
    if isinstance(exc, pydantic.ValidationError):
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '(config)'}: {e['msg']}" for e in exc.errors()
        )
        return f"invalid config: {problems}"
    if isinstance(exc, DatasetError | ConfigError):
        return str(exc)
    if isinstance(exc, CalibrationError):  # the data cannot be calibrated: the message says why
        return f"calibration failed: {exc}"
    return None


def _system_detail(reference: str) -> str:
    """The user-facing detail of an internal error: a reference, never the exception."""
    return (
        f"internal error while running the job (reference {reference}); the worker's log has "
        "the details under that reference: tell the administrator, or try again"
    )


def _memory_limit_bytes() -> int | None:
    text = os.environ.get(MEMORY_LIMIT_ENV, "").strip()
    if text:
        try:
            return int(text)
        except ValueError:
            _log.warning("ignoring %s=%r: not a whole number of bytes", MEMORY_LIMIT_ENV, text)
    return default_memory_limit_bytes()


def _data_entry(record: Dataset | None, dataset_id: str) -> dict[str, Any]:
    """The data file of a dataset record (whatever its place in `files`), with a path."""
    entry = None
    if record is not None and record.files:
        try:
            entry = data_file(record.files)
        except DatasetError:
            entry = None
    if entry is None or not entry.get("path"):
        raise DatasetError(f"dataset {dataset_id} has no data file on the server; upload it again")
    return dict(entry)


def _named(message: str, entry: dict[str, Any], files: list[dict[str, Any]] | None) -> str:
    """`message` with the server path of every file of the dataset replaced by its name."""
    return scrub_paths(message, path_names([entry, *(files or ())]))


class _Heartbeater:
    """Renews the lease and stores new progress every `interval`, in a daemon thread."""

    def __init__(
        self, store: JobStore, spec: ChildSpec, tracker: ProgressTracker, flags: _Flags
    ) -> None:
        self._store, self._spec, self._tracker, self._flags = store, spec, tracker, flags
        self._interval = min(spec.heartbeat_s, spec.lease_s / 3)
        self._done = threading.Event()
        self._written = -1
        self._last_ok = time.monotonic()
        self._parent = os.getppid() if spec.supervisor_pid is None else spec.supervisor_pid
        self._final: bool | None = None
        self._thread = threading.Thread(target=self._loop, name="icgd-heartbeat", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _loop(self) -> None:
        while not self._done.wait(self._interval):
            self.beat()
            if os.getppid() != self._parent:  # the supervisor is gone: wind down
                self._flags.stop.set()

    def beat(self) -> bool:
        """One heartbeat; whether the lease is still held."""
        version = self._tracker.version
        progress = self._tracker.document() if version != self._written else None
        try:
            answer = self._store.heartbeat(
                self._spec.job_id, self._spec.worker_id, self._spec.lease_s, progress
            )
        except Exception as exc:  # the database may be briefly unreachable: retry
            _log.warning("heartbeat failed: %s", exc)
            if time.monotonic() - self._last_ok > self._spec.lease_s:
                self._flags.lease_lost.set()
            return not self._flags.lease_lost.is_set()
        self._last_ok = time.monotonic()
        if progress is not None:
            self._written = version
        if answer.cancel_requested:
            self._flags.cancel.set()
        if not answer.lease_held:
            self._flags.lease_lost.set()
        return answer.lease_held

    def stop(self) -> bool:
        """Stop the thread and send a last heartbeat (once); whether the lease is held."""
        if self._final is None:
            self._done.set()
            if self._thread.is_alive():
                self._thread.join()
            self._final = self.beat()
        return self._final


class _Job:
    """One run of one job inside the child (private state of `run_job`)."""

    def __init__(self, store: JobStore, spec: ChildSpec, flags: _Flags) -> None:
        self.store, self.spec, self.flags = store, spec, flags
        self.layout = Layout(Path(spec.storage_dir))
        self.dir = self.layout.job_dir(spec.job_id)
        self.checkpoint_dir = self.layout.checkpoint_dir(spec.job_id)
        self.results_path = self.layout.results_dir(spec.job_id)
        self.heart: _Heartbeater | None = None
        self.tracker: ProgressTracker | None = None

    # -- ends of the job ------------------------------------------------------------------
    def _last_beat(self) -> bool:
        return self.heart.stop() if self.heart is not None else True

    def _settle(self, action: str, *args: Any) -> ChildExit:
        held = self._last_beat()
        if not held:
            return ChildExit.LEASE_LOST
        try:
            getattr(self.store, action)(self.spec.job_id, self.spec.worker_id, *args)
        except StoreError as exc:
            _log.warning("could not %s job %s: %s", action, self.spec.job_id, exc)
            return ChildExit.LEASE_LOST
        if action != "release":
            shutil.rmtree(self.checkpoint_dir, ignore_errors=True)
        return ChildExit.STOPPED if action == "release" else ChildExit.SETTLED

    def _write(self, result: Any, attrs: dict[str, Any]) -> str:
        """Results store (with the precision analysis), then plots and the report (best
        effort: a failed plot or report is logged, the results stand)."""
        from worker.report import analyse_precision, write_report

        if self.tracker is not None:
            self.tracker.set_message("analysing the result")
        precision = analyse_precision(result)
        if self.tracker is not None:
            self.tracker.set_message("writing results")
        path = write_results(
            result,
            self.results_path,
            attrs={**attrs, "precision": precision.summary()},
            analysis=precision.arrays(),
        )
        plots: dict[str, Path] = {}
        try:
            plots = write_previews(result, self.layout.previews_dir(self.spec.job_id))
        except Exception:
            _log.exception("job %s: previews not written", self.spec.job_id)
        try:
            write_report(
                result,
                self.layout.report_file(self.spec.job_id),
                attrs=attrs,
                plots=plots,
                precision=precision,
            )
        except Exception:
            _log.exception("job %s: report not written", self.spec.job_id)
        return str(path)

    def fail(self, kind: ErrorKind, detail: str) -> ChildExit:
        _log.error("job %s failed (%s): %s", self.spec.job_id, kind, detail)
        if self.tracker is not None:
            self.tracker.set_message(f"failed: {detail}")
        return self._settle("fail", kind, detail)

    # -- the run --------------------------------------------------------------------------
    def _resume_point(self, config: ReconstructionConfig) -> Checkpoint | None:
        if not Checkpoint.exists(self.checkpoint_dir):
            return None
        try:
            checkpoint = Checkpoint.load(self.checkpoint_dir)
        except Exception as exc:  # a damaged checkpoint costs time, not the job
            _log.warning("ignoring unreadable checkpoint %s: %s", self.checkpoint_dir, exc)
            return None
        if checkpoint.config_json != config.model_dump_json():
            _log.warning("ignoring checkpoint written for another config")
            return None
        return checkpoint

    def run(self) -> ChildExit:
        job = self.store.get_job(self.spec.job_id)
        if job is None or job.status != JobStatus.RUNNING or job.worker_id != self.spec.worker_id:
            return ChildExit.LEASE_LOST
        try:
            return self._run(job)
        except _LeaseLost:
            return ChildExit.LEASE_LOST
        except Exception as exc:
            detail = _user_error(exc)
            if detail is not None:
                return self.fail(ErrorKind.USER_ERROR, detail)
            reference = uuid.uuid4().hex[:12]
            _log.error(
                "job %s: unexpected error (reference %s)",
                self.spec.job_id,
                reference,
                exc_info=exc,
            )
            return self.fail(ErrorKind.SYSTEM_ERROR, _system_detail(reference))

    def _run(self, job: Any) -> ChildExit:
        config = ReconstructionConfig.model_validate(job.config)
        stages, total = stage_specs(config)
        self.tracker = ProgressTracker(stages, total, previous=job.progress)
        self.tracker.set_message("loading dataset")
        self.heart = _Heartbeater(self.store, self.spec, self.tracker, self.flags)
        self.heart.beat()  # learn at once of a cancel requested before the child started
        self.heart.start()
        self.dir.mkdir(parents=True, exist_ok=True)
        record = self.store.get_dataset(job.dataset_id)
        entry = _data_entry(record, job.dataset_id)  # raises without a record
        files = None if record is None else record.files
        try:
            dataset = self._load(entry, config, files)
        except (_Cancelled, _Stop) as cause:  # while loading: nothing to save
            return self._stopped(cause, None, {})
        attrs = {
            "job_id": job.id,
            "dataset_id": job.dataset_id,
            "dataset_sha256": dataset.sha256 or entry.get("sha256"),
            "attempt": job.attempt,
            "labels": job.labels,
        }
        resume = self._resume_point(config)
        if resume is not None:
            _log.info("resuming from the checkpoint at iteration %d", resume.next_iteration)
        self.tracker.set_message("resuming from checkpoint" if resume else "starting")
        try:
            self.flags.check()
            if self.flags.stop.is_set():
                raise _Stop()
            result = reconstruct(
                dataset,
                config,
                callback=self._callback,
                resume_from=resume,
                checkpoint_every=1,  # every snapshot is offered; _on_checkpoint saves some
                on_checkpoint=self._on_checkpoint,
            )
        except ReconstructionStopped as stopped:
            return self._stopped(stopped.cause, stopped.partial, attrs)
        except (_Cancelled, _Stop) as cause:  # raised before the first iteration
            return self._stopped(cause, None, attrs)
        path = self._write(result, attrs)
        self.tracker.complete()
        return self._settle("finish", path)

    def _load(
        self,
        entry: dict[str, Any],
        config: ReconstructionConfig,
        files: list[dict[str, Any]] | None = None,
    ) -> Any:
        """Check the dataset's files (`check_fileset`: the reader opens the data file `entry`
        and its declared header, nothing else), probe the data file, check geometry and memory,
        then load it block by block; a file that no reader can parse is a `DatasetError`
        naming it (the traceback is logged). Messages name the files as the user does."""
        path = entry["path"]
        name = str(entry.get("name") or Path(path).name)
        try:
            if files:
                check_fileset(files, config.data)
            info = probe_file(path, config.data)
            if info.scan_shape is not None:
                check_geometry(config, info.pattern_shape, info.scan_shape)
                limit = _memory_limit_bytes()
                if limit is not None:
                    check_job_memory(
                        config,
                        info.scan_shape,
                        info.pattern_shape,
                        limit,
                        load_bytes=getattr(info, "load_bytes", None),
                    )
            # single use: the run takes the patterns over and computes in place (one stack)
            return load_dataset(
                path, config.data, config.experiment, on_block=self._on_block, single_use=True
            )
        except DatasetError as exc:  # name the file as the user knows it, not the server path
            raise DatasetError(_named(str(exc), entry, files)) from exc
        except (ConfigError, _Cancelled, _Stop, _LeaseLost, MemoryError):
            raise
        except _UNREADABLE as exc:
            _log.warning("job %s: %s cannot be read", self.spec.job_id, path, exc_info=exc)
            raise DatasetError(
                f"{name}: the file cannot be read as config.data says "
                f"({_named(str(exc), entry, files)}); check data.format and "
                "data.dataset_path, or re-save the file and upload it again"
            ) from exc

    def _on_block(self, fraction: float) -> None:
        """After each block the loader reads: progress, and stop for cancel, stop, lost lease."""
        if self.tracker is not None:
            self.tracker.set_message(f"loading dataset ({100 * fraction:.0f} %)")
        self.flags.check()
        if self.flags.stop.is_set():
            raise _Stop()

    def _stopped(self, cause: BaseException, partial: Any, attrs: dict[str, Any]) -> ChildExit:
        if isinstance(cause, _LeaseLost):
            return ChildExit.LEASE_LOST
        if isinstance(cause, _Cancelled):
            path = None
            if partial is not None:
                try:
                    path = self._write(partial, attrs)
                except Exception:  # the cancellation matters more than the partial results
                    _log.exception("job %s: partial results not written", self.spec.job_id)
            if self.tracker is not None:
                self.tracker.set_message("cancelled")
            return self._settle("mark_cancelled", path)
        if isinstance(cause, _Stop):
            if self.tracker is not None:
                self.tracker.set_message("stopped by the worker; will resume")
            return self._settle("release")
        if isinstance(cause, Exception):
            raise cause
        raise AssertionError(f"unexpected stop cause {cause!r}")

    def _callback(self, report: Any) -> None:
        assert self.tracker is not None
        self.tracker.report(
            report.stage.value,
            report.stage_iteration,
            report.iteration,
            report.error,
            report.position_update_rms_A,
        )
        if report.message:  # a decision of the run (e.g. engine.upsample = auto's factor)
            self.tracker.set_message(report.message)
            _log.info("job %s: %s", self.spec.job_id, report.message)
        self.flags.check()
        if self.flags.stop.is_set() and report.stage is Stage.CALIBRATION:
            raise _Stop()  # no checkpoint exists before the first iteration

    def _on_checkpoint(self, checkpoint: Checkpoint) -> None:
        if self.flags.lease_lost.is_set():
            raise _LeaseLost()
        every = self.spec.checkpoint_every
        if self.flags.stop.is_set():
            checkpoint.save(self.checkpoint_dir)
            raise _Stop()
        if every and checkpoint.next_iteration % every == 0:
            checkpoint.save(self.checkpoint_dir)


def run_job(spec: ChildSpec, stop: threading.Event | None = None) -> ChildExit:
    """Run the claimed job of `spec` to its end; `stop` set = checkpoint and release."""
    store = open_store(spec.store_url)
    job = _Job(store, spec, _Flags(stop))
    try:
        return job.run()
    finally:
        if job.heart is not None:
            job.heart.stop()
        store.close()


def main(argv: list[str] | None = None) -> int:
    """Entry point of the child process: the spec comes in `ICGD_WORKER_CHILD_SPEC`."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    try:
        spec = ChildSpec.from_json(os.environ.get(SPEC_ENV, ""))
    except ValueError as exc:
        print(f"worker.child: {exc} (set {SPEC_ENV}; the supervisor does)", file=sys.stderr)
        return ChildExit.BAD_SPEC
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda _n, _f: stop.set())
    _log.info("job %s attempt under worker %s", spec.job_id, spec.worker_id)
    code = run_job(spec, stop)
    _log.info("job %s: child exits with %s", spec.job_id, code.name)
    return int(code)


if __name__ == "__main__":
    sys.exit(main())
