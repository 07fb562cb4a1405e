"""Zarr stores (v3, and v2 as zarr-python reads it): an array, or a group and a path in it.

The store is confined to its root: every key is resolved (symlinks followed) before a byte is
read, and a key whose file lies outside the root is refused, so a symlinked chunk, a symlinked
directory or an absolute key never makes the service read another file.
"""

from __future__ import annotations

import math
import os
from collections.abc import AsyncIterator, Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from zarr.storage import LocalStore

from icgd_core.config import DataConfig, DataFormat
from icgd_core.io._attrs import ATTR_ALIASES, TEXT_ATTRS
from icgd_core.io._source import (
    BOMB_MIN_BYTES,
    MAX_COMPRESSION_RATIO,
    FrameSource,
    check_positions_node,
    human_bytes,
)
from icgd_core.io.errors import DatasetError
from icgd_core.io.layout import (
    LayoutHint,
    classify_axis,
    hint_from_axis_names,
    resolve_axis_order,
)

if TYPE_CHECKING:  # zarr itself is imported where a store is opened
    import zarr
    from zarr.abc.buffer import Buffer, BufferPrototype
    from zarr.abc.store import ByteRequest
    from zarr.types import ArrayV2, ArrayV3

    _Array = ArrayV2 | ArrayV3

__all__ = ["ConfinedStore", "open_zarr"]

_MAX_LISTED = 20
_METADATA_NAMES = frozenset({"zarr.json", ".zarray", ".zattrs", ".zgroup", ".zmetadata"})


def _outside(label: str, key: str) -> DatasetError:
    return DatasetError(
        f"'{label}': zarr key '{key}' leads outside the store (a symlink or an absolute path); "
        "data outside the uploaded dataset are never read: copy the store with its links "
        "replaced by the files (cp -rL) and upload it again",
        path=label,
        dataset=key,
    )


class ConfinedStore(LocalStore):
    """A read-only :class:`zarr.storage.LocalStore` that reads no file outside its root.

    ``label`` names the store in messages (the path the caller gave, not the resolved one).
    Reads of a key whose resolved path leaves the root raise :class:`DatasetError`; listings
    leave such keys out.
    """

    def __init__(self, root: Path | str, *, read_only: bool = True, label: str | None = None):
        super().__init__(Path(root).resolve(), read_only=read_only)
        self.label = str(root) if label is None else label

    def with_read_only(self, read_only: bool = False) -> ConfinedStore:
        """The same confined store with another read-only flag (zarr asks for one)."""
        return type(self)(self.root, read_only=read_only, label=self.label)

    def _inside(self, path: Path) -> bool:
        return path.resolve().is_relative_to(self.root)

    def confined_path(self, key: str) -> Path:
        """The resolved file of ``key``, or :class:`DatasetError` when it leaves the root."""
        if "\0" in key:
            raise DatasetError(
                f"'{self.label}': zarr key {key!r} holds a NUL character; check "
                "data.dataset_path / data.positions_path",
                path=self.label,
                dataset=key,
            )
        try:
            resolved = (self.root / key).resolve()
        except OSError as exc:  # a symlink loop
            raise _outside(self.label, key) from exc
        if not resolved.is_relative_to(self.root):
            raise _outside(self.label, key)
        if resolved.exists() and not (resolved.is_file() or resolved.is_dir()):
            raise DatasetError(  # a FIFO or a device would block or never end
                f"'{self.label}': zarr key '{key}' is not a regular file; upload the store's "
                "files themselves",
                path=self.label,
                dataset=key,
            )
        return resolved

    def get_sync(
        self,
        key: str,
        *,
        prototype: BufferPrototype | None = None,
        byte_range: ByteRequest | None = None,
    ) -> Buffer | None:
        """Read ``key`` (confined)."""
        self.confined_path(key)
        return super().get_sync(key, prototype=prototype, byte_range=byte_range)

    async def get(
        self,
        key: str,
        prototype: BufferPrototype | None = None,
        byte_range: ByteRequest | None = None,
    ) -> Buffer | None:
        """Read ``key`` (confined)."""
        self.confined_path(key)
        return await super().get(key, prototype, byte_range)

    async def get_partial_values(
        self, prototype: BufferPrototype, key_ranges: Iterable[tuple[str, ByteRequest | None]]
    ) -> list[Buffer | None]:
        """Read parts of several keys (each confined)."""
        key_ranges = list(key_ranges)
        for key, _ in key_ranges:
            self.confined_path(key)
        return await super().get_partial_values(prototype, key_ranges)

    async def exists(self, key: str) -> bool:
        """Whether ``key`` is a file inside the root."""
        self.confined_path(key)
        return await super().exists(key)

    async def getsize(self, key: str) -> int:
        """Size of ``key`` (confined)."""
        self.confined_path(key)
        return await super().getsize(key)

    async def list(self) -> AsyncIterator[str]:
        """Keys inside the root."""
        async for key in super().list():
            if self._inside(self.root / key):
                yield key

    async def list_prefix(self, prefix: str) -> AsyncIterator[str]:
        """Keys under ``prefix`` inside the root."""
        async for key in super().list_prefix(prefix):
            if self._inside(self.root / key):
                yield key

    async def list_dir(self, prefix: str) -> AsyncIterator[str]:
        """Children of ``prefix`` inside the root."""
        async for name in super().list_dir(prefix):
            if self._inside(self.root / prefix / name):
                yield name


def _stored(store: ConfinedStore, array_path: str) -> tuple[int, int]:
    """``(files, bytes)`` of the chunks stored under an array, links followed inside the root.

    Raises :class:`DatasetError` for a symlink (file or directory) that leaves the root.
    """
    top = store.confined_path(array_path)
    files = size = 0
    seen: set[Path] = set()
    counted: set[Path] = set()  # a chunk linked under many names is stored once
    pending = [top]
    while pending:
        folder = pending.pop()
        if folder in seen:
            continue
        seen.add(folder)
        with os.scandir(folder) as entries:
            for entry in entries:
                path = Path(entry.path)
                key = path.relative_to(store.root).as_posix() if entry.is_symlink() else ""
                real = store.confined_path(key) if key else path
                if real.is_dir():
                    pending.append(real)
                elif real.is_file() and entry.name not in _METADATA_NAMES:
                    stored = real.resolve()
                    if stored in counted:
                        continue
                    counted.add(stored)
                    files += 1
                    size += stored.stat().st_size
    return files, size


def _check_storage(
    store: ConfinedStore, array: _Array, location: str, name: str | None
) -> None:
    """Refuse an array that declares data its store does not hold (a decompression bomb).

    Zarr leaves chunks that equal the fill value unwritten, so absent chunks alone are no
    fault; a store holding none of them, or far too few bytes for what it declares, is refused.
    """
    logical = int(array.nbytes)
    if logical == 0:
        return
    files, size = _stored(store, array.path)
    grid = array.shards or array.chunks
    need = math.prod(-(-s // c) for s, c in zip(array.shape, grid, strict=True))
    declared = f"declares {human_bytes(logical)} ({need} chunks) but stores {size} bytes"
    if files == 0:
        raise DatasetError(
            f"{location} {declared}: none of its chunks was written; write the data (or "
            "re-copy the store) and upload it again",
            path=store.label,
            dataset=name,
        )
    if logical >= BOMB_MIN_BYTES and logical > MAX_COMPRESSION_RATIO * size:
        raise DatasetError(
            f"{location} {declared} in {files} chunk files, a ratio of {logical / size:.0f}:1 "
            f"(more than {MAX_COMPRESSION_RATIO}:1 is not detector data); write every frame (or "
            "re-copy the store) and upload it again",
            path=store.label,
            dataset=name,
        )


def _list_arrays(group: zarr.Group) -> list[str]:
    import zarr

    found: list[str] = []
    for name, node in group.members(max_depth=None):
        if isinstance(node, zarr.Array):
            found.append(f"{name} {tuple(node.shape)} {node.dtype}")
        if len(found) >= _MAX_LISTED:
            break
    return found


def _get(group: zarr.Group, name: str, label: str) -> _Array | zarr.Group | None:
    try:
        return group[name.strip("/")]
    except KeyError:
        return None
    except DatasetError:
        raise
    except ValueError as exc:  # zarr refuses '.', '..' and NUL segments
        raise DatasetError(
            f"'{label}': '{name}' is not a path in a zarr store ({exc}); name the array by its "
            "path from the store's root, e.g. 'scan/datacube'",
            path=label,
            dataset=name,
        ) from exc


def _positions_reader(node: zarr.Group, label: str) -> Callable[[str], np.ndarray | None]:
    import zarr

    def read(pname: str) -> np.ndarray | None:
        found = _get(node, pname, label)
        if found is None:
            return None
        check_positions_node(found, isinstance(found, zarr.Array), pname, label, "array")
        assert isinstance(found, zarr.Array)  # a group was refused just above
        return np.asarray(found[...])  # already a NumPy array: no copy

    return read


def _describe(
    array: _Array, node: _Array | zarr.Group, hint: LayoutHint | None
) -> dict[str, Any]:
    """Acquisition settings from the array's (and the group's) attributes, same names as HDF5."""
    found: dict[str, Any] = {}
    for holder in (node, array):
        try:
            attrs = dict(holder.attrs)
        except Exception:  # unreadable attributes say nothing
            continue
        for name, (key, factor) in ATTR_ALIASES.items():
            value = attrs.get(name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                continue
            if math.isfinite(value):
                found[key] = float(value) * factor
        for name, key in TEXT_ATTRS.items():
            if isinstance(attrs.get(name), str):
                found[key] = attrs[name]
    layout = None
    if hint is not None:
        layout = {"order": None if hint.order is None else hint.order.value, "source": hint.source}
    return {"metadata": found, "header": {}, "layout": layout}


def open_zarr(path: str, data: DataConfig) -> FrameSource:
    """The array of a zarr store, or the one at ``data.dataset_path`` in a zarr group."""
    import zarr

    path = str(path)
    store = ConfinedStore(path, label=path)
    try:
        node = zarr.open(store=store, mode="r")
    except DatasetError:
        raise
    except Exception as exc:  # zarr raises several types for a missing or broken store
        raise DatasetError(
            f"'{path}' cannot be opened as a zarr store ({type(exc).__name__}: {exc}); it needs "
            "a zarr.json (v3) at its root: check the path or set data.format",
            path=path,
        ) from exc
    read_positions = None
    dataset_path: str | None = None
    if isinstance(node, zarr.Group):
        name = data.dataset_path
        array = _get(node, name, path)
        if not isinstance(array, zarr.Array):
            listing = "; ".join(_list_arrays(node)) or "no arrays"
            what = "is a group, not an array" if array is not None else "does not exist"
            raise DatasetError(
                f"'{path}': array '{name}' {what}; the store has: {listing}. Set "
                "data.dataset_path to the 4D datacube (or 3D frame stack)",
                path=path,
                dataset=name,
            )
        location = f"zarr store '{path}' array '{name}'"
        read_positions = _positions_reader(node, path)
        dataset_path = name
    else:
        array = node
        location = f"zarr array '{path}'"
    shape = tuple(int(n) for n in array.shape)
    names = getattr(array.metadata, "dimension_names", None) or ()
    hint = None
    if len(names) == len(shape):
        hint = hint_from_axis_names(
            shape, [classify_axis(n) for n in names], "zarr dimension_names"
        )
    order = resolve_axis_order(
        shape, data.axis_order, hint, location=location, path=path, dataset=dataset_path
    )
    source = FrameSource(
        format=DataFormat.ZARR,
        path=path,
        location=location,
        array=array,
        dataset_path=dataset_path,
        read_positions=read_positions,
        axis_order=order,
        detector_transform=data.detector_transform,
        describe=lambda: _describe(array, node, hint),
    )
    _check_storage(store, array, location, dataset_path)
    return source
