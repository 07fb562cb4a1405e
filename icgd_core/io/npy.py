"""NumPy ``.npy`` files, memory-mapped: a 4D datacube or a 3D frame stack (needs scan_shape)."""

import math
import os
from collections.abc import Callable

import numpy as np

from icgd_core.config import AxisOrder, DataConfig, DataFormat
from icgd_core.io._source import FrameSource
from icgd_core.io.errors import DatasetError
from icgd_core.io.layout import resolve_axis_order

__all__ = ["NPY_MAGIC", "open_npy"]

NPY_MAGIC = b"\x93NUMPY"
_HEADER_OFFSET = 8  # magic (6 bytes) + version (2): the header's length and text follow
_MAX_DIM = 2**31  # no axis of a detector dataset is longer; larger ones are a corrupt header


def _header_error(path: str, detail: str) -> DatasetError:
    return DatasetError(
        f"'{path}': the .npy header starting at byte offset {_HEADER_OFFSET} cannot be read "
        f"({detail}); the file is truncated or corrupt: re-copy it, or save the array again "
        "with np.save, and upload it again",
        path=path,
    )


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
            dtype = np.dtype(dtype)
        except Exception as exc:  # tokenize, ast, dtype, EOF errors: each means a bad header
            raise _header_error(path, f"{type(exc).__name__}: {exc}") from exc
        offset = fh.tell()
    if not isinstance(shape, tuple) or not all(
        isinstance(n, int) and not isinstance(n, bool) for n in shape
    ):
        raise _header_error(path, f"shape {shape!r} is not a tuple of integers")
    if any(n < 0 or n > _MAX_DIM for n in shape):
        raise _header_error(path, f"shape {shape} has a negative or absurd dimension")
    return shape, bool(fortran), dtype, offset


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
    if dtype.kind not in "uif" or dtype.itemsize > 8:
        raise DatasetError(
            f"'{path}' has dtype {dtype}, not detector intensities (need integer or real "
            "floating point); save a numeric array with np.save",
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
    location = f"'{path}'"
    order = resolve_axis_order(shape, data.axis_order, None, location=location, path=path)
    if math.prod(shape) == 0:
        array = np.zeros(shape, dtype=dtype)
    elif not fortran and order in _CONTIGUOUS_FRAMES:
        # Frames lie one after another: read them with plain file reads into a buffer of the
        # block's size, so no page of the file stays mapped (and counted) in this process.
        return FrameSource(
            format=DataFormat.NPY,
            path=path,
            location=location,
            array=None,
            shape=shape,
            dtype=dtype,
            read_frames=_frame_reader(path, shape, dtype, offset),
            size_bytes=size,
            axis_order=order,
            detector_transform=data.detector_transform,
        )
    else:  # strided frames (Fortran order, detector axes first): a mapping read block by block
        array = np.memmap(
            path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C"
        )
    return FrameSource(
        format=DataFormat.NPY,
        path=path,
        location=location,
        array=array,
        size_bytes=size,
        axis_order=order,
        detector_transform=data.detector_transform,
    )


_CONTIGUOUS_FRAMES = (AxisOrder.FRAMES_FIRST, AxisOrder.SCAN_SCAN_DET_DET)
"""Axis orders whose C-order frames are contiguous, one after another, in flat index order."""


def read_contiguous_frames(
    path: str, dtype: np.dtype, frame_shape: tuple[int, ...], offset: int, start: int, stop: int
) -> np.ndarray:
    """Frames ``[start, stop)`` of ``frame_shape`` items of ``dtype`` stored one after another
    from byte ``offset`` of ``path``, read into a new array (no mapping); short reads raise."""
    per_frame = math.prod(frame_shape)
    count = max(0, stop - start) * per_frame
    with open(path, "rb") as fh:
        fh.seek(offset + start * per_frame * dtype.itemsize)
        out = np.fromfile(fh, dtype=dtype, count=count)
    if out.size != count:
        raise OSError(
            f"read {out.size} of {count} values at byte offset "
            f"{offset + start * per_frame * dtype.itemsize}: the file is shorter than its header"
        )
    return out.reshape(-1, *frame_shape)


def _frame_reader(
    path: str, shape: tuple[int, ...], dtype: np.dtype, offset: int
) -> Callable[[int, int], np.ndarray]:
    """``read_frames(start, stop)`` of a C-order array whose last two axes are a frame."""
    frame_shape = tuple(shape[-2:])

    def read(start: int, stop: int) -> np.ndarray:
        return read_contiguous_frames(path, dtype, frame_shape, offset, start, stop)

    return read
