"""The storage directory's layout: the one place where a storage path is built.

The service and the worker both import it (standard library only, like the rest of
`worker.store`); nothing else joins a storage path by hand (``tests/test_storage_layout.py``
checks the source). Under the root (``ICGD_STORAGE_DIR``):

- ``uploads/<key>.part``: the bytes of a tus upload in progress; ``<key>`` is random
  (:func:`new_key`), the upload record holds the path;
- ``datasets/<key>/<file name>``: an uploaded dataset's files; ``<key>`` is random, chosen when
  the record is created (its files' paths are fixed before its id exists), so it is *not* the
  dataset id: the record's ``files[i].path`` is the link;
- ``jobs/<job id>/``: ``checkpoint/``, ``results.zarr/`` (atomic), ``previews/<name>.{png,svg,
  thumb.png}`` for each of `PREVIEW_NAMES`, ``report.html`` and ``logs/attempt-<n>.log``.

Also here: the checks that keep user-given names inside it (`check_file_name`, `safe_join`)
and the scrubbing that shows a user the names of their files instead of server paths
(`path_names`, `scrub_paths`).
"""

from __future__ import annotations

import re
import secrets
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "PREVIEW_NAMES",
    "PREVIEW_SUFFIXES",
    "Layout",
    "check_file_name",
    "new_key",
    "path_names",
    "safe_join",
    "scrub_paths",
]

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+=@-]{0,254}$")
_KEY_BYTES = 16
_UPLOADS, _DATASETS, _JOBS = "uploads", "datasets", "jobs"
_PART_SUFFIX = ".part"
_CHECKPOINT, _RESULTS, _PREVIEWS, _REPORT, _LOGS = (
    "checkpoint",
    "results.zarr",
    "previews",
    "report.html",
    "logs",
)
_READINESS_PREFIX = ".readyz-"

PREVIEW_NAMES = ("phase", "amplitude", "probe", "positions", "error")
"""The previews the worker writes (``jobs/<id>/previews/<name>.png``) and the service serves."""

PREVIEW_SUFFIXES = (".png", ".svg", ".thumb.png")
"""The files of one preview: full-size PNG (served), SVG and a small PNG thumbnail."""


def new_key() -> str:
    """A fresh random name (32 hex digits) for an upload's part file or a dataset's folder."""
    return secrets.token_hex(_KEY_BYTES)


def check_file_name(name: str) -> str | None:
    """Why ``name`` is not a safe file name (``None`` when it is).

    Allowed: letters, digits and ``._+=@-``, starting with a letter or digit, up to 255
    characters; no separators, no ``..``, nothing hidden.
    """
    if not isinstance(name, str) or not name:
        return "a file name must be a non-empty string"
    if "/" in name or "\\" in name:
        return f"{name!r} contains a path separator; give the bare file name"
    if ".." in name:
        return f"{name!r} contains '..'; give the bare file name"
    if not _NAME.match(name):
        return (
            f"{name!r} is not a safe file name: use letters, digits and ._+=@- only, "
            "starting with a letter or digit, at most 255 characters"
        )
    return None


def safe_join(root: Path, key: str) -> Path | None:
    """``root / key`` if ``key`` is a relative path of plain segments that stays inside
    ``root`` (symlinks resolved); ``None`` otherwise."""
    if not key or key.startswith("/") or "\\" in key or "\x00" in key:
        return None
    parts = key.split("/")
    if any(p in ("", ".", "..") for p in parts):
        return None
    base = root.resolve()
    target = (base / key).resolve()
    if target != base and base not in target.parents:
        return None
    return target


def path_names(entries: Iterable[Mapping[str, Any]]) -> dict[str, str]:
    """Server path → the user's file name, for dataset file entries ``{name, path}`` (an entry
    without a name shows the path's last segment; one without a path is skipped)."""
    return {
        str(e["path"]): str(e.get("name") or Path(str(e["path"])).name)
        for e in entries
        if e.get("path")
    }


def scrub_paths(value: Any, names: Mapping[str, str]) -> Any:
    """``value`` (a string, or dicts and lists of them) with every server path of ``names``
    replaced by its file name, longest path first (so a path's prefix never wins); what a user
    sees never carries a server path. Other values are returned as they are."""
    if isinstance(value, str):
        for path in sorted(names, key=len, reverse=True):
            value = value.replace(path, names[path])
        return value
    if isinstance(value, dict):
        return {k: scrub_paths(v, names) for k, v in value.items()}
    if isinstance(value, list):
        return [scrub_paths(v, names) for v in value]
    return value


@dataclass(frozen=True)
class Layout:
    """Paths inside one storage directory ``root`` (none of them is created but by `create`)."""

    root: Path

    @property
    def uploads(self) -> Path:
        """The folder of the tus part files."""
        return self.root / _UPLOADS

    @property
    def datasets(self) -> Path:
        """The folder of the uploaded datasets' folders."""
        return self.root / _DATASETS

    @property
    def jobs(self) -> Path:
        """The folder of the jobs' folders."""
        return self.root / _JOBS

    def create(self) -> None:
        """Make the top-level folders (idempotent)."""
        for folder in (self.uploads, self.datasets, self.jobs):
            folder.mkdir(parents=True, exist_ok=True)

    def readiness_probe_file(self) -> Path:
        """A fresh hidden file name at the root, for checking that the root is writable."""
        return self.root / f"{_READINESS_PREFIX}{new_key()[:8]}"

    # -- uploads and datasets -----------------------------------------------------------------
    def part_file(self, key: str) -> Path:
        """The bytes of the upload whose part file is named ``key``."""
        return self.uploads / f"{key}{_PART_SUFFIX}"

    def new_part_file(self) -> Path:
        """A part file name no upload has (random)."""
        return self.part_file(new_key())

    def dataset_dir(self, key: str) -> Path:
        """The folder of one uploaded dataset (``key``: random, from `new_key`)."""
        return self.datasets / key

    def dataset_file(self, key: str, name: str) -> Path:
        """The file ``name`` (a checked bare name) of the dataset folder ``key``."""
        return self.dataset_dir(key) / name

    # -- jobs ---------------------------------------------------------------------------------
    def job_dir(self, job_id: str) -> Path:
        """Everything one job writes."""
        return self.jobs / job_id

    def checkpoint_dir(self, job_id: str) -> Path:
        """The job's last checkpoint (resumed by a later attempt)."""
        return self.job_dir(job_id) / _CHECKPOINT

    def results_dir(self, job_id: str) -> Path:
        """The job's results zarr store (moved into place atomically)."""
        return self.job_dir(job_id) / _RESULTS

    def previews_dir(self, job_id: str) -> Path:
        """The folder of the job's previews."""
        return self.job_dir(job_id) / _PREVIEWS

    def preview_file(self, job_id: str, name: str, suffix: str = ".png") -> Path:
        """One file of a preview: ``name`` of `PREVIEW_NAMES`, ``suffix`` of
        `PREVIEW_SUFFIXES` (ValueError otherwise: the names are not user input to join)."""
        if name not in PREVIEW_NAMES or suffix not in PREVIEW_SUFFIXES:
            raise ValueError(
                f"no preview {name!r}{suffix!r}: names {PREVIEW_NAMES}, suffixes {PREVIEW_SUFFIXES}"
            )
        return self.previews_dir(job_id) / f"{name}{suffix}"

    def report_file(self, job_id: str) -> Path:
        """The job's self-contained HTML report."""
        return self.job_dir(job_id) / _REPORT

    def logs_dir(self, job_id: str) -> Path:
        """The folder of the job's child-process logs."""
        return self.job_dir(job_id) / _LOGS

    def log_file(self, job_id: str, attempt: int) -> Path:
        """The log of one attempt's child process."""
        return self.logs_dir(job_id) / f"attempt-{int(attempt)}.log"
