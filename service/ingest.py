"""From received bytes to a usable dataset: whole-file sha256, move into place, format probe.

Everything here is blocking (disk, hashing, the probe) and runs in a worker thread; the
service never reads more of a dataset than the probe needs and never reconstructs.
"""

import dataclasses
import enum
import hashlib
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from worker.store import Dataset, DatasetStatus, JobStore

__all__ = ["data_config_of", "finalize_dataset", "probe_dataset", "sha256_file"]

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


def data_config_of(metadata: Mapping[str, Any]):
    """The ``DataConfig`` a dataset is probed with: ``metadata["data"]`` or the defaults."""
    from icgd_core.config import DataConfig

    return DataConfig.model_validate(metadata.get("data") or {})


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if hasattr(value, "model_dump"):
        return value.model_dump(mode="json")
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item") and callable(value.item):  # numpy scalar
        return value.item()
    if value is None or isinstance(value, str | int | float | bool):
        return value
    return str(value)


def probe_dataset(dataset: Dataset) -> tuple[dict[str, Any] | None, str | None]:
    """Probe the dataset's first file and scan its values: ``(info, None)`` or
    ``(None, reason)``."""
    from icgd_core.io import DatasetError, check_values, probe_file

    if not dataset.files:
        return None, "the dataset has no files"
    path = dataset.files[0]["path"]
    try:
        data = data_config_of(dataset.metadata)
        info = probe_file(path, data)
        check_values(path, data)
    except DatasetError as exc:  # name the file as the user knows it, not the server path
        return None, str(exc).replace(str(path), dataset.files[0]["name"])
    except (OSError, ValueError) as exc:
        return None, f"{dataset.files[0]['name']}: cannot be read ({type(exc).__name__}: {exc})"
    out = _jsonable(info)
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


def finalize_dataset(store: JobStore, dataset_id: str, digests: Mapping[str, str]) -> Dataset:
    """Verify every uploaded file of a ``probing`` dataset, move it into the dataset folder and
    probe the format; returns the dataset as ``ready`` or ``invalid`` with the reason.

    ``digests`` maps upload ids to sha256 digests already computed while the bytes streamed
    in; other files are hashed here. Safe to repeat after a restart (moved files are kept).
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
    info, reason = probe_dataset(dataset)
    if reason is not None:
        _log.info("dataset %s is invalid: %s", dataset_id, reason)
        return store.update_dataset(dataset_id, DatasetStatus.INVALID, reason=reason)
    return store.update_dataset(dataset_id, DatasetStatus.READY, info=info)
