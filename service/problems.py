"""One error shape for the whole API: RFC 9457 problem documents, mapped in one place.

Handlers raise :class:`Problem` (or let the store's errors propagate); :func:`install` maps
those, FastAPI's request validation errors and Starlette's HTTP errors to
``application/problem+json`` with ``type, title, status, detail`` (and ``errors`` for 422:
each with ``loc``, ``msg`` and ``type``) and the ``request_id`` of the request, which is also
its ``X-Request-ID`` response header and the ``request_id`` of its log records
(:class:`RequestIdLogFilter`). Nothing about the server's inside reaches a client: an
unexpected error answers a generic 500 naming only the request id, the details go to the log.

:func:`document_problems` makes the OpenAPI document say so: every error response is
``application/problem+json`` with the :class:`ProblemDocument` schema.
"""

import logging
from collections.abc import Iterable, Mapping, MutableMapping, Sequence
from contextvars import ContextVar, Token
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from worker.store import IllegalTransition, NotFound, StoreUnavailable

__all__ = [
    "PROBLEM_MEDIA_TYPE",
    "PROBLEM_RESPONSES",
    "REQUEST_ID_HEADER",
    "FieldError",
    "Problem",
    "ProblemDocument",
    "RequestIdLogFilter",
    "bind_request_id",
    "current_request_id",
    "document_problems",
    "install",
    "problem_response",
    "release_request_id",
    "validation_problem",
]

PROBLEM_MEDIA_TYPE = "application/problem+json"
REQUEST_ID_HEADER = "X-Request-ID"
_SCOPE_KEY = "icgd.request_id"
_REQUEST_ID: ContextVar[str | None] = ContextVar("icgd_request_id", default=None)
_TITLES = {460: "Checksum Mismatch"}  # tus's checksum extension
_log = logging.getLogger("icgd.service")


class FieldError(BaseModel):
    """One invalid field of a request: where it is, what is wrong and how to fix it."""

    loc: list[str | int]
    """Path of the field, e.g. ``["body", "config", "schedule", "B"]``."""
    msg: str
    """What is wrong and what would be accepted."""
    type: str
    """Machine-readable error kind (pydantic's error type, or ``value_error``)."""


class ProblemDocument(BaseModel):
    """The body of every error response (``application/problem+json``)."""

    type: str = "about:blank"
    """URI naming the kind of problem."""
    title: str
    """Short summary of the kind of problem."""
    status: int
    """The HTTP status code."""
    detail: str
    """What went wrong in this request and how to fix it."""
    errors: list[FieldError] | None = Field(None)
    """The invalid fields (422 only)."""
    request_id: str | None = Field(None)
    """The request's id (also its ``X-Request-ID`` header); quote it when reporting a problem."""


def bind_request_id(scope: MutableMapping[str, Any], request_id: str) -> Token:
    """Make ``request_id`` the id of the request of ``scope`` (and of this context's log
    records); give the token to :func:`release_request_id` when the request is done."""
    scope[_SCOPE_KEY] = request_id
    return _REQUEST_ID.set(request_id)


def release_request_id(token: Token) -> None:
    """Undo :func:`bind_request_id` in this context."""
    _REQUEST_ID.reset(token)


def current_request_id() -> str | None:
    """The id of the request being served in this context, if any."""
    return _REQUEST_ID.get()


def _request_id_of(request: Request) -> str | None:
    return request.scope.get(_SCOPE_KEY) or _REQUEST_ID.get()


class RequestIdLogFilter(logging.Filter):
    """Adds ``request_id`` (``-`` outside a request) to every record it sees, so that a log
    format can show ``%(request_id)s``."""

    def filter(self, record: logging.LogRecord) -> bool:
        if not hasattr(record, "request_id"):
            record.request_id = _REQUEST_ID.get() or "-"
        return True


class Problem(Exception):
    """An error to answer with a problem document; ``headers`` are added to the response."""

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        slug: str | None = None,
        errors: Sequence[FieldError] | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = int(status)
        self.detail = detail
        self.slug = slug
        self.errors = list(errors) if errors is not None else None
        self.headers = dict(headers or {})


def validation_problem(
    errors: Iterable[FieldError], *, prefix: Sequence[str | int] = ()
) -> Problem:
    """A 422 problem for field errors; ``prefix`` is prepended to each ``loc``."""
    fixed = [e.model_copy(update={"loc": [*prefix, *e.loc]}) for e in errors]
    detail = "; ".join(f"{_dotted(e.loc)}: {e.msg}" for e in fixed) or "the request is invalid"
    return Problem(422, detail, slug="validation-error", errors=fixed)


def problem_response(
    status: int,
    detail: str,
    *,
    slug: str | None = None,
    errors: Sequence[FieldError] | None = None,
    headers: Mapping[str, str] | None = None,
    request_id: str | None = None,
) -> JSONResponse:
    """The problem document response itself; ``request_id`` defaults to the current one."""
    phrase = _TITLES.get(status) or _phrase(status)
    request_id = request_id or _REQUEST_ID.get()
    doc = ProblemDocument(
        type=f"urn:icgd:problem:{slug}" if slug else "about:blank",
        title=phrase,
        status=status,
        detail=detail,
        errors=list(errors) if errors is not None else None,
        request_id=request_id,
    )
    out_headers = dict(headers or {})
    if request_id:
        out_headers[REQUEST_ID_HEADER] = request_id
    return JSONResponse(
        doc.model_dump(mode="json", exclude_none=True),
        status_code=status,
        media_type=PROBLEM_MEDIA_TYPE,
        headers=out_headers,
    )


def _phrase(status: int) -> str:
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def _dotted(loc: Sequence[str | int]) -> str:
    parts = [str(p) for p in loc if p != "body"]
    return ".".join(parts) if parts else "body"


def _from_pydantic(errors: Sequence[Mapping[str, Any]]) -> list[FieldError]:
    out = []
    for err in errors:
        loc = [p if isinstance(p, int) else str(p) for p in err.get("loc", ())]
        out.append(FieldError(loc=loc, msg=str(err.get("msg", "invalid")), type=str(err["type"])))
    return out


async def _on_problem(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, Problem)
    return problem_response(
        exc.status,
        exc.detail,
        slug=exc.slug,
        errors=exc.errors,
        headers=exc.headers,
        request_id=_request_id_of(request),
    )


async def _on_validation(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    problem = validation_problem(_from_pydantic(exc.errors()))
    return await _on_problem(request, problem)


_FASTAPI_BODY_ERROR = "There was an error parsing the body"


async def _on_http(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
    if exc.status_code == 400 and detail == _FASTAPI_BODY_ERROR:  # e.g. not UTF-8: as bad JSON
        error = FieldError(
            loc=["body"], msg="the body is not JSON text (UTF-8 encoded)", type="json_invalid"
        )
        return await _on_problem(request, validation_problem([error]))
    if exc.status_code == 404 and detail == "Not Found":
        detail = f"there is no resource at {request.url.path}"
    elif exc.status_code == 405:
        detail = f"{request.method} is not allowed on {request.url.path}"
    return problem_response(
        exc.status_code,
        detail,
        headers=getattr(exc, "headers", None),
        request_id=_request_id_of(request),
    )


async def _on_not_found(request: Request, exc: Exception) -> JSONResponse:
    return problem_response(404, str(exc), slug="not-found", request_id=_request_id_of(request))


async def _on_illegal(request: Request, exc: Exception) -> JSONResponse:
    return problem_response(409, str(exc), slug="conflict", request_id=_request_id_of(request))


async def _on_unavailable(request: Request, exc: Exception) -> JSONResponse:
    request_id = _request_id_of(request)
    _log.error(
        "job store unavailable (request %s): %s", request_id, exc, extra={"request_id": request_id}
    )
    return problem_response(
        503,
        "the job store is unavailable; try again in a moment",
        slug="store-unavailable",
        headers={"Retry-After": "5"},
        request_id=request_id,
    )


async def _on_unexpected(request: Request, exc: Exception) -> JSONResponse:
    request_id = _request_id_of(request)
    _log.error(
        "unexpected error on %s %s (request %s)",
        request.method,
        request.url.path,
        request_id,
        exc_info=exc,
        extra={"request_id": request_id},
    )
    return problem_response(
        500,
        f"the server failed unexpectedly while answering this request; it is logged under "
        f"request id {request_id}: quote it when reporting the problem",
        slug="internal",
        request_id=request_id,
    )


def install(app: FastAPI) -> None:
    """Map every error the API raises to a problem document."""
    app.add_exception_handler(Exception, _on_unexpected)
    app.add_exception_handler(Problem, _on_problem)
    app.add_exception_handler(RequestValidationError, _on_validation)
    app.add_exception_handler(StarletteHTTPException, _on_http)
    app.add_exception_handler(NotFound, _on_not_found)
    app.add_exception_handler(IllegalTransition, _on_illegal)
    app.add_exception_handler(StoreUnavailable, _on_unavailable)


_PROBLEM_REF = "#/components/schemas/ProblemDocument"


def _problem_content() -> dict[str, Any]:
    return {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": _PROBLEM_REF}}}


def _problem_schema(description: str) -> dict[str, Any]:
    return {"description": description, "content": _problem_content()}


PROBLEM_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: _problem_schema("Missing or unknown bearer token"),
    404: _problem_schema("No such resource (or it belongs to another user)"),
    422: _problem_schema("The request is invalid; `errors` names each field"),
    500: _problem_schema("Unexpected server error; `request_id` names it in the server log"),
}
"""OpenAPI descriptions of the common error responses, shared by the routers."""

_FASTAPI_VALIDATION_SCHEMAS = ("HTTPValidationError", "ValidationError")


def document_problems(openapi: dict[str, Any]) -> dict[str, Any]:
    """Make every 4xx/5xx (and ``default``) response of an OpenAPI document what the server
    sends: ``application/problem+json`` with the :class:`ProblemDocument` schema (FastAPI
    would say ``application/json`` and, for 422, its own validation error schema)."""
    schemas = openapi.setdefault("components", {}).setdefault("schemas", {})
    problem = ProblemDocument.model_json_schema(ref_template="#/components/schemas/{model}")
    for name, schema in problem.pop("$defs", {}).items():
        schemas.setdefault(name, schema)
    schemas.setdefault("ProblemDocument", problem)
    for path_item in openapi.get("paths", {}).values():
        for operation in path_item.values():
            if not isinstance(operation, dict):
                continue
            for code, response in operation.get("responses", {}).items():
                if str(code) == "default" or str(code)[:1] in ("4", "5"):
                    response["content"] = _problem_content()
    text = repr(openapi.get("paths", {}))
    for name in _FASTAPI_VALIDATION_SCHEMAS:
        if f"#/components/schemas/{name}'" not in text:
            schemas.pop(name, None)
    return openapi
