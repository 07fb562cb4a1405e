"""NumPy ``.npy`` files, memory-mapped: a 4D datacube or a 3D frame stack (needs scan_shape)."""

import math
import os

import numpy as np

from icgd_core.config import DataConfig, DataFormat
from icgd_core.io._source import FrameSource
from icgd_core.io.errors import DatasetError

__all__ = ["NPY_MAGIC", "open_npy"]

NPY_MAGIC = b"\x93NUMPY"


def _read_header(path: str) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """Shape, Fortran order, dtype and data offset (bytes) from the header."""
    fmt = np.lib.format
    with open(path, "rb") as fh:
        try:
            major, _minor = fmt.read_magic(fh)
        except ValueError as exc:
            raise DatasetError(
                f"'{path}' is not a .npy file (no NumPy magic string at byte offset 0): {exc}; "
                "set data.format to the file's real format",
                path=path,
            ) from exc
        try:
            if major == 1:
                shape, fortran, dtype = fmt.read_array_header_1_0(fh)
            else:  # 2.0 and 3.0 differ only in the header's text encoding
                shape, fortran, dtype = fmt.read_array_header_2_0(fh)
        except (ValueError, OSError, SyntaxError) as exc:
            raise DatasetError(
                f"'{path}': the .npy header starting at byte offset 8 cannot be read ({exc}); "
                "the file is truncated or corrupt: re-copy or re-upload it",
                path=path,
            ) from exc
        return tuple(shape), bool(fortran), np.dtype(dtype), fh.tell()


def open_npy(path: str, data: DataConfig) -> FrameSource:
    """Memory-map a ``.npy`` file after checking that the header's promise fits the file."""
    path = str(path)
    if data.positions_path is not None:
        raise DatasetError(
            f"'{path}': a .npy file holds one array, so data.positions_path "
            f"('{data.positions_path}') cannot be read from it; use HDF5 or zarr to ship positions "
            "with the patterns, or set data.positions_path to null (the raster)",
            path=path,
        )
    shape, fortran, dtype, offset = _read_header(path)
    if dtype.hasobject:
        raise DatasetError(
            f"'{path}' holds Python objects (dtype {dtype}); save a numeric array with np.save",
            path=path,
        )
    size = os.path.getsize(path)
    need = offset + math.prod(shape) * dtype.itemsize
    if size < need:
        frame_bytes = math.prod(shape[-2:]) * dtype.itemsize if len(shape) >= 2 else 1
        first_bad = (size - offset) // frame_bytes if frame_bytes else 0
        raise DatasetError(
            f"'{path}': truncated .npy file: its header declares shape {shape} {dtype}, "
            f"{need - offset} bytes from byte offset {offset}, so the file should be {need} bytes, "
            f"but it ends at byte offset {size} ({need - size} bytes missing, from frame "
            f"{first_bad} on); re-copy or re-upload it",
            path=path,
        )
    if math.prod(shape) == 0:
        array = np.zeros(shape, dtype=dtype)
    else:
        array = np.memmap(
            path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C"
        )
    return FrameSource(
        format=DataFormat.NPY,
        path=path,
        location=f"'{path}'",
        array=array,
        size_bytes=size,
    )
