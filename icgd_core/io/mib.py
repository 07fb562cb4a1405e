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
still wins over the .hdr. A multi-file acquisition (one ``<stem>.hdr``, several
``<stem>*.mib``) is opened through its .hdr (:func:`merlin_files`); the frames are read by
:mod:`icgd_core.io.mib_reader`, raw frames unscrambled by :mod:`icgd_core.io.mib_raw`.
"""

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from icgd_core.io.errors import DatasetError
from icgd_core.io.mib_raw import raw_dtype, raw_payload_bytes

__all__ = [
    "HDR_MAGIC",
    "MIB_MAGIC",
    "MerlinHdr",
    "MibHeader",
    "check_hdr",
    "hdr_field",
    "merlin_files",
    "paired_files",
    "parse_hdr",
    "parse_mib_header",
    "read_hdr",
]

HDR_MAGIC = b"HDR"
_MAX_HDR_BYTES = 1 << 20  # an acquisition header is some 2 kB
_COUNTER_DEPTHS = {1: "U08", 6: "U08", 12: "U16", 24: "U32"}

MIB_MAGIC = b"MQ1,"
_DEPTHS = {"U08": ">u1", "U16": ">u2", "U32": ">u4", "U64": ">u8"}
_MAX_HEADER_BYTES = 1 << 20
_MAX_SET_FILES = 100_000


@dataclass(frozen=True)
class MibHeader:
    """The layout a frame header declares."""

    header_bytes: int
    chips: int
    width: int
    height: int
    depth: str
    layout: str
    sequence: int = 0
    """The frame's number in the acquisition (1 for the first)."""
    raw_bits: int | None = None
    """Counter depth of raw (``R64``) frames, from the header's last field; none otherwise."""

    @property
    def is_raw(self) -> bool:
        """Raw-mode frames (``R64``), unscrambled by :mod:`icgd_core.io.mib_raw`."""
        return self.depth == "R64"

    @property
    def dtype(self) -> np.dtype:
        """Pixel dtype as stored (big-endian), or as decoded for raw frames."""
        if self.is_raw:
            return raw_dtype(self.raw_bits or 12)
        return np.dtype(_DEPTHS[self.depth])

    @property
    def payload_bytes(self) -> int:
        """Bytes of one frame's pixels."""
        if self.is_raw:
            return raw_payload_bytes(self.raw_bits or 12, self.height, self.width)
        return self.width * self.height * self.dtype.itemsize

    @property
    def frame_bytes(self) -> int:
        """Header plus pixels of one frame."""
        return self.header_bytes + self.payload_bytes

    def key(self) -> tuple[int, int, int, int, str]:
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
    if depth not in _DEPTHS and depth != "R64":
        raise DatasetError(
            f"{where}: pixel depth '{depth}' is not supported (need U08, U16, U32, U64 or raw "
            "R64); record in 8-, 16- or 32-bit counting mode",
            path=path,
        )
    sequence = fields[1].strip()
    raw_bits = None
    if depth == "R64":
        tail = [f.strip(b"\0 ") for f in fields[8:]]
        tail = [f for f in tail if f]
        raw_bits = int(tail[-1]) if tail and tail[-1].isdigit() and len(tail[-1]) < 4 else None
    if not 0 < header_bytes <= _MAX_HEADER_BYTES or width < 1 or height < 1:
        raise DatasetError(
            f"{where} declares a {header_bytes}-byte header and {width}×{height} pixels, which "
            "cannot be right; the file is corrupt",
            path=path,
        )
    number = int(sequence) if sequence.isdigit() and len(sequence) < 12 else 0
    return MibHeader(header_bytes, chips, width, height, depth, layout, number, raw_bits)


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


def hdr_field(fields: dict[str, str], *names: str) -> str | None:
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
        text = hdr_field(fields, *names)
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
    assembly = hdr_field(fields, "Assembly Size")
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


def _set_members(hdr: Path) -> list[Path]:
    """The ``<stem>*.mib`` beside the .hdr ``hdr`` (regular files, no symlinks), by name."""
    stem = hdr.stem
    folder = hdr.resolve().parent
    found = []
    for n, entry in enumerate(sorted(hdr.parent.iterdir())):
        if n > _MAX_SET_FILES:
            raise DatasetError(
                f"'{hdr}': its folder holds more than {_MAX_SET_FILES} files; put the "
                "acquisition in a folder of its own",
                path=str(hdr),
            )
        name = entry.name
        if not name.startswith(stem) or entry.suffix.lower() != ".mib":
            continue
        if entry.is_symlink() or not entry.is_file() or entry.resolve().parent != folder:
            continue
        found.append(entry)
    return found


def merlin_files(path: str | Path) -> tuple[list[Path], Path | None]:
    """``(mibs, hdr)`` the reader reads for ``path``: a .mib and the .hdr beside it (none when
    missing); for a .hdr, the .mib of the same stem, or, for a multi-file acquisition, every
    ``<stem>*.mib`` beside it (the reader orders them by their frame numbers). A .hdr without
    any .mib is refused, naming the .mib it expects."""
    p = Path(path)
    if p.suffix.lower() != ".hdr":
        return [p], _beside(p, ".hdr")
    single = _beside(p, ".mib")
    members = _set_members(p)
    if single is not None and members == [single]:
        return [single], p
    if not members:
        paired_files(p)  # raises, naming the .mib
    return members, p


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


def check_hdr(hdr: MerlinHdr, first: MibHeader, n_frames: int, path: str) -> None:
    """Refuse a .hdr that describes other frames than the .mib files hold (``n_frames``)."""
    where = f"'{hdr.path}' (beside '{path}')"
    if first.is_raw and hdr.counter_depth is not None and hdr.counter_depth != first.raw_bits:
        raise DatasetError(
            f"{where}: Counter Depth {hdr.counter_depth} but the raw frames declare "
            f"{first.raw_bits}-bit counters: the two files come from different acquisitions; "
            "pair the .mib with its own .hdr",
            path=path,
        )
    if hdr.depth is not None and not first.is_raw and hdr.depth != first.depth:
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
