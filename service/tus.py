"""The tus 1.0 protocol as this server speaks it: versions, extensions, checksum algorithms,
the parsing of its request headers, the headers of its answers, its problem documents and the
OpenAPI documentation of its headers and errors (the routes are in :mod:`service.uploads`)."""

import base64
import binascii
import re
from datetime import UTC, datetime
from email.utils import format_datetime
from typing import Any

from fastapi import Request

from service.limits import MAX_HEADER_DIGITS, MAX_HEADER_INT
from service.problems import Problem
from worker.store import Upload

__all__ = [
    "CHECKSUM_ALGORITHMS",
    "CHECKSUM_MISMATCH",
    "OCTETS",
    "TUS_EXTENSIONS",
    "TUS_VERSION",
    "check_not_expired",
    "discovery_headers",
    "http_date",
    "offset_headers",
    "parse_checksum",
    "parse_int_header",
    "parse_metadata",
    "request_header",
    "require_tus",
    "response_header",
    "tus_errors",
    "tus_openapi",
    "tus_problem",
    "tus_success",
]

TUS_VERSION = "1.0.0"
TUS_EXTENSIONS = "creation,creation-with-upload,checksum,termination,expiration"
CHECKSUM_ALGORITHMS = ("sha256", "sha1")
CHECKSUM_MISMATCH = 460
OCTETS = "application/offset+octet-stream"
_DIGITS = re.compile(rf"[0-9]{{1,{MAX_HEADER_DIGITS}}}")


def request_header(name: str, description: str, required: bool = True, **schema: Any) -> dict:
    """An OpenAPI request-header parameter (``schema``: its JSON Schema, a string by default)."""
    return {
        "name": name,
        "in": "header",
        "required": required,
        "description": description,
        "schema": schema or {"type": "string"},
    }


def response_header(description: str, **schema: Any) -> dict:
    """An OpenAPI response header (``schema``: its JSON Schema, a string by default)."""
    return {"description": description, "schema": schema or {"type": "string"}}


_TUS_RESUMABLE_PARAM = request_header(
    "Tus-Resumable",
    f"The tus version the client speaks; must be {TUS_VERSION} (412 otherwise)",
    type="string",
    enum=[TUS_VERSION],
)
_HEADERS_DOC = {
    "Tus-Resumable": response_header(
        "The tus version the server speaks", type="string", enum=[TUS_VERSION]
    ),
    "Upload-Offset": response_header(
        "Bytes the server holds durably; resume from here", type="integer", minimum=0
    ),
    "Upload-Expires": response_header("When an unfinished upload is deleted (HTTP date)"),
}


_TUS_ERRORS = {
    400: "A tus header is missing or malformed (the detail names it)",
    409: "The upload's state does not allow this (the detail says why and what to do)",
    410: "The upload expired; create it again",
    412: f"Tus-Resumable is missing or not {TUS_VERSION}",
    413: "More bytes than the upload's length or the server's limit",
    415: f"The body's Content-Type is not {OCTETS}",
    460: "Upload-Checksum mismatch; nothing of the chunk was kept",
    507: "The server's disk is full; nothing of the chunk was kept",
}


def tus_errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The documented error responses (problem documents) of a tus route."""
    return {code: {"description": _TUS_ERRORS[code]} for code in codes}


def tus_openapi(*params: dict) -> dict[str, Any]:
    """``openapi_extra`` of a tus route: the ``Tus-Resumable`` request header and ``params``."""
    return {"parameters": [_TUS_RESUMABLE_PARAM, *params]}


def tus_success(status: int, description: str, *names: str, **more: dict) -> dict:
    """The documented success response of a tus route, with its headers."""
    headers = {n: _HEADERS_DOC[n] for n in ("Tus-Resumable", *names)}
    headers.update(more)
    return {status: {"description": description, "headers": headers}}


def tus_problem(status: int, detail: str, headers: dict[str, str] | None = None) -> Problem:
    """A problem document of a tus route (it carries ``Tus-Resumable``)."""
    return Problem(
        status, detail, slug="upload", headers={"Tus-Resumable": TUS_VERSION, **(headers or {})}
    )


def require_tus(request: Request) -> None:
    """Refuse (412) a request that does not speak this tus version."""
    version = request.headers.get("tus-resumable")
    if version != TUS_VERSION:
        raise Problem(
            412,
            f"send the header 'Tus-Resumable: {TUS_VERSION}' (got {version!r}); this server "
            f"speaks tus {TUS_VERSION} only",
            slug="upload",
            headers={"Tus-Version": TUS_VERSION, "Tus-Resumable": TUS_VERSION},
        )


def http_date(when: datetime) -> str:
    """``when`` as an HTTP date (``Upload-Expires``)."""
    return format_datetime(when.astimezone(UTC), usegmt=True)


def discovery_headers(max_size_bytes: int) -> dict[str, str]:
    """The headers of a tus discovery (OPTIONS) answer; ``max_size_bytes``: Tus-Max-Size."""
    return {
        "Tus-Resumable": TUS_VERSION,
        "Tus-Version": TUS_VERSION,
        "Tus-Extension": TUS_EXTENSIONS,
        "Tus-Max-Size": str(max_size_bytes),
        "Tus-Checksum-Algorithm": ",".join(CHECKSUM_ALGORITHMS),
    }


def offset_headers(upload: Upload, offset: int) -> dict[str, str]:
    """The headers that tell an upload's durable ``offset`` (and its expiry while unfinished)."""
    headers = {"Tus-Resumable": TUS_VERSION, "Upload-Offset": str(offset)}
    if upload.expires is not None and upload.completed is None:
        headers["Upload-Expires"] = http_date(upload.expires)
    return headers


def parse_metadata(header: str | None) -> dict[str, str]:
    """The ``Upload-Metadata`` pairs, values decoded (400 when one is not base64 UTF-8)."""
    out: dict[str, str] = {}
    for item in (header or "").split(","):
        item = item.strip()
        if not item:
            continue
        key, _, value = item.partition(" ")
        try:
            out[key] = base64.b64decode(value.strip(), validate=True).decode("utf-8")
        except (binascii.Error, UnicodeDecodeError) as exc:
            raise tus_problem(
                400, f"Upload-Metadata: the value of {key!r} is not base64-encoded UTF-8"
            ) from exc
    return out


def parse_checksum(header: str | None) -> tuple[str, bytes] | None:
    """``(algorithm, digest)`` of an ``Upload-Checksum`` header, or None without one (400 if
    malformed)."""
    if header is None:
        return None
    algorithm, _, encoded = header.strip().partition(" ")
    if algorithm not in CHECKSUM_ALGORITHMS:
        raise tus_problem(
            400,
            f"Upload-Checksum: algorithm {algorithm!r} is not supported; use one of "
            f"{', '.join(CHECKSUM_ALGORITHMS)}",
        )
    try:
        return algorithm, base64.b64decode(encoded.strip(), validate=True)
    except binascii.Error as exc:
        raise tus_problem(400, "Upload-Checksum: the digest is not valid base64") from exc


def parse_int_header(request: Request, name: str) -> int | None:
    """A header of ASCII digits as an int, None when absent (400 when malformed or too large)."""
    raw = request.headers.get(name)
    if raw is None:
        return None
    text = raw.strip()
    if not _DIGITS.fullmatch(text) or int(text) > MAX_HEADER_INT:
        shown = raw if len(raw) <= 40 else raw[:40] + "..."
        raise tus_problem(
            400,
            f"{_header_name(name)}: must be a non-negative integer of at most "
            f"{MAX_HEADER_DIGITS} ASCII digits (0-9) not above {MAX_HEADER_INT}, got {shown!r}",
        )
    return int(text)


def _header_name(name: str) -> str:
    return "-".join(part.capitalize() for part in name.split("-"))


def check_not_expired(upload: Upload) -> None:
    """Refuse (410) an unfinished upload past its ``Upload-Expires``."""
    expires = upload.expires
    if upload.completed is None and expires is not None and expires < datetime.now(UTC):
        raise tus_problem(
            410, f"upload {upload.id} expired at {http_date(expires)}; create it again"
        )
