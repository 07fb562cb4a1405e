"""What every reader gives the loader: frames by flat index, plus named position arrays.

A :class:`FrameSource` wraps one array of rank 4 ``(scan_y, scan_x, det_y, det_x)`` or rank 3
``(frames, det_y, det_x)`` that supports basic slicing along its first axis (an h5py dataset, a
zarr array, a NumPy memmap) and reads a range of flat frame indices at a time.
"""

import math
import os
from collections.abc import Callable
from enum import StrEnum
from typing import Any

import numpy as np

from icgd_core.config import AxisOrder, DataFormat, DetectorTransform
from icgd_core.io.errors import DatasetError
from icgd_core.io.layout import (
    MAX_DETECTOR_PX,
    MIN_DETECTOR_PX,
    apply_detector_transform,
    logical_shape,
    transformed_frame_shape,
)

__all__ = [
    "BOMB_MIN_BYTES",
    "MAX_COMPRESSION_RATIO",
    "MAX_DETECTOR_PX",
    "MAX_FRAMES",
    "MIN_DETECTOR_PX",
    "FrameSource",
    "check_positions",
    "check_positions_node",
    "human_bytes",
    "physical_memory_bytes",
    "scan_shape_suggestions",
]

MAX_FRAMES = 2**26
MAX_POSITION_VALUES = 2 * MAX_FRAMES  # (N, 2) positions of the largest scan read
# Counted detector data compress 10–100× (sparse frames, bitshuffle/LZ4); a dataset that
# declares more than 1000 times the bytes it stores is a decompression bomb or a fill-value
# placeholder, not frames. Below 256 MiB the worst case is cheap, so small arrays (masks,
# test data) are not judged.
MAX_COMPRESSION_RATIO = 1000
BOMB_MIN_BYTES = 256 << 20


class FrameSource:
    """Frames of one dataset, read lazily. ``close()`` releases the file.

    ``axis_order`` is the stored array's concrete order (:func:`icgd_core.io.layout.
    resolve_axis_order`); ``shape`` is the loader's view of it, frames (scan) first, with
    ``detector_transform`` applied to the detector axes; ``stored_shape`` is as stored.
    ``declared_scan_shape``: a scan shape the file's metadata declares for a frame stack
    (a Merlin .hdr), used when ``data.scan_shape`` is not set. ``array`` may be none when
    ``read_frames``, ``shape`` and ``dtype`` are given. ``explain_read_error(exc)``: the
    format's own :class:`DatasetError` for an exception raised while reading frames (a missing
    HDF5 filter), or none.
    """

    def __init__(
        self,
        *,
        format: DataFormat | StrEnum,
        path: str,
        location: str,
        array: Any,
        dataset_path: str | None = None,
        read_positions: Callable[[str], np.ndarray | None] | None = None,
        read_frames: Callable[[int, int], np.ndarray] | None = None,
        shape: tuple[int, ...] | None = None,
        dtype: np.dtype | None = None,
        close: Callable[[], None] | None = None,
        size_bytes: int = 0,
        axis_order: AxisOrder = AxisOrder.FRAMES_FIRST,
        detector_transform: DetectorTransform = DetectorTransform.IDENTITY,
        declared_scan_shape: tuple[int, int] | None = None,
        declared_scan_source: str = "Merlin .hdr",
        describe: Callable[[], dict[str, Any]] | None = None,
        explain_read_error: Callable[[Exception], DatasetError | None] | None = None,
    ):
        self.format = format
        self.path = path
        self.location = location
        """Where the frames are, for messages (``'file.h5' dataset '/datacube'``)."""
        self.dataset_path = dataset_path
        self.size_bytes = size_bytes
        self._array = array
        self._read_positions = read_positions
        self._read_frames_override = read_frames
        self._close = close
        self.stored_shape = tuple(int(s) for s in (array.shape if shape is None else shape))
        self.shape = self.stored_shape
        self.dtype = np.dtype(array.dtype if dtype is None else dtype)
        self.axis_order = AxisOrder(axis_order)
        self.detector_transform = DetectorTransform(detector_transform)
        self.declared_scan_shape = declared_scan_shape
        self.declared_scan_source = declared_scan_source
        """Where ``declared_scan_shape`` comes from, for messages (``Merlin .hdr``)."""
        self._describe = describe
        self._explain_read_error = explain_read_error
        if len(self.stored_shape) in (3, 4):
            view = logical_shape(self.stored_shape, self.axis_order)
            det = transformed_frame_shape((view[-2], view[-1]), self.detector_transform)
            self.shape = (*view[:-2], *det)
        self._check_layout()

    # ---- layout -------------------------------------------------------------------------------
    def _check_layout(self) -> None:
        rank = len(self.shape)
        if rank not in (3, 4):
            raise DatasetError(
                f"{self.location} has rank {rank} (shape {self.stored_shape}); need a 4D datacube "
                "(scan_y, scan_x, det_y, det_x) or a 3D frame stack (frames, det_y, det_x) with "
                "data.scan_shape; check data.dataset_path",
                path=self.path,
                dataset=self.dataset_path,
            )
        kind = self.dtype.kind
        if kind not in "uif" or self.dtype.itemsize > 8:
            raise DatasetError(
                f"{self.location} has dtype {self.dtype}, not detector intensities (need integer "
                "or real floating point); check data.dataset_path",
                path=self.path,
                dataset=self.dataset_path,
            )
        ky, kx = self.frame_shape
        if not (
            MIN_DETECTOR_PX <= ky <= MAX_DETECTOR_PX and MIN_DETECTOR_PX <= kx <= MAX_DETECTOR_PX
        ):
            raise DatasetError(
                f"{self.location}: detector frames of {ky}×{kx} pixels are out of range (expected "
                f"{MIN_DETECTOR_PX}–{MAX_DETECTOR_PX} per side, shape {self.stored_shape} read "
                f"as {self.axis_order.value}); the axes may be in another order (set "
                "data.axis_order), or data.dataset_path names the wrong dataset",
                path=self.path,
                dataset=self.dataset_path,
            )
        if self.n_frames < 1:
            raise DatasetError(
                f"{self.location} holds no frames (shape {self.shape})",
                path=self.path,
                dataset=self.dataset_path,
            )
        if self.n_frames > MAX_FRAMES:
            raise DatasetError(
                f"{self.location} claims {self.n_frames} frames (shape {self.shape}), more than "
                f"the {MAX_FRAMES} this service reads; the header or the axes are wrong",
                path=self.path,
                dataset=self.dataset_path,
            )

    @property
    def frame_shape(self) -> tuple[int, int]:
        """``(det_y, det_x)`` as recorded."""
        return self.shape[-2], self.shape[-1]

    @property
    def n_frames(self) -> int:
        """Frames in the dataset (scan points of a 4D datacube)."""
        return math.prod(self.shape[:-2])

    @property
    def scan_shape_in_file(self) -> tuple[int, int] | None:
        """``(scan_y, scan_x)`` of a 4D datacube; none for a frame stack."""
        return (self.shape[0], self.shape[1]) if len(self.shape) == 4 else None

    # ---- reading ------------------------------------------------------------------------------
    def read_frames(self, start: int, stop: int) -> np.ndarray:
        """Frames ``[start, stop)`` by flat index, ``(n, det_y, det_x)`` in the stored dtype."""
        try:
            return apply_detector_transform(self._read_stored(start, stop), self.detector_transform)
        except DatasetError:
            raise
        except Exception as exc:  # readers raise many types (codecs, HDF5, OS); name them all
            explained = None if self._explain_read_error is None else self._explain_read_error(exc)
            if explained is not None:
                raise explained from exc
            raise DatasetError(
                f"{self.location}: cannot read frames {start}–{stop - 1}: "
                f"{type(exc).__name__}: {exc}. {_read_fix(exc)}",
                path=self.path,
                dataset=self.dataset_path,
            ) from exc

    def _read_stored(self, start: int, stop: int) -> np.ndarray:
        """Frames ``[start, stop)`` in the recorded orientation, ``(n, det_y, det_x)``."""
        if self._read_frames_override is not None:
            return self._read_frames_override(start, stop)
        order = self.axis_order
        if order is AxisOrder.FRAMES_FIRST:
            return np.asarray(self._array[start:stop])
        if order is AxisOrder.FRAMES_LAST:  # (det_y, det_x, frames)
            return np.moveaxis(np.asarray(self._array[:, :, start:stop]), -1, 0)
        nx = self.shape[1]
        row0, row1 = start // nx, -(-stop // nx)
        if order is AxisOrder.DET_DET_SCAN_SCAN:  # (det_y, det_x, scan_y, scan_x)
            block = np.asarray(self._array[:, :, row0:row1]).transpose(2, 3, 0, 1)
        else:
            block = np.asarray(self._array[row0:row1])
        block = block.reshape(-1, *block.shape[-2:])
        return block[start - row0 * nx : stop - row0 * nx]

    def read_positions(self, name: str) -> np.ndarray | None:
        """The array at ``name`` in the same file, or none when absent (or unsupported)."""
        if self._read_positions is None:
            return None
        return self._read_positions(name)

    def describe(self) -> dict[str, Any]:
        """What the file says about the acquisition, without reading frames: ``{"metadata":
        {energy_eV, semiangle_mrad, ...}, "header": {raw fields}, "layout": ...}`` (see
        :func:`icgd_core.io.read_metadata`); empty when the format says nothing."""
        return {} if self._describe is None else self._describe()

    def close(self) -> None:
        """Release the file."""
        if self._close is not None:
            self._close()
            self._close = None

    def __enter__(self) -> "FrameSource":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _read_fix(exc: Exception) -> str:
    text = str(exc).lower()
    if "filter" in text or "plugin" in text:
        return (
            "The data use a compression filter that is not installed: install hdf5plugin "
            "(pip install hdf5plugin; part of icgd[core])."
        )
    return "The file may be truncated or corrupt: re-copy or re-upload it."


def check_positions_node(node: Any, is_array: bool, name: str, label: str, kind: str) -> None:
    """Before reading the positions at ``name`` in the file or store ``label``: refuse a group
    (``is_array`` false; ``kind``: what the format calls an array) and an array with more
    values than the positions of any scan it reads."""
    if not is_array:
        raise DatasetError(
            f"'{label}': '{name}' is a group, not a positions {kind}", path=label, dataset=name
        )
    if node.size > MAX_POSITION_VALUES:
        raise DatasetError(
            f"'{label}': positions '{name}' have shape {node.shape}, far more values than a "
            "scan's (N, 2) positions; check data.positions_path",
            path=label,
            dataset=name,
        )


def check_positions(
    array: Any, name: str, location: str, counts: tuple[int, ...], path: str
) -> np.ndarray:
    """Validate a positions array: ``(N, 2)`` finite numbers with ``N`` in ``counts``."""
    arr = np.asarray(array)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] not in counts:
        want = " or ".join(f"({n}, 2)" for n in counts)
        raise DatasetError(
            f"{location}: positions '{name}' have shape {arr.shape}; need {want} (y, x) Å, one "
            "row per scan point in row-major order; check data.positions_path",
            path=path,
            dataset=name,
        )
    if arr.dtype.kind not in "uif":
        raise DatasetError(
            f"{location}: positions '{name}' have dtype {arr.dtype}; need numbers in Å",
            path=path,
            dataset=name,
        )
    arr = arr.astype(np.float64)
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise DatasetError(
            f"{location}: positions '{name}' hold {int(bad.sum())} non-finite rows (first: row "
            f"{int(np.argmax(bad))}); repair them or use the raster (data.positions_path = null)",
            path=path,
            dataset=name,
        )
    return arr


def scan_shape_suggestions(n_frames: int, limit: int = 6) -> list[tuple[int, int]]:
    """Near-square ``(Ny, Nx)`` factorisations of ``n_frames``, the squarest first."""
    pairs = []
    for a in range(1, math.isqrt(n_frames) + 1):
        if n_frames % a == 0:
            b = n_frames // a
            if b <= 16 * a:
                pairs.append((a, b))
    pairs.sort(key=lambda p: p[1] / p[0])
    out: list[tuple[int, int]] = []
    for a, b in pairs[: limit // 2 + 1]:
        out.append((a, b))
        if a != b:
            out.append((b, a))
    return out[:limit]


def human_bytes(n: int) -> str:
    """``n`` bytes for messages: GiB from 1 GiB up, else bytes."""
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n} bytes"


def physical_memory_bytes() -> int | None:
    """Installed memory of this machine, or none when the platform does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None
