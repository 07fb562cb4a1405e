"""EMPAD (Electron Microscope Pixel Array Detector): an ``.xml`` acquisition file and the
``.raw`` frames it names.

The ``.raw`` holds little-endian float32 frames of 130 rows × 128 columns, one after the other;
the last 2 rows of each frame are the detector's metadata, not pixels, and are dropped: the
patterns are 128 × 128. The ``.xml`` (root element ``<root>``) names the raw file
(``<raw_file filename="…"/>``) and the scan: ``<pix_x>``/``<pix_y>`` (older software), else
``<scan_parameters mode="acquire">`` ``<scan_resolution_x>``/``<scan_resolution_y>``, or
``<scan_parameters><series_count>`` for a frame stack. Where present: ``iom_measurements/
high_voltage`` (V), ``nominal_camera_length`` (m), ``full_scan_field_of_view`` ``x``/``y`` (m;
older files: ``get_full_scan_field_of_view`` as ``(x, y)``), ``scan_rotation``,
``exposure_time``. Frames follow the scan row by row (x fastest): the datacube is
``(scan_y, scan_x, 130, 128)``.

The reader opens the ``.xml``; the raw file it names must be a plain name (no folder, no
``..``) of a regular, non-symlinked file beside it (:func:`icgd_core.io.fileset.check_fileset`
further checks it is one of the dataset's declared files). The XML is at most 1 MiB and may
declare no DOCTYPE or entity.
"""

from __future__ import annotations

import math
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icgd_core.config import AxisOrder, DataConfig
from icgd_core.io._reader_format import ReaderFormat
from icgd_core.io._source import FrameSource
from icgd_core.io.errors import DatasetError
from icgd_core.io.layout import resolve_axis_order

__all__ = [
    "EMPAD_FRAME_ROWS",
    "EMPAD_PATTERN_SHAPE",
    "EmpadXml",
    "ReaderFormat",
    "looks_like_empad_xml",
    "open_empad",
    "parse_empad_xml",
    "raw_path",
]

EMPAD_PATTERN_SHAPE = (128, 128)
EMPAD_FRAME_ROWS = 130  # 128 rows of pixels + 2 rows of metadata
_DTYPE = np.dtype("<f4")
_FRAME_BYTES = EMPAD_FRAME_ROWS * EMPAD_PATTERN_SHAPE[1] * _DTYPE.itemsize
_MAX_XML_BYTES = 1 << 20


def looks_like_empad_xml(head: bytes) -> bool:
    """Whether the first bytes of an ``.xml`` are an EMPAD acquisition file's."""
    text = head.lstrip(b"\xef\xbb\xbf").lstrip()
    return text.startswith(b"<") and b"<root" in text[:4096]


@dataclass(frozen=True)
class EmpadXml:
    """What an EMPAD ``.xml`` says."""

    path: str
    raw_filename: str
    scan_shape: tuple[int, int] | None
    """``(Ny, Nx)``; none for a frame stack (``series_count``)."""
    series_count: int | None
    metadata: dict[str, Any] = field(default_factory=dict)
    header: dict[str, Any] = field(default_factory=dict)


def _bad(path: str, what: str) -> DatasetError:
    return DatasetError(
        f"'{path}': {what}; give the EMPAD acquisition .xml as the software wrote it (it names "
        "the .raw beside it)",
        path=path,
    )


def _float(node: ET.Element | None) -> float | None:
    if node is None or node.text is None:
        return None
    try:
        value = float(node.text.strip())
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def _int(node: ET.Element | None) -> int | None:
    value = _float(node)
    return int(value) if value is not None and value == int(value) and value > 0 else None


def parse_empad_xml(raw: bytes, *, path: str = "<bytes>") -> EmpadXml:
    """Parse an EMPAD acquisition ``.xml`` (its raw file name, scan and optics)."""
    if len(raw) > _MAX_XML_BYTES:
        raise _bad(path, f"{len(raw)} bytes is far more than an EMPAD .xml holds")
    if b"<!DOCTYPE" in raw.upper() or b"<!ENTITY" in raw.upper():
        raise _bad(path, "the XML declares a DOCTYPE or entities, which an EMPAD .xml never does")
    try:
        root = ET.fromstring(raw)
    except ET.ParseError as exc:
        raise _bad(path, f"not well-formed XML ({exc})") from exc
    if root.tag != "root":
        raise _bad(path, f"the root element is <{root.tag}>, not the <root> of an EMPAD .xml")
    raw_file = root.find("raw_file")
    name = None if raw_file is None else raw_file.get("filename")
    if not name:
        raise _bad(path, 'no <raw_file filename="…"/> names the frames')
    if (
        name in (".", "..")
        or any(c in name for c in ("/", "\\", "\0", ":"))
        or name != name.strip()
    ):
        raise DatasetError(
            f"'{path}': <raw_file filename={name!r}> is not a plain file name in the .xml's "
            "folder; data outside the uploaded files are never read: put the .raw beside the "
            ".xml under the name the .xml gives",
            path=path,
        )
    header: dict[str, Any] = {"raw_file": name}
    series = None
    scan = None
    pix_x, pix_y = _int(root.find("pix_x")), _int(root.find("pix_y"))
    acquire = root.find("scan_parameters[@mode='acquire']")
    if acquire is None:
        acquire = root.find("scan_parameters")
    series_node = root.find("scan_parameters/series_count")
    if series_node is not None and _int(series_node):
        series = _int(series_node)
        header["series_count"] = series
    elif pix_x and pix_y:
        scan = (pix_y, pix_x)
        header.update(pix_x=pix_x, pix_y=pix_y)
    elif acquire is not None and _int(acquire.find("scan_resolution_x")):
        rx, ry = _int(acquire.find("scan_resolution_x")), _int(acquire.find("scan_resolution_y"))
        if rx and ry:
            scan = (ry, rx)
            header.update(scan_resolution_x=rx, scan_resolution_y=ry)
    found: dict[str, Any] = {"detector": "EMPAD"}
    iom = root.find("iom_measurements")
    if iom is not None:
        voltage = _float(iom.find("high_voltage"))
        if voltage is not None and voltage > 0:
            found["energy_eV"] = voltage
        camera = _float(iom.find("nominal_camera_length"))
        if camera is not None and camera > 0:
            found["camera_length_mm"] = camera * 1e3
        rotation = _float(iom.find("scan_rotation"))
        if rotation is not None:
            header["scan_rotation"] = rotation
        fov = iom.find("full_scan_field_of_view")
        fov_x = _float(None if fov is None else fov.find("x"))
        fov_y = _float(None if fov is None else fov.find("y"))
        old = iom.find("get_full_scan_field_of_view")
        if fov_x is None and old is not None and old.text:
            numbers = re.findall(r"[-+]?\d*\.?\d+(?:[eE][-+]?\d+)?", old.text)
            if len(numbers) >= 2:
                fov_x, fov_y = float(numbers[0]), float(numbers[1])
        if fov_x and fov_y:
            header["full_scan_field_of_view_m"] = [fov_x, fov_y]
            if scan is not None:
                step_x, step_y = fov_x / scan[1] * 1e10, fov_y / scan[0] * 1e10
                found["scan_step_A"] = step_x
                if not math.isclose(step_x, step_y, rel_tol=1e-3):
                    found["scan_step_y_A"] = step_y
        pixel = _float(iom.find("calibrated_pixelsize"))
        if pixel is not None:
            header["calibrated_pixelsize"] = pixel
    exposure = _float(root.find("exposure_time"))
    if exposure is not None:
        header["exposure_time"] = exposure
    version = root.find("software_version")
    if version is not None and version.text:
        header["software_version"] = version.text.strip()
    return EmpadXml(path, name, scan, series, found, header)


def raw_path(xml_path: str | Path, parsed: EmpadXml) -> Path:
    """The ``.raw`` the ``.xml`` names, beside it: a regular, non-symlinked file."""
    xml_path = Path(xml_path)
    candidate = xml_path.parent / parsed.raw_filename
    if candidate.is_symlink():
        raise DatasetError(
            f"'{xml_path}': its frames file '{parsed.raw_filename}' is a symbolic link; data "
            "outside the uploaded files are never read: upload the .raw itself",
            path=str(xml_path),
        )
    if not candidate.exists():
        raise DatasetError(
            f"'{xml_path}' names the frames file '{parsed.raw_filename}', which is not beside "
            "it: upload the .raw in the same dataset under that name",
            path=str(xml_path),
        )
    if not candidate.is_file() or candidate.resolve().parent != xml_path.resolve().parent:
        raise DatasetError(
            f"'{xml_path}': '{parsed.raw_filename}' is not a regular file beside the .xml",
            path=str(xml_path),
        )
    return candidate


def read_empad_xml(path: str | Path) -> EmpadXml:
    """Parse the ``.xml`` at ``path`` (at most 1 MiB)."""
    size = os.path.getsize(path)
    if size > _MAX_XML_BYTES:
        raise _bad(str(path), f"{size} bytes is far more than an EMPAD .xml holds")
    with open(path, "rb") as fh:
        return parse_empad_xml(fh.read(), path=str(path))


def open_empad(path: str, data: DataConfig) -> FrameSource:
    """Memory-map the frames of the ``.raw`` an EMPAD ``.xml`` names (metadata rows dropped)."""
    parsed = read_empad_xml(path)
    raw = raw_path(path, parsed)
    if data.positions_path is not None:
        raise DatasetError(
            f"'{path}': an EMPAD acquisition holds no positions, so data.positions_path "
            f"('{data.positions_path}') cannot be read from it; set it to null (the raster)",
            path=path,
        )
    size = raw.stat().st_size
    n_frames, remainder = divmod(size, _FRAME_BYTES)
    if remainder or n_frames == 0:
        raise DatasetError(
            f"'{raw}': {size} bytes is {n_frames} EMPAD frames of {_FRAME_BYTES} bytes "
            f"({EMPAD_FRAME_ROWS}×{EMPAD_PATTERN_SHAPE[1]} float32) plus {remainder} bytes of "
            f"frame {n_frames}, which starts at byte offset {n_frames * _FRAME_BYTES}: the file "
            "is truncated or not EMPAD frames; re-copy it",
            path=str(raw),
        )
    expected = parsed.series_count or (
        None if parsed.scan_shape is None else math.prod(parsed.scan_shape)
    )
    if expected is not None and expected != n_frames:
        what = "the truncated .raw" if n_frames < expected else "a .raw of another acquisition"
        raise DatasetError(
            f"'{path}' declares {expected} frames (scan {parsed.scan_shape or parsed.series_count}"
            f") but '{raw.name}' holds {n_frames} ({size} bytes): this is {what}; pair the .xml "
            "with its own .raw (re-copy it)",
            path=path,
        )
    location = f"EMPAD '{path}' (frames in '{raw.name}')"
    ky, kx = EMPAD_PATTERN_SHAPE
    order = resolve_axis_order(
        (n_frames, ky, kx),
        data.axis_order,
        None,
        location=location,
        path=path,
        fixed=AxisOrder.FRAMES_FIRST,
    )
    records = np.memmap(raw, dtype=_DTYPE, mode="r", shape=(n_frames, EMPAD_FRAME_ROWS, kx))

    def read_frames(start: int, stop: int) -> np.ndarray:
        return np.array(records[start:stop, :ky, :])

    def describe() -> dict[str, Any]:
        layout = {"order": AxisOrder.FRAMES_FIRST.value, "source": "EMPAD: frames follow the scan"}
        return {"metadata": dict(parsed.metadata), "header": {"empad": parsed.header},
                "layout": layout}  # fmt: skip

    return FrameSource(
        format=ReaderFormat.EMPAD,
        path=path,
        location=location,
        array=None,
        shape=(n_frames, ky, kx),
        dtype=_DTYPE,
        read_frames=read_frames,
        read_positions=lambda name: None,
        size_bytes=os.path.getsize(path) + size,
        axis_order=order,
        detector_transform=data.detector_transform,
        declared_scan_shape=parsed.scan_shape,
        declared_scan_source="EMPAD .xml",
        describe=describe,
    )
