"""The storage directory's layout (docs/CONTRACTS.md) and the checks that keep names inside it.

``uploads/<upload_id>.part`` while a tus upload runs, ``datasets/<dataset_id>/<file name>``
once verified, ``jobs/<job_id>/{checkpoint, results.zarr, previews}`` written by the worker.
"""

import re
from dataclasses import dataclass
from pathlib import Path

__all__ = ["PREVIEW_NAMES", "Layout", "check_file_name", "safe_join"]

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+=@-]{0,254}$")

PREVIEW_NAMES = ("phase", "amplitude", "probe", "positions", "error")
"""The PNG previews the worker writes under ``jobs/<id>/previews/``."""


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


@dataclass(frozen=True)
class Layout:
    """Paths inside one storage directory."""

    root: Path

    @property
    def uploads(self) -> Path:
        return self.root / "uploads"

    @property
    def datasets(self) -> Path:
        return self.root / "datasets"

    @property
    def jobs(self) -> Path:
        return self.root / "jobs"

    def create(self) -> None:
        """Make the top-level folders (idempotent)."""
        for folder in (self.uploads, self.datasets, self.jobs):
            folder.mkdir(parents=True, exist_ok=True)

    def part_file(self, upload_id: str) -> Path:
        return self.uploads / f"{upload_id}.part"

    def dataset_dir(self, dataset_id: str) -> Path:
        return self.datasets / dataset_id

    def dataset_file(self, dataset_id: str, name: str) -> Path:
        return self.dataset_dir(dataset_id) / name

    def job_dir(self, job_id: str) -> Path:
        return self.jobs / job_id

    def results_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "results.zarr"

    def previews_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "previews"
