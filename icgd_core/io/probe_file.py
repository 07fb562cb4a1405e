"""Format detection, the scan/detector plan shared by probe and load, and the cheap probe."""

import posixpath
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icgd_core.config import DataConfig, DataFormat
from icgd_core.conventions import REAL
from icgd_core.io._reader_format import ReaderFormat
from icgd_core.io._source import FrameSource, check_positions, scan_shape_suggestions
from icgd_core.io.dm import looks_like_dm, open_dm
from icgd_core.io.empad import looks_like_empad_xml, open_empad
from icgd_core.io.errors import DatasetError
from icgd_core.io.fileset import DATA_SUFFIXES
from icgd_core.io.hdf5 import HDF5_SIGNATURE, open_hdf5
from icgd_core.io.mib import HDR_MAGIC, MIB_MAGIC
from icgd_core.io.mib_reader import open_mib
from icgd_core.io.npy import NPY_MAGIC, open_npy
from icgd_core.io.tiff import looks_like_tiff, open_tiff
from icgd_core.io.zarr_store import open_zarr

__all__ = [
    "LOAD_BLOCK_BYTES",
    "DatasetInfo",
    "ScanPlan",
    "block_rows",
    "detect_format",
    "load_bytes",
    "open_source",
    "plan_scan",
    "probe_file",
    "read_file_positions",
    "sibling_path",
]

_SUFFIXES = {**DATA_SUFFIXES, ".hdr": DataFormat.MIB}
_ZARR_MARKERS = ("zarr.json", ".zgroup", ".zarray")
NOMINAL_NAME = "positions_nominal"
TRUE_NAME = "positions_true"
LOAD_BLOCK_BYTES = 16 << 20
"""Bytes of frames the loader reads at a time (whole scan rows, at least one; counted at
least 4 bytes a pixel): small beside the kept patterns, so that a block's copies (raw, float32,
checked) add little to the load's peak. :attr:`DatasetInfo.load_bytes` counts this block."""
# Pattern-sized float32 copies a block passes through besides its float32 copy: binned,
# value-checked (NaN zeroed, negatives clamped), ifftshifted.
_BLOCK_PATTERN_COPIES = 3


def _missing(path: Path) -> DatasetError:
    return DatasetError(
        f"'{path}': no such file or directory; check the path (for an upload, that it finished)",
        path=str(path),
    )


def detect_format(path: str | Path) -> DataFormat | ReaderFormat:
    """The format of ``path`` from its signature (HDF5, .npy, Merlin, TIFF, DM3/DM4 with a
    ``.dm3``/``.dm4`` name, an EMPAD ``.xml``) or zarr metadata. EMPAD, TIFF and DM have no
    ``data.format`` of their own: they are read with ``auto`` only."""
    p = Path(path)
    if not p.exists():
        raise _missing(p)
    if p.is_dir():
        if any((p / m).exists() for m in _ZARR_MARKERS):
            return DataFormat.ZARR
        raise DatasetError(
            f"'{p}' is a directory without zarr metadata (no zarr.json); give the zarr store's "
            "root or a dataset file",
            path=str(p),
        )
    size = p.stat().st_size
    if size == 0:
        raise DatasetError(f"'{p}' is empty (0 bytes); re-copy or re-upload it", path=str(p))
    with open(p, "rb") as fh:
        head = fh.read(16)
        if looks_like_tiff(head):
            return ReaderFormat.TIFF
        if p.suffix.lower() in (".dm3", ".dm4") and looks_like_dm(head):
            return ReaderFormat.DM
        head = head[:8]
        if head.startswith(HDF5_SIGNATURE):
            return DataFormat.HDF5
        if head.startswith(NPY_MAGIC):
            return DataFormat.NPY
        if head.startswith(MIB_MAGIC):
            return DataFormat.MIB
        if head.startswith(HDR_MAGIC) and p.suffix.lower() == ".hdr":
            return DataFormat.MIB  # a Merlin acquisition header: its .mib is beside it
        if p.suffix.lower() == ".xml":
            fh.seek(0)
            if looks_like_empad_xml(fh.read(4096)):
                return ReaderFormat.EMPAD
        if p.suffix.lower() == ".raw":
            raise DatasetError(
                f"'{p}': an EMPAD .raw holds only the frames; open the acquisition .xml that "
                "names it (upload both in one dataset: the .xml is the data file)",
                path=str(p),
            )
        offset = 512  # HDF5 allows a user block of 512 · 2^n bytes before the superblock
        while offset + 8 <= size:
            fh.seek(offset)
            if fh.read(8) == HDF5_SIGNATURE:
                return DataFormat.HDF5
            offset *= 2
    claimed = _SUFFIXES.get(p.suffix.lower())
    hint = (
        f"its name says {claimed.value} but the signature is missing (corrupt or wrong name)"
        if claimed is not None
        else "it is not HDF5/EMD, .npy, zarr, Merlin .mib, TIFF, DM3/DM4 or an EMPAD .xml"
    )
    raise DatasetError(
        f"'{p}': cannot tell the format from its first bytes {head!r}: {hint}; set data.format "
        "or convert the file",
        path=str(p),
    )


def open_source(path: str | Path, data: DataConfig) -> FrameSource:
    """Open the frames of ``path`` as ``data`` says (``format: auto`` detects it)."""
    p = Path(path)
    if not p.exists():
        raise _missing(p)
    fmt = detect_format(p) if data.format is DataFormat.AUTO else data.format
    if p.is_dir() and fmt is not DataFormat.ZARR:
        raise DatasetError(
            f"'{p}' is a directory, not a {fmt.value} file; give the file, or set data.format "
            "to zarr for a zarr store",
            path=str(p),
        )
    try:
        if fmt is DataFormat.HDF5:
            return open_hdf5(str(p), data)
        elif fmt is DataFormat.NPY:
            return open_npy(str(p), data)
        elif fmt is DataFormat.ZARR:
            return open_zarr(str(p), data)
        elif fmt is DataFormat.MIB:
            return open_mib(str(p), data)
        elif fmt is ReaderFormat.EMPAD:
            return open_empad(str(p), data)
        elif fmt is ReaderFormat.TIFF:
            return open_tiff(str(p), data)
        elif fmt is ReaderFormat.DM:
            return open_dm(str(p), data)
        else:
            raise DatasetError(f"data.format '{fmt}' has no reader", path=str(p))
    except OSError as exc:  # permissions, I/O errors: the readers name their own format errors
        raise DatasetError(
            f"'{p}' cannot be read ({type(exc).__name__}: {exc}); check the file's permissions "
            "and the storage",
            path=str(p),
        ) from exc


def sibling_path(dataset_path: str | None, name: str) -> str:
    """``name`` in the group that holds ``dataset_path`` (the file root when none)."""
    parent = posixpath.dirname(dataset_path.rstrip("/")) if dataset_path else ""
    return posixpath.join(parent or "/", name)


@dataclass(frozen=True)
class ScanPlan:
    """How the frames of a file map to scan points and patterns."""

    n_frames: int
    """Frames in the file."""
    frame_offset: int
    """Leading frames skipped."""
    recorded_scan_shape: tuple[int, int] | None
    """``(Ny, Nx)`` as recorded, fly-back columns included; none when unknown."""
    flyback_columns: int
    """Columns dropped at the end of each row."""
    crop_start: tuple[int, int]
    """First detector row and column kept."""
    crop_size: tuple[int, int]
    """Detector window kept before binning."""
    detector_bin: int
    """Binning factor."""

    @property
    def scan_shape(self) -> tuple[int, int] | None:
        """``(Ny, Nx)`` of the loaded positions (fly-back columns dropped)."""
        if self.recorded_scan_shape is None:
            return None
        ny, nx = self.recorded_scan_shape
        return ny, nx - self.flyback_columns

    @property
    def pattern_shape(self) -> tuple[int, int]:
        """Pattern shape after crop and bin."""
        return self.crop_size[0] // self.detector_bin, self.crop_size[1] // self.detector_bin


def _mismatch(src: FrameSource, data: DataConfig, shape: tuple[int, int]) -> DatasetError:
    n, off = src.n_frames, data.frame_offset
    need = shape[0] * shape[1]
    avail = n - off
    after = f" after data.frame_offset = {off}" if off else ""
    fits = ", ".join(f"{a}×{b}" for a, b in scan_shape_suggestions(avail)) if avail > 0 else ""
    parts = [
        f"{src.location}: scan shape {shape[0]}×{shape[1]} needs {need} frames but the file has "
        f"{avail}{after} ({n} in all)."
    ]
    if fits:
        parts.append(f"Scan shapes that fit {avail} frames: {fits}.")
    if n > need:
        parts.append(f"Or set data.frame_offset = {n - need} to skip leading trigger frames.")
    parts.append("Set data.scan_shape (and data.frame_offset) to the acquisition's.")
    return DatasetError(" ".join(parts), path=src.path, dataset=src.dataset_path)


def plan_scan(src: FrameSource, data: DataConfig, *, require_scan: bool) -> ScanPlan:
    """Resolve scan shape, offset, fly-back, crop and bin against the file, or say what is wrong.

    ``require_scan``: raise when the scan shape is unknown (a frame stack without
    ``data.scan_shape``) instead of planning without one.
    """
    n, off = src.n_frames, data.frame_offset
    if off >= n:
        raise DatasetError(
            f"{src.location}: data.frame_offset = {off} skips every one of its {n} frames; "
            "lower it",
            path=src.path,
            dataset=src.dataset_path,
        )
    in_file = src.scan_shape_in_file
    if data.scan_shape is not None:
        recorded: tuple[int, int] | None = (int(data.scan_shape[0]), int(data.scan_shape[1]))
    elif in_file is not None and off == 0:
        recorded = in_file
    elif src.declared_scan_shape is not None:  # a Merlin .hdr: leading frames may be skipped
        recorded = src.declared_scan_shape
    else:
        recorded = None
    if recorded is None:
        if require_scan:
            what = "a frame stack" if in_file is None else "a datacube read with data.frame_offset"
            fits = ", ".join(f"{a}×{b}" for a, b in scan_shape_suggestions(n - off))
            raise DatasetError(
                f"{src.location} is {what} of {n - off} frames with no scan shape: set "
                f"data.scan_shape (shapes that fit: {fits or 'none near square'})",
                path=src.path,
                dataset=src.dataset_path,
            )
    elif recorded[0] * recorded[1] != n - off:
        raise _mismatch(src, data, recorded)
    if recorded is not None and data.flyback_columns >= recorded[1]:
        raise DatasetError(
            f"{src.location}: data.flyback_columns = {data.flyback_columns} leaves no columns "
            f"of the {recorded[1]}-column scan; lower it",
            path=src.path,
            dataset=src.dataset_path,
        )
    ky, kx = src.frame_shape
    if data.detector_crop_px is not None:
        c = data.detector_crop_px
        if c > min(ky, kx):
            raise DatasetError(
                f"{src.location}: data.detector_crop_px = {c} is larger than the {ky}×{kx} "
                f"detector; use at most {min(ky, kx)} or null",
                path=src.path,
                dataset=src.dataset_path,
            )
        crop_size = (c, c)
        crop_start = (ky // 2 - c // 2, kx // 2 - c // 2)
    else:
        crop_size, crop_start = (ky, kx), (0, 0)
    b = data.detector_bin
    if crop_size[0] % b or crop_size[1] % b:
        divisors = [d for d in range(1, 17) if crop_size[0] % d == 0 and crop_size[1] % d == 0]
        raise DatasetError(
            f"{src.location}: data.detector_bin = {b} does not divide the "
            f"{crop_size[0]}×{crop_size[1]} detector window; use one of {divisors} or set "
            f"data.detector_crop_px to a multiple of {b}",
            path=src.path,
            dataset=src.dataset_path,
        )
    return ScanPlan(
        n_frames=n,
        frame_offset=off,
        recorded_scan_shape=recorded,
        flyback_columns=data.flyback_columns,
        crop_start=crop_start,
        crop_size=crop_size,
        detector_bin=b,
    )


def _walk(plan: ScanPlan) -> tuple[int, int, int]:
    """``(rows, recorded frames per row, kept frames per row)`` the loader steps through; a
    stack without a scan shape counts as rows of one frame."""
    if plan.recorded_scan_shape is None:
        return plan.n_frames - plan.frame_offset, 1, 1
    ny, nx_rec = plan.recorded_scan_shape
    return ny, nx_rec, nx_rec - plan.flyback_columns


def block_rows(src: FrameSource, plan: ScanPlan, block_bytes: int = LOAD_BLOCK_BYTES) -> int:
    """Scan rows the loader reads per block: ``block_bytes`` of frames, at least one row."""
    _, nx_rec, _ = _walk(plan)
    ky, kx = src.frame_shape
    row_bytes = nx_rec * ky * kx * max(src.dtype.itemsize, np.dtype(REAL).itemsize)
    return max(1, block_bytes // row_bytes)


def load_bytes(src: FrameSource, plan: ScanPlan, block_bytes: int = LOAD_BLOCK_BYTES) -> int:
    """Bytes :func:`icgd_core.io.load_dataset` allocates: the kept float32 patterns (after
    fly-back, crop and bin) plus one block's temporaries (the raw frames, their float32 copy
    and the pattern-sized copies made while binning, checking and shifting)."""
    rows, nx_rec, nx = _walk(plan)
    ky, kx = src.frame_shape
    cy, cx = plan.crop_size
    py, px = plan.pattern_shape
    real = np.dtype(REAL).itemsize
    block = min(rows, block_rows(src, plan, block_bytes))
    kept = rows * nx * py * px * real
    raw = block * nx_rec * ky * kx * src.dtype.itemsize
    copy = block * nx * cy * cx * real
    return kept + raw + copy + _BLOCK_PATTERN_COPIES * block * nx * py * px * real


@dataclass(frozen=True)
class DatasetInfo:
    """What a cheap look at a dataset file tells."""

    format: str
    """``hdf5``, ``npy``, ``zarr``, ``mib``, ``empad``, ``tiff`` or ``dm``."""
    path: str
    dataset_path: str | None
    """The dataset inside an HDF5 file or zarr group (none for .npy, .mib, a zarr array)."""
    shape: tuple[int, ...]
    """Shape of the stored array (frames of a .mib: ``(n, det_y, det_x)``)."""
    dtype: str
    n_frames: int
    scan_shape: tuple[int, int] | None
    """``(Ny, Nx)`` that will be loaded (fly-back columns dropped); none when the file does not
    say and ``data.scan_shape`` is not set."""
    detector_shape: tuple[int, int]
    """``(det_y, det_x)`` as recorded (after ``data.detector_transform``)."""
    pattern_shape: tuple[int, int]
    """Pattern shape after ``data.detector_crop_px`` and ``data.detector_bin`` (what
    :func:`icgd_core.config.check_geometry` needs)."""
    positions_in_file: bool
    """The file holds nominal positions: ``data.positions_path`` when set, else
    ``positions_nominal`` beside the dataset."""
    true_positions_in_file: bool
    """The file holds ``positions_true`` beside the dataset (simulated benchmarks)."""
    size_bytes: int
    """Size of the file (0 for a zarr directory)."""
    load_bytes: int
    """Memory :func:`icgd_core.io.load_dataset` allocates: float32 patterns after crop, bin
    and fly-back, plus its largest per-block buffers (frames after ``data.frame_offset`` when
    the scan shape is unknown)."""
    axis_order: str = "frames_first"
    """The stored array's axis order as read (``data.axis_order``, or what ``auto`` found)."""
    detector_transform: str = "identity"
    """``data.detector_transform`` applied to each frame; ``detector_shape`` is after it."""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return asdict(self)


def probe_file(path: str | Path, data: DataConfig) -> DatasetInfo:
    """Format, shape, dtype, scan and detector shape of ``path``, without reading the frames.

    Raises :class:`DatasetError` (naming the dataset or byte offset and the fix) for a missing,
    truncated or unreadable file, a missing dataset, a wrong rank or dtype, absurd sizes, a scan
    shape that does not match the frame count, and impossible crop/bin/offset settings.
    """
    with open_source(path, data) as src:
        plan = plan_scan(src, data, require_scan=False)
        nominal_name = data.positions_path or sibling_path(src.dataset_path, NOMINAL_NAME)
        has_nominal = _has(src, nominal_name)
        if data.positions_path is not None and not has_nominal:
            raise DatasetError(
                f"{src.location}: data.positions_path '{data.positions_path}' is not in the file; "
                "set it to the positions dataset or to null (the raster)",
                path=src.path,
                dataset=data.positions_path,
            )
        has_true = _has(src, sibling_path(src.dataset_path, TRUE_NAME))
        if plan.scan_shape is not None:  # cheap: positions are small; check their count now
            read_file_positions(src, plan, nominal_name)
            read_file_positions(src, plan, sibling_path(src.dataset_path, TRUE_NAME))
        return DatasetInfo(
            format=src.format.value,
            path=str(path),
            dataset_path=src.dataset_path,
            shape=src.shape,
            dtype=str(src.dtype),
            n_frames=src.n_frames,
            scan_shape=plan.scan_shape,
            detector_shape=src.frame_shape,
            pattern_shape=plan.pattern_shape,
            positions_in_file=has_nominal,
            true_positions_in_file=has_true,
            size_bytes=src.size_bytes,
            load_bytes=load_bytes(src, plan),
            axis_order=src.axis_order.value,
            detector_transform=src.detector_transform.value,
        )


def _has(src: FrameSource, name: str) -> bool:
    return src.read_positions(name) is not None


def read_file_positions(src: FrameSource, plan: ScanPlan, name: str) -> np.ndarray | None:
    """Positions ``(N, 2)`` at ``name`` in the file, fly-back columns dropped; none if absent.

    The array may list every recorded scan point (fly-back columns included) or only the kept
    ones.
    """
    raw = src.read_positions(name)
    if raw is None or plan.recorded_scan_shape is None:
        return None
    ny, nx_rec = plan.recorded_scan_shape
    nx = nx_rec - plan.flyback_columns
    counts = (ny * nx_rec,) if plan.flyback_columns == 0 else (ny * nx_rec, ny * nx)
    arr = check_positions(raw, name, src.location, counts, src.path)
    if arr.shape[0] == ny * nx_rec and plan.flyback_columns:
        arr = arr.reshape(ny, nx_rec, 2)[:, :nx].reshape(-1, 2)
    return arr
