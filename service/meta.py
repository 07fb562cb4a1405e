"""Health, readiness and what this server offers (limits, tus, the config schema)."""

import functools
import logging
import os
from importlib.metadata import PackageNotFoundError, version
from typing import Any

from fastapi import APIRouter, Request
from pydantic import BaseModel

from icgd_core.config import ReconstructionConfig
from service.deps import off_loop
from service.limits import MAX_JSON_BODY_BYTES, MAX_METADATA_BYTES, MAX_PAGE_LIMIT
from service.problems import Problem
from service.state import ServiceState, StateDep
from service.tus import CHECKSUM_ALGORITHMS, TUS_EXTENSIONS, TUS_VERSION

__all__ = ["ServiceInfo", "router", "software_version"]

router = APIRouter(tags=["service"])
_log = logging.getLogger("icgd.service")


def software_version() -> str:
    """The installed icgd version."""
    try:
        return version("icgd")
    except PackageNotFoundError:
        return "unknown"


class ServiceInfo(BaseModel):
    """What a client needs to know before it talks to this server."""

    name: str
    version: str
    auth: str
    """``bearer`` (send a token) or ``open`` (loopback, no tokens configured)."""
    tus: dict[str, Any]
    limits: dict[str, Any]
    links: dict[str, str]


@router.get("/healthz", summary="Liveness")
async def healthz() -> dict[str, str]:
    """200 while the process serves requests."""
    return {"status": "ok"}


def _check_storage(state: ServiceState) -> None:
    probe = state.layout.readiness_probe_file()
    fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, b"ok")
        os.fsync(fd)
    finally:
        os.close(fd)
        probe.unlink(missing_ok=True)


@router.get(
    "/readyz",
    summary="Readiness",
    responses={503: {"description": "not ready (the reason is in the server log)"}},
)
async def readyz(state: StateDep) -> dict[str, str]:
    """200 when the job store answers and the storage directory is writable, else 503."""
    try:
        await off_loop(state.store.ping)
    except Exception as exc:
        _log.warning("not ready: the job store does not answer: %s", exc)
        raise Problem(503, "the job store does not answer", slug="not-ready") from exc
    try:
        await off_loop(_check_storage, state)
    except OSError as exc:
        _log.warning("not ready: the storage directory %s: %s", state.layout.root, exc)
        raise Problem(
            503, "the storage directory is not writable (see the server log)", slug="not-ready"
        ) from exc
    return {"status": "ready"}


@router.get("/v1/service-info", response_model=ServiceInfo, summary="Version, limits, links")
async def service_info(request: Request, state: StateDep) -> ServiceInfo:
    """Version, authentication mode, tus capabilities and limits of this server."""
    settings = state.settings
    tokens = await off_loop(state.store.count_tokens)
    return ServiceInfo(
        name="icgd",
        version=software_version(),
        auth="open" if tokens == 0 and settings.open_mode else "bearer",
        tus={
            "version": TUS_VERSION,
            "extensions": TUS_EXTENSIONS.split(","),
            "checksum_algorithms": list(CHECKSUM_ALGORITHMS),
            "max_size": settings.max_upload_bytes,
            "endpoint": str(request.url_for("tus_create")),
        },
        limits={
            "max_upload_bytes": settings.max_upload_bytes,
            "max_user_bytes": settings.max_user_bytes,
            "max_storage_bytes": settings.max_storage_bytes,
            "max_metadata_bytes": MAX_METADATA_BYTES,
            "max_json_body_bytes": MAX_JSON_BODY_BYTES,
            "upload_expiry_s": settings.upload_expiry_s,
            "max_page": MAX_PAGE_LIMIT,
        },
        links={
            "config_schema": str(request.url_for("config_schema")),
            "openapi": str(request.url_for("openapi")),
            "datasets": str(request.url_for("create_dataset")),
            "jobs": str(request.url_for("create_job")),
        },
    )


@functools.cache
def _config_schema() -> dict[str, Any]:
    return ReconstructionConfig.json_schema()


@router.get("/v1/config-schema", summary="JSON Schema of the reconstruction config")
async def config_schema() -> dict[str, Any]:
    """The schema every job's ``config`` is validated against."""
    return _config_schema()
