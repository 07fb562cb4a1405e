"""Typed errors of the client; each API error carries the server's problem document.

The server answers every error with one problem-document shape (RFC 9457: ``type, title,
status, detail``, plus extension members such as ``errors`` for validation failures). The
client maps the HTTP status onto a small hierarchy so that scripts can ``except NotFound``
instead of inspecting numbers, and keeps the whole document in ``.problem``.
"""

from typing import Any

__all__ = [
    "ApiError",
    "Conflict",
    "DatasetInvalid",
    "IcgdError",
    "JobFailed",
    "NotFound",
    "ServerUnreachable",
    "Unauthorized",
    "UploadFailed",
    "ValidationFailed",
]


class IcgdError(Exception):
    """Base class of every error the client raises on purpose."""


class ApiError(IcgdError):
    """The server answered with an error status; ``problem`` is its problem document."""

    def __init__(self, status: int, problem: dict[str, Any], *, method: str = "", url: str = ""):
        self.status = int(status)
        self.problem = dict(problem)
        self.method = method
        self.url = url
        super().__init__(self._message())

    @property
    def title(self) -> str:
        """The problem's short summary (``title``), or the HTTP reason."""
        return str(self.problem.get("title") or "")

    @property
    def detail(self) -> str:
        """The problem's explanation (``detail``), what to fix."""
        detail = self.problem.get("detail")
        if isinstance(detail, str):
            return detail
        return "" if detail is None else repr(detail)

    def _message(self) -> str:
        where = f" ({self.method} {self.url})" if self.method else ""
        head = f"{self.status} {self.title}".strip()
        text = f"{head}: {self.detail}" if self.detail else head
        errors = self.problem.get("errors")
        if isinstance(errors, list) and errors:
            lines = [_format_field_error(e) for e in errors[:20]]
            text += "\n" + "\n".join(f"  - {line}" for line in lines)
        return text + where


def _format_field_error(error: Any) -> str:
    if not isinstance(error, dict):
        return str(error)
    loc = error.get("loc") or error.get("field") or error.get("pointer") or ""
    if isinstance(loc, list | tuple):
        loc = ".".join(str(part) for part in loc)
    msg = error.get("msg") or error.get("message") or error.get("detail") or ""
    return f"{loc}: {msg}" if loc else str(msg)


class Unauthorized(ApiError):
    """401/403: no token, an unknown token, or a token without the right."""


class NotFound(ApiError):
    """404 (or 410): no such dataset, job, upload or result key, or it belongs to another user."""


class Conflict(ApiError):
    """409/412: the resource is not in a state that allows the request (e.g. results of a
    running job, an upload offset that moved on)."""


class ValidationFailed(ApiError):
    """400/413/415/422: the request was refused before anything was created; the problem
    document names the field and the fix."""


class ServerUnreachable(IcgdError):
    """No HTTP answer: connection refused, reset or timed out after every retry."""

    def __init__(self, url: str, cause: BaseException):
        self.url = url
        self.cause = cause
        super().__init__(
            f"cannot reach the icgd server at {url}: {type(cause).__name__}: {cause} "
            "(is `icgd serve` running, and is --url / ICGD_URL right?)"
        )


class UploadFailed(IcgdError):
    """An upload cannot complete (the server keeps rejecting a chunk, or the local file
    changed while it was being sent); the message names the file and the byte offset."""


class DatasetInvalid(IcgdError):
    """The upload finished but the server's format probe, or a worker's scan of its values,
    rejected the dataset."""

    def __init__(self, dataset_id: str, reason: str, document: dict[str, Any]):
        self.dataset_id = dataset_id
        self.reason = reason
        self.document = dict(document)
        super().__init__(f"dataset {dataset_id} is invalid: {reason}")


class JobFailed(IcgdError):
    """The job ended failed or cancelled; ``document`` is its last status document."""

    def __init__(self, job_id: str, document: dict[str, Any]):
        self.job_id = job_id
        self.document = dict(document)
        self.job_status = str(document.get("status", ""))
        error = document.get("error") or {}
        self.kind = str(error.get("kind") or "") if isinstance(error, dict) else ""
        self.detail = str(error.get("detail") or "") if isinstance(error, dict) else str(error)
        message = document.get("message") or ""
        why = self.detail or message or "no detail recorded"
        kind = f" ({self.kind})" if self.kind else ""
        super().__init__(f"job {job_id} {self.job_status}{kind}: {why}")
