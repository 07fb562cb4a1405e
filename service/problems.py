"""One error shape for the whole API: RFC 9457 problem documents, mapped in one place.

Handlers raise :class:`Problem` (or let the store's errors propagate); :func:`install` maps
those, FastAPI's request validation errors and Starlette's HTTP errors to
``application/problem+json`` with ``type, title, status, detail`` (and ``errors`` for 422:
each with ``loc``, ``msg`` and ``type``).
"""

import logging
from collections.abc import Iterable, Mapping, Sequence
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from worker.store import IllegalTransition, NotFound, StoreUnavailable

__all__ = [
    "PROBLEM_RESPONSES",
    "FieldError",
    "Problem",
    "ProblemDocument",
    "install",
    "problem_response",
    "validation_problem",
]

_MEDIA_TYPE = "application/problem+json"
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
) -> JSONResponse:
    """The problem document response itself."""
    phrase = _TITLES.get(status) or _phrase(status)
    doc = ProblemDocument(
        type=f"urn:icgd:problem:{slug}" if slug else "about:blank",
        title=phrase,
        status=status,
        detail=detail,
        errors=list(errors) if errors is not None else None,
    )
    return JSONResponse(
        doc.model_dump(mode="json", exclude_none=True),
        status_code=status,
        media_type=_MEDIA_TYPE,
        headers=dict(headers or {}),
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
        exc.status, exc.detail, slug=exc.slug, errors=exc.errors, headers=exc.headers
    )


async def _on_validation(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    problem = validation_problem(_from_pydantic(exc.errors()))
    return await _on_problem(request, problem)


async def _on_http(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
    if exc.status_code == 404 and detail == "Not Found":
        detail = f"there is no resource at {request.url.path}"
    elif exc.status_code == 405:
        detail = f"{request.method} is not allowed on {request.url.path}"
    return problem_response(exc.status_code, detail, headers=getattr(exc, "headers", None))


async def _on_not_found(request: Request, exc: Exception) -> JSONResponse:
    return problem_response(404, str(exc), slug="not-found")


async def _on_illegal(request: Request, exc: Exception) -> JSONResponse:
    return problem_response(409, str(exc), slug="conflict")


async def _on_unavailable(request: Request, exc: Exception) -> JSONResponse:
    _log.error("job store unavailable: %s", exc)
    return problem_response(503, f"the job store is unavailable: {exc}", slug="store-unavailable")


async def _on_unexpected(request: Request, exc: Exception) -> JSONResponse:
    _log.exception("unexpected error on %s %s", request.method, request.url.path, exc_info=exc)
    return problem_response(
        500, f"unexpected server error ({type(exc).__name__}); see the server log", slug="internal"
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


def _problem_schema(description: str) -> dict[str, Any]:
    return {"model": ProblemDocument, "description": description}


PROBLEM_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: _problem_schema("Missing or unknown bearer token"),
    404: _problem_schema("No such resource (or it belongs to another user)"),
    422: _problem_schema("The request is invalid; `errors` names each field"),
}
"""OpenAPI descriptions of the common error responses, shared by the routers."""
