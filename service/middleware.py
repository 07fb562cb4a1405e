"""ASGI middleware of the app: a request id for every request, a size bound on JSON bodies.

:class:`RequestIdMiddleware` takes the client's ``X-Request-ID`` when it is a short safe
token (letters, digits, ``._-``, at most 64 characters) and makes one otherwise; it binds it
for the problem documents and log records of the request and sends it back as
``X-Request-ID``. :class:`BodyLimitMiddleware` answers 413 to a request body larger than
``max_bytes`` before anything reads it, except on the routes under ``exempt`` (tus bodies).
"""

import re
import secrets
from collections.abc import Sequence

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.problems import (
    REQUEST_ID_HEADER,
    bind_request_id,
    problem_response,
    release_request_id,
)

__all__ = ["BodyLimitMiddleware", "RequestIdMiddleware"]

_SAFE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
_DIGITS = re.compile(r"[0-9]{1,19}")
_HEADER = REQUEST_ID_HEADER.lower().encode("latin-1")


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key.lower() == name:
            return value.decode("latin-1")
    return None


class RequestIdMiddleware:
    """Give every HTTP request an id (the client's ``X-Request-ID`` when it is safe)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        offered = _header(scope, _HEADER)
        if offered is not None and _SAFE_ID.fullmatch(offered.strip()):
            request_id = offered.strip()
        else:
            request_id = secrets.token_hex(16)
        raw_id = request_id.encode("latin-1")

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", ()))
                if not any(key.lower() == _HEADER for key, _ in headers):
                    headers.append((_HEADER, raw_id))
                message = {**message, "headers": headers}
            await send(message)

        token = bind_request_id(scope, request_id)
        try:
            await self.app(scope, receive, send_with_id)
        finally:
            release_request_id(token)


class BodyLimitMiddleware:
    """413 for request bodies over ``max_bytes``, except on paths starting with ``exempt``."""

    def __init__(self, app: ASGIApp, *, max_bytes: int, exempt: Sequence[str] = ()) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)
        self.exempt = tuple(exempt)

    def _exempt(self, scope: Scope) -> bool:
        path = scope.get("path", "")
        root = scope.get("root_path", "")
        if root and path.startswith(root):
            path = path[len(root) :]
        return any(path == p or path.startswith(p + "/") for p in self.exempt)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or self._exempt(scope):
            await self.app(scope, receive, send)
            return
        declared = _header(scope, b"content-length")
        if declared is not None:
            text = declared.strip()
            if _DIGITS.fullmatch(text) and int(text) > self.max_bytes:
                await self._refuse(scope, receive, send)
                return
            await self.app(scope, receive, send)  # the server holds the body to its length
            return
        if _header(scope, b"transfer-encoding") is None:
            await self.app(scope, receive, send)  # no body
            return
        messages: list[Message] = []
        size = 0
        while True:  # a chunked body: gather it (at most max_bytes), then replay it
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break
            size += len(message.get("body", b""))
            if size > self.max_bytes:
                await self._refuse(scope, receive, send)
                return
            if not message.get("more_body", False):
                break
        await self.app(scope, _replay(messages, receive), send)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = problem_response(
            413,
            f"the request body is larger than {self.max_bytes} bytes, the most this endpoint "
            "accepts; send less (files go to the tus upload URLs, which take any size)",
            slug="body-too-large",
            headers={"Connection": "close"},
        )
        await response(scope, receive, send)


def _replay(messages: list[Message], receive: Receive) -> Receive:
    pending = list(messages)

    async def replay() -> Message:
        if pending:
            return pending.pop(0)
        return await receive()

    return replay
