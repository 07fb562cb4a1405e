"""HTTP plumbing of the client: one httpx session, bearer auth, retries, error mapping.

Requests that are safe to repeat (GET, HEAD, PUT, DELETE, and tus PATCH, whose offset makes a
repeat harmless) are retried with exponential backoff on connection errors and on 502/503/504
(and 500 for reads). A POST that creates something is retried only when the connection was
refused, i.e. the request certainly never reached the server.
"""

import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import httpx

from icgd.client.errors import (
    ApiError,
    Conflict,
    NotFound,
    ServerUnreachable,
    Unauthorized,
    ValidationFailed,
)

__all__ = ["DEFAULT_URL", "RetryPolicy", "Transport", "resolve_token", "resolve_url"]

DEFAULT_URL = "http://127.0.0.1:8000"

_RETRY_STATUS = frozenset({502, 503, 504})
_IDEMPOTENT = frozenset({"GET", "HEAD", "PUT", "DELETE", "OPTIONS", "PATCH"})


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how patiently to retry: delays grow as ``base_s · 2^k`` up to ``max_s``."""

    attempts: int = 6
    """Tries in total (1 = no retry)."""
    base_s: float = 0.25
    """First delay, seconds."""
    max_s: float = 8.0
    """Longest delay, seconds."""

    def delay_s(self, attempt: int) -> float:
        """Delay before try ``attempt + 1`` (``attempt`` counts from 0)."""
        return min(self.max_s, self.base_s * 2.0**attempt)


def resolve_url(url: str | None) -> str:
    """The server URL: the argument, else ``ICGD_URL``, else the loopback default."""
    chosen = url or os.environ.get("ICGD_URL") or DEFAULT_URL
    if not chosen.startswith(("http://", "https://")):
        raise ValueError(f"server URL {chosen!r} must start with http:// or https://")
    return chosen.rstrip("/")


def resolve_token(token: str | None) -> str | None:
    """The API token: the argument, else ``ICGD_TOKEN``, else none (an open loopback server)."""
    return token or os.environ.get("ICGD_TOKEN") or None


def _problem_of(response: httpx.Response) -> dict[str, Any]:
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and ("title" in body or "detail" in body or "type" in body):
        return body
    if isinstance(body, dict) and "detail" in body:
        return {"title": response.reason_phrase, "status": response.status_code, **body}
    text = response.text.strip()[:2000] if not response.is_stream_consumed else ""
    return {
        "type": "about:blank",
        "title": response.reason_phrase or "error",
        "status": response.status_code,
        "detail": text,
    }


def raise_for_problem(response: httpx.Response) -> None:
    """Raise the typed :class:`ApiError` for an error response (status ≥ 400)."""
    status = response.status_code
    if status < 400:
        return
    if not response.is_stream_consumed:
        response.read()
    problem = _problem_of(response)
    method, url = response.request.method, str(response.request.url)
    if status in (401, 403):
        cls: type[ApiError] = Unauthorized
    elif status in (404, 410):
        cls = NotFound
    elif status in (409, 412):
        cls = Conflict
    elif status in (400, 413, 415, 422):
        cls = ValidationFailed
    else:
        cls = ApiError
    raise cls(status, problem, method=method, url=url)


class Transport:
    """One keep-alive session to one server, with auth, retries and problem mapping."""

    def __init__(
        self,
        url: str,
        token: str | None,
        *,
        retry: RetryPolicy,
        timeout_s: float,
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.url = url
        self.token = token
        self.retry = retry
        self.sleep = sleep
        headers = {"User-Agent": "icgd-client"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self.auth_headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(
            base_url=url,
            headers=headers,
            timeout=httpx.Timeout(timeout_s, connect=min(timeout_s, 10.0)),
            transport=transport,
            follow_redirects=False,
        )

    def close(self) -> None:
        """Close the keep-alive connections."""
        self._http.close()

    def absolute(self, path_or_url: str) -> str:
        """An absolute URL for a server path (or an absolute URL unchanged)."""
        if path_or_url.startswith(("http://", "https://")):
            return path_or_url
        return self.url + "/" + path_or_url.lstrip("/")

    def request(
        self,
        method: str,
        path: str,
        *,
        ok: tuple[int, ...] = (),
        retry: bool | None = None,
        **kwargs: Any,
    ) -> httpx.Response:
        """Send a request, retrying as the policy allows; raise the typed error on ≥ 400
        unless the status is in ``ok``. ``retry`` overrides the idempotency rule."""
        method = method.upper()
        repeatable = method in _IDEMPOTENT if retry is None else retry
        url = self.absolute(path)
        last_error: BaseException | None = None
        for attempt in range(self.retry.attempts):
            if attempt:
                self.sleep(self.retry.delay_s(attempt - 1))
            try:
                response = self._http.request(method, url, **kwargs)
            except (httpx.ConnectError, httpx.ConnectTimeout) as exc:  # nothing was sent
                last_error = exc
                continue
            except (httpx.TransportError, httpx.StreamError) as exc:
                last_error = exc
                if repeatable:
                    continue
                raise ServerUnreachable(self.url, exc) from exc
            status = response.status_code
            retry_status = status in _RETRY_STATUS or (status == 500 and method in ("GET", "HEAD"))
            if retry_status and repeatable and attempt + 1 < self.retry.attempts:
                response.close()
                continue
            if status >= 400 and status not in ok:
                raise_for_problem(response)
            return response
        assert last_error is not None
        raise ServerUnreachable(self.url, last_error) from last_error

    @contextmanager
    def stream(self, method: str, path: str, **kwargs: Any) -> Iterator[httpx.Response]:
        """A streamed response (SSE, downloads); connection errors become ServerUnreachable
        after the retry policy; error statuses raise the typed error."""
        url = self.absolute(path)
        last_error: BaseException | None = None
        for attempt in range(self.retry.attempts):
            if attempt:
                self.sleep(self.retry.delay_s(attempt - 1))
            yielded = False
            try:
                with self._http.stream(method, url, **kwargs) as response:
                    if response.status_code in _RETRY_STATUS and attempt + 1 < self.retry.attempts:
                        continue
                    raise_for_problem(response)
                    yielded = True
                    yield response
                    return
            except httpx.ConnectError as exc:
                if yielded:
                    raise
                last_error = exc
        assert last_error is not None
        raise ServerUnreachable(self.url, last_error) from last_error
