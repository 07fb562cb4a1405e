"""The FastAPI app factory: routers, error mapping and the lifespan that opens the job store.

``uvicorn --factory service.app:create_app`` serves it with settings from the environment;
``icgd serve`` runs it beside a worker supervisor.
"""

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from typing import Any

from fastapi import FastAPI

from service import datasets, jobs, meta, problems, results, uploads
from service.deps import off_loop
from service.limits import MAX_JSON_BODY_BYTES
from service.middleware import BodyLimitMiddleware, RequestIdMiddleware
from service.settings import Settings, is_loopback
from service.state import ServiceState
from service.ui import router as ui_router
from worker.store import DatasetStatus, open_store
from worker.store.layout import Layout

__all__ = ["OpenModeRefused", "check_open_mode", "create_app", "openapi_json"]

_log = logging.getLogger("icgd.service")
_RECOVERY_PAGE = 500


class _App(FastAPI):
    """The app; its OpenAPI document describes the problem responses the server sends."""

    def openapi(self) -> dict[str, Any]:
        if self.openapi_schema is None:
            self.openapi_schema = problems.document_problems(super().openapi())
        return self.openapi_schema


class OpenModeRefused(RuntimeError):
    """The server would accept requests without a token on a non-loopback address."""


def check_open_mode(settings: Settings, token_count: int) -> None:
    """Refuse to serve open (no token in the store) unless bound to loopback."""
    if token_count == 0 and not is_loopback(settings.host):
        raise OpenModeRefused(
            f"refusing to start: bound to {settings.host}, which is not a loopback address, and "
            "the job store has no API token, so anyone could use this server. Create a token "
            "first ('icgd token create --user NAME --db URL'), or bind to 127.0.0.1"
        )


async def _dataset_ids(state: ServiceState, status: DatasetStatus) -> list[str]:
    """The ids of every dataset in ``status`` (all pages, listed before anything changes)."""
    ids: list[str] = []
    while True:
        page = await off_loop(
            state.store.list_datasets, status=status, limit=_RECOVERY_PAGE, offset=len(ids)
        )
        ids.extend(d.id for d in page)
        if len(page) < _RECOVERY_PAGE:
            return ids


async def _recover_uploads(state: ServiceState, dataset_ids: list[str]) -> None:
    """Finish the datasets whose last bytes were stored but whose uploads a stop of the server
    left uncompleted (they would stay ``uploading``: their offsets tell clients to send
    nothing more)."""
    for dataset_id in dataset_ids:
        try:
            await state.complete_received(dataset_id)
        except Exception:
            _log.exception("could not complete the received uploads of dataset %s", dataset_id)


async def _maintain(state: ServiceState, uploading: list[str]) -> None:
    """At start-up, recover fully received uploads; then delete expired uploads, forever."""
    await _recover_uploads(state, uploading)
    while True:
        try:
            removed = await uploads.expire_uploads(state)
            if removed:
                _log.info("deleted %d expired uploads", len(removed))
        except Exception:
            _log.exception("the expired-upload sweep failed; trying again later")
        await asyncio.sleep(state.settings.expiry_sweep_s)


@contextlib.asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    layout = Layout(await off_loop(settings.storage_dir.resolve))
    await off_loop(layout.create)
    store = await off_loop(open_store, settings.store_url)
    state = ServiceState(settings=settings, store=store, layout=layout)
    try:
        check_open_mode(settings, await off_loop(store.count_tokens))
        app.state.service = state
        interrupted = await _dataset_ids(state, DatasetStatus.PROBING)
        uploading = await _dataset_ids(state, DatasetStatus.UPLOADING)
        for dataset_id in interrupted:  # verification cut short by a restart: do it again
            state.spawn(state.verify(dataset_id))
        state.spawn(_maintain(state, uploading))
        yield
    finally:
        for task in list(state.tasks):
            task.cancel()
        await asyncio.gather(*state.tasks, return_exceptions=True)
        await off_loop(store.close)


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new app; ``settings`` default to the environment (``ICGD_*``). Nothing is opened
    until the lifespan starts (so the OpenAPI document can be built without storage)."""
    app = _App(
        title="icgd",
        summary="Scan-position correction for electron ptychography (iCGD), as a service",
        version=meta.software_version(),
        lifespan=_lifespan,
        generate_unique_id_function=lambda route: route.name,
    )
    app.state.settings = settings or Settings()
    problems.install(app)
    app.add_middleware(
        BodyLimitMiddleware, max_bytes=MAX_JSON_BODY_BYTES, exempt=(uploads.router.prefix,)
    )
    app.add_middleware(RequestIdMiddleware)  # the outermost: every response carries the id
    for module in (meta, datasets, uploads, jobs, results):
        app.include_router(module.router)
    app.include_router(ui_router)
    _install_log_filter()
    return app


def _install_log_filter() -> None:
    """Records of the service logger carry the id of the request they were written for."""
    logger = logging.getLogger("icgd.service")
    if not any(isinstance(f, problems.RequestIdLogFilter) for f in logger.filters):
        logger.addFilter(problems.RequestIdLogFilter())


def openapi_json() -> str:
    """The OpenAPI document of the app as committed in ``openapi/openapi.json``."""
    import json

    document = create_app(Settings(storage_dir="icgd-data")).openapi()
    return json.dumps(document, indent=2, ensure_ascii=False) + "\n"
