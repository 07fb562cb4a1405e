"""Quantum Detectors Merlin ``.mib`` files: a stack of frames, each an ASCII header + pixels.

Each frame starts with a comma-separated ASCII header (padded to its stated size)::

    MQ1,<sequence>,<header bytes>,<chips>,<width>,<height>,<depth>,<layout>,<chip select>,...

e.g. ``MQ1,000001,00384,01,0256,0256,U16,   1x1,01,2020-05-18 16:51:49.971626,...``: field 2 is
the header size in bytes (384 for one chip, 768 for a quad), fields 4 and 5 the frame width
(x, columns) and height (y, rows) in pixels, field 6 the pixel depth (``U08``, ``U16``, ``U32``,
``U64``: big-endian unsigned integers; ``R64``: raw chip words). The pixels follow the header
row by row; the next frame's header follows the pixels.

A .mib holds no scan shape. The acquisition header the Merlin software writes beside it (same
stem, ``.hdr``: a line ``HDR,``, then ``Key:<TAB>value`` lines, then ``End``) does:
``Frames in Acquisition (Number)`` and ``Frames per Trigger (Number)`` (one trigger per scan
row: the row length), and ``ScanX`` / ``ScanY`` where newer software writes them; also
``Counter Depth (number)`` (1, 6, 12 or 24 bits: U08, U08, U16, U32 frames) and
``Assembly Size (NX1, 2X2)`` (``1x1`` one chip, ``2x2`` a quad), which must agree with the
frame headers. Given either file, the reader pairs it with the other one; ``data.scan_shape``
still wins over the .hdr.
"""

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from icgd_core.config import AxisOrder, DataConfig, DataFormat
from icgd_core.io._source import FrameSource
from icgd_core.io.errors import DatasetError
from icgd_core.io.layout import resolve_axis_order

__all__ = [
    "HDR_MAGIC",
    "MIB_MAGIC",
    "MerlinHdr",
    "MibHeader",
    "open_mib",
    "paired_files",
    "parse_hdr",
    "parse_mib_header",
]

HDR_MAGIC = b"HDR"
_MAX_HDR_BYTES = 1 << 20  # an acquisition header is some 2 kB
_COUNTER_DEPTHS = {1: "U08", 6: "U08", 12: "U16", 24: "U32"}

MIB_MAGIC = b"MQ1,"
_DEPTHS = {"U08": ">u1", "U16": ">u2", "U32": ">u4", "U64": ">u8"}
_MAX_HEADER_BYTES = 1 << 20


@dataclass(frozen=True)
class MibHeader:
    """The layout a frame header declares."""

    header_bytes: int
    chips: int
    width: int
    height: int
    depth: str
    layout: str

    @property
    def dtype(self) -> np.dtype:
        """Pixel dtype (big-endian)."""
        return np.dtype(_DEPTHS[self.depth])

    @property
    def frame_bytes(self) -> int:
        """Header plus pixels of one frame."""
        return self.header_bytes + self.width * self.height * self.dtype.itemsize

    def key(self) -> tuple:
        """The fields every frame of a file must share."""
        return (self.header_bytes, self.chips, self.width, self.height, self.depth)


def parse_mib_header(raw: bytes, *, path: str = "<bytes>", offset: int = 0) -> MibHeader:
    """Parse one frame header starting at byte ``offset`` of ``path`` (for messages)."""
    where = f"'{path}': the Merlin frame header at byte offset {offset}"
    if not raw.startswith(MIB_MAGIC):
        raise DatasetError(
            f"{where} does not start with 'MQ1,' (found {raw[:16]!r}); the file is not a Merlin "
            ".mib, or it is corrupt here (set data.format if it is another format)",
            path=path,
        )
    fields = raw.split(b",")
    if len(fields) < 8:
        raise DatasetError(
            f"{where} has {len(fields)} comma-separated fields, fewer than the 8 of a Merlin "
            "header (MQ1, sequence, header size, chips, width, height, depth, layout); the file "
            "is truncated or corrupt",
            path=path,
        )
    try:
        header_bytes = int(fields[2])
        chips = int(fields[3])
        width = int(fields[4])
        height = int(fields[5])
    except ValueError as exc:
        raise DatasetError(
            f"{where}: header size, chips, width or height ({fields[2:6]!r}) is not a number; "
            "the file is corrupt",
            path=path,
        ) from exc
    depth = fields[6].decode("ascii", "replace").strip()
    layout = fields[7].decode("ascii", "replace").strip()
    if depth == "R64":
        raise DatasetError(
            f"{where}: raw-mode frames (pixel depth R64) hold the chips' counter words in "
            "readout order and need the detector layout to unscramble; record in a processed "
            "mode (U08/U16/U32) or convert the file with the Merlin software first",
            path=path,
        )
    if depth not in _DEPTHS:
        raise DatasetError(
            f"{where}: pixel depth '{depth}' is not supported (need U08, U16, U32 or U64); "
            "record in 8-, 16- or 32-bit counting mode",
            path=path,
        )
    if not 0 < header_bytes <= _MAX_HEADER_BYTES or width < 1 or height < 1:
        raise DatasetError(
            f"{where} declares a {header_bytes}-byte header and {width}×{height} pixels, which "
            "cannot be right; the file is corrupt",
            path=path,
        )
    return MibHeader(header_bytes, chips, width, height, depth, layout)


@dataclass(frozen=True)
class MerlinHdr:
    """What a Merlin acquisition header (``.hdr``) says."""

    path: str
    fields: dict[str, str] = field(repr=False)
    """Every ``key: value`` line, as written."""
    frames_in_acquisition: int | None
    frames_per_trigger: int | None
    counter_depth: int | None
    assembly_size: str | None
    """``1x1``, ``2x2``, ``Nx1``... lower-case."""
    scan_shape: tuple[int, int] | None
    """``(Ny, Nx)``: ``ScanY``/``ScanX``, else ``(frames / frames per trigger, frames per
    trigger)`` when that divides; none when the header does not say (one trigger for the
    whole scan)."""

    @property
    def depth(self) -> str | None:
        """The frames' pixel depth the counter depth implies (``U08``, ``U16``, ``U32``)."""
        return None if self.counter_depth is None else _COUNTER_DEPTHS.get(self.counter_depth)


def _field(fields: dict[str, str], *names: str) -> str | None:
    """The value of the first key that starts with one of ``names`` (case-insensitive)."""
    for name in names:
        for key, value in fields.items():
            if key.lower().startswith(name.lower()):
                return value
    return None


def parse_hdr(raw: bytes, *, path: str = "<bytes>") -> MerlinHdr:
    """Parse a Merlin ``.hdr`` acquisition header."""
    if not raw.startswith(HDR_MAGIC):
        raise DatasetError(
            f"'{path}' does not start with 'HDR' (found {raw[:16]!r}): it is not a Merlin "
            "acquisition header; give the .mib (or its .hdr)",
            path=path,
        )
    fields: dict[str, str] = {}
    for line in raw.decode("latin-1").splitlines()[1:]:
        if line.strip() == "End" or line.startswith("End\t"):
            break
        key, sep, value = line.partition("\t")
        if not sep:
            key, sep, value = line.partition(":")
        if key.strip():
            fields[key.strip().rstrip(":").strip()] = value.strip()

    def number(*names: str) -> int | None:
        text = _field(fields, *names)
        if text is None:
            return None
        m = re.match(r"\s*(-?\d+)", text)
        if m is None:
            raise DatasetError(
                f"'{path}': the .hdr field '{names[0]}' is '{text}', not a number; the header "
                "is corrupt: re-copy it, or remove it and set data.scan_shape",
                path=path,
            )
        return int(m.group(1))

    total = number("Frames in Acquisition")
    per_trigger = number("Frames per Trigger")
    scan_x, scan_y = number("ScanX"), number("ScanY")
    assembly = _field(fields, "Assembly Size")
    scan: tuple[int, int] | None = None
    if scan_x and scan_y and scan_x > 0 and scan_y > 0:
        scan = (scan_y, scan_x)
    elif total and per_trigger and 0 < per_trigger < total and total % per_trigger == 0:
        scan = (total // per_trigger, per_trigger)
    return MerlinHdr(
        path=path,
        fields=fields,
        frames_in_acquisition=total,
        frames_per_trigger=per_trigger,
        counter_depth=number("Counter Depth"),
        assembly_size=None if assembly is None else assembly.strip().lower(),
        scan_shape=scan,
    )


def _beside(path: Path, suffix: str) -> Path | None:
    """The file with ``path``'s stem and ``suffix`` (either case) in the same folder: a regular
    file, no symlink, so that pairing never reads outside the dataset's folder."""
    for candidate in (path.with_suffix(suffix.lower()), path.with_suffix(suffix.upper())):
        if candidate.is_symlink() or not candidate.is_file():
            continue
        if candidate.resolve().parent == path.resolve().parent:
            return candidate
    return None


def paired_files(path: str | Path) -> tuple[Path, Path | None]:
    """``(mib, hdr)`` for a path to either: the .hdr beside a .mib may be missing (none); a
    .hdr given alone is refused, naming the .mib it expects."""
    p = Path(path)
    if p.suffix.lower() == ".hdr":
        mib = _beside(p, ".mib")
        if mib is None:
            raise DatasetError(
                f"'{p}' is a Merlin acquisition header; its frames are in "
                f"'{p.with_suffix('.mib').name}' (same folder, same name), which is not there: "
                "upload the .mib with it (in the same dataset) or give the .mib's path",
                path=str(p),
            )
        return mib, p
    return p, _beside(p, ".hdr")


def read_hdr(path: Path) -> MerlinHdr:
    """Parse the .hdr at ``path`` (at most 1 MiB)."""
    size = path.stat().st_size
    if size > _MAX_HDR_BYTES:
        raise DatasetError(
            f"'{path}': {size} bytes is far more than a Merlin .hdr holds; it is not the "
            "acquisition header: remove it or give the .mib alone with data.scan_shape",
            path=str(path),
        )
    with open(path, "rb") as fh:
        return parse_hdr(fh.read(), path=str(path))


def _check_hdr(hdr: MerlinHdr, first: MibHeader, n_frames: int, path: str) -> None:
    """Refuse a .hdr that describes other frames than the .mib holds."""
    where = f"'{hdr.path}' (beside '{path}')"
    if hdr.depth is not None and hdr.depth != first.depth:
        raise DatasetError(
            f"{where}: Counter Depth {hdr.counter_depth} means {hdr.depth} frames but the .mib "
            f"holds {first.depth} frames: the two files come from different acquisitions; "
            "pair the .mib with its own .hdr",
            path=path,
        )
    if hdr.assembly_size is not None:
        m = re.fullmatch(r"(\d+)x(\d+)", hdr.assembly_size)
        layout = first.layout.strip().lower()
        if (m and int(m.group(1)) * int(m.group(2)) != first.chips) or (
            re.fullmatch(r"\d+x\d+", layout) and layout != hdr.assembly_size
        ):
            raise DatasetError(
                f"{where}: Assembly Size {hdr.assembly_size} but the frame headers declare "
                f"{first.chips} chips in layout '{layout}': the two files come from different "
                "acquisitions; pair the .mib with its own .hdr",
                path=path,
            )
    total = hdr.frames_in_acquisition
    if total is not None and 0 < n_frames < total:
        raise DatasetError(
            f"{where}: the acquisition has {total} frames (Frames in Acquisition) but the .mib "
            f"holds {n_frames}: the .mib is truncated; re-copy it",
            path=path,
        )


def _head(path: str, offset: int, n: int) -> bytes:
    with open(path, "rb") as fh:
        fh.seek(offset)
        return fh.read(n)


def open_mib(path: str, data: DataConfig) -> FrameSource:
    """Memory-map the frames of a .mib after checking its first and last frame headers; with
    its .hdr (given, or found beside it) for the scan shape."""
    mib_path, hdr_path = paired_files(path)
    hdr = None if hdr_path is None else read_hdr(hdr_path)
    path = str(mib_path)
    if data.positions_path is not None:
        raise DatasetError(
            f"'{path}': a Merlin .mib holds no positions, so data.positions_path "
            f"('{data.positions_path}') cannot be read from it; set it to null (the raster)",
            path=path,
        )
    size = os.path.getsize(path)
    first = parse_mib_header(_head(path, 0, 1024), path=path, offset=0)
    # The full header of the first frame (a quad's is longer than the first 1024 bytes can be).
    first_raw = _head(path, 0, first.header_bytes)
    first = parse_mib_header(first_raw, path=path, offset=0)
    expected_fields = first_raw.split(b",", 7)[2:7]
    record = first.frame_bytes
    n_frames, remainder = divmod(size, record)
    if remainder:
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
    if hdr is not None:
        _check_hdr(hdr, first, n_frames, path)
    location = f"Merlin file '{path}'"
    order = resolve_axis_order(
        (n_frames, first.height, first.width),
        data.axis_order,
        None,
        location=location,
        path=path,
        fixed=AxisOrder.FRAMES_FIRST,
    )
    rec_dtype = np.dtype(
        [("header", f"S{first.header_bytes}"), ("data", first.dtype, (first.height, first.width))]
    )
    records = np.memmap(path, dtype=rec_dtype, mode="r", shape=(n_frames,))

    def read_frames(start: int, stop: int) -> np.ndarray:
        block = records[start:stop]
        for i, raw in enumerate(block["header"]):
            if not raw.startswith(MIB_MAGIC):
                offset = (start + i) * record
                raise DatasetError(
                    f"'{path}': frame {start + i} (byte offset {offset}) does not start with a "
                    f"Merlin header (found {raw[:16]!r}); the file is corrupt there",
                    path=path,
                )
            if raw.split(b",", 7)[2:7] != expected_fields:
                offset = (start + i) * record
                header = parse_mib_header(bytes(raw), path=path, offset=offset)
                raise DatasetError(
                    f"'{path}': frame {start + i} (byte offset {offset}) declares "
                    f"{header.key()} but frame 0 declares {first.key()} (header bytes, chips, "
                    "width, height, depth); the file mixes acquisitions or is corrupt",
                    path=path,
                )
        return block["data"]

    def describe() -> dict:
        fields = first_raw.split(b",")
        header = {
            "chips": first.chips,
            "width": first.width,
            "height": first.height,
            "depth": first.depth,
            "layout": first.layout,
        }
        for i, key in ((9, "timestamp"), (10, "shutter_time_s")):
            if len(fields) > i:
                header[key] = fields[i].decode("ascii", "replace").strip()
        found: dict = {"detector": f"Merlin ({first.layout} {first.depth})"}
        if hdr is not None:
            header["hdr"] = {"path": hdr.path, **hdr.fields}
            if hdr.counter_depth is not None:
                found["counter_depth_bits"] = hdr.counter_depth
            readout = _field(hdr.fields, "Readout System")
            if readout:
                found["detector"] = f"{readout} ({first.layout} {first.depth})"
        return {"metadata": found, "header": header, "layout": None}

    return FrameSource(
        format=DataFormat.MIB,
        path=path,
        location=location,
        array=records,
        shape=(n_frames, first.height, first.width),
        dtype=first.dtype,
        read_frames=read_frames,
        size_bytes=size,
        axis_order=order,
        detector_transform=data.detector_transform,
        declared_scan_shape=None if hdr is None else hdr.scan_shape,
        describe=describe,
    )
