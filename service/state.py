"""What one running app holds between requests: the store, the layout, upload hash state and
its background tasks (dataset verification, upload expiry)."""

import asyncio
import logging
from collections.abc import Coroutine
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, Request

from service.deps import off_loop
from service.ingest import finalize_dataset
from service.layout import Layout
from service.settings import Settings
from worker.store import DatasetStatus, JobStore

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
    tasks: set[asyncio.Task] = field(default_factory=set)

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

    async def verify(self, dataset_id: str) -> None:
        """Verify and probe a ``probing`` dataset (off the event loop); never raises."""
        try:
            await off_loop(finalize_dataset, self.store, dataset_id, dict(self.digests))
        except Exception as exc:
            _log.exception("verifying dataset %s failed", dataset_id)
            reason = f"the server could not verify the dataset ({type(exc).__name__}: {exc})"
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
