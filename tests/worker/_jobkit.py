"""Helpers of the worker tests: a tiny real dataset, job configs, a supervisor in a thread or
in its own process, a clock the test moves by hand."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from worker._protocol import SYSTEM_CLOCK, Clock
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
    # Generous: a job child writes its partial results before it stops, which on a loaded machine
    # can take many seconds; tests of the grace itself set their own.
    cancel_grace_s=60.0,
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

    from icgd_core.simulate import ErrorCase, SimulationParams, simulate
    from icgd_core.simulate.writer import write_simulation_h5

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


def wait_for(what: str, predicate: Callable[[], Any], timeout_s: float = 300.0) -> Any:
    """Poll `predicate` every 20 ms until it returns something truthy; fail after `timeout_s`
    (a hang guard only: generous, since CI may share its cores with other work)."""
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
    url: str,
    storage: Path,
    slots: int = 1,
    settings: WorkerSettings = FAST,
    *,
    clock: Clock = SYSTEM_CLOCK,
    python: str = sys.executable,
) -> Iterator[Supervisor]:
    """A real supervisor serving in a background thread; stopped (and joined) on exit."""
    supervisor = Supervisor(url, storage, slots, settings, clock=clock, python=python)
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


_SUPERVISOR_MAIN = """
import dataclasses, json, logging, sys
from worker.supervisor import WorkerSettings, serve
logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
args = json.loads(sys.argv[1])
sys.exit(serve(args["url"], args["storage"], args["slots"], WorkerSettings(**args["settings"])))
"""


def supervisor_process(
    url: str, storage: Path, settings: WorkerSettings = FAST, slots: int = 1
) -> subprocess.Popen[bytes]:
    """A supervisor in a process of its own (one that `kill -9` can take down), with any
    `settings`; SIGTERM stops it cleanly. Its log is appended to `storage/../supervisor.log`."""
    storage.mkdir(parents=True, exist_ok=True)
    args = {
        "url": url,
        "storage": str(storage),
        "slots": slots,
        "settings": dataclasses.asdict(settings),
    }
    with open(storage.parent / "supervisor.log", "ab") as log:
        return subprocess.Popen(
            [sys.executable, "-c", _SUPERVISOR_MAIN, json.dumps(args)],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
        )


def job_children(parent: int) -> list[int]:
    """Live (not zombie) `worker.child` processes whose parent is `parent`."""
    found = []
    for pid in child_pids(parent):
        with contextlib.suppress(OSError):
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
            if state != "Z" and b"worker.child" in Path(f"/proc/{pid}/cmdline").read_bytes():
                found.append(pid)
    return found


class ManualClock:
    """A `Clock` that moves only when the test says so; `wait` and `sleep` block until then.

    The code under test runs in another thread; `step(dt)` moves the clock on and returns once
    that code is waiting again (one turn of its loop done), so what it did at each instant can
    be checked without any real-time condition. (Real time only bounds a hang.)
    """

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._cond = threading.Condition()
        self._waits = 0

    def monotonic(self) -> float:
        with self._cond:
            return self._now

    def sleep(self, seconds: float) -> None:
        self.wait(threading.Event(), seconds)

    def wait(self, event: threading.Event, seconds: float) -> bool:
        with self._cond:
            self._waits += 1
            self._cond.notify_all()
            until = self._now + seconds
            while self._now < until and not event.is_set():
                self._cond.wait(0.01)  # Event.set() does not notify this condition: look again
            return event.is_set()

    @property
    def waits(self) -> int:
        """How many times the code under test has started to wait or sleep."""
        with self._cond:
            return self._waits

    def settle(self, waits: int = 1, hang_guard_s: float = 60.0) -> None:
        """Block until the code under test has started `waits` waits in all."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._waits >= waits, hang_guard_s):
                raise AssertionError(f"the code under test never waited {waits} times")

    def advance(self, seconds: float) -> None:
        """Move the clock on without waiting for the code under test."""
        with self._cond:
            self._now += seconds
            self._cond.notify_all()

    def step(self, seconds: float, hang_guard_s: float = 60.0) -> float:
        """Move the clock on, then block until the code under test waits again; the new time."""
        with self._cond:
            before = self._waits
            self._now += seconds
            self._cond.notify_all()
            if not self._cond.wait_for(lambda: self._waits > before, hang_guard_s):
                raise AssertionError(f"nothing waited again after the clock moved to {self._now}")
            return self._now
