"""Results of a job: a manifest, the zarr v3 store served read-only, a streamed zip, previews
and the report (self-contained HTML, written by the worker next to the previews); every file
is where `worker.store.layout.Layout` puts it.

``/v1/jobs/{id}/results/zarr/`` is a plain read-only HTTP view of the job's ``results.zarr``
folder: GET and HEAD with byte ranges (``bytes=a-b``, ``a-``, suffix ``-n``), 404 for keys
that are absent or not plain relative paths, so that ``zarr.open_group(url, mode="r")``
(fsspec's HTTP file system) reads it directly.
"""

import os
import re
import stat as stat_mode
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.responses import FileResponse, StreamingResponse
from pydantic import BaseModel

from service.deps import CurrentUser, off_loop
from service.jobs import owned_job
from service.problems import PROBLEM_RESPONSES, Problem
from service.state import StateDep
from worker.store import Job
from worker.store.layout import PREVIEW_NAMES, Layout, safe_join

__all__ = ["ArrayEntry", "ResultsManifest", "router"]

router = APIRouter(prefix="/v1/jobs", tags=["results"], responses=PROBLEM_RESPONSES)

_RANGE = re.compile(r"^\s*([0-9]{0,19})\s*-\s*([0-9]{0,19})\s*$")  # ASCII, int64
_ZIP_BLOCK = 4 * 2**20
_ZIP64_FROM = 2**31
# the report is self-contained: inline styles and data: images, nothing else may load or run
_REPORT_HEADERS = {
    "Cache-Control": "no-cache",
    "X-Content-Type-Options": "nosniff",
    "Content-Security-Policy": (
        "default-src 'none'; img-src data:; style-src 'unsafe-inline'; "
        "frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
    ),
}


class ArrayEntry(BaseModel):
    """One array of the results group."""

    key: str
    """Path inside the group, e.g. ``positions/final``."""
    shape: list[int]
    dtype: str
    chunks: list[int]
    attributes: dict[str, Any]
    url: str
    """The array's folder in the served zarr store."""


class ResultsManifest(BaseModel):
    """What a job's results hold and where to get them."""

    job_id: str
    status: str
    complete: bool
    """False for the partial results of a cancelled job."""
    arrays: list[ArrayEntry]
    attributes: dict[str, Any]
    """Root attributes: config, software version, timings, calibration, ..."""
    previews: dict[str, str]
    """Preview name → PNG URL (phase, amplitude, probe, positions, error)."""
    links: dict[str, str]


def _results_dir(layout: Layout, job: Job) -> Path:
    path = Path(job.result_path) if job.result_path else layout.results_dir(job.id)
    if not (path / "zarr.json").is_file():
        raise Problem(
            404,
            f"job {job.id} has no results (it is {job.status}); results appear when it "
            "succeeds or is cancelled after it started",
            slug="no-results",
        )
    return path


def _written(layout: Layout, job_id: str) -> tuple[list[str], bool]:
    """The previews (PNG) the job has, by name, and whether it has a report. Blocks (stat)."""
    previews = [n for n in PREVIEW_NAMES if layout.preview_file(job_id, n).is_file()]
    return previews, layout.report_file(job_id).is_file()


def _manifest(root: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    import zarr

    group = zarr.open_group(str(root), mode="r")
    arrays: list[dict[str, Any]] = []
    for key, node in group.members(max_depth=None):
        if isinstance(node, zarr.Array):
            arrays.append(
                {
                    "key": key,
                    "shape": list(node.shape),
                    "dtype": str(node.dtype),
                    "chunks": list(node.chunks),
                    "attributes": dict(node.attrs),
                }
            )
    arrays.sort(key=lambda a: a["key"])
    return dict(group.attrs), arrays


@router.get("/{job_id}/results", response_model=ResultsManifest, summary="Results manifest")
async def results_manifest(
    job_id: str, request: Request, state: StateDep, user: CurrentUser
) -> ResultsManifest:
    """The arrays (shapes, dtypes, chunks), root attributes and links of a job's results."""
    job = await owned_job(state, job_id, user)
    root = await off_loop(_results_dir, state.layout, job)
    attributes, arrays = await off_loop(_manifest, root)
    base = str(request.url_for("results_manifest", job_id=job.id))
    written, has_report = await off_loop(_written, state.layout, job.id)
    previews = {
        name: str(request.url_for("results_preview", job_id=job.id, name=name)) for name in written
    }
    report = (
        {"report": str(request.url_for("results_report", job_id=job.id))} if has_report else {}
    )
    return ResultsManifest(
        job_id=job.id,
        status=job.status.value,
        complete=bool(attributes.get("completed", job.status.value == "succeeded")),
        arrays=[ArrayEntry(**a, url=f"{base}/zarr/{a['key']}") for a in arrays],
        attributes=attributes,
        previews=previews,
        links={
            "zarr": f"{base}/zarr",
            "zip": str(request.url_for("results_zip", job_id=job.id)),
            "job": str(request.url_for("get_job", job_id=job.id)),
            **report,
        },
    )


def _check_range(header: str | None, size: int) -> None:
    """Refuse (400/416, as problem documents) a Range the file cannot satisfy; valid ones
    are served by ``FileResponse``."""
    if header is None:
        return
    unit, _, spec = header.partition("=")
    if unit.strip().lower() != "bytes" or not spec.strip():
        raise Problem(400, f"Range {header!r}: only 'bytes=first-last' ranges are supported")
    for part in spec.split(","):
        match = _RANGE.match(part)
        if match is None or match.groups() == ("", ""):
            raise Problem(
                400, f"Range {header!r}: {part.strip()!r} is not first-last, first- or -n"
            )
        first, last = match.groups()
        if first and last and int(last) < int(first):
            raise Problem(400, f"Range {header!r}: the last byte comes before the first")
        if (first and int(first) >= size) or (not first and int(last) == 0):
            raise Problem(
                416,
                f"Range {header!r} is outside the {size}-byte file",
                slug="range-not-satisfiable",
                headers={"Content-Range": f"bytes */{size}"},
            )


def _media_type(key: str) -> str:
    return "application/json" if key.endswith(".json") else "application/octet-stream"


@router.head(
    "/{job_id}/results/zarr/{key:path}",
    name="results_zarr_key_head",
    summary="Size and headers of one key of the results zarr store",
    response_class=Response,
)
@router.get(
    "/{job_id}/results/zarr/{key:path}",
    summary="One key of the results zarr store (read-only, Range supported)",
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": {}}},
        206: {"description": "the requested byte range"},
        416: {"description": "range outside the file"},
    },
)
async def results_zarr_key(
    job_id: str, key: str, request: Request, state: StateDep, user: CurrentUser
) -> Response:
    """Serve ``results.zarr/<key>`` (``zarr.json`` files and chunks); absent keys and keys
    that are not plain relative paths inside the store are 404."""
    job = await owned_job(state, job_id, user)
    root = await off_loop(_results_dir, state.layout, job)
    path = safe_join(root, key)
    stat = None
    if path is not None:
        try:
            stat = await off_loop(os.stat, path)
        except OSError:
            stat = None
    if path is None or stat is None or not stat_mode.S_ISREG(stat.st_mode):
        raise Problem(
            404, f"the results store of job {job.id} has no key {key!r}", slug="not-found"
        )
    _check_range(request.headers.get("range"), stat.st_size)
    return FileResponse(
        path,
        media_type=_media_type(key),
        stat_result=stat,
        headers={"Cache-Control": "private, max-age=60"},
    )


class _Sink:
    """A write-only, unseekable file that hands what was written to a generator."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.offset = 0

    def write(self, data: bytes) -> int:
        self.parts.append(bytes(data))
        self.offset += len(data)
        return len(data)

    def tell(self) -> int:
        return self.offset

    def flush(self) -> None:
        pass

    def close(self) -> None:
        """Nothing to release (a writable file has it; `zipfile` leaves passed files open)."""

    def take(self) -> bytes:
        out, self.parts = b"".join(self.parts), []
        return out


def _zip_members(layout: Layout, job_id: str, results: Path) -> list[tuple[Path, str]]:
    """The files of the zip and their names in it: the results store (from ``results``, which
    may lie elsewhere), the previews (PNG, SVG) and the report, named as in the job's folder.
    Blocks (walks the store)."""
    job_dir = layout.job_dir(job_id)
    store_name = layout.results_dir(job_id).relative_to(job_dir).as_posix()
    members = [
        (p, f"{store_name}/{p.relative_to(results).as_posix()}")
        for p in sorted(results.rglob("*"))
        if p.is_file()
    ]
    extras = [layout.preview_file(job_id, n, s) for n in PREVIEW_NAMES for s in (".png", ".svg")]
    extras.append(layout.report_file(job_id))
    members += [(p, p.relative_to(job_dir).as_posix()) for p in extras if p.is_file()]
    return members


def _zip_stream(members: list[tuple[Path, str]]) -> Iterator[bytes]:
    sink = _Sink()
    with zipfile.ZipFile(sink, mode="w", compression=zipfile.ZIP_STORED) as archive:
        for path, name in members:
            size = path.stat().st_size
            info = zipfile.ZipInfo.from_file(path, arcname=name)
            with (
                open(path, "rb") as src,
                archive.open(info, "w", force_zip64=size >= _ZIP64_FROM) as dst,
            ):
                while block := src.read(_ZIP_BLOCK):
                    dst.write(block)
                    yield sink.take()
            yield sink.take()
    yield sink.take()


@router.get(
    "/{job_id}/results.zip",
    summary="The results store, previews and report as one zip (streamed)",
    response_class=StreamingResponse,
    responses={200: {"content": {"application/zip": {}}}},
)
async def results_zip(job_id: str, state: StateDep, user: CurrentUser) -> StreamingResponse:
    """``results.zarr/…`` (open it with ``zarr.storage.ZipStore`` or unpack it),
    ``previews/*.png`` and ``*.svg``, and ``report.html``."""
    job = await owned_job(state, job_id, user)
    root = await off_loop(_results_dir, state.layout, job)
    members = await off_loop(_zip_members, state.layout, job.id, root)
    return StreamingResponse(
        _zip_stream(members),
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="icgd-{job.id}.zip"'},
    )


@router.get(
    "/{job_id}/previews/{name}.png",
    summary="A preview image",
    response_class=FileResponse,
    responses={200: {"content": {"image/png": {}}}},
)
async def results_preview(
    job_id: str, name: str, state: StateDep, user: CurrentUser
) -> FileResponse:
    """``phase``, ``amplitude``, ``probe``, ``positions`` (corrections as a quiver) or
    ``error`` (the error curve), as written by the worker."""
    job = await owned_job(state, job_id, user)
    path = state.layout.preview_file(job.id, name) if name in PREVIEW_NAMES else None
    if path is None or not await off_loop(path.is_file):
        raise Problem(
            404,
            f"job {job.id} has no preview {name!r} (previews: {', '.join(PREVIEW_NAMES)}; "
            "they appear when the job writes results)",
            slug="not-found",
        )
    return FileResponse(path, media_type="image/png", headers={"Cache-Control": "no-cache"})


@router.get(
    "/{job_id}/report",
    summary="The job's report (self-contained HTML)",
    response_class=FileResponse,
    responses={200: {"content": {"text/html": {}}}},
)
async def results_report(job_id: str, state: StateDep, user: CurrentUser) -> FileResponse:
    """One HTML page with the config, the calibration record, the timings, the plots and the
    precision analysis, as written by the worker with the results."""
    job = await owned_job(state, job_id, user)
    path = state.layout.report_file(job.id)
    if not await off_loop(path.is_file):
        raise Problem(
            404,
            f"job {job.id} has no report (it appears when the job writes results)",
            slug="not-found",
        )
    return FileResponse(path, media_type="text/html; charset=utf-8", headers=_REPORT_HEADERS)
