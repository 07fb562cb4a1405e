"""Fixed bounds on what a request may ask for, shared by the routers (standard library only,
so that any module may import them).

Query parameters and user-supplied JSON are bounded in the request schemas, so that FastAPI
answers 422 (and the OpenAPI document says so) before a handler or the job store sees a
value the database cannot hold or a document nobody should store.
"""

import json

__all__ = [
    "MAX_HEADER_DIGITS",
    "MAX_HEADER_INT",
    "MAX_JSON_BODY_BYTES",
    "MAX_LABELS_BYTES",
    "MAX_METADATA_BYTES",
    "MAX_PAGE_LIMIT",
    "MAX_PAGE_OFFSET",
    "bounded_json",
    "json_size",
]

MAX_PAGE_LIMIT = 200
"""Largest ``limit`` of a listing (``?limit=``)."""
MAX_PAGE_OFFSET = 2**31 - 1
"""Largest ``offset`` of a listing (``?offset=``): ``Query(ge=0, le=MAX_PAGE_OFFSET)``."""
MAX_METADATA_BYTES = 64 * 2**10
"""Largest ``metadata`` of a dataset, serialised as compact UTF-8 JSON (:func:`json_size`)."""
MAX_LABELS_BYTES = 16 * 2**10
"""Largest ``labels`` of a job, serialised as compact UTF-8 JSON (:func:`json_size`)."""
MAX_JSON_BODY_BYTES = 2**20
"""Largest request body of the JSON endpoints (413 above it); tus bodies are exempt."""
MAX_HEADER_DIGITS = 19
"""Most ASCII digits accepted in an integer header (``Upload-Offset``, ``Content-Length``)."""
MAX_HEADER_INT = 2**63 - 1
"""Largest integer header value (what the job store's integer columns hold)."""


def json_size(value: object) -> int:
    """Bytes of ``value`` as compact UTF-8 JSON (what the job store keeps)."""
    return len(json.dumps(value, separators=(",", ":"), ensure_ascii=False).encode("utf-8"))


def bounded_json(value: object, limit: int, what: str, advice: str) -> object:
    """``value`` unchanged when its JSON takes at most ``limit`` bytes, else a ``ValueError``
    (a pydantic validator's 422) naming ``what`` and the ``advice``."""
    size = json_size(value)
    if size > limit:
        raise ValueError(
            f"{what} takes {size} bytes as JSON; at most {limit} are accepted: {advice}"
        )
    return value
