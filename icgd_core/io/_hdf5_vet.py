"""HDF5 objects vetted before the loader opens them: nothing outside the file is reached
(external links, external raw storage, virtual datasets are refused), declared sizes the file
does not hold are refused, and compression filters that are not installed are named."""

from __future__ import annotations

import contextlib
import importlib
import math
import os
from types import ModuleType
from typing import TYPE_CHECKING

from icgd_core.io._source import BOMB_MIN_BYTES, MAX_COMPRESSION_RATIO, human_bytes
from icgd_core.io.errors import DatasetError

if TYPE_CHECKING:  # h5py ships no type information: these name what is passed, for readers
    import h5py

__all__ = [
    "check_filters",
    "check_stored_size",
    "filter_error",
    "guarded_dapl",
    "h5py_module",
    "missing_filters",
    "outside_error",
    "vetted_object",
]

_MAX_SOFT_LINKS = 16  # HDF5's own default limit on link traversals (H5L_NUM_LINKS)


def h5py_module() -> ModuleType:
    """h5py, with the compression filters of hdf5plugin registered when installed."""
    h5py = importlib.import_module("h5py")  # a module, not the untyped package's Any

    # compression filters (bitshuffle, LZ4, Blosc, ...): hdf5plugin is a core dependency, but a
    # missing one is named by the filter checks rather than failing here
    with contextlib.suppress(ImportError):
        import hdf5plugin  # noqa: F401
    return h5py


def outside_error(path: str, name: str, what: str) -> DatasetError:
    return DatasetError(
        f"'{path}': {what}; data outside the uploaded file are never read: copy the data into "
        f"the file (h5repack) and upload it again",
        path=path,
        dataset=name,
    )


def _is_group(f: h5py.File, hard_path: str) -> bool:
    """Whether the object at a path of hard links is a group (without opening it)."""
    h5py = h5py_module()
    return bool(h5py.h5o.get_info(f.id, hard_path.encode()).type == h5py.h5o.TYPE_GROUP)


def _resolve(f: h5py.File, name: str, path: str) -> str | None:
    """The hard-link path of ``name`` after following its soft links; none when absent.

    Every component of the path, and of every soft link's target, is looked at as a link:
    an external link anywhere on the way is refused, so nothing outside the file is opened.
    """
    h5py = h5py_module()
    if "\0" in name:
        raise DatasetError(
            f"'{path}': {name!r} holds a NUL character, which no HDF5 path has; check "
            "data.dataset_path / data.positions_path",
            path=path,
            dataset=name,
        )
    pending = [p for p in name.split("/") if p and p != "."]
    done: list[str] = []
    hops = 0
    while pending:
        part = pending.pop(0)
        if done and not _is_group(f, "/" + "/".join(done)):
            return None  # a path through a dataset names nothing
        sub = "/" + "/".join([*done, part])
        link = f.get(sub, getlink=True)
        if link is None:
            return None
        if isinstance(link, h5py.ExternalLink):
            raise outside_error(path, name, f"'{sub}' (on the way to '{name}') is an external link")
        if isinstance(link, h5py.SoftLink):
            hops += 1
            if hops > _MAX_SOFT_LINKS:
                raise DatasetError(
                    f"'{path}': '{name}' goes through more than {_MAX_SOFT_LINKS} soft links (a "
                    "loop?); point data.dataset_path / data.positions_path at the dataset itself",
                    path=path,
                    dataset=name,
                )
            target = [p for p in link.path.split("/") if p and p != "."]
            if link.path.startswith("/"):
                done = []
            pending = target + pending
            continue
        done.append(part)
    return "/" + "/".join(done)


def check_stored_size(dset: h5py.Dataset, name: str, path: str) -> None:
    """Refuse declared data the file does not hold: unwritten chunks, or a compression bomb."""
    h5py = h5py_module()
    logical = math.prod(dset.shape or ()) * dset.dtype.itemsize
    if logical == 0:
        return
    stored = dset.id.get_storage_size()
    where = f"'{path}': dataset '{name}'"
    declared = f"the file declares {human_bytes(logical)} but stores {stored} bytes"
    if dset.chunks is not None:
        need = math.prod(-(-s // c) for s, c in zip(dset.shape, dset.chunks, strict=True))
        have = dset.id.get_num_chunks()
        if have < need:
            raise DatasetError(
                f"{where}: {need - have} of {need} chunks were never written; {declared}. The "
                "acquisition did not finish or the copy is incomplete: write every frame (or "
                "re-copy the file) and upload it again",
                path=path,
                dataset=name,
            )
    elif stored == 0 and dset.id.get_create_plist().get_layout() != h5py.h5d.COMPACT:
        raise DatasetError(
            f"{where} was never written; {declared}: write the data (or re-copy the file) and "
            "upload it again",
            path=path,
            dataset=name,
        )
    if logical >= BOMB_MIN_BYTES and logical > MAX_COMPRESSION_RATIO * stored:
        raise DatasetError(
            f"{where}: {declared}, a compression ratio of {logical / max(stored, 1):.0f}:1 (more "
            f"than {MAX_COMPRESSION_RATIO}:1 is not detector data); check data.dataset_path, or "
            "store the frames with ordinary compression",
            path=path,
            dataset=name,
        )


def guarded_dapl(path: str) -> h5py.h5p.PropDAID:
    """Dataset access that points HDF5's external-file and virtual-source prefixes at a
    directory that cannot exist (below the file itself), so a relative external name that a
    check missed resolves to nothing. Absolute names ignore the prefix: the checks refuse them.
    """
    h5py = h5py_module()
    nowhere = os.path.join(os.fsencode(path), b"no-external-files")
    dapl = h5py.h5p.create(h5py.h5p.DATASET_ACCESS)
    dapl.set_efile_prefix(nowhere)
    dapl.set_virtual_prefix(nowhere)
    return dapl


def vetted_object(
    f: h5py.File, name: str, path: str, *, check_storage: bool = True
) -> h5py.Group | h5py.Dataset | None:
    """The object at ``name`` in the open file ``f`` (none when absent), after refusing
    anything that would make HDF5 read outside the file: an external link on the path, a
    dataset with external raw storage or a virtual dataset; and (``check_storage``, which the
    datacube defers until its layout is checked) datasets whose declared size the file does not
    hold. Every object the loader opens goes through here. A dataset comes back opened with
    :func:`_guarded_dapl`.
    """
    h5py = h5py_module()
    resolved = _resolve(f, name, path)
    if resolved is None:
        return None
    if h5py.h5o.get_info(f.id, resolved.encode()).type != h5py.h5o.TYPE_DATASET:
        return f.get(resolved)
    # open it guarded first: HDF5 refuses other prefixes while the dataset is open
    dset_id = h5py.h5d.open(f.id, resolved.encode(), dapl=guarded_dapl(path))
    obj = h5py.Dataset(dset_id, readonly=True)
    if obj.external:
        raise outside_error(
            path, name, f"dataset '{name}' keeps its bytes in another file (HDF5 external storage)"
        )
    if obj.is_virtual:
        raise outside_error(
            path, name, f"dataset '{name}' is a virtual dataset mapping other files"
        )
    if check_storage:
        check_stored_size(obj, name, path)
    return obj


# Registered HDF5 filters (https://github.com/HDFGroup/hdf5_plugins/blob/master/docs/
# RegisteredFilterPlugins.md) that detector data use; a file's own name for a filter is shown too.
_FILTER_NAMES = {
    1: "deflate (gzip)", 2: "shuffle", 3: "fletcher32", 4: "szip", 5: "nbit",
    6: "scaleoffset", 307: "bzip2", 32000: "LZF", 32001: "Blosc", 32004: "LZ4",
    32008: "bitshuffle", 32013: "zfp", 32015: "Zstandard", 32017: "SZ", 32026: "Blosc2",
}  # fmt: skip


def missing_filters(dset: h5py.Dataset) -> list[tuple[int, str]]:
    """``(id, name)`` of each filter in ``dset``'s pipeline that this HDF5 cannot apply."""
    h5py = h5py_module()
    plist = dset.id.get_create_plist()
    missing: list[tuple[int, str]] = []
    for i in range(plist.get_nfilters()):
        code, _, _, raw_name = plist.get_filter(i)
        if h5py.h5z.filter_avail(code):
            continue
        known = _FILTER_NAMES.get(int(code))
        own = raw_name.decode("utf-8", "replace").split(";")[0].strip() if raw_name else ""
        name = known or own or "unregistered filter"
        if own and known and own.lower() not in known.lower():
            name = f"{known}, '{own}' in the file"
        missing.append((int(code), name))
    return missing


def _filter_message(path: str, name: str, missing: list[tuple[int, str]]) -> str:
    which = ", ".join(f"'{n}' (HDF5 filter id {code})" for code, n in missing)
    return (
        f"'{path}': dataset '{name}' is compressed with {which}, which this installation "
        "cannot decompress: install hdf5plugin (pip install hdf5plugin; part of icgd[core]) "
        "on the server and worker, or store the frames with gzip or no compression"
    )


def filter_error(dset: h5py.Dataset, name: str, path: str) -> DatasetError | None:
    """The :class:`DatasetError` naming the filters of ``dset`` that are not installed, or none
    when every filter is (the error was something else)."""
    try:
        missing = missing_filters(dset)
    except Exception:  # the property list cannot be read: nothing to say
        return None
    if not missing:
        return None
    return DatasetError(_filter_message(path, name, missing), path=path, dataset=name)


def check_filters(dset: h5py.Dataset, name: str, path: str) -> None:
    """Refuse, before reading a frame, a dataset compressed with a filter not installed here."""
    error = filter_error(dset, name, path)
    if error is not None:
        raise error
