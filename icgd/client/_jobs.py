"""Datasets and jobs as seen from the client: records, status updates, waiting, results.

Updates come from the job's server-sent-event stream (``GET /v1/jobs/{id}/events``); when the
stream is unavailable or drops, the client polls the status document (with ``ETag``) instead,
so waiting works through proxies that buffer SSE.
"""

import contextlib
import json
import os
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
from tqdm import tqdm

from icgd.client._http import Transport
from icgd.client.errors import IcgdError, JobFailed, NotFound, ServerUnreachable
from worker.store.progress_record import StageProgress, StageStatus

if TYPE_CHECKING:
    import zarr

__all__ = ["STAGE_ORDER", "TERMINAL", "Dataset", "Job"]

TERMINAL = frozenset({"succeeded", "failed", "cancelled"})
STAGE_ORDER = ("calibration", "stage1", "stage2", "stage3", "stage4")
"""The workflow's stages in the order they run (DESIGN.md §4.4)."""

_POLL_MIN_S = 0.2
_POLL_MAX_S = 2.0
_SSE_READ_TIMEOUT_S = 30.0
_SSE_FAILURES_BEFORE_POLLING = 3


@dataclass(frozen=True)
class Dataset:
    """A dataset on the server, as its status document described it."""

    id: str
    name: str
    status: str
    files: tuple[dict[str, Any], ...]
    info: dict[str, Any] | None
    reason: str | None
    metadata: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_document(cls, document: dict[str, Any]) -> "Dataset":
        """Build from the server's dataset document."""
        return cls(
            id=str(document["id"]),
            name=str(document.get("name", "")),
            status=str(document.get("status", "")),
            files=tuple(dict(f) for f in document.get("files") or ()),
            info=document.get("info"),
            reason=document.get("reason"),
            metadata=dict(document.get("metadata") or {}),
        )


def _parse_sse(lines: Iterator[str]) -> Iterator[tuple[str, str, str | None]]:
    """Server-sent events from a line iterator: ``(event, data, id)`` per dispatched event."""
    event = "message"
    data: list[str] = []
    last_id: str | None = None
    for raw in lines:
        line = raw.rstrip("\r")
        if not line:
            if data:
                yield event, "\n".join(data), last_id
            event, data = "message", []
            continue
        if line.startswith(":"):
            continue
        name, _, value = line.partition(":")
        value = value.removeprefix(" ")
        if name == "event":
            event = value or "message"
        elif name == "data":
            data.append(value)
        elif name == "id":
            last_id = value
    if data:
        yield event, "\n".join(data), last_id


def _stage(info: Any) -> StageProgress | None:
    """One stage of a status document as its record (the server's title included); None
    for an entry this client cannot read. Fields of a newer server are ignored."""
    try:
        return StageProgress.from_json(info, strict=False)
    except ValueError:
        return None


class _StageBars:
    """One tqdm bar per stage on stderr, in stage order: a stage that ran entirely between two
    updates still gets its (full) bar; the running stage's bar follows its iterations."""

    def __init__(self, job_id: str, enabled: bool):
        self.job_id = job_id
        self.enabled = enabled
        self._bar: tqdm | None = None
        self._stage: str | None = None
        self._shown: set[str] = set()

    def show(self, document: dict[str, Any]) -> None:
        if not self.enabled:
            return
        succeeded = document.get("status") == "succeeded"
        for info in document.get("stages") or ():
            stage = _stage(info)
            if stage is None:
                continue
            if stage.name in self._shown and stage.name != self._stage:
                continue
            if stage.status is StageStatus.PENDING:
                if succeeded:
                    continue  # a stage this run did not need
                break
            done = succeeded or stage.status is StageStatus.DONE
            if stage.name != self._stage:
                self._close_bar()
                self._open(stage)
            self._advance(stage, done=done)
            if not done:
                break
            self._close_bar()
        if document.get("status") in TERMINAL:
            self._close_bar()

    def _open(self, stage: StageProgress) -> None:
        total = max(stage.iterations_total, 1)
        self._bar = tqdm(
            total=total,
            initial=min(stage.iteration, total),
            desc=f"{self.job_id[:8]} {stage.label}",
            unit="it",
            file=sys.stderr,
            dynamic_ncols=True,
        )
        self._stage = stage.name
        self._shown.add(stage.name)

    def _advance(self, stage: StageProgress, done: bool) -> None:
        bar = self._bar
        if bar is None:
            return
        total = max(stage.iterations_total, 1)
        if bar.total != total:
            bar.total = total
        target = total if done else min(stage.iteration, total)
        if target > bar.n:
            bar.update(target - bar.n)
        if stage.metrics.error is not None:
            bar.set_postfix(error=f"{stage.metrics.error:.4g}", refresh=False)
        bar.refresh()

    def _close_bar(self) -> None:
        if self._bar is not None:
            self._bar.close()
        self._bar = None
        self._stage = None

    def close(self) -> None:
        self._close_bar()


class Job:
    """A handle on one job of a server; cheap to create (no request until you ask)."""

    def __init__(self, transport: Transport, job_id: str, document: dict[str, Any] | None = None):
        self._transport = transport
        self.id = job_id
        self._last = dict(document) if document else None

    def __repr__(self) -> str:
        status = self._last.get("status") if self._last else "?"
        return f"Job(id={self.id!r}, status={status!r})"

    @property
    def url(self) -> str:
        """The job's status-document URL."""
        return f"{self._transport.url}/v1/jobs/{self.id}"

    @property
    def last_status(self) -> dict[str, Any] | None:
        """The status document seen most recently (without asking the server)."""
        return dict(self._last) if self._last else None

    def status(self) -> dict[str, Any]:
        """The job's current status document (``status, progress, stage, stages, error, …``)."""
        self._last = self._transport.request("GET", f"/v1/jobs/{self.id}").json()
        return dict(self._last)

    def cancel(self) -> dict[str, Any]:
        """Ask the worker to stop the job (cooperatively; partial results are kept)."""
        response = self._transport.request("POST", f"/v1/jobs/{self.id}/cancel", retry=True)
        document = response.json() if response.content else self.status()
        self._last = document
        return dict(document)

    def delete(self) -> None:
        """Delete the job and its results (a running job is cancelled first by the server)."""
        self._transport.request("DELETE", f"/v1/jobs/{self.id}", ok=(404,))

    def updates(self, timeout: float | None = None) -> Iterator[dict[str, Any]]:
        """Status documents as the job progresses, the terminal one last.

        Uses the SSE stream, falling back to polling after repeated stream failures; raises
        :class:`TimeoutError` when ``timeout`` seconds pass first.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        document = self.status()
        yield document
        if document.get("status") in TERMINAL:
            return
        sse_failures = 0
        while True:
            if sse_failures < _SSE_FAILURES_BEFORE_POLLING:
                try:
                    for event, document in self._sse(deadline):
                        if event == "end" or document.get("status") in TERMINAL:
                            # the stream's last word; the status document is the full story
                            # (and a 404 when the job was deleted meanwhile)
                            yield self.status()
                            return
                        yield document
                except (httpx.TransportError, ServerUnreachable, _NoStream):
                    sse_failures += 1
                except NotFound:
                    sse_failures = _SSE_FAILURES_BEFORE_POLLING
                else:
                    sse_failures += 1  # the stream ended before the job did
                document = self.status()
                yield document
                if document.get("status") in TERMINAL:
                    return
                _check_deadline(deadline, self.id, document)
                continue
            yield from self._poll(deadline)
            return

    def _sse(self, deadline: float | None) -> Iterator[tuple[str, dict[str, Any]]]:
        read_timeout = _SSE_READ_TIMEOUT_S
        if deadline is not None:
            read_timeout = max(0.5, min(read_timeout, deadline - time.monotonic()))
        headers = {"Accept": "text/event-stream", "Cache-Control": "no-store"}
        timeout = httpx.Timeout(10.0, read=read_timeout)
        with self._transport.stream(
            "GET", f"/v1/jobs/{self.id}/events", headers=headers, timeout=timeout
        ) as response:
            if "text/event-stream" not in response.headers.get("content-type", ""):
                raise _NoStream
            try:
                for event, data, _id in _parse_sse(response.iter_lines()):
                    try:
                        payload = json.loads(data)
                    except ValueError:
                        continue
                    if not isinstance(payload, dict):
                        continue
                    if event == "end":
                        yield event, payload
                        return
                    merged = {**(self._last or {}), **payload}
                    self._last = merged
                    yield event, dict(merged)
                    _check_deadline(deadline, self.id, merged)
            except httpx.ReadTimeout:
                _check_deadline(deadline, self.id, self._last or {})
                raise

    def _poll(self, deadline: float | None) -> Iterator[dict[str, Any]]:
        etag = None
        pause = _POLL_MIN_S
        while True:
            time.sleep(pause)
            headers: dict[str, str] = {"If-None-Match": etag} if etag else {}
            response = self._transport.request(
                "GET", f"/v1/jobs/{self.id}", headers=headers, ok=(304,)
            )
            if response.status_code == 304 and self._last is not None:
                pause = min(_POLL_MAX_S, pause * 1.5)
                _check_deadline(deadline, self.id, self._last)
                continue
            etag = response.headers.get("ETag")
            self._last = response.json()
            pause = _POLL_MIN_S
            yield dict(self._last)
            if self._last.get("status") in TERMINAL:
                return
            _check_deadline(deadline, self.id, self._last)

    def wait(
        self,
        progress: bool = True,
        timeout: float | None = None,
        *,
        raise_on_failure: bool = True,
        on_update: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Block until the job ends and return its final status document.

        ``progress`` shows one bar per stage on stderr; ``on_update`` is called with every
        status document seen. Raises :class:`JobFailed` for a failed or cancelled job unless
        ``raise_on_failure`` is False, and :class:`TimeoutError` after ``timeout`` seconds.
        """
        bars = _StageBars(self.id, progress)
        document: dict[str, Any] = {}
        try:
            for document in self.updates(timeout=timeout):
                bars.show(document)
                if on_update is not None:
                    on_update(dict(document))
        finally:
            bars.close()
        if raise_on_failure and document.get("status") != "succeeded":
            raise JobFailed(self.id, document)
        return document

    def results_manifest(self) -> dict[str, Any]:
        """The results manifest (``GET /v1/jobs/{id}/results``): keys, links, attributes."""
        return self._transport.request("GET", f"/v1/jobs/{self.id}/results").json()

    def results(self) -> "zarr.Group":
        """The results as a read-only zarr group served over HTTP (needs ``icgd[results]``).

        Arrays are fetched chunk by chunk as you index them: ``job.results()["object"][:]``.
        """
        try:
            import zarr
        except ImportError as exc:
            raise ImportError(
                "job.results() needs zarr, fsspec and aiohttp: pip install 'icgd[results]'"
            ) from exc
        self.results_manifest()  # a typed error (404 / 409 with detail) before zarr guesses
        url = f"{self._transport.url}/v1/jobs/{self.id}/results/zarr"
        options: dict[str, Any] = {}
        if self._transport.auth_headers:
            options["headers"] = dict(self._transport.auth_headers)
        return zarr.open_group(url, mode="r", storage_options=options)

    def preview(self, name: str) -> bytes:
        """One preview image as PNG bytes: ``phase``, ``amplitude``, ``probe``, ``positions``
        or ``error``."""
        stem = name.removesuffix(".png")
        return self._transport.request("GET", f"/v1/jobs/{self.id}/previews/{stem}.png").content

    def report(self) -> str:
        """The job's report (``GET /v1/jobs/{id}/report``): one self-contained HTML page with
        the config, the calibration record, the timings, the plots and the precision analysis.

        Written by the worker with the results (also ``report.html`` in ``results.zip``); a
        job without results yet raises :class:`NotFound`.
        """
        return self._transport.request("GET", f"/v1/jobs/{self.id}/report").text

    def save_report(self, dest: str | os.PathLike) -> Path:
        """Write :meth:`report` to ``dest`` (a file, or a folder for ``<job id>.report.html``),
        atomically; the path written."""
        target = Path(dest).expanduser()
        if target.is_dir():
            target = target / f"{self.id}.report.html"
        text = self.report()
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.parent / f".{target.name}.{uuid.uuid4().hex}.part"
        try:
            tmp.write_text(text, encoding="utf-8")
            os.replace(tmp, target)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        return target

    def download(self, dest: str | os.PathLike) -> Path:
        """Download ``results.zip`` to ``dest`` (a file, or a folder for ``<job id>.zip``).

        The archive holds the zarr store under ``results.zarr/``, the preview images under
        ``previews/`` and the report as ``report.html`` (:meth:`save_report` fetches only that):
        ``zarr.open_group(zarr.storage.ZipStore(path, mode="r"), path="results.zarr",
        mode="r")``.

        The archive is streamed to a temporary file beside the target and renamed into place
        only when complete, so ``dest`` never holds half an archive.
        """
        target = Path(dest).expanduser()
        if target.is_dir():
            target = target / f"{self.id}.zip"
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.parent / f".{target.name}.{uuid.uuid4().hex}.part"
        try:
            with open(tmp, "xb") as out, self._transport.stream(
                "GET", f"/v1/jobs/{self.id}/results.zip"
            ) as response:
                expected = response.headers.get("content-length")
                written = 0
                for block in response.iter_bytes(1 << 20):
                    out.write(block)
                    written += len(block)
                if expected is not None and written != int(expected):
                    raise IcgdError(
                        f"results.zip of job {self.id} ended after {written} of {expected} bytes;"
                        " download it again"
                    )
                out.flush()
                os.fsync(out.fileno())
            os.replace(tmp, target)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        return target


class _NoStream(Exception):
    """The events endpoint answered without an event stream."""


def _check_deadline(deadline: float | None, job_id: str, document: dict[str, Any]) -> None:
    if deadline is not None and time.monotonic() > deadline:
        raise TimeoutError(
            f"job {job_id} is still {document.get('status', '?')} "
            f"(stage {document.get('stage') or '-'}) after the timeout"
        )
