"""Test kit of the client tests: client options, small simulated datasets and configs.

The server they talk to is a real ``icgd serve`` from ``_serve.start_serve``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from icgd.client import ClientOptions, RetryPolicy, UploadOptions

__all__ = [
    "SMALL",
    "client_options",
    "job_config",
    "sha256_of",
    "simulated_h5",
]

# A small, well-sampled geometry: 32-pixel detector, bright-field disc radius ≈ 7.9 px.
SMALL = {"detector_px": 32, "detector_pixel_mrad": 3.8, "scan_step_A": 0.4}


def client_options(resume_file: Path, **upload: Any) -> ClientOptions:
    """Options for tests: quick retries, a private resume file."""
    return ClientOptions(
        timeout_s=30.0,
        retry=RetryPolicy(attempts=4, base_s=0.05, max_s=0.5),
        upload=UploadOptions(**upload) if upload else UploadOptions(),
        resume_file=resume_file,
    )


def simulated_h5(path: Path, scan_shape: tuple[int, int], seed: int, case: str = "none") -> Any:
    """Write a simulated MoS2-like dataset (icgd_core.simulate) to ``path``; the Simulation."""
    from icgd_core.simulate import ErrorCase, SimulationParams, simulate
    from icgd_core.simulate.writer import write_simulation_h5

    params = SimulationParams(scan_shape=scan_shape, **SMALL)
    sim = simulate(ErrorCase(case), params, np.random.default_rng(seed))
    write_simulation_h5(sim, path)
    return sim


def job_config(sim: Any, *, mode: str = "icgd", schedule: dict[str, int] | None = None) -> dict:
    """A complete config for ``sim`` with a short schedule, as JSON-ready dict."""
    config = sim.to_config().model_dump(mode="json")
    config["schedule"] = schedule or {"A": 2, "B": 6, "C": 8, "final": 2}
    config["mode"] = mode
    config["line"] = {**config["line"], "pieces_every": 2}
    config["engine"] = {**config["engine"], "workers": 1}
    return config


def sha256_of(path: Path) -> str:
    """Hex sha256 of a file."""
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        while block := fh.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()
