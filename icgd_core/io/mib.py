"""Quantum Detectors Merlin ``.mib`` files: a stack of frames, each an ASCII header + pixels.

Each frame starts with a comma-separated ASCII header (padded to its stated size)::

    MQ1,<sequence>,<header bytes>,<chips>,<width>,<height>,<depth>,<layout>,<chip select>,...

e.g. ``MQ1,000001,00384,01,0256,0256,U16,   1x1,01,2020-05-18 16:51:49.971626,...``: field 2 is
the header size in bytes (384 for one chip, 768 for a quad), fields 4 and 5 the frame width
(x, columns) and height (y, rows) in pixels, field 6 the pixel depth (``U08``, ``U16``, ``U32``,
``U64``: big-endian unsigned integers; ``R64``: raw chip words). The pixels follow the header
row by row; the next frame's header follows the pixels. A .mib holds no scan shape:
``data.scan_shape`` gives it.
"""

import os
from dataclasses import dataclass

import numpy as np

from icgd_core.config import DataConfig, DataFormat
from icgd_core.io._source import FrameSource
from icgd_core.io.errors import DatasetError

__all__ = ["MIB_MAGIC", "MibHeader", "open_mib", "parse_mib_header"]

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


def _head(path: str, offset: int, n: int) -> bytes:
    with open(path, "rb") as fh:
        fh.seek(offset)
        return fh.read(n)


def open_mib(path: str, data: DataConfig) -> FrameSource:
    """Memory-map the frames of a .mib after checking its first and last frame headers."""
    path = str(path)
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

    return FrameSource(
        format=DataFormat.MIB,
        path=path,
        location=f"Merlin file '{path}'",
        array=records,
        shape=(n_frames, first.height, first.width),
        dtype=first.dtype,
        read_frames=read_frames,
        size_bytes=size,
    )
