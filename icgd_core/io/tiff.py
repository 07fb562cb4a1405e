"""TIFF stacks: one frame per page (multi-page TIFF), or an ImageJ hyperstack, through tifffile.

The file is parsed by ``tifffile`` (BSD-3-Clause) from a file object the reader opened itself,
with its multi-file series readers off (:data:`_SINGLE_FILE`), so nothing but the file is read.
The frames are tifffile's first series: a multi-page stack
``(frames, det_y, det_x)``, an ImageJ hyperstack ``(…, det_y, det_x)`` (axes ``TZC`` before
``YX``), or tifffile's own ``shaped`` series. Only uncompressed, strip-organised pages are read
(the bytes each page declares are checked against the file before a frame is read); a
compressed or tiled file is recognised and refused, naming its compression, since the work to
decompress it cannot be bounded from its header.

Scan shape: an ImageJ hyperstack (or a tifffile ``shaped`` series) of rank 4 declares it, the
two leading axes in storage order being ``(scan_y, scan_x)`` (the slower first: ImageJ stores
``T`` outside ``Z`` outside ``C``, so frame ``n = iy * Nx + ix`` is page ``n``); a rank-3 stack
needs ``data.scan_shape``, as a ``.npy`` stack does; ``data.scan_shape`` always wins. A
hyperstack with three scan-like axes is refused as ambiguous.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypedDict

import numpy as np

from icgd_core.config import AxisOrder, DataConfig
from icgd_core.io._reader_format import ReaderFormat
from icgd_core.io._source import MAX_FRAMES, FrameSource
from icgd_core.io.errors import DatasetError
from icgd_core.io.layout import resolve_axis_order

if TYPE_CHECKING:  # imported where a TIFF is opened
    import tifffile

__all__ = ["TIFF_MAGICS", "looks_like_tiff", "open_tiff"]

TIFF_MAGICS = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
"""Classic TIFF and BigTIFF, little- and big-endian."""
_UNCOMPRESSED = 1
_COMPRESSION_NAMES = {
    5: "LZW", 7: "JPEG", 8: "deflate (Adobe)", 32946: "deflate", 32773: "PackBits",
    34712: "JPEG 2000", 50000: "Zstandard", 34925: "LZMA", 50001: "WebP",
}  # fmt: skip


def looks_like_tiff(head: bytes) -> bool:
    """Whether the first bytes are a TIFF or BigTIFF signature."""
    return head[:4] in TIFF_MAGICS


def _refuse(path: str, what: str, fix: str) -> DatasetError:
    return DatasetError(f"'{path}': {what}; {fix}", path=path)


def _check_page(path: str, page: Any, index: int) -> None:
    """Refuse a page the reader cannot bound: missing (tifffile gives None for a page whose
    IFD it could not read), compressed, tiled, several samples per pixel."""
    if page is None:
        raise _refuse(
            path,
            f"TIFF page {index} cannot be read: its image header (IFD) is missing or corrupt",
            "the file is truncated or corrupt: re-copy or re-upload it",
        )
    key = page.keyframe  # a TiffFrame shares its tags with its key page
    code = int(key.compression)
    if code != _UNCOMPRESSED:
        name = _COMPRESSION_NAMES.get(code, f"compression code {code}")
        raise _refuse(
            path,
            f"TIFF page {index} (IFD at byte offset {page.offset}) is compressed with {name}: "
            "recognised but not supported (the decompressed size cannot be bounded from the "
            "header)",
            "save the stack uncompressed (tifffile.imwrite(..., compression=None)), or convert "
            "it to HDF5 or .npy",
        )
    if key.is_tiled:
        raise _refuse(
            path,
            f"TIFF page {index} (IFD at byte offset {page.offset}) is tiled: recognised but "
            "not supported",
            "save one frame per page in strips (the default of tifffile and ImageJ)",
        )
    if int(key.samplesperpixel) != 1 and key.planarconfig != 2:
        raise _refuse(
            path,
            f"TIFF page {index} holds {key.samplesperpixel} samples per pixel (colour), not "
            "detector counts",
            "save grey-scale frames, one per page",
        )


def _check_bytes(path: str, page: Any, index: int, size: int) -> None:
    """Refuse a page whose strips the file does not hold (truncated file, lying header)."""
    for offset, count in zip(page.dataoffsets, page.databytecounts, strict=False):
        if offset + count > size:
            raise _refuse(
                path,
                f"TIFF page {index} declares {count} bytes of pixels at byte offset {offset}, "
                f"beyond the end of the file ({size} bytes): the file is truncated",
                "re-copy or re-upload it",
            )


class _TiffFlags(TypedDict):
    _multifile: bool
    is_ome: bool
    is_mmstack: bool
    is_ndtiff: bool


_SINGLE_FILE: _TiffFlags = {
    "_multifile": False, "is_ome": False, "is_mmstack": False, "is_ndtiff": False
}
"""tifffile's readers of multi-file series (OME-TIFF, Micro-Manager, NDTiff) open the files
their metadata name, beside the file or anywhere a ``../`` leads: turned off, so that only the
uploaded file is read (such a file is read as the pages it holds itself)."""


def _scan_axes(series: Any, path: str) -> tuple[int, int] | None:
    """``(scan_y, scan_x)`` the hyperstack's metadata declare, or none for a frame stack."""
    shape = tuple(int(s) for s in series.shape)
    if series.kind not in ("imagej", "shaped") or len(shape) < 4:
        return None
    if len(shape) > 4:
        raise _refuse(
            path,
            f"the {series.kind} hyperstack has shape {shape} (axes {series.axes}): more than two "
            "axes besides the frame's, so the scan axes are ambiguous",
            "save it as (scan_y, scan_x, det_y, det_x), or as a frame stack and set "
            "data.scan_shape",
        )
    return shape[0], shape[1]


def _describe(tif: Any, series: Any, scan: tuple[int, int] | None) -> dict[str, Any]:
    page = series.pages[0] if series.pages else None
    header: dict[str, Any] = {"series": series.kind, "axes": series.axes,
                              "shape": list(series.shape)}  # fmt: skip
    found: dict[str, Any] = {}
    if tif.is_imagej and tif.imagej_metadata:
        meta = tif.imagej_metadata
        header["imagej"] = {k: v for k, v in meta.items() if isinstance(v, int | float | str)}
        unit = str(meta.get("unit", "")).lower()
        spacing = meta.get("spacing")
        if unit in ("nm", "nanometer") and isinstance(spacing, int | float) and spacing > 0:
            header["spacing_nm"] = float(spacing)
    if page is not None:
        software = page.tags.get("Software")
        if software is not None and isinstance(software.value, str):
            header["software"] = software.value[:200]
        description = page.tags.get("ImageDescription")
        if description is not None and isinstance(description.value, str):
            header["description"] = description.value[:500]
    layout = {
        "order": AxisOrder.FRAMES_FIRST.value,
        "source": f"TIFF {series.kind} series: frames one per page",
    }
    if scan is not None:
        header["scan_shape_from"] = f"{series.kind} metadata (axes {series.axes})"
    return {"metadata": found, "header": {"tiff": header}, "layout": layout}


def open_tiff(path: str, data: DataConfig) -> FrameSource:
    """The frames of a TIFF stack, memory-mapped where they are contiguous, else read page by
    page; refuses compressed and tiled files, and pages the file does not hold."""
    import tifffile

    path = str(path)
    if data.positions_path is not None:
        raise _refuse(
            path,
            f"a TIFF stack holds no positions, so data.positions_path ('{data.positions_path}') "
            "cannot be read from it",
            "set it to null (the raster)",
        )
    size = os.path.getsize(path)
    fh = open(path, "rb")  # noqa: SIM115  (closed with the source)
    try:
        try:
            tif = tifffile.TiffFile(fh, **_SINGLE_FILE)
            series = tif.series[0] if tif.series else None
            pages = list(series.pages) if series is not None else []
        except Exception as exc:  # tifffile raises many types for a corrupt header
            raise _refuse(
                path,
                f"cannot be parsed as TIFF ({type(exc).__name__}: {exc})",
                "the file is truncated or corrupt: re-copy or re-upload it",
            ) from exc
        if series is None or not pages:
            raise _refuse(
                path,
                f"the TIFF ({size} bytes) holds no readable image: the offset of its first IFD "
                "(image header) at byte offset 4 points nowhere, or the file is truncated",
                "re-copy or re-upload it",
            )
        if tif.is_imagej and series.kind != "imagej":
            meta = tif.imagej_metadata or {}
            declared = {k: meta[k] for k in ("images", "slices", "frames", "channels") if k in meta}
            raise _refuse(
                path,
                f"its ImageJ description declares {declared or 'a hyperstack'}, which the "
                f"{len(pages)} pages of {size} bytes do not hold: the header lies or the file "
                "is truncated",
                "re-copy it, or save it again from ImageJ",
            )
        return _source(path, data, tif, series, pages, size, fh.close)
    except BaseException:
        fh.close()
        raise


def _source(
    path: str,
    data: DataConfig,
    tif: tifffile.TiffFile,
    series: tifffile.TiffPageSeries,
    pages: list[Any],  # tifffile types a page as TiffPage | TiffFrame | None
    size: int,
    close: Callable[[], None],
) -> FrameSource:
    """The :class:`FrameSource` of the parsed ``series``; ``close`` releases the file."""
    shape = tuple(int(s) for s in series.shape)
    if len(shape) < 2 or not series.axes.endswith("YX"):
        raise _refuse(
            path,
            f"the first TIFF series has shape {shape} (axes {series.axes}), not frames of "
            "rows × columns",
            "save a stack of 2D frames",
        )
    dtype = np.dtype(series.dtype).newbyteorder(tif.byteorder)
    ky, kx = shape[-2:]
    n_frames = math.prod(shape[:-2])
    if n_frames < 1 or min(shape) < 1:
        raise _refuse(path, f"the TIFF series has shape {shape}: no frames", "upload the stack")
    if n_frames > MAX_FRAMES:
        raise _refuse(
            path,
            f"the header declares {n_frames} frames (shape {shape}), more than any scan",
            "the header is corrupt: re-copy the file",
        )
    scan = _scan_axes(series, path)
    frame_bytes = ky * kx * dtype.itemsize
    offset = series.dataoffset
    location = f"TIFF '{path}'"
    order = resolve_axis_order(
        (n_frames, ky, kx),
        data.axis_order,
        None,
        location=location,
        path=path,
        fixed=AxisOrder.FRAMES_FIRST,
    )
    if offset is not None:
        _check_page(path, pages[0], 0)
        end = offset + n_frames * frame_bytes
        if end > size:
            raise _refuse(
                path,
                f"the TIFF series declares {n_frames} frames of {ky}×{kx} {dtype} from byte "
                f"offset {offset}, {end} bytes, but the file ends at byte offset {size} "
                f"({end - size} bytes missing): the file is truncated or its header lies",
                "re-copy or re-upload it",
            )
        array = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=(n_frames, ky, kx))

        def read_frames(start: int, stop: int) -> np.ndarray:
            return np.array(array[start:stop])
    else:
        if len(pages) != n_frames:
            raise _refuse(
                path,
                f"the TIFF series has {len(pages)} pages for {n_frames} frames",
                "save one frame per page",
            )
        for i, page in enumerate(pages):
            _check_page(path, page, i)
            if tuple(page.keyframe.shape) != (ky, kx):
                raise _refuse(
                    path,
                    f"TIFF page {i} has shape {tuple(page.keyframe.shape)}, page 0 {(ky, kx)}",
                    "save frames of one size",
                )
            _check_bytes(path, page, i, size)

        def read_frames(start: int, stop: int) -> np.ndarray:
            out = np.empty((max(0, stop - start), ky, kx), dtype=dtype)
            for i in range(start, stop):
                out[i - start] = pages[i].asarray()
            return out

    return FrameSource(
        format=ReaderFormat.TIFF,
        path=path,
        location=location,
        array=None,
        shape=(n_frames, ky, kx),
        dtype=dtype,
        read_frames=read_frames,
        read_positions=lambda name: None,
        close=close,
        size_bytes=size,
        axis_order=order,
        detector_transform=data.detector_transform,
        declared_scan_shape=scan,
        declared_scan_source=f"TIFF {series.kind} metadata",
        describe=lambda: _describe(tif, series, scan),
    )
