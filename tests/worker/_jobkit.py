"""Helpers of the worker tests: a tiny real dataset, job configs, a supervisor in a thread."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from worker.store import JobStore
from worker.supervisor import Supervisor, WorkerSettings

# Conventional GD: positions move in stages 2-3 and every stage of the schedule runs. (On this
# 8x8 scan, hundreds of iCGD iterations push positions off the object grid, which the core
# refuses; the worker then records a system_error. These tests are about the worker.)
WORKER_MODE = "gd"

FAST = WorkerSettings(
    lease_s=2.0,
    heartbeat_s=0.1,
    poll_s=0.05,
    reclaim_every_s=0.2,
    checkpoint_every=10,
    cancel_grace_s=5.0,
    kill_grace_s=2.0,
    shutdown_grace_s=20.0,
)


@dataclass(frozen=True)
class TinyData:
    """A simulated dataset file and the experiment section that describes it."""

    path: Path
    experiment: dict[str, Any]

    def config(self, total: int, mode: str = WORKER_MODE) -> dict[str, Any]:
        """A config running `total` iterations split over the four stages."""
        a, b = 2, max(3, total // 2)
        c = max(b + 1, (3 * total) // 4)
        return {
            "experiment": dict(self.experiment),
            "engine": {"workers": 1},
            "schedule": {"A": a, "B": b, "C": c, "final": total - c},
            "mode": mode,
        }


def make_tiny_data(path: Path) -> TinyData:
    import numpy as np

    from icgd_core.io import write_simulation_h5
    from icgd_core.simulate import ErrorCase, SimulationParams, simulate

    sim = simulate(
        ErrorCase.COMPRESS,
        SimulationParams(scan_shape=(8, 8), detector_px=32),
        np.random.default_rng(0),
    )
    write_simulation_h5(sim, path)
    return TinyData(path, sim.to_config().model_dump(mode="json")["experiment"])


def add_ready_dataset(store: JobStore, path: Path, owner: str = "alice") -> str:
    """A dataset record pointing at `path`, as the service leaves it after a verified upload."""
    files = [{"name": path.name, "size": path.stat().st_size, "sha256": None, "path": str(path)}]
    dataset = store.create_dataset(owner, path.stem, files)
    store.update_dataset(dataset.id, "ready", info={"format": "hdf5"})
    return dataset.id


def wait_for(what: str, predicate: Callable[[], Any], timeout_s: float = 60.0) -> Any:
    """Poll `predicate` every 20 ms until it returns something truthy; fail after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


@contextlib.contextmanager
def running_supervisor(
    url: str, storage: Path, slots: int = 1, settings: WorkerSettings = FAST
) -> Iterator[Supervisor]:
    """A real supervisor serving in a background thread; stopped (and joined) on exit."""
    supervisor = Supervisor(url, storage, slots, settings)
    thread = threading.Thread(target=supervisor.run, name="supervisor")
    thread.start()
    try:
        yield supervisor
    finally:
        supervisor.stop()
        thread.join(120)
        assert not thread.is_alive(), "the supervisor did not stop"


def reference_run(data: TinyData, config: dict[str, Any]):
    """The same job run uninterrupted, in this process."""
    from icgd_core.config import ReconstructionConfig
    from icgd_core.io import load_dataset
    from icgd_core.workflow import reconstruct

    cfg = ReconstructionConfig.model_validate(config)
    return reconstruct(load_dataset(data.path, cfg.data, cfg.experiment), cfg)


def child_pids(parent: int) -> list[int]:
    """Processes whose parent is `parent` (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == parent:
                found.append(int(stat.parent.name))
    return found
