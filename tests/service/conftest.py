"""Fixtures of the service tests: real uvicorn servers on loopback (open and with tokens)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

from _service_testkit import LiveServer, live_server  # noqa: E402


@pytest.fixture
def live(tmp_path: Path) -> Iterator[LiveServer]:
    """A server in open mode (loopback, no tokens)."""
    with live_server(tmp_path / "storage") as server:
        yield server


@pytest.fixture
def tokens() -> dict[str, str]:
    """Filled by ``authed`` with a token for alice and one for bob."""
    return {"alice": "", "bob": ""}


@pytest.fixture
def authed(tmp_path: Path, tokens: dict[str, str]) -> Iterator[LiveServer]:
    """A server with two users' tokens in its store (so it is not open)."""
    with live_server(tmp_path / "storage", tokens=tokens) as server:
        yield server
