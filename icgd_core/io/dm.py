"""Gatan Digital Micrograph DM3/DM4 files: the 3D/4D image of a 4D-STEM acquisition.

Written by hand (the maintained readers are GPL-3, which a BSD-3 project cannot depend on):
only the tag tree is walked, and only what the loader needs is taken from it: the image data's
byte offset, element type and dimensions, its calibrations, and a few microscope settings.
The frames are then memory-mapped with NumPy; no pixel is read while parsing.

Layout (all structure integers big-endian; DM3 uses 4-byte sizes, DM4 8-byte)::

    version (4 bytes: 3 or 4), root size (4 | 8), byte order of the data (4: 1 = little endian)
    root group: sorted (1), open (1), tag count (4 | 8), tags...
    tag: kind (1: 20 group, 21 data), name length (2), name, [DM4: tag size (8)]
      group: sorted (1), open (1), tag count (4 | 8), tags...
      data:  "%%%%", info count (4 | 8), info words (4 | 8 each), the value

``ImageList`` holds the images (the first is usually an RGB thumbnail); each has
``ImageData/{Data, DataType, Dimensions, Calibrations/Dimension}`` and ``ImageTags``.
``Dimensions`` lists the sizes fastest first: for Gatan's 4D-STEM (STEMx) stacks
``[det_x, det_y, scan_x, scan_y]`` (the calibrations of dimensions 0–1 are reciprocal or
angular, 2–3 lengths), so in C order the array is ``(scan_y, scan_x, det_y, det_x)``: the
project's datacube order. Calibration units that say otherwise (lengths first) select
``det_det_scan_scan``; a 3D image is a frame stack ``(frames, det_y, det_x)`` that needs
``data.scan_shape``. Bounded: at most 32 nested groups, 200 000 tags, 64 info words, and
every size is checked against the file before anything is read or mapped.
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np

from icgd_core.config import AxisOrder, DataConfig
from icgd_core.io._reader_format import ReaderFormat
from icgd_core.io._source import FrameSource
from icgd_core.io.errors import DatasetError
from icgd_core.io.layout import LayoutHint, classify_axis, hint_from_axis_names, resolve_axis_order

__all__ = ["DmArray", "looks_like_dm", "open_dm", "parse_dm_tags"]

_MAX_DEPTH = 32
_MAX_TAGS = 200_000
_MAX_INFO = 64
_MAX_VALUE_BYTES = 4096  # arrays up to this size are read as values (units, names); larger are data
_SIMPLE = {2: "i2", 3: "i4", 4: "u2", 5: "u4", 6: "f4", 7: "f8", 8: "u1", 9: "i1", 10: "u1",
           11: "i8", 12: "u8"}  # fmt: skip
_GROUP, _DATA = 20, 21
_STRUCT, _STRING, _ARRAY = 15, 18, 20
# ImageData/DataType → dtype (Gatan's image data types)
_IMAGE_TYPES = {1: "i2", 2: "f4", 6: "u1", 7: "i4", 9: "i1", 10: "u2", 11: "u4", 12: "f8",
                39: "i8", 40: "u8"}  # fmt: skip
_UNSUPPORTED_TYPES = {3: "complex64", 13: "complex128", 14: "binary", 23: "RGB"}


@dataclass(frozen=True)
class DmArray:
    """A large array in the file, not read: where it is and what it holds."""

    offset: int
    """Byte offset of the first element."""
    count: int
    dtype: np.dtype


def looks_like_dm(head: bytes) -> bool:
    """Whether the first 16 bytes are a DM3 or DM4 header (version, size, byte order 0|1)."""
    if len(head) < 16:
        return False
    version = struct.unpack(">I", head[:4])[0]
    if version == 3:
        order = struct.unpack(">I", head[8:12])[0]
    elif version == 4:
        order = struct.unpack(">I", head[12:16])[0]
    else:
        return False
    return order in (0, 1)


class _Parser:
    """Walks the tag tree of one open file; every read is bounded by the file's size."""

    def __init__(self, fh: BinaryIO, size: int, path: str) -> None:
        self.fh, self.size, self.path = fh, size, path
        self.tags = self.version = 0
        head = self._read(16, "the DM header")
        self.version = struct.unpack(">I", head[:4])[0]
        if self.version not in (3, 4):
            raise self._bad(0, f"version {self.version}, not 3 or 4")
        self.word = ">I" if self.version == 3 else ">Q"
        self.wsize = 4 if self.version == 3 else 8
        order_at = 8 if self.version == 3 else 12
        order = struct.unpack(">I", head[order_at : order_at + 4])[0]
        if order not in (0, 1):
            raise self._bad(order_at, f"byte order {order}, not 0 (big) or 1 (little endian)")
        self.endian = "<" if order == 1 else ">"
        self.fh.seek(order_at + 4)

    def _bad(self, offset: int, what: str) -> DatasetError:
        return DatasetError(
            f"'{self.path}': the DM{self.version or ''} tag tree at byte offset "
            f"{offset}: {what}; the file is truncated or corrupt: re-copy it, or export the "
            "data from Digital Micrograph again",
            path=self.path,
        )

    def _read(self, n: int, what: str) -> bytes:
        at = self.fh.tell()
        if n < 0 or at + n > self.size:
            raise self._bad(at, f"{what} needs {n} bytes but the file ends at byte {self.size}")
        return self.fh.read(n)

    def _words(self, n: int, what: str) -> tuple[int, ...]:
        return struct.unpack(f">{n}{self.word[1]}", self._read(n * self.wsize, what))

    def group(self, depth: int) -> dict[str, Any]:
        at = self.fh.tell()
        if depth > _MAX_DEPTH:
            raise self._bad(at, f"groups nested deeper than {_MAX_DEPTH}")
        self._read(2, "a group header")
        (count,) = self._words(1, "a group's tag count")
        if count > _MAX_TAGS or self.tags + count > _MAX_TAGS:
            raise self._bad(at, f"{count} tags, more than the {_MAX_TAGS} this reader reads")
        out: dict[str, Any] = {}
        for i in range(count):
            self.tags += 1
            kind_at = self.fh.tell()
            kind, length = struct.unpack(">BH", self._read(3, "a tag header"))
            name = self._read(length, "a tag name").decode("latin-1") if length else f"[{i}]"
            if self.version == 4:
                self._words(1, "a tag size")
            if kind == _GROUP:
                out[name] = self.group(depth + 1)
            elif kind == _DATA:
                out[name] = self.data()
            else:
                raise self._bad(kind_at, f"tag kind {kind}, neither 20 (group) nor 21 (data)")
        return out

    def data(self) -> Any:
        at = self.fh.tell()
        if self._read(4, "a data tag's '%%%%'") != b"%%%%":
            raise self._bad(at, "a data tag does not start with '%%%%'")
        (n,) = self._words(1, "an info count")
        if not 1 <= n <= _MAX_INFO:
            raise self._bad(at, f"{n} info words (1–{_MAX_INFO} expected)")
        info = self._words(n, "the info words")
        kind = info[0]
        if kind in _SIMPLE:
            return self._scalar(_SIMPLE[kind])
        if kind == _STRING and n >= 2:
            return self._skip(info[1] * 2, "a string")
        if kind == _STRUCT and n >= 3:
            fields = [info[4 + 2 * k] for k in range(info[2]) if 4 + 2 * k < n]
            return tuple(self._scalar(_SIMPLE[f]) for f in self._simple(fields, at))
        if kind == _ARRAY and n >= 3:
            if info[1] == _STRUCT:
                fields = [info[5 + 2 * k] for k in range(info[3]) if 5 + 2 * k < n]
                item = sum(np.dtype(_SIMPLE[f]).itemsize for f in self._simple(fields, at))
                return self._skip(info[-1] * item, "an array of structs")
            (elem,) = self._simple([info[1]], at)
            dtype = np.dtype(self.endian + _SIMPLE[elem])
            count = info[2]
            if count * dtype.itemsize <= _MAX_VALUE_BYTES:
                return self._values(_SIMPLE[elem], count)
            offset = self.fh.tell()
            self._skip(count * dtype.itemsize, "an array")
            return DmArray(offset, count, dtype)
        raise self._bad(at, f"info words {info[:4]} name no type this reader knows")

    def _simple(self, fields: list[int], at: int) -> list[int]:
        for f in fields:
            if f not in _SIMPLE:
                raise self._bad(at, f"element type {f} is not a number type")
        return fields

    def _values(self, code: str, count: int) -> np.ndarray:
        dtype = np.dtype(self.endian + code)
        return np.frombuffer(self._read(count * dtype.itemsize, "a tag value"), dtype=dtype)

    def _scalar(self, code: str) -> int | float:
        value: np.generic = self._values(code, 1)[0]
        if value.dtype == np.float32:  # its shortest decimal (0.8, not 0.800000011920929)
            return float(str(value))
        item: int | float = value.item()
        return item

    def _skip(self, n: int, what: str) -> None:
        at = self.fh.tell()
        if n < 0 or at + n > self.size:
            raise self._bad(at, f"{what} of {n} bytes runs past the end of the file ({self.size})")
        self.fh.seek(at + n)
        return None


def parse_dm_tags(fh: BinaryIO, size: int, path: str) -> tuple[int, str, dict[str, Any]]:
    """``(version, byte order '<' | '>', root group)`` of the DM3/DM4 file open as ``fh``
    (``size`` bytes). Groups are dicts (unnamed tags keyed ``[i]``), numbers Python values,
    small arrays NumPy arrays, large arrays :class:`DmArray` (never read)."""
    parser = _Parser(fh, size, path)
    return parser.version, parser.endian, parser.group(0)


def _text(value: object) -> str | None:
    """A DM text tag (an array of UTF-16 code units) as a string."""
    if isinstance(value, np.ndarray) and value.dtype.kind in "ui" and value.ndim == 1:
        return "".join(chr(int(c)) for c in value if 0 < int(c) < 0x110000).strip()
    return None


def _number(value: object) -> float | None:
    if isinstance(value, list) and len(value) == 1:
        value = value[0]
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


@dataclass(frozen=True)
class _Image:
    index: int
    array: DmArray
    dims: tuple[int, ...]
    """Fastest first, as Gatan lists them."""
    dtype: np.dtype
    calibrations: list[tuple[float | None, str | None]]
    """(scale, units) per entry of ``dims``."""
    tags: dict[str, Any]


def _images(root: dict[str, Any], path: str, endian: str) -> list[_Image]:
    images = []
    for index, (_, image) in enumerate((root.get("ImageList") or {}).items()):
        data = image.get("ImageData") if isinstance(image, dict) else None
        if not isinstance(data, dict) or not isinstance(data.get("Data"), DmArray):
            continue
        dims_group = data.get("Dimensions") or {}
        dims = tuple(int(v) for v in dims_group.values() if isinstance(v, int))
        code = data.get("DataType")
        if code in _UNSUPPORTED_TYPES:
            if len(dims) >= 3:
                raise DatasetError(
                    f"'{path}': image {index} holds {_UNSUPPORTED_TYPES[code]} data: recognised "
                    "but not detector intensities; export the raw counts",
                    path=path,
                )
            continue
        if code not in _IMAGE_TYPES:
            continue
        calibrations = []
        cal = ((data.get("Calibrations") or {}).get("Dimension")) or {}
        for _, entry in cal.items():
            entry = entry if isinstance(entry, dict) else {}
            calibrations.append((_number(entry.get("Scale")), _text(entry.get("Units"))))
        dtype = np.dtype(endian + _IMAGE_TYPES[code])
        images.append(_Image(index, data["Data"], dims, dtype, calibrations,
                             image.get("ImageTags") or {}))  # fmt: skip
    return images


def _pick(images: list[_Image], path: str) -> _Image:
    stacks = [im for im in images if len(im.dims) in (3, 4)]
    if not stacks:
        shapes = ", ".join(str(im.dims[::-1]) for im in images) or "none"
        raise DatasetError(
            f"'{path}': the DM file holds no 3D or 4D image (images: {shapes}); a 4D-STEM "
            "dataset is one (scan_y, scan_x, det_y, det_x) image: export the 4D stack",
            path=path,
        )
    if len(stacks) > 1:
        raise DatasetError(
            f"'{path}': the DM file holds {len(stacks)} 3D/4D images; which holds the patterns "
            "is ambiguous: save the 4D stack alone",
            path=path,
        )
    return stacks[0]


def _hint(image: _Image) -> LayoutHint:
    rank = len(image.dims)
    units = [u for _, u in image.calibrations][:rank]
    if len(units) == rank:
        classes = [classify_axis(None, u) for u in units[::-1]]  # to C order
        hint = hint_from_axis_names(image.dims[::-1], classes, "DM calibration units")
        if hint is not None:
            return hint
    if rank == 4:
        return LayoutHint(AxisOrder.SCAN_SCAN_DET_DET, "Gatan 4D-STEM order (detector fastest)")
    return LayoutHint(AxisOrder.FRAMES_FIRST, "DM 3D image: a stack of frames")


def _tag(tags: dict[str, Any], *names: str) -> object:
    node: Any = tags
    for name in names:
        if not isinstance(node, dict) or name not in node:
            return None
        node = node[name]
    return node


_LENGTH_A = {"nm": 10.0, "µm": 1e4, "um": 1e4, "å": 1.0, "a": 1.0, "pm": 0.01}
_INV_A = {"1/nm": 0.1, "1/å": 1.0, "1/a": 1.0, "1/pm": 100.0}


def _describe(image: _Image, order: AxisOrder, version: int) -> dict[str, Any]:
    found: dict[str, Any] = {"detector": "Gatan (DM)"}
    header: dict[str, Any] = {"version": version, "image": image.index,
                              "dimensions": list(image.dims)}  # fmt: skip
    header["calibrations"] = [{"scale": s, "units": u} for s, u in image.calibrations]
    voltage = _number(_tag(image.tags, "Microscope Info", "Voltage"))
    if voltage is not None and voltage > 0:
        found["energy_eV"] = voltage
    camera = _number(_tag(image.tags, "Microscope Info", "STEM Camera Length"))
    if camera is not None and camera > 0:
        found["camera_length_mm"] = camera
    name = _text(_tag(image.tags, "Acquisition", "Device", "Name"))
    if name:
        found["detector"] = name
    rank = len(image.dims)
    det_first = order in (AxisOrder.DET_DET_SCAN_SCAN, AxisOrder.FRAMES_LAST)
    det = (rank - 2, rank - 1) if det_first else (0, 1)  # Gatan's order: fastest first
    scan = (0, 1) if det_first else (2, 3)
    for k in det:
        if k < len(image.calibrations):
            scale, units = image.calibrations[k]
            u = (units or "").lower()
            if scale and u == "mrad":
                found.setdefault("detector_pixel_mrad", abs(scale))
            elif scale and u in _INV_A:
                found.setdefault("detector_pixel_invA", abs(scale) * _INV_A[u])
    if rank == 4:
        for k in scan:
            scale, units = image.calibrations[k] if k < len(image.calibrations) else (None, None)
            u = (units or "").lower()
            if scale and u in _LENGTH_A:
                found.setdefault("scan_step_A", abs(scale) * _LENGTH_A[u])
    layout = {"order": order.value, "source": _hint(image).source}
    return {"metadata": found, "header": {"dm": header}, "layout": layout}


def open_dm(path: str, data: DataConfig) -> FrameSource:
    """Memory-map the 3D/4D image of a DM3/DM4 file after walking its tag tree."""
    path = str(path)
    if data.positions_path is not None:
        raise DatasetError(
            f"'{path}': a DM file holds no positions, so data.positions_path "
            f"('{data.positions_path}') cannot be read from it; set it to null (the raster)",
            path=path,
        )
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        version, endian, root = parse_dm_tags(fh, size, path)
    image = _pick(_images(root, path, endian), path)
    shape = image.dims[::-1]
    if min(shape) < 1:
        raise DatasetError(
            f"'{path}': image {image.index} declares dimensions {image.dims}, one of them empty; "
            "the header is corrupt: export the data again",
            path=path,
        )
    need = math.prod(shape) * image.dtype.itemsize
    have = image.array.count * image.array.dtype.itemsize
    if need != have:
        raise DatasetError(
            f"'{path}': image {image.index} declares dimensions {image.dims} of {image.dtype} "
            f"({need} bytes) but its data at byte offset {image.array.offset} hold {have} "
            "bytes: the header is corrupt; export the data again",
            path=path,
        )
    location = f"DM{version} '{path}' (image {image.index})"
    order = resolve_axis_order(shape, data.axis_order, _hint(image), location=location, path=path)
    array = np.memmap(path, dtype=image.dtype, mode="r", offset=image.array.offset, shape=shape)
    return FrameSource(
        format=ReaderFormat.DM,
        path=path,
        location=location,
        array=array,
        read_positions=lambda name: None,
        size_bytes=size,
        axis_order=order,
        detector_transform=data.detector_transform,
        describe=lambda: _describe(image, order, version),
    )
