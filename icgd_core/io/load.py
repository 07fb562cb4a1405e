"""Load a dataset into the engine's layout: float32 ``(N, K, K)`` patterns, ifftshifted once.

One pass over the file, a block of scan rows at a time: read (in the stored axis order, each
frame reoriented by ``data.detector_transform``), drop fly-back columns, crop, bin,
check for NaN/Inf, negative and empty patterns, ifftshift, store. A large file is therefore read
once, through bounded buffers (file reads, HDF5 hyperslabs; the readers map no file whose frames
are contiguous), so the process holds the kept float32 patterns and one block at a time.
"""

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from icgd_core._arrays import readonly
from icgd_core.config import DataConfig, ExperimentConfig
from icgd_core.conventions import REAL
from icgd_core.io._source import FrameSource, physical_memory_bytes
from icgd_core.io.errors import DatasetError
from icgd_core.io.positions import raster_positions
from icgd_core.io.probe_file import (
    LOAD_BLOCK_BYTES,
    NOMINAL_NAME,
    TRUE_NAME,
    ScanPlan,
    block_rows,
    load_bytes,
    open_source,
    plan_scan,
    read_file_positions,
    sibling_path,
)
from icgd_core.physics import real_space_pixel_A

__all__ = ["Dataset", "check_values", "load_dataset", "load_source"]

_CHUNK_BYTES = LOAD_BLOCK_BYTES
"""Bytes of frames read at a time (:data:`~icgd_core.io.probe_file.LOAD_BLOCK_BYTES`, the
block that ``DatasetInfo.load_bytes`` counts)."""
# An all-zero pattern is implausible when patterns hold this many counts on average
# (Poisson probability exp(-20) ≈ 2e-9); below it (very low dose) empty patterns are kept.
_ZERO_PATTERN_MIN_MEAN = 20.0
# Patterns are detector counts or intensities. Dark-subtracted detectors (EMPAD, gain-normalised
# Gatan) leave small negative noise around zero, which the loader clamps to 0; negative values
# holding more than 1 % of the positive mass are no such noise but wrong data (a signed/unsigned
# mix-up, a background subtracted twice, a phase image), and are refused.
_MAX_NEGATIVE_FRACTION = 0.01


@dataclass(frozen=True)
class Dataset:
    """Patterns and positions ready for the engine. Arrays are read-only.

    ``positions_true_A`` is in the frame of ``positions_nominal_A``: when the nominal positions
    are the raster and the file also carries ``positions_nominal``, the true positions are
    translated by the difference of the two nominal sets' means.
    """

    patterns: npt.NDArray[np.float32]
    """float32 ``(N, K, K)``, zero frequency at ``(0, 0)`` (ifftshifted)."""
    scan_shape: tuple[int, int]
    """``(Ny, Nx)``, ``N = Ny * Nx``, row-major."""
    positions_nominal_A: npt.NDArray[np.float64]
    """float64 ``(N, 2)`` ``(y, x)`` Å: from ``data.positions_path`` or the centred raster."""
    positions_true_A: npt.NDArray[np.float64] | None
    """float64 ``(N, 2)`` when the file has ``positions_true`` (benchmarks), else none."""
    pixel_size_A: float
    """Real-space pixel of the reconstruction, ``1 / (K Δk)`` with the binned detector pixel."""
    sha256: str | None = None
    """Whole-file checksum when the caller knows it (the service does)."""
    source: str = ""
    """Where the patterns came from, for messages."""
    single_use: bool = False
    """The patterns belong to this dataset alone and serve one reconstruction
    (``load_dataset(..., single_use=True)``): :func:`icgd_core.workflow.reconstruct` takes them
    over (:meth:`take_patterns`) and turns them into the engine's amplitudes in place, so a run
    holds one pattern-sized array. The dataset is then spent: its ``patterns`` are empty and a
    second reconstruction refuses it. Without it a run copies the patterns and leaves them."""

    def take_patterns(self) -> npt.NDArray[np.float32]:
        """Hand the patterns of a :attr:`single_use` dataset over, writeable, to the caller,
        who becomes their only holder; the dataset keeps an empty ``(0, K, K)`` stack. Raises
        ``ValueError`` for a dataset that is not single-use or whose patterns were taken."""
        if not self.single_use:
            raise ValueError(
                f"{self.source or 'dataset'}: its patterns may be shared, so they cannot be "
                "taken over; load it with single_use=True"
            )
        patterns = self.patterns
        if patterns.shape[0] == 0:
            raise ValueError(
                f"{self.source or 'dataset'}: its patterns were taken by an earlier "
                "reconstruction (single_use); load the dataset again"
            )
        patterns.flags.writeable = True  # raises for a view of someone else's read-only array
        # The one documented change of a frozen dataset: the stack moves to the caller.
        object.__setattr__(self, "patterns", readonly(np.empty((0, *patterns.shape[1:]), REAL)))
        return patterns

    @property
    def n_positions(self) -> int:
        """N."""
        return int(self.patterns.shape[0])

    @property
    def window_px(self) -> int:
        """K."""
        return int(self.patterns.shape[-1])


def _bin(frames: npt.NDArray[np.float32], b: int) -> npt.NDArray[np.float32]:
    if b == 1:
        return frames
    n, ky, kx = frames.shape
    binned: npt.NDArray[np.float32] = frames.reshape(n, ky // b, b, kx // b, b).sum(axis=(2, 4))
    return binned


def _known(shape: tuple[int, int] | None) -> tuple[int, int]:
    """A scan shape of a plan made with ``require_scan`` (so never none)."""
    if shape is None:
        raise ValueError("the scan plan has no scan shape: plan it with require_scan=True")
    return shape


def _check_memory(src: FrameSource, plan: ScanPlan) -> None:
    ny, nx = _known(plan.scan_shape)
    ky, kx = plan.pattern_shape
    need = load_bytes(src, plan, _CHUNK_BYTES)
    have = physical_memory_bytes()
    if have is not None and need > have:
        raise DatasetError(
            f"{src.location}: loading needs {need / 2**30:.1f} GiB ({ny * nx} patterns of "
            f"{ky}×{kx} float32 and the block being read) but this machine has "
            f"{have / 2**30:.1f} GiB; set data.detector_bin or data.detector_crop_px, or use a "
            "larger worker",
            path=src.path,
            dataset=src.dataset_path,
        )


class _ValueTally:
    """NaN/Inf, negative and empty-pattern bookkeeping over blocks of patterns, then one verdict.

    ``where(m)`` names pattern ``m`` for messages (a scan index, or a file frame). In the block
    handed back non-finite values are zeroed and negative values clamped to 0, so the caller
    can store it; :meth:`finish` refuses the dataset when either was more than noise.
    """

    def __init__(
        self, src: FrameSource, n: int, where: Callable[[int], str], fix_nonfinite: str
    ) -> None:
        self.src, self.n, self.where, self.fix_nonfinite = src, n, where, fix_nonfinite
        self.may_be_nonfinite = src.dtype.kind == "f"  # integer counts cannot hold NaN
        self.may_be_negative = src.dtype.kind in "if"
        self.bad_values = self.bad_patterns = self.zero_patterns = 0
        self.first_bad = self.first_zero = -1
        self.total = self.negative = 0.0
        self.heavy: tuple[int, float, float] | None = None  # first pattern negative beyond noise
        self.nonpositive = 0
        self.first_nonpositive: tuple[int, float] | None = None

    def add(self, frames: np.ndarray, first: int) -> np.ndarray:
        if self.may_be_nonfinite:
            finite = np.isfinite(frames)
            if not finite.all():
                per_pattern = (~finite).sum(axis=(1, 2))
                self.bad_values += int(per_pattern.sum())
                self.bad_patterns += int(np.count_nonzero(per_pattern))
                if self.first_bad < 0:
                    self.first_bad = first + int(np.argmax(per_pattern > 0))
                frames = np.where(finite, frames, 0)
        self.total += float(frames.sum(dtype=np.float64))
        zeros = ~np.any(frames != 0, axis=(1, 2))
        if zeros.any():
            self.zero_patterns += int(zeros.sum())
            if self.first_zero < 0:
                self.first_zero = first + int(np.argmax(zeros))
        if self.may_be_negative and frames.size and frames.min() < 0:
            frames = self._negatives(frames, first, zeros)
        return frames

    def _negatives(self, frames: np.ndarray, first: int, zeros: np.ndarray) -> np.ndarray:
        """Tally the negative mass of a block and hand it back clamped to 0."""
        sums = frames.sum(axis=(1, 2), dtype=np.float64)
        negative = -np.minimum(frames, 0).sum(axis=(1, 2), dtype=np.float64)
        positive = sums + negative
        self.negative += float(negative.sum())
        heavy = negative > _MAX_NEGATIVE_FRACTION * positive
        if self.heavy is None and heavy.any():
            m = int(np.argmax(heavy))
            self.heavy = (first + m, float(negative[m]), float(positive[m]))
        nonpositive = (sums <= 0) & ~zeros
        if nonpositive.any():
            self.nonpositive += int(nonpositive.sum())
            if self.first_nonpositive is None:
                m = int(np.argmax(nonpositive))
                self.first_nonpositive = (first + m, float(sums[m]))
        clamped: np.ndarray = np.maximum(frames, 0)
        return clamped

    def finish(self) -> None:
        src, n = self.src, self.n
        if self.bad_values:
            raise DatasetError(
                f"{src.location}: {self.bad_values} non-finite values (NaN or Inf) in "
                f"{self.bad_patterns} of {n} patterns; the first is {self.where(self.first_bad)}. "
                f"Replace them (e.g. by 0 for dead pixels) {self.fix_nonfinite}",
                path=src.path,
                dataset=src.dataset_path,
            )
        if self.zero_patterns == n:
            raise DatasetError(
                f"{src.location}: every pattern is zero; the dataset holds no signal. Check "
                "data.dataset_path (it may name a mask or dark frame) and the detector settings",
                path=src.path,
                dataset=src.dataset_path,
            )
        self._check_negatives()
        mean = self.total / max(1, n - self.zero_patterns)
        if self.zero_patterns and mean >= _ZERO_PATTERN_MIN_MEAN:
            raise DatasetError(
                f"{src.location}: {self.zero_patterns} of {n} patterns are entirely zero (the "
                f"first is {self.where(self.first_zero)}) while the others hold {mean:.4g} counts "
                "on average; this usually means skipped trigger frames (set data.frame_offset) "
                "or fly-back columns (set data.flyback_columns)",
                path=src.path,
                dataset=src.dataset_path,
            )

    def _check_negatives(self) -> None:
        src, n = self.src, self.n
        positive = self.total + self.negative
        if self.negative > _MAX_NEGATIVE_FRACTION * positive:
            first = ""
            if self.heavy is not None:
                m, neg, pos = self.heavy
                first = (
                    f"; the first pattern beyond 1 % is {self.where(m)} ({neg:.4g} negative "
                    f"against {pos:.4g} positive)"
                )
            share = (
                f"{100 * self.negative / positive:.3g} % of the positive {positive:.4g}"
                if positive > 0
                else "and no value is positive"
            )
            raise DatasetError(
                f"{src.location}: negative values sum to -{self.negative:.4g}, {share}{first}. "
                "Detector counts or dark-subtracted intensities dip "
                f"below zero by noise only (at most {100 * _MAX_NEGATIVE_FRACTION:g} %): check "
                "data.dataset_path, the dtype (signed or unsigned), and that the dark reference "
                "is subtracted once",
                path=src.path,
                dataset=src.dataset_path,
            )
        if self.first_nonpositive is not None and positive > 0:
            m, total = self.first_nonpositive
            mean = self.total / max(1, n - self.zero_patterns)
            raise DatasetError(
                f"{src.location}: {self.nonpositive} of {n} patterns sum to zero or less (the "
                f"first is {self.where(m)}, sum {total:.4g}) while the patterns hold {mean:.4g} "
                "on average; a pattern without signal but with negative values is not detector "
                "data: check the dark subtraction and data.frame_offset",
                path=src.path,
                dataset=src.dataset_path,
            )


def _ifftshift_into(out: np.ndarray, frames: np.ndarray) -> None:
    """``out[...] = np.fft.ifftshift(frames, axes=(-2, -1))`` without the shifted copy."""
    hy, hx = frames.shape[-2] // 2, frames.shape[-1] // 2
    ky, kx = frames.shape[-2] - hy, frames.shape[-1] - hx  # ifftshift: out[i] = in[(i + h) % K]
    out[:, :ky, :kx] = frames[:, hy:, hx:]
    out[:, :ky, kx:] = frames[:, hy:, :hx]
    out[:, ky:, :kx] = frames[:, :hy, hx:]
    out[:, ky:, kx:] = frames[:, :hy, :hx]


def _read_patterns(
    src: FrameSource, plan: ScanPlan, on_block: Callable[[float], None] | None
) -> npt.NDArray[np.float32]:
    ny, nx_rec = _known(plan.recorded_scan_shape)
    nx = nx_rec - plan.flyback_columns
    k = plan.pattern_shape
    y0, x0 = plan.crop_start
    cy, cx = plan.crop_size
    out = np.empty((ny * nx, *k), dtype=REAL)
    rows_per_chunk = block_rows(src, plan, _CHUNK_BYTES)

    def where(m: int) -> str:
        iy, ix = divmod(m, nx)
        return f"file frame {plan.frame_offset + iy * nx_rec + ix} (scan iy={iy}, ix={ix})"

    tally = _ValueTally(src, ny * nx, where, "before loading")
    for r0 in range(0, ny, rows_per_chunk):
        r1 = min(ny, r0 + rows_per_chunk)
        start = plan.frame_offset + r0 * nx_rec
        raw = src.read_frames(start, start + (r1 - r0) * nx_rec)
        raw = raw.reshape(r1 - r0, nx_rec, *src.frame_shape)[:, :nx]
        raw = raw.reshape(-1, *src.frame_shape)[:, y0 : y0 + cy, x0 : x0 + cx]
        frames = tally.add(_bin(raw.astype(REAL), plan.detector_bin), r0 * nx)
        del raw
        _ifftshift_into(out[r0 * nx : r1 * nx], frames)
        if on_block is not None:
            on_block(r1 / ny)
    tally.finish()
    return out


def check_values(
    path: str | Path, data: DataConfig, *, on_block: Callable[[float], None] | None = None
) -> None:
    """Read every frame of ``path`` once, in bounded blocks, keeping none, and raise
    :class:`DatasetError` for what :func:`load_dataset` would refuse in the values: NaN/Inf,
    a dataset that is zero throughout, empty patterns among full ones, negative values beyond
    noise. For checking an upload without the memory a load takes (and without a scan shape:
    frames are counted as stored). ``on_block(fraction)`` as for :func:`load_dataset`.
    """
    with open_source(path, data) as src:
        n = src.n_frames
        step = max(1, _CHUNK_BYTES // (src.frame_shape[0] * src.frame_shape[1] * 4))
        tally = _ValueTally(src, n, lambda m: f"file frame {m}", "and upload again")
        for start in range(0, n, step):
            stop = min(n, start + step)
            tally.add(src.read_frames(start, stop).astype(REAL), start)
            if on_block is not None:
                on_block(stop / n)
        tally.finish()


def _positions(
    src: FrameSource, plan: ScanPlan, data: DataConfig, experiment: ExperimentConfig
) -> tuple[np.ndarray, np.ndarray | None]:
    raster = raster_positions(
        _known(plan.scan_shape), experiment.scan_step_A, rotation_deg=experiment.scan_rotation_deg
    )
    translate = np.zeros(2)
    if data.positions_path is not None:
        nominal = read_file_positions(src, plan, data.positions_path)
        if nominal is None:
            raise DatasetError(
                f"{src.location}: data.positions_path '{data.positions_path}' is not in the "
                "file; set it to the positions dataset or to null (the raster)",
                path=src.path,
                dataset=data.positions_path,
            )
    else:
        nominal = raster
        in_file = read_file_positions(src, plan, sibling_path(src.dataset_path, NOMINAL_NAME))
        if in_file is not None:
            translate = raster.mean(axis=0) - in_file.mean(axis=0)
    true = read_file_positions(src, plan, sibling_path(src.dataset_path, TRUE_NAME))
    if true is not None:
        true = true + translate
    return nominal, true


def load_source(
    src: FrameSource,
    data: DataConfig,
    experiment: ExperimentConfig,
    sha256: str | None,
    on_block: Callable[[float], None] | None = None,
    *,
    single_use: bool = False,
) -> Dataset:
    """The :class:`Dataset` of an open :class:`FrameSource` (what :func:`load_dataset` does
    once the file is open); for sources that are no file, such as a simulation in memory."""
    plan = plan_scan(src, data, require_scan=True)
    ky, kx = plan.pattern_shape
    if ky != kx:
        raise DatasetError(
            f"{src.location}: the patterns are {ky}×{kx} pixels; the engine needs a square "
            f"window: set data.detector_crop_px (at most {min(ky, kx) * plan.detector_bin})",
            path=src.path,
            dataset=src.dataset_path,
        )
    _check_memory(src, plan)
    patterns = _read_patterns(src, plan, on_block)
    nominal, true = _positions(src, plan, data, experiment)
    pixel_invA = experiment.pixel_invA * plan.detector_bin
    return Dataset(
        patterns=readonly(patterns),
        scan_shape=_known(plan.scan_shape),
        positions_nominal_A=readonly(np.ascontiguousarray(nominal, dtype=np.float64)),
        positions_true_A=None if true is None else readonly(np.ascontiguousarray(true)),
        pixel_size_A=real_space_pixel_A(ky, pixel_invA),
        sha256=sha256,
        source=src.location,
        single_use=single_use,
    )


def load_dataset(
    path: str | Path,
    data: DataConfig,
    experiment: ExperimentConfig,
    *,
    sha256: str | None = None,
    on_block: Callable[[float], None] | None = None,
    single_use: bool = False,
) -> Dataset:
    """Read ``path`` as ``data`` says, with positions from the file or the raster.

    Raises :class:`DatasetError` naming the dataset, frame or byte offset and the fix for every
    problem :func:`probe_file` finds, and for NaN/Inf values (how many, the first frame), empty
    patterns, non-square patterns and data too large for this machine.

    Negative values: small ones are the noise of dark-subtracted detectors and are clamped to 0
    (after binning); the dataset is refused when they hold more than 1 % of the positive mass,
    or when a pattern that is not all zero sums to zero or less.

    ``on_block(fraction)`` is called after each block of scan rows with the fraction of frames
    read so far, in (0, 1]; whatever it raises propagates (a worker stops a load this way).

    ``single_use``: the dataset is for one reconstruction, which takes its patterns over and
    holds them once, as amplitudes (:attr:`Dataset.single_use`); for a caller that reads
    nothing of the patterns afterwards (the command line, a worker job).

    The source is read through bounded buffers (file reads, HDF5 hyperslabs), not mapped, and
    is closed on return: the process holds the kept patterns and one block at a time.
    """
    with open_source(path, data) as src:
        return load_source(src, data, experiment, sha256, on_block, single_use=single_use)
