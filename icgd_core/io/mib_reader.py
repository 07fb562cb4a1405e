"""Reading Merlin ``.mib`` frames: one file or a multi-file acquisition, processed or raw.

A multi-file acquisition is one ``<stem>.hdr`` and several ``<stem>*.mib`` beside it (opened
through the .hdr; :func:`icgd_core.io.mib.merlin_files`). The files are put in the order of
the frame number in their first frame's header (``MQ1,<number>,...``); every file's frames must
be numbered consecutively and the files must follow one another without a gap or an overlap,
so a missing or duplicated file is refused, naming the frame numbers. Raw-mode (``R64``) frames
are unscrambled by :mod:`icgd_core.io.mib_raw` with the counter depth the frame header (or the
.hdr) gives and the layout (``1x1`` or ``2x2``) the frame header names.
"""

import dataclasses
import itertools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icgd_core.config import AxisOrder, DataConfig, DataFormat
from icgd_core.io._source import FrameSource
from icgd_core.io.errors import DatasetError
from icgd_core.io.layout import resolve_axis_order
from icgd_core.io.mib import (
    MIB_MAGIC,
    MerlinHdr,
    MibHeader,
    check_hdr,
    hdr_field,
    merlin_files,
    parse_mib_header,
    read_hdr,
)
from icgd_core.io.mib_raw import check_raw_layout, decode_raw
from icgd_core.io.npy import read_contiguous_frames

__all__ = ["open_mib"]


def _head(path: str, offset: int, n: int) -> bytes:
    with open(path, "rb") as fh:
        fh.seek(offset)
        return fh.read(n)


def _layout(header: MibHeader) -> str:
    """The chip layout a frame header names, normalised (``1x1``, ``2x2``...)."""
    text = header.layout.strip().lower().rstrip("g")
    return text or ("1x1" if header.chips == 1 else f"{header.chips} chips")


@dataclass(frozen=True)
class _Part:
    path: str
    first: MibHeader
    first_raw: bytes
    n_frames: int
    record_dtype: np.dtype
    """One frame as stored: its header bytes, then its pixels (read by file reads, not mapped)."""

    def records(self, lo: int, hi: int) -> np.ndarray:
        """Frames ``[lo, hi)`` of this file, headers and pixels, read into a new array."""
        return read_contiguous_frames(self.path, self.record_dtype, (), 0, lo, hi)


def _with_depth(first: MibHeader, hdr: MerlinHdr | None, path: str) -> MibHeader:
    """A raw frame header with its counter depth (from the .hdr when the frame has none)."""
    if not first.is_raw:
        return first
    bits = first.raw_bits
    if bits is None and hdr is not None:
        bits = hdr.counter_depth
    if bits is None:
        raise DatasetError(
            f"'{path}': raw-mode frames (R64) whose header gives no counter depth, and no .hdr "
            "beside the .mib gives one: upload the acquisition's .hdr with it",
            path=path,
        )
    first = dataclasses.replace(first, raw_bits=bits)
    where = f"'{path}': the Merlin frame header at byte offset 0"
    check_raw_layout(bits, first.height, first.width, _layout(first), where=where, path=path)
    return first


def _open_part(path: str, hdr: MerlinHdr | None) -> _Part:
    """One .mib: its first and last frame headers checked, its frames memory-mapped."""
    size = os.path.getsize(path)
    first = parse_mib_header(_head(path, 0, 1024), path=path, offset=0)
    # The full header of the first frame (a quad's is longer than the first 1024 bytes can be).
    first_raw = _head(path, 0, first.header_bytes)
    first = _with_depth(parse_mib_header(first_raw, path=path, offset=0), hdr, path)
    record = first.frame_bytes
    n_frames, remainder = divmod(size, record)
    if remainder or n_frames == 0:
        raise DatasetError(
            f"'{path}': truncated or mixed Merlin file: {size} bytes is {n_frames} frames of "
            f"{record} bytes ({first.header_bytes}-byte header + {first.height}×{first.width} "
            f"{first.depth}) plus {remainder} bytes of frame {n_frames}, which starts at byte "
            f"offset {n_frames * record}; re-copy the file (or check that all its frames share "
            "one format)",
            path=path,
        )
    last_offset = (n_frames - 1) * record
    last = parse_mib_header(
        _head(path, last_offset, first.header_bytes), path=path, offset=last_offset
    )
    if last.key() != first.key():
        raise DatasetError(
            f"'{path}': the last frame's header (byte offset {last_offset}) declares "
            f"{last.key()} but the first declares {first.key()} (header bytes, chips, width, "
            "height, depth); the file mixes acquisitions or is corrupt",
            path=path,
        )
    if first.sequence and last.sequence and last.sequence != first.sequence + n_frames - 1:
        raise DatasetError(
            f"'{path}': its {n_frames} frames are numbered {first.sequence} to {last.sequence} "
            f"(frame headers at byte offsets 0 and {last_offset}), not consecutively: frames "
            "are missing or duplicated; re-copy the file",
            path=path,
        )
    payload: tuple[str, np.dtype[np.generic], tuple[int, ...]] = (
        "data",
        first.dtype,
        (first.height, first.width),
    )
    if first.is_raw:
        payload = ("data", np.dtype(np.uint8), (first.payload_bytes,))
    rec_dtype = np.dtype([("header", f"S{first.header_bytes}"), payload])
    return _Part(path, first, first_raw, n_frames, rec_dtype)


def _order(parts: list[_Part], where: str, path: str) -> list[_Part]:
    """The files in frame-number order; refused when frames are missing or duplicated."""
    if len(parts) == 1:
        return parts
    unnumbered = [p for p in parts if not p.first.sequence]
    if unnumbered:
        raise DatasetError(
            f"{where}: '{Path(unnumbered[0].path).name}' has no frame number in its first "
            "frame header, so the files cannot be put in order; re-copy the acquisition",
            path=path,
        )
    parts = sorted(parts, key=lambda p: p.first.sequence)
    for prev, part in itertools.pairwise(parts):
        if part.first.key() != parts[0].first.key():
            raise DatasetError(
                f"{where}: '{Path(part.path).name}' declares {part.first.key()} but "
                f"'{Path(parts[0].path).name}' {parts[0].first.key()} (header bytes, chips, "
                "width, height, depth): the files come from different acquisitions",
                path=path,
            )
        expected = prev.first.sequence + prev.n_frames
        got = part.first.sequence
        if got != expected:
            what = (
                f"frames {expected}–{got - 1} are missing"
                if got > expected
                else f"frames {got}–{expected - 1} are duplicated"
            )
            raise DatasetError(
                f"{where}: '{Path(prev.path).name}' ends at frame {expected - 1} but "
                f"'{Path(part.path).name}' starts at frame {got}: {what}; upload every .mib "
                "of the acquisition once",
                path=path,
            )
    return parts


def open_mib(path: str, data: DataConfig) -> FrameSource:
    """Memory-map the frames of a .mib (or of every .mib of a multi-file acquisition) after
    checking each file's first and last frame headers; with the .hdr for the scan shape."""
    mibs, hdr_path = merlin_files(path)
    hdr = None if hdr_path is None else read_hdr(hdr_path)
    given = str(path)
    path = str(mibs[0]) if len(mibs) == 1 else given
    if data.positions_path is not None:
        raise DatasetError(
            f"'{path}': a Merlin .mib holds no positions, so data.positions_path "
            f"('{data.positions_path}') cannot be read from it; set it to null (the raster)",
            path=path,
        )
    if len(mibs) == 1:
        location = f"Merlin file '{path}'"
    else:
        location = f"Merlin acquisition '{path}' ({len(mibs)} .mib files)"
    parts = _order([_open_part(str(m), hdr) for m in mibs], location, path)
    first = parts[0].first
    starts = np.cumsum([0] + [p.n_frames for p in parts])
    n_frames = int(starts[-1])
    if hdr is not None:
        check_hdr(hdr, first, n_frames, path)
    order = resolve_axis_order(
        (n_frames, first.height, first.width),
        data.axis_order,
        None,
        location=location,
        path=path,
        fixed=AxisOrder.FRAMES_FIRST,
    )
    layout = _layout(first)
    raw_bits = first.raw_bits  # set for raw frames by _with_depth

    def read_part(part: _Part, lo: int, hi: int) -> np.ndarray:
        expected_fields = part.first_raw.split(b",", 7)[2:7]
        record = part.first.frame_bytes
        block = part.records(lo, hi)
        for i, raw in enumerate(block["header"]):
            offset = (lo + i) * record
            if not raw.startswith(MIB_MAGIC):
                raise DatasetError(
                    f"'{part.path}': frame {lo + i} (byte offset {offset}) does not start with "
                    f"a Merlin header (found {raw[:16]!r}); the file is corrupt there",
                    path=part.path,
                )
            if raw.split(b",", 7)[2:7] != expected_fields:
                header = parse_mib_header(bytes(raw), path=part.path, offset=offset)
                raise DatasetError(
                    f"'{part.path}': frame {lo + i} (byte offset {offset}) declares "
                    f"{header.key()} but frame 0 declares {first.key()} (header bytes, chips, "
                    "width, height, depth); the file mixes acquisitions or is corrupt",
                    path=part.path,
                )
        if raw_bits is not None and first.is_raw:
            return decode_raw(
                np.asarray(block["data"]), raw_bits, first.height, first.width, layout
            )
        return np.asarray(block["data"])

    def read_frames(start: int, stop: int) -> np.ndarray:
        out = np.empty((max(0, stop - start), first.height, first.width), dtype=first.dtype)
        k = int(np.searchsorted(starts, start, side="right")) - 1
        pos = start
        while pos < stop:
            lo, hi = pos - int(starts[k]), min(stop, int(starts[k + 1])) - int(starts[k])
            out[pos - start : pos - start + hi - lo] = read_part(parts[k], lo, hi)
            pos += hi - lo
            k += 1
        return out

    def describe() -> dict[str, Any]:
        fields = parts[0].first_raw.split(b",")
        header = {
            "chips": first.chips,
            "width": first.width,
            "height": first.height,
            "depth": first.depth,
            "layout": first.layout,
        }
        if first.is_raw:
            header["raw_counter_depth_bits"] = first.raw_bits
        if len(parts) > 1:
            header["files"] = [
                {"file": Path(p.path).name, "first_frame": p.first.sequence, "frames": p.n_frames}
                for p in parts
            ]
        for i, key in ((9, "timestamp"), (10, "shutter_time_s")):
            if len(fields) > i:
                header[key] = fields[i].decode("ascii", "replace").strip()
        found: dict[str, Any] = {"detector": f"Merlin ({first.layout} {first.depth})"}
        if first.is_raw:
            found["counter_depth_bits"] = first.raw_bits
        if hdr is not None:
            header["hdr"] = {"path": hdr.path, **hdr.fields}
            if hdr.counter_depth is not None:
                found["counter_depth_bits"] = hdr.counter_depth
            readout = hdr_field(hdr.fields, "Readout System")
            if readout:
                found["detector"] = f"{readout} ({first.layout} {first.depth})"
        return {"metadata": found, "header": header, "layout": None}

    return FrameSource(
        format=DataFormat.MIB,
        path=path,
        location=location,
        array=None,
        shape=(n_frames, first.height, first.width),
        dtype=first.dtype,
        read_frames=read_frames,
        size_bytes=sum(os.path.getsize(p.path) for p in parts),
        axis_order=order,
        detector_transform=data.detector_transform,
        declared_scan_shape=None if hdr is None else hdr.scan_shape,
        describe=describe,
    )
