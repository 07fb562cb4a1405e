"""From received bytes to a dataset a worker verifies: whole-file sha256, move into place,
light format probe (no value is read) → ``verifying``, or ``invalid`` with the reason.

The full value scan (every frame, for NaN/Inf and empty patterns) is a worker's job
(:mod:`worker.verify`): the dataset stays ``verifying`` until a worker has run it.
Everything here is blocking (disk, hashing, waiting for the probe) and runs in a worker
thread; the probe itself, which reads a file's headers, runs in a bounded child process
(:mod:`worker.probe_runner`), so the API process never does unbounded work on an upload.
"""

import hashlib
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from icgd_core.io.fileset import data_file, read_files
from service.settings import Settings
from worker.probe_runner import ProbeLimits, probe_limits, run_probe
from worker.store import Dataset, DatasetStatus, JobStore

__all__ = [
    "data_config_of",
    "finalize_dataset",
    "probe_dataset",
    "probe_limits_for",
    "sha256_file",
]

_HASH_BLOCK = 8 * 2**20
_log = logging.getLogger("icgd.service")


def sha256_file(path: Path, length: int | None = None) -> str:
    """Hex sha256 of the first ``length`` bytes of ``path`` (all of it when ``None``)."""
    digest = hashlib.sha256()
    remaining = length
    with open(path, "rb", buffering=0) as fh:
        while remaining is None or remaining > 0:
            want = _HASH_BLOCK if remaining is None else min(_HASH_BLOCK, remaining)
            block = fh.read(want)
            if not block:
                break
            digest.update(block)
            if remaining is not None:
                remaining -= len(block)
    return digest.hexdigest()


def _read_files(dataset: Dataset) -> list[Mapping[str, Any]]:
    return read_files(dataset.files) if dataset.files else []


def data_config_of(metadata: Mapping[str, Any]):
    """The ``DataConfig`` a dataset is probed with: ``metadata["data"]`` or the defaults."""
    from icgd_core.config import DataConfig

    return DataConfig.model_validate(metadata.get("data") or {})


def probe_limits_for(dataset: Dataset, settings: Settings | None = None) -> ProbeLimits:
    """The probe child's limits for ``dataset``: from ``settings`` when given,
    else the defaults; the CPU time scales with the stored size of the files the readers
    open (the data file and its header; companions are never read)."""
    size = sum(int(e.get("size") or 0) for e in _read_files(dataset))
    if settings is None:
        return probe_limits(size)
    return probe_limits(
        size,
        cpu_s=settings.probe_cpu_s,
        memory_bytes=settings.probe_memory_bytes,
        wall_s=settings.probe_wall_s,
    )


def probe_dataset(
    dataset: Dataset, limits: ProbeLimits | None = None, *, values: bool = False
) -> tuple[dict[str, Any] | None, str | None]:
    """Probe the dataset's data file (whatever its place in ``files``; its header is found
    beside it) and, with ``values``, scan every value, in a bounded child process
    (:mod:`worker.probe_runner`), which first checks that the readers open only the dataset's
    own files: ``(info, None)`` or ``(None, reason)``. Blocks."""
    if not dataset.files:
        return None, "the dataset has no files"
    entry = data_file(dataset.files)
    try:
        data = data_config_of(dataset.metadata)
    except ValueError as exc:
        return None, f"metadata.data: {exc}"
    if limits is None:
        limits = probe_limits_for(dataset)
    outcome = run_probe(
        entry["path"], entry["name"], data, values=values, limits=limits, files=dataset.files
    )
    if outcome.info is None:
        return None, outcome.reason
    out = dict(outcome.info)
    out["data"] = data.model_dump(mode="json")
    return out, None


def _move_into_place(part: Path, dest: Path) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    os.replace(part, dest)
    fd = os.open(dest.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def finalize_dataset(
    store: JobStore,
    dataset_id: str,
    digests: Mapping[str, str],
    settings: Settings | None = None,
) -> Dataset:
    """Verify every uploaded file of a ``probing`` dataset, move it into the dataset folder and
    probe the format (in a bounded child process, reading no value); returns the dataset as
    ``verifying`` (a worker scans the values next) or ``invalid`` with the reason.

    ``digests`` maps upload ids to sha256 digests already computed while the bytes streamed
    in; other files are hashed here. ``settings`` (the service's ``Settings``) sets the probe's
    limits (none: the defaults). Safe to repeat after a restart (moved files are kept).
    """
    dataset = store.get_dataset(dataset_id)
    if dataset is None:
        raise LookupError(f"dataset {dataset_id} vanished while it was being verified")
    uploads = {u.file_name: u for u in store.list_uploads(dataset_id)}
    for entry in dataset.files:
        upload = uploads.get(entry["name"])
        if upload is None:  # a registered server-side file: nothing to verify or move
            continue
        dest, part = Path(entry["path"]), Path(upload.path)
        if part.exists():
            digest = digests.get(upload.id) or sha256_file(part, upload.length)
            declared = entry.get("sha256")
            if declared and digest != declared:
                part.unlink(missing_ok=True)
                reason = (
                    f"file {entry['name']!r}: the sha256 of the {upload.length} bytes received is "
                    f"{digest}, but {declared} was declared; the file changed or was corrupted "
                    "on the way: create the dataset again and upload it again"
                )
                return store.update_dataset(dataset_id, DatasetStatus.INVALID, reason=reason)
            _move_into_place(part, dest)
        elif not dest.exists():
            reason = f"file {entry['name']!r}: the received bytes are gone from the server"
            return store.update_dataset(dataset_id, DatasetStatus.INVALID, reason=reason)
    info, refusal = probe_dataset(dataset, probe_limits_for(dataset, settings))
    if refusal is not None:
        _log.info("dataset %s is invalid: %s", dataset_id, refusal)
        return store.update_dataset(dataset_id, DatasetStatus.INVALID, reason=refusal)
    return store.update_dataset(dataset_id, DatasetStatus.VERIFYING, info=info)
