"""Server-side sources: a file (or zarr folder) the server reads in place, under one of the
administrator's allowed roots (``ICGD_ALLOWED_SOURCE_ROOTS``), never inside the server's own
storage; symlinks leading outside the roots are refused. Every function here blocks (stat,
walk): call it off the event loop."""

import logging
import os
import stat as stat_mode
from pathlib import Path
from typing import Any

from icgd_core.io.fileset import FileRole, header_name_for
from service.problems import FieldError, Problem, validation_problem
from service.state import ServiceState

__all__ = ["resolve_source", "source_files"]

_log = logging.getLogger("icgd.service")


def source_files(path: Path, size: int) -> list[dict[str, Any]]:
    """The record's files for a registered server-side ``path``: the data file, and the
    Merlin ``.hdr`` the reader pairs with it (same stem, same folder, a regular file), or the
    ``.mib`` when ``path`` is that ``.hdr``. Blocks (stat)."""

    def entry(p: Path, role: FileRole, n: int | None = None) -> dict[str, Any]:
        n = p.stat().st_size if n is None else n
        return {"name": p.name, "size": n, "sha256": None, "path": str(p), "role": role.value}

    data = entry(path, FileRole.DATA, size)
    if not path.is_file():
        return [data]
    if path.suffix.lower() == ".hdr":
        mibs = [path.with_suffix(s) for s in (".mib", ".MIB")]
        mib = next((m for m in mibs if m.is_file() and not m.is_symlink()), None)
        if mib is None:
            return [data]  # the probe says which .mib it expects
        if header_name_for(mib.name, [path.name]) == path.name:
            return [entry(mib, FileRole.DATA), entry(path, FileRole.HEADER, size)]
        return [data]
    siblings = [path.with_suffix(s).name for s in (".hdr", ".HDR")]
    present = [n for n in siblings if (path.parent / n).is_file()]
    header = header_name_for(path.name, present)
    if header is None or (path.parent / header).is_symlink():
        return [data]
    return [data, entry(path.parent / header, FileRole.HEADER)]


def resolve_source(state: ServiceState, raw: str) -> tuple[Path, int]:
    """The resolved path and size of a server-side source, or a problem naming the field."""
    roots = state.settings.allowed_source_roots
    if not roots:
        raise Problem(
            403,
            "source.path: this server does not register server-side files; its administrator "
            "can allow folders with ICGD_ALLOWED_SOURCE_ROOTS, or upload the file instead",
            slug="forbidden-source",
        )
    path = Path(raw)
    if not path.is_absolute():
        raise _path_problem(f"{raw!r} must be an absolute path")
    resolved = path.resolve()
    if not _inside(resolved, roots):
        raise Problem(
            403,
            f"source.path: {raw!r} is not inside an allowed source root "
            f"({', '.join(str(r) for r in roots)}); move the file there or upload it",
            slug="forbidden-source",
        )
    storage = state.layout.root.resolve()
    if resolved == storage or storage in resolved.parents or resolved in storage.parents:
        # Other users' uploads, results and the job store live there, whatever the roots say.
        raise Problem(
            403,
            f"source.path: {raw!r} is inside (or holds) this server's own storage, which is "
            "never registered; upload the file instead",
            slug="forbidden-source",
        )
    if not resolved.exists():
        raise _path_problem(f"{raw!r} does not exist on the server")
    try:
        if resolved.is_dir():
            size = _folder_size(resolved, raw, roots, state.settings.max_source_entries)
        else:
            size = resolved.stat().st_size
    except OSError as exc:
        _log.warning("cannot read the source %s: %s", resolved, exc)
        raise _path_problem(
            f"{raw!r} cannot be read by the server (permissions or I/O error)"
        ) from None
    return resolved, size


def _path_problem(message: str) -> Problem:
    """A 422 at ``source.path`` of the request body."""
    return validation_problem(
        [FieldError(loc=["source", "path"], msg=message, type="value_error")], prefix=("body",)
    )


def _inside(path: Path, roots: list[Path]) -> bool:
    return any(path == root or root in path.parents for root in roots)


def _folder_size(folder: Path, raw: str, roots: list[Path], max_entries: int) -> int:
    """Bytes of the files under ``folder`` (a zarr store), walked without following symlinks
    and at most ``max_entries`` entries; a symlink leading outside the roots is refused."""
    size = entries = 0
    pending = [folder]
    while pending:
        current = pending.pop()
        with os.scandir(current) as it:
            for entry in it:
                entries += 1
                if entries > max_entries:
                    raise Problem(
                        413,
                        f"source.path: {raw!r} holds more than {max_entries} files and folders, "
                        "the most this server registers (setting ICGD_MAX_SOURCE_ENTRIES); "
                        "store the data in fewer, larger chunks",
                        slug="source-too-large",
                    )
                info = entry.stat(follow_symlinks=False)
                if stat_mode.S_ISLNK(info.st_mode):
                    try:
                        target = Path(entry.path).resolve(strict=True)
                    except (OSError, RuntimeError):  # dangling or a loop
                        target = None
                    if target is None or not _inside(target, roots):
                        shown = Path(raw) / Path(entry.path).relative_to(folder)
                        raise Problem(
                            403,
                            f"source.path: {str(shown)!r} is a symbolic link leading outside "
                            "the allowed source roots (or nowhere); replace it with the data "
                            "itself",
                            slug="forbidden-source",
                        )
                    if target.is_file():
                        size += target.stat().st_size
                elif stat_mode.S_ISDIR(info.st_mode):
                    pending.append(Path(entry.path))
                elif stat_mode.S_ISREG(info.st_mode):
                    size += info.st_size
    return size
