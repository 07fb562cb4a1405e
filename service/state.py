"""What one running app holds between requests: the store, the layout, upload hash state and
its background tasks (dataset verification, upload expiry)."""

import asyncio
import contextlib
import logging
from collections.abc import Coroutine
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, Request

from service.deps import off_loop
from service.ingest import finalize_dataset
from service.settings import Settings
from worker.store import DatasetStatus, IllegalTransition, JobStore, NotFound
from worker.store.layout import Layout

__all__ = ["ServiceState", "StateDep", "get_state"]

_log = logging.getLogger("icgd.service")


@dataclass
class ServiceState:
    """Per-app runtime state, created by the lifespan.

    ``running_hashes`` maps an upload id to ``(offset, sha256 object)`` covering its first
    ``offset`` bytes, so that the whole-file digest needs no second read of the file in the
    common case; ``digests`` holds finished whole-file digests until verification takes them.
    Both are caches: after a restart the files are hashed from disk instead.
    """

    settings: Settings
    store: JobStore
    layout: Layout
    running_hashes: dict[str, tuple[int, Any]] = field(default_factory=dict)
    digests: dict[str, str] = field(default_factory=dict)
    finalize_lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    quota_lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    """Held from the quota check of a new dataset until its record exists."""
    tasks: set[asyncio.Task] = field(default_factory=set)
    probe_slots: asyncio.Semaphore = field(init=False)
    """Bounds the probe children running at once (``settings.max_concurrent_probes``)."""

    def __post_init__(self) -> None:
        self.probe_slots = asyncio.Semaphore(self.settings.max_concurrent_probes)

    def spawn(self, coro: Coroutine[Any, Any, Any]) -> asyncio.Task:
        """Run ``coro`` in the background; it is awaited (or cancelled) at shutdown."""
        task = asyncio.get_running_loop().create_task(coro)
        self.tasks.add(task)
        task.add_done_callback(self.tasks.discard)
        return task

    def forget_upload(self, upload_id: str) -> None:
        """Drop the cached hash state of an upload."""
        self.running_hashes.pop(upload_id, None)
        self.digests.pop(upload_id, None)

    async def maybe_finalize(self, dataset_id: str) -> None:
        """Once every file of an ``uploading`` dataset is complete, mark it ``probing`` and
        verify and probe it in the background (exactly once per dataset in this process)."""
        async with self.finalize_lock:
            dataset = await off_loop(self.store.get_dataset, dataset_id)
            if dataset is None or dataset.status is not DatasetStatus.UPLOADING:
                return
            uploads = {u.file_name: u for u in await off_loop(self.store.list_uploads, dataset_id)}
            if not all(
                uploads.get(f["name"]) is not None and uploads[f["name"]].completed is not None
                for f in dataset.files
            ):
                return
            await off_loop(self.store.update_dataset, dataset_id, DatasetStatus.PROBING)
        self.spawn(self.verify(dataset_id))

    async def complete_received(self, dataset_id: str) -> None:
        """Complete the uploads of a dataset that hold all their bytes but were never marked
        complete (the server stopped between storing the last chunk and completing it), then
        finalize the dataset if that was all it waited for."""
        for upload in await off_loop(self.store.list_uploads, dataset_id):
            if upload.completed is None and upload.offset == upload.length:
                with contextlib.suppress(NotFound, IllegalTransition):
                    await off_loop(self.store.complete_upload, upload.id)
        await self.maybe_finalize(dataset_id)

    async def verify(self, dataset_id: str) -> None:
        """Verify and probe a ``probing`` dataset (off the event loop); never raises."""
        try:
            async with self.probe_slots:
                await off_loop(
                    finalize_dataset, self.store, dataset_id, dict(self.digests), self.settings
                )
        except Exception as exc:
            _log.exception("verifying dataset %s failed: %s", dataset_id, exc)
            reason = (
                "the server failed while verifying the dataset (the details are in its log "
                f"under dataset {dataset_id}); delete it and upload it again, or tell the "
                "administrator"
            )
            try:
                await off_loop(
                    self.store.update_dataset, dataset_id, DatasetStatus.INVALID, reason=reason
                )
            except Exception:
                _log.exception("could not record dataset %s as invalid", dataset_id)
        finally:
            for upload in await _uploads_or_empty(self.store, dataset_id):
                self.forget_upload(upload.id)


async def _uploads_or_empty(store: JobStore, dataset_id: str) -> list:
    try:
        return await off_loop(store.list_uploads, dataset_id)
    except Exception:
        return []


async def get_state(request: Request) -> ServiceState:
    """The app's runtime state (a dependency)."""
    return request.app.state.service


StateDep = Annotated[ServiceState, Depends(get_state)]
