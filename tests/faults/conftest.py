"""Fixtures of the fault tests: the worker tests' helpers (`_jobkit`) and a tiny dataset."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

_WORKER_TESTS = str(Path(__file__).resolve().parents[1] / "worker")
if _WORKER_TESTS not in sys.path:
    sys.path.insert(0, _WORKER_TESTS)

from _jobkit import TinyData, make_tiny_data  # noqa: E402


@pytest.fixture(scope="session")
def fault_data(tmp_path_factory: pytest.TempPathFactory) -> TinyData:
    """An 8×8-scan, 32-px simulated dataset, as HDF5 on disk (seconds per job)."""
    return make_tiny_data(tmp_path_factory.mktemp("fault-data") / "tiny.h5")
