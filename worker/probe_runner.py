"""The dataset probe, bounded: format probe and value scan of user data in a child process.

Neither the API process nor the worker supervisor reads user data beyond a file's signature
(DESIGN.md §8): the probe (``icgd_core.io.probe_file``) and the value scan (``check_values``,
which reads every frame) run in ``python -m worker.probe_runner``, a child whose CPU time
(``RLIMIT_CPU``) and address space (``RLIMIT_AS``) are limited by the child itself before it
imports the readers, and which the parent kills after a wall-clock timeout. The request goes
in as one JSON object on stdin, the answer comes back as one JSON object on stdout. A child
stopped by a limit is an answer too: the dataset is ``invalid`` with a reason that says which
limit and what to do.

One home for both users: the service runs the light probe (``values=False``) when an upload
is complete and when a job reads a dataset another way; a worker runs the value scan
(``values=True``, :mod:`worker.verify`). This module imports only the standard library and
``worker.store.layout`` (the core is imported in the child only), so the service may use it.

:func:`run_probe` blocks (it waits for the child): call it off the event loop.
"""

import json
import logging
import math
import os
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from worker.store.layout import path_names, scrub_paths

__all__ = [
    "DEFAULT_PROBE_MEMORY_BYTES",
    "ProbeLimits",
    "ProbeOutcome",
    "main",
    "probe_limits",
    "run_probe",
]

_log = logging.getLogger("icgd.probe")

_GIB = 2**30
DEFAULT_PROBE_MEMORY_BYTES = 2 * _GIB
"""Address space a probe child may use (``Settings.probe_memory_bytes``'s default)."""
_CPU_BASE_S = 30.0
_CPU_PER_GIB_S = 20.0
_CPU_MAX_S = 3600.0
_WALL_FACTOR = 2.0  # reading may wait on the disk: the wall clock gets twice the CPU time
_WALL_EXTRA_S = 60.0
_HARD_CPU_EXTRA_S = 5  # SIGXCPU at the soft limit, SIGKILL this much later
_STDERR_TAIL = 4000
_WATCH_S = 1.0  # by default, how often a watched child's ``watch`` is asked whether to go on
# Keep the child's address space small and predictable: one BLAS thread, few malloc arenas.
_CHILD_ENV = {
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "MALLOC_ARENA_MAX": "2",
    "PYTHONDONTWRITEBYTECODE": "1",
}


@dataclass(frozen=True)
class ProbeLimits:
    """What one probe child may use: CPU seconds, bytes of address space, wall seconds."""

    cpu_s: float
    memory_bytes: int
    wall_s: float


@dataclass(frozen=True)
class ProbeOutcome:
    """``info`` (the probe's ``DatasetInfo`` as JSON) or a user-facing ``reason``; neither,
    with ``stopped``, when the caller's ``watch`` stopped the child (no verdict)."""

    info: dict[str, Any] | None
    reason: str | None
    stopped: bool = False


def probe_limits(
    size_bytes: int,
    *,
    cpu_s: float | None = None,
    memory_bytes: int | None = None,
    wall_s: float | None = None,
) -> ProbeLimits:
    """Limits for probing ``size_bytes`` of stored file: ``cpu_s`` or 30 s + 20 s per GiB
    (at most an hour), ``memory_bytes`` or 2 GiB, ``wall_s`` or twice the CPU time + 60 s."""
    if cpu_s is None:
        cpu_s = min(_CPU_MAX_S, _CPU_BASE_S + _CPU_PER_GIB_S * max(0, size_bytes) / _GIB)
    if memory_bytes is None:
        memory_bytes = DEFAULT_PROBE_MEMORY_BYTES
    if wall_s is None:
        wall_s = _WALL_FACTOR * cpu_s + _WALL_EXTRA_S
    return ProbeLimits(cpu_s=float(cpu_s), memory_bytes=int(memory_bytes), wall_s=float(wall_s))


def _seconds(s: float) -> str:
    return f"{s:.3g} s"


def _limit_reason(name: str, what: str) -> str:
    return (
        f"{name}: {what}; the file costs far more to read than its size suggests (a sparse or "
        "extremely compressed dataset, or huge chunks?): save it again with ordinary chunks "
        "and compression and upload it again, or ask the administrator to raise the probe "
        "limits"
    )


def _memory_reason(name: str, limits: ProbeLimits) -> str:
    gib = f"{limits.memory_bytes / _GIB:.3g} GiB"
    return _limit_reason(name, f"reading the file needed more than {gib} of memory")


def _reason_for_exit(code: int, name: str, limits: ProbeLimits, stderr: str) -> str:
    cpu = _seconds(math.ceil(limits.cpu_s))
    if code == -signal.SIGKILL:  # the hard CPU limit, or the kernel out of memory
        gib = f"{limits.memory_bytes / _GIB:.3g} GiB"
        return _limit_reason(
            name, f"reading the file took more than {cpu} of CPU or {gib} of memory"
        )
    if code == -signal.SIGXCPU:
        return _limit_reason(name, f"reading the file took more than {cpu} of CPU")
    if "MemoryError" in stderr or code in (-signal.SIGSEGV, -signal.SIGABRT, -signal.SIGBUS):
        return _memory_reason(name, limits)
    return (
        f"{name}: the file cannot be read (the reader stopped); check its format and upload it "
        "again"
    )


def _child_command() -> list[str]:
    return [sys.executable, "-m", "worker.probe_runner"]


def _child_env() -> dict[str, str]:
    """The server's environment without its own settings (a database URL may hold a
    password), with the child's thread and allocator limits."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ICGD_")}
    env.update(_CHILD_ENV)
    root = str(Path(__file__).resolve().parents[1])  # where the ``worker`` package lives
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    return env


def run_probe(
    path: str | Path,
    name: str,
    data: Any,
    *,
    values: bool,
    limits: ProbeLimits,
    files: Sequence[Mapping[str, Any]] | None = None,
    watch: Callable[[], bool] | None = None,
    watch_every_s: float = _WATCH_S,
) -> ProbeOutcome:
    """Probe ``path`` as ``data`` (a ``DataConfig``, or its JSON) says and, with ``values``,
    scan every value, in a bounded child; messages name the file ``name`` (as the user knows
    it), never the server path. ``files`` (the dataset record's entries ``{name, path,
    role}``, ``path`` among them) are checked first in the child
    (``icgd_core.io.fileset.check_fileset``: the reader opens no file but the dataset's data
    file and its header), and their paths are replaced by their names in messages too.
    ``watch``, when given, is called every ``watch_every_s`` seconds while the child runs (to
    renew a lease, to notice a stop): False kills the child, and the outcome is ``stopped``.
    Blocks until the child ends or is killed."""
    request: dict[str, Any] = {
        "path": str(path),
        "data": dict(data) if isinstance(data, Mapping) else data.model_dump(mode="json"),
        "values": bool(values),
        "cpu_s": limits.cpu_s,
        "memory_bytes": limits.memory_bytes,
    }
    if files:
        request["files"] = [
            {"name": str(e["name"]), "path": str(e["path"]), "role": e.get("role")}
            for e in files
            if e.get("path")
        ]
    names = path_names([{"path": str(path), "name": name}, *request.get("files", ())])
    ended = _run_child(json.dumps(request).encode(), limits.wall_s, watch, watch_every_s)
    if ended is None:
        _log.warning("probe of %s: killed after %.0f s of wall-clock time", path, limits.wall_s)
        what = f"reading the file took more than {_seconds(limits.wall_s)}"
        return ProbeOutcome(None, _limit_reason(name, what))
    if isinstance(ended, _Stopped):
        _log.info("probe of %s: stopped by its caller", path)
        return ProbeOutcome(None, None, stopped=True)
    returncode, stdout, stderr_bytes = ended
    stderr = stderr_bytes.decode(errors="replace")[-_STDERR_TAIL:]
    answer = _answer(stdout)
    if returncode != 0 or answer is None:
        _log.warning("probe of %s: child exited with %s: %s", path, returncode, stderr)
        return ProbeOutcome(None, _reason_for_exit(returncode, name, limits, stderr))
    if answer.get("info") is not None:
        return ProbeOutcome(answer["info"], None)
    if answer.get("memory"):
        return ProbeOutcome(None, _memory_reason(name, limits))
    message = str(answer.get("reason") or "the file cannot be read")
    return ProbeOutcome(None, scrub_paths(message, names))


class _Stopped:
    """The caller's ``watch`` stopped the child."""


def _run_child(
    request: bytes, wall_s: float, watch: Callable[[], bool] | None, watch_every_s: float
) -> tuple[int, bytes, bytes] | _Stopped | None:
    """Run the child on ``request``: ``(returncode, stdout, stderr)``, ``_Stopped`` when
    ``watch`` said to stop, None when it ran past ``wall_s`` (killed and reaped either way)."""
    process = subprocess.Popen(
        _child_command(),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=_child_env(),
    )
    deadline = time.monotonic() + wall_s
    pending: bytes | None = request
    try:
        while True:
            left = deadline - time.monotonic()
            step = left if watch is None else min(watch_every_s, left)
            try:
                stdout, stderr = process.communicate(pending, timeout=max(0.0, step))
            except subprocess.TimeoutExpired:
                pending = None  # communicate() keeps what it has not written yet
                if time.monotonic() >= deadline:
                    return None
                if watch is not None and not watch():
                    return _Stopped()
                continue
            return int(process.returncode), stdout, stderr
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()


def _answer(stdout: bytes) -> dict[str, Any] | None:
    lines = stdout.decode(errors="replace").strip().splitlines()
    try:
        answer = json.loads(lines[-1]) if lines else None
    except json.JSONDecodeError:
        return None
    return answer if isinstance(answer, dict) else None


# -- the child -------------------------------------------------------------------------------


def _limit_self(cpu_s: float, memory_bytes: int) -> None:
    soft = max(1, math.ceil(cpu_s))
    resource.setrlimit(resource.RLIMIT_CPU, (soft, soft + _HARD_CPU_EXTRA_S))
    resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, memory_bytes))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalar
        return value.item()
    if value is None or isinstance(value, str | int | float | bool):
        return value
    return str(value)


def _probe(request: dict[str, Any]) -> dict[str, Any]:
    from icgd_core.config import DataConfig
    from icgd_core.io import DatasetError, check_fileset, check_values, probe_file

    path = request["path"]
    try:
        data = DataConfig.model_validate(request["data"])
        if request.get("files"):
            check_fileset(request["files"], data)
        info = probe_file(path, data)
        if request.get("values"):
            check_values(path, data)
    except DatasetError as exc:
        if isinstance(exc.__cause__, MemoryError):  # a reader wrapped the address-space limit
            return {"memory": True}
        return {"reason": str(exc)}
    except MemoryError:
        return {"memory": True}
    except Exception as exc:  # a reader's bug or a file no reader expected: the user's file
        print(f"probe: {type(exc).__name__}: {exc}", file=sys.stderr)
        return {"reason": f"{path}: the file cannot be read; check its format (and data.*)"}
    return {"info": _jsonable(info.as_dict())}


def main() -> int:
    """The child: limit itself, read the request on stdin, answer on stdout."""
    request = json.loads(sys.stdin.buffer.read())
    _limit_self(float(request["cpu_s"]), int(request["memory_bytes"]))
    answer = _probe(request)
    sys.stdout.write(json.dumps(answer) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
