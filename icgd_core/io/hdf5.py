"""HDF5 / EMD files: the frames at a dataset path and the positions beside them.

Every object is opened through :mod:`icgd_core.io._hdf5_vet` (nothing outside the file is
reached); the metadata are read by :mod:`icgd_core.io._hdf5_meta`."""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from io import BufferedReader
from typing import TYPE_CHECKING

import numpy as np

from icgd_core.config import DataConfig, DataFormat
from icgd_core.io._hdf5_meta import describe_hdf5, layout_hint
from icgd_core.io._hdf5_vet import (
    check_filters,
    check_stored_size,
    filter_error,
    guarded_dapl,
    h5py_module,
    missing_filters,
    vetted_object,
)
from icgd_core.io._source import FrameSource, check_positions_node
from icgd_core.io.errors import DatasetError
from icgd_core.io.layout import resolve_axis_order

if TYPE_CHECKING:  # h5py ships no type information: these name what is passed, for readers
    import h5py

__all__ = [
    "HDF5_SIGNATURE",
    "filter_error",
    "missing_filters",
    "open_file",
    "open_hdf5",
    "reads_dectris_master",
]

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_MAX_LISTED = 20


def _list_datasets(f: h5py.File) -> list[str]:
    h5py = h5py_module()
    found: list[str] = []

    def visit(name: str, obj: object) -> bool | None:
        if isinstance(obj, h5py.Dataset):
            found.append(f"/{name} {tuple(obj.shape)} {obj.dtype}")
        return True if len(found) >= _MAX_LISTED else None  # True stops the walk

    f.visititems(visit)
    return found


def _open_error(path: str, exc: OSError) -> DatasetError:
    text = str(exc)
    size = os.path.getsize(path)
    m = re.search(r"eof = (\d+).*stored_eof = (\d+)", text)
    if m:
        eof, stored = int(m.group(1)), int(m.group(2))
        return DatasetError(
            f"'{path}': truncated HDF5 file: it ends at byte offset {eof} but its superblock "
            f"says {stored} bytes ({stored - eof} bytes missing); re-copy or re-upload it",
            path=path,
        )
    return DatasetError(
        f"'{path}' ({size} bytes) cannot be opened as HDF5: {text}; the file may be corrupt or "
        "truncated (re-copy it), or set data.format if it is not HDF5",
        path=path,
    )


def _positions_reader(f: h5py.File, path: str) -> Callable[[str], np.ndarray | None]:
    h5py = h5py_module()

    def read(name: str) -> np.ndarray | None:
        obj = vetted_object(f, name, path)
        if obj is None:
            return None
        check_positions_node(obj, isinstance(obj, h5py.Dataset), name, path, "dataset")
        value: np.ndarray = obj[()]
        return value

    return read


def open_file(path: str) -> tuple[h5py.File, BufferedReader]:
    """``(h5py.File, file object)``: HDF5 reads the file through the Python file object, so an
    external link or a virtual dataset's source (when a check missed one) opens this same file,
    never another.
    """
    h5py = h5py_module()
    fh = open(path, "rb")  # noqa: SIM115  (closed with the h5py file)
    try:
        return h5py.File(fh, "r"), fh
    except OSError as exc:
        fh.close()
        raise _open_error(path, exc) from exc
    except BaseException:
        fh.close()
        raise


# The names the hostile-file tests import from here, as before the module was split.
_guarded_dapl = guarded_dapl
_open_file = open_file

_DEFAULT_DATASET_PATH = DataConfig.model_fields["dataset_path"].default
_MASTER_PATHS = ("/entry/data", "entry/data", "/entry/data/")


def reads_dectris_master(f: h5py.File, data: DataConfig) -> bool:
    """Whether ``f`` is read as a DECTRIS master: it is one, and ``data.dataset_path`` names
    its ``/entry/data`` or is the default while the file has no such dataset."""
    from icgd_core.io.dectris import is_master

    if data.dataset_path in _MASTER_PATHS:
        return is_master(f)
    if data.dataset_path != _DEFAULT_DATASET_PATH:
        return False
    return f.get(_DEFAULT_DATASET_PATH, getlink=True) is None and is_master(f)


def open_hdf5(path: str, data: DataConfig) -> FrameSource:
    """The frames at ``data.dataset_path`` of an HDF5/EMD file, or those of a DECTRIS master's
    series (:mod:`icgd_core.io.dectris`)."""
    h5py = h5py_module()
    path = str(path)
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head != HDF5_SIGNATURE and not h5py.is_hdf5(path):
        raise DatasetError(
            f"'{path}' is not an HDF5 file (no HDF5 signature at byte offset 0; it starts with "
            f"{head!r}); set data.format to the file's real format",
            path=path,
        )
    f, fh = open_file(path)

    def close() -> None:
        f.close()
        fh.close()

    try:
        if reads_dectris_master(f, data):
            from icgd_core.io.dectris import open_dectris

            return open_dectris(path, data, f, close)
        name = data.dataset_path
        obj = vetted_object(f, name, path, check_storage=False)
        if obj is None or not isinstance(obj, h5py.Dataset):
            listing = "; ".join(_list_datasets(f)) or "no datasets"
            what = "is a group, not a dataset" if obj is not None else "does not exist"
            raise DatasetError(
                f"'{path}': dataset '{name}' {what}; the file has: {listing}. "
                "Set data.dataset_path to the 4D datacube (or 3D frame stack)",
                path=path,
                dataset=name,
            )
        location = f"'{path}' dataset '{obj.name}'"
        shape = tuple(int(n) for n in obj.shape)
        hint = layout_hint(f, obj, path)
        order = resolve_axis_order(
            shape, data.axis_order, hint, location=location, path=path, dataset=obj.name
        )
        source = FrameSource(
            format=DataFormat.HDF5,
            path=path,
            location=location,
            array=obj,
            dataset_path=obj.name,
            read_positions=_positions_reader(f, path),
            close=close,
            size_bytes=os.path.getsize(path),
            axis_order=order,
            detector_transform=data.detector_transform,
            describe=lambda: describe_hdf5(f, obj, path, hint),
            explain_read_error=lambda exc: filter_error(obj, obj.name, path),
        )
        check_stored_size(obj, name, path)
        check_filters(obj, obj.name, path)
        return source
    except BaseException:
        close()
        raise
