"""Fixtures of the client tests: one real ``icgd serve`` on loopback and small datasets."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

from _client_testkit import client_options, simulated_h5  # noqa: E402
from _serve import ServeProcess, start_serve  # noqa: E402

from icgd.client import Client  # noqa: E402


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServeProcess]:
    """One server + worker for the whole session, on a fresh storage folder."""
    root = tmp_path_factory.mktemp("icgd-server")
    with start_serve(root / "storage", env={"ICGD_CACHE_DIR": str(root / "cache")}) as running:
        yield running


@pytest.fixture
def resume_file(tmp_path: Path) -> Path:
    """A private resume file per test (never the user's ~/.cache)."""
    return tmp_path / "cache" / "uploads.json"


@pytest.fixture
def client(server: ServeProcess, resume_file: Path) -> Iterator[Client]:
    """A client of the session's server."""
    with Client(server.url, options=client_options(resume_file)) as c:
        yield c


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    """A 10 × 10 scan on a 32-pixel detector, written once per session: (path, simulation)."""
    path = tmp_path_factory.mktemp("data") / "small.h5"
    sim = simulated_h5(path, (10, 10), seed=7)
    return path, sim


