"""Axis order of a stored array and the detector's orientation: from the stored layout to the
loader's ``(frames, det_y, det_x)`` / ``(scan_y, scan_x, det_y, det_x)``.

Velox EMD (and other frames-last writers) store ``(det_y, det_x, frames)``: read as
frames-first, a 64×64×16 cube would pass as 64 frames of 64×16. The order is therefore taken
from the file's own metadata where it has some (:class:`LayoutHint`); without metadata, a
shape whose reading is ambiguous is refused with a message naming ``data.axis_order``.
"""

import re
from dataclasses import dataclass

import numpy as np

from icgd_core.config import AxisOrder, DetectorTransform
from icgd_core.io.errors import DatasetError

__all__ = [
    "LayoutHint",
    "apply_detector_transform",
    "classify_axis",
    "hint_from_axis_names",
    "is_frames_first",
    "logical_shape",
    "resolve_axis_order",
    "transformed_frame_shape",
]

MIN_DETECTOR_PX = 8
MAX_DETECTOR_PX = 4096
_FRAMES_FIRST_ORDERS = (AxisOrder.FRAMES_FIRST, AxisOrder.SCAN_SCAN_DET_DET)
_RANK = {
    AxisOrder.FRAMES_FIRST: 3,
    AxisOrder.FRAMES_LAST: 3,
    AxisOrder.SCAN_SCAN_DET_DET: 4,
    AxisOrder.DET_DET_SCAN_SCAN: 4,
}
# Axis names as writers spell them (compared lower-case, without '_', '-', ' ' and a unit in
# brackets): EMD 1.0 / py4DSTEM / prismatic ``dimN`` names, HDF5 dimension labels.
_FRAME_NAMES = {
    "frame", "frames", "framenumber", "frameindex", "n", "index", "time", "t", "stack",
    "probe", "probeposition", "position", "positions", "scanposition", "scanpoint", "scan",
}  # fmt: skip
_SCAN_NAMES = {
    "rx", "ry", "scanx", "scany", "scanrow", "scancolumn", "probex", "probey", "realx",
    "realy", "navx", "navy",
}  # fmt: skip
_DET_NAMES = {
    "qx", "qy", "kx", "ky", "detx", "dety", "detectorx", "detectory", "detectorrow",
    "detectorcolumn", "thetax", "thetay", "sigx", "sigy",
}  # fmt: skip


@dataclass(frozen=True)
class LayoutHint:
    """What a file's metadata says about its axis order."""

    order: AxisOrder | None
    """The order the metadata determines; none when it says nothing conclusive."""
    source: str
    """Where it was read, for messages (``Velox metadata``, ``EMD 1.0 dim1..dim3``)."""
    contradiction: str | None = None
    """Set when the metadata contradicts itself or the shape: the file is refused."""


def classify_axis(name: str | None, units: str | None = None) -> str | None:
    """``'frame'``, ``'scan'``, ``'det'`` or none for an axis's name (and units)."""
    key = re.sub(r"\[.*?\]|\(.*?\)|[\s_\-]", "", (name or "").lower())
    if key in _FRAME_NAMES:
        return "frame"
    if key in _SCAN_NAMES:
        return "scan"
    if key in _DET_NAMES:
        return "det"
    u = re.sub(r"[\s\[\]_]", "", (units or "").lower())
    if not u:
        return None
    if u.startswith("1/") or u in {"mrad", "rad", "nm^-1", "a^-1", "å^-1", "1/a"}:
        return "det"
    if u in {"nm", "a", "å", "angstrom", "m", "um", "µm", "pm"}:
        return "scan"
    return None


def hint_from_axis_names(
    shape: tuple[int, ...], classes: list[str | None], source: str
) -> LayoutHint | None:
    """The order that per-axis classes (from :func:`classify_axis`) determine; none when they
    say nothing. A 3D stack's flattened scan axis counts as frames."""
    if not any(classes):
        return None
    rank = len(shape)
    if rank == 3:
        classes = ["frame" if c == "scan" else c for c in classes]
        candidates = {
            AxisOrder.FRAMES_FIRST: ["frame", "det", "det"],
            AxisOrder.FRAMES_LAST: ["det", "det", "frame"],
        }
    elif rank == 4:
        candidates = {
            AxisOrder.SCAN_SCAN_DET_DET: ["scan", "scan", "det", "det"],
            AxisOrder.DET_DET_SCAN_SCAN: ["det", "det", "scan", "scan"],
        }
    else:
        return None
    fits = [
        order
        for order, want in candidates.items()
        if all(c is None or c == w for c, w in zip(classes, want, strict=True))
    ]
    named = ", ".join(f"axis {i}: {c or '?'}" for i, c in enumerate(classes))
    if len(fits) == 1:
        return LayoutHint(fits[0], source)
    if not fits:
        return LayoutHint(
            None, source, f"{source} names the axes ({named}) in an order no layout has"
        )
    return None


def _ambiguity(shape: tuple[int, ...]) -> tuple[str, AxisOrder] | None:
    """Without metadata: a reason and the likelier order when the default reading is in doubt
    (the other reading gives square frames of a detector's size)."""

    def detector(n: int) -> bool:
        return MIN_DETECTOR_PX <= n <= MAX_DETECTOR_PX

    if not detector(shape[0]):
        return None
    if len(shape) == 3:
        a, b, c = shape
        if a == b == c:
            return (
                f"a {a}×{b}×{c} cube reads as {a} frames of {b}×{c} or as {c} frames of {a}×{b}",
                AxisOrder.FRAMES_LAST,
            )
        if a == b and b != c:
            return (
                f"read frames first it gives {a} frames of {b}×{c} pixels (not square), read "
                f"frames last {c} frames of {a}×{b} (square, as Velox EMD stores them)",
                AxisOrder.FRAMES_LAST,
            )
    if len(shape) == 4:
        a, b, c, d = shape
        if c != d and a == b:
            return (
                f"read scan first it gives {c}×{d}-pixel patterns (not square), read detector "
                f"first {a}×{b} (square)",
                AxisOrder.DET_DET_SCAN_SCAN,
            )
    return None


def resolve_axis_order(
    shape: tuple[int, ...],
    requested: AxisOrder,
    hint: LayoutHint | None,
    *,
    location: str,
    path: str,
    dataset: str | None = None,
    fixed: AxisOrder | None = None,
) -> AxisOrder:
    """The concrete axis order of an array of ``shape`` (as stored).

    ``requested`` (``data.axis_order``) wins when it is not ``auto``; else the metadata's
    ``hint``; else the stored order is frames (scan) first unless the shape makes that
    reading doubtful, which is refused. ``fixed``: the only order the format can have (Merlin).
    """
    rank = len(shape)
    if rank not in (3, 4):
        return AxisOrder.FRAMES_FIRST  # FrameSource names the wrong rank
    orders = " or ".join(o.value for o, r in _RANK.items() if r == rank)
    default = AxisOrder.FRAMES_FIRST if rank == 3 else AxisOrder.SCAN_SCAN_DET_DET
    if requested is not AxisOrder.AUTO:
        if _RANK[requested] != rank:
            raise DatasetError(
                f"{location}: data.axis_order = {requested.value} is for {_RANK[requested]}D "
                f"arrays but the data have shape {shape} ({rank}D); use {orders} or auto",
                path=path,
                dataset=dataset,
            )
        if fixed is not None and requested is not fixed:
            raise DatasetError(
                f"{location}: the format stores frames as {fixed.value}, so data.axis_order = "
                f"{requested.value} cannot apply; set it to auto or {fixed.value}",
                path=path,
                dataset=dataset,
            )
        return requested
    if fixed is not None:
        return fixed
    if hint is not None:
        if hint.contradiction is not None:
            raise DatasetError(
                f"{location} (shape {shape}): {hint.contradiction}; set data.axis_order to "
                f"the file's layout ({orders})",
                path=path,
                dataset=dataset,
            )
        if hint.order is not None:
            return hint.order
    doubt = _ambiguity(shape)
    if doubt is not None:
        reason, likely = doubt
        raise DatasetError(
            f"{location}: the axis order of shape {shape} is ambiguous and the file carries no "
            f"metadata naming its axes: {reason}. Set data.axis_order = {likely.value} if the "
            f"array is stored that way, or {default.value}",
            path=path,
            dataset=dataset,
        )
    return default


def logical_shape(shape: tuple[int, ...], order: AxisOrder) -> tuple[int, ...]:
    """The stored ``shape`` in the loader's order (frames or scan first)."""
    if order is AxisOrder.FRAMES_LAST:
        return shape[2], shape[0], shape[1]
    if order is AxisOrder.DET_DET_SCAN_SCAN:
        return shape[2], shape[3], shape[0], shape[1]
    return tuple(shape)


def is_frames_first(order: AxisOrder) -> bool:
    """Whether ``order`` stores frames (scan points) on the leading axes."""
    return order in _FRAMES_FIRST_ORDERS


_SWAPS = {DetectorTransform.TRANSPOSE, DetectorTransform.ANTITRANSPOSE,
          DetectorTransform.ROTATE_90, DetectorTransform.ROTATE_270}  # fmt: skip


def transformed_frame_shape(
    frame_shape: tuple[int, int], transform: DetectorTransform
) -> tuple[int, int]:
    """``(det_y, det_x)`` after ``transform``."""
    ky, kx = frame_shape
    return (kx, ky) if transform in _SWAPS else (ky, kx)


def apply_detector_transform(frames: np.ndarray, transform: DetectorTransform) -> np.ndarray:
    """``transform`` applied to each frame of ``(n, det_y, det_x)`` (a view where possible)."""
    t = DetectorTransform(transform)
    if t is DetectorTransform.IDENTITY:
        return frames
    if t is DetectorTransform.FLIP_ROWS:
        return frames[:, ::-1, :]
    if t is DetectorTransform.FLIP_COLUMNS:
        return frames[:, :, ::-1]
    if t is DetectorTransform.ROTATE_180:
        return frames[:, ::-1, ::-1]
    if t is DetectorTransform.TRANSPOSE:
        return frames.transpose(0, 2, 1)
    if t is DetectorTransform.ANTITRANSPOSE:
        return frames[:, ::-1, ::-1].transpose(0, 2, 1)
    if t is DetectorTransform.ROTATE_90:
        return np.rot90(frames, 1, axes=(1, 2))
    return np.rot90(frames, -1, axes=(1, 2))  # ROTATE_270
