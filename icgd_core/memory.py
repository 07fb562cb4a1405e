"""How much memory a reconstruction job needs, estimated before any pattern is read.

The service refuses a job whose estimate exceeds what a worker may use (a 422 naming the field
to change) and the worker child checks again before loading, so that a job that cannot fit
fails as the user's mistake with the fix instead of as a ``MemoryError`` hours later.

The estimate is an upper bound of the arrays that are alive at the same time, in bytes:

- **patterns**: the run of a single-use dataset (``load_dataset(..., single_use=True)``, as
  the command line and a worker job load it) holds the patterns once: the loaded float32
  ``(N, K, K)`` stack becomes the engine's amplitudes ``√I`` in place, and a transposition
  found by the calibration is made in place too. So the part is the larger of the load's peak
  (the loader's own figure ``load_bytes``: the stack plus one block being read) and the stack
  plus what stands beside it later: the calibration's bounded working set and, in double
  precision, the float64 amplitudes (a new array);
- **object**: complex ``(H, W)`` over the field of view, i.e. the scan's extent plus one
  probe window, the engine's halo and its margin (``8 px + 10 %`` of the extent), on the
  reconstruction grid (``engine.upsample`` included; for ``auto`` the finest grid it may
  choose, :data:`~icgd_core.config.UPSAMPLE_AUTO_MAX`), times :data:`OBJECT_COPIES`
  (engine state, deformed object, checkpoint snapshot, the constraints' double-precision FFT,
  the results);
- **engine**: the probe (``(u K)²`` complex, :data:`PROBE_COPIES` of it); what each pass holds
  per position: its sub-pixel Fourier ramps, two ``(N, u K)`` complex arrays
  (:func:`ramp_bytes_per_pixel`; the conjugates are formed where used) made through one
  bounded complex128 block (:data:`RAMP_WORK_BYTES`), and :data:`POSITION_OBJECT_BYTES` of
  per-position views and sums; in a dense 256² scan of 128² windows the ramps take 128 MiB
  (complex64). Then the batch buffers of ``engine.update``: ``sequential`` preallocates them
  for at most ``2²⁰`` window pixels per batch (one window when a window is larger) plus one
  position's patch and 2D ramp; ``simultaneous`` on the CPU makes the arrays of one
  mini-batch (``engine.batch_size`` windows, at most ``2¹⁷`` window pixels or one window:
  :data:`SIMULTANEOUS_WINDOW_ITEMS` per window pixel) and its object update sums
  over the object grid in float64 (counted in **object**,
  :data:`SIMULTANEOUS_OBJECT_BYTES` per pixel);
- with ``engine.device = gpu`` the check is of **host** memory: the patterns, the object
  copies, the probe copies and the ramps (made on the host, then copied) are counted; the
  mini-batch arrays, the object update sums and the device copies of amplitudes, object,
  probe and ramps live in the device's memory, which is not checked here (a batch that does
  not fit there fails as CuPy's out-of-memory error; lower ``engine.batch_size``);
- the HPF fit at C (``icgd`` with ``hpf.enabled``), which runs between passes: its basis of
  at most :data:`HPF_MAX_FIT_PEAKS` (and N / 48) peaks, :data:`HPF_FIT_BYTES` per peak and
  position, counted in the engine part (it runs between passes, beside the plan's buffers);
- :data:`PROCESS_BASE_BYTES` for the interpreter and its libraries.
"""

import math
import os
from dataclasses import dataclass

from icgd_core.config import (
    ConfigError,
    Device,
    Mode,
    Precision,
    ReconstructionConfig,
    UpdateMode,
    Upsample,
)
from icgd_core.physics import real_space_pixel_A

__all__ = [
    "CALIBRATION_WORK_BYTES",
    "HPF_FIT_BYTES",
    "HPF_MAX_FIT_PEAKS",
    "OBJECT_COPIES",
    "POSITION_OBJECT_BYTES",
    "PROBE_COPIES",
    "PROCESS_BASE_BYTES",
    "RAMP_WORK_BYTES",
    "SIMULTANEOUS_OBJECT_BYTES",
    "SIMULTANEOUS_WINDOW_ITEMS",
    "MemoryEstimate",
    "check_job_memory",
    "default_memory_limit_bytes",
    "estimate_job_memory",
    "estimate_job_memory_bytes",
    "ramp_bytes_per_pixel",
]

OBJECT_COPIES = 8
"""Object-sized complex arrays alive at once (state, deformation, snapshot, FFTs, results)."""
PROBE_COPIES = 8
"""Probe-sized complex arrays alive at once (probe, its update, snapshot, results)."""
PROCESS_BASE_BYTES = 256 * 2**20
"""The worker process before any array: interpreter, NumPy, SciPy, h5py, zarr."""
POSITION_OBJECT_BYTES = 1024
"""Python objects a pass keeps per position (views of its ramps, amplitudes and GD sums, its
window start as a list; measured about 0.7 kB)."""

_HALO_PX = 1  # icgd_core.engine.grid.HALO_PX (not imported: that would load SciPy)
HPF_MAX_FIT_PEAKS = 32
"""``icgd_core.constraints.hpf.MAX_FIT_PEAKS`` (not imported: that would load SciPy)."""
HPF_FIT_BYTES = 640
"""Bytes per fitted HPF peak and scan position at the fit's peak: 12 float64 basis maps, their
high-pass and the least-squares copies (measured 440–520 B on a 256² scan)."""
_BATCH_ELEMENTS = 1 << 20  # icgd_core.engine.epie._BUFFER_ELEMENTS: window pixels per batch
_MARGIN_PX = 8  # icgd_core.engine.state.initial_state: 8 px + 10 % of the scan's extent
_MARGIN_FRACTION = 0.1
CALIBRATION_WORK_BYTES = 2 * 2**22 * 8
"""The calibration's working set beside the patterns at most: a float64 block of 2²² values
(whole patterns, fewer when the stack is smaller) and its whole-number test
(``icgd_core.calibration.com``)."""
_FLOAT32 = 4
_INDEX = 8  # int64 flat object indices of the simultaneous gathers and scatters
_SIMULTANEOUS_ELEMENTS = 1 << 17  # icgd_core.engine.epie._SIMULTANEOUS_CPU_ELEMENTS
RAMP_WORK_BYTES = 2 * 16 * (1 << 16)
"""The complex128 block through which a pass makes its ramps (``icgd_core.engine._pass``:
``2¹⁶`` phases, reused), twice over for its small per-block temporaries."""
SIMULTANEOUS_OBJECT_BYTES = 64
"""Bytes per object pixel of the simultaneous object update on the CPU at its peak: four
float64 ``bincount`` sums (illumination, its step, the real and imaginary updates) and their
complex128 combination and its sum (``icgd_core.engine._simultaneous``)."""
SIMULTANEOUS_WINDOW_ITEMS = (6, 3, 2)
"""Per window pixel of a simultaneous mini-batch on the CPU, what is alive at once at most:
complex items (shifted probe, ramp, exit wave, probe update and two temporaries), real items
(the illumination's squares and sum) and 8-byte items (the scattered pixels' int64 indices
and a ``bincount``'s float64 weights); the halo window and its indices, the detector's arrays
and, with upsampling, the window-sized factor are counted beside them."""


def ramp_bytes_per_pixel(complex_item: int) -> int:
    """Bytes per position and window-side pixel that a pass keeps for its sub-pixel ramps: the
    two per-axis ``(N, W)`` arrays of the engine's complex dtype (``complex_item`` bytes); they
    are made through :data:`RAMP_WORK_BYTES` at most, whatever ``N``."""
    return 2 * complex_item


def _sequential_buffers(capacity: int, window: int, detector: int, complex_item: int,
                        real_item: int) -> int:
    """The sequential pass's preallocated work arrays (``icgd_core.engine._workspace``) for
    batches of ``capacity`` windows: shifted probes, exit waves and probe updates, and with
    upsampling the window-sized modulus factor."""
    per_window = 3 * complex_item * window * window
    per_window += real_item * (window * window if window > detector else 1)
    return capacity * per_window


def _simultaneous_buffers(capacity: int, window: int, detector: int, complex_item: int,
                          real_item: int) -> int:
    """The arrays of one simultaneous mini-batch of ``capacity`` windows on the CPU at their
    peak (``icgd_core.engine._simultaneous``), and the probe's spectrum and update."""
    halo = window + 2 * _HALO_PX
    n_complex, n_real, n_wide = SIMULTANEOUS_WINDOW_ITEMS
    per_window = (n_complex * complex_item + n_real * real_item + n_wide * 8) * window * window
    per_window += (_INDEX + complex_item) * halo * halo  # the halo's indices and its gather
    # The detector's modulus, amplitudes, residual and its square; with upsampling the
    # window-sized factor and the measured pixels of the wave, gathered.
    per_window += 4 * real_item * detector * detector
    if window > detector:
        per_window += real_item * window * window + complex_item * detector * detector
    # The probe's spectrum, its update, their product and its cast.
    return capacity * per_window + 4 * window * window * complex_item


_GIB = 2**30


@dataclass(frozen=True)
class MemoryEstimate:
    """The memory a job needs, in bytes, by what holds it (see the module docstring)."""

    patterns: int
    """The pattern stack (held once, as the amplitudes) and what stands beside it."""
    object: int
    """Object-sized arrays over the field of view (and the simultaneous update's sums)."""
    engine: int
    """Probe copies, the per-position ramps and views, and the batch work buffers."""
    base: int
    """The process itself."""
    object_shape: tuple[int, int]
    """``(H, W)`` pixels of the object grid."""
    pixel_size_A: float
    """Object pixel (reconstruction grid, upsampling included), Å."""
    field_of_view_A: tuple[float, float]
    """Extent of the scan positions ``(y, x)``, Å."""

    @property
    def total(self) -> int:
        """Everything at once, in bytes."""
        return self.patterns + self.object + self.engine + self.base


def _extent_A(config: ReconstructionConfig, scan_shape: tuple[int, int]) -> tuple[float, float]:
    """Bounding box ``(y, x)`` in Å of the (rotated) nominal raster."""
    exp = config.experiment
    ly = (scan_shape[0] - 1) * exp.scan_step_A
    lx = (scan_shape[1] - 1) * exp.scan_step_A
    theta = math.radians(exp.scan_rotation_deg)
    c, s = abs(math.cos(theta)), abs(math.sin(theta))
    return c * ly + s * lx, s * ly + c * lx


def estimate_job_memory(
    config: ReconstructionConfig,
    scan_shape: tuple[int, int],
    pattern_shape: tuple[int, int],
    *,
    load_bytes: int | None = None,
) -> MemoryEstimate:
    """The memory a reconstruction of ``config`` on a ``scan_shape`` scan of ``pattern_shape``
    patterns (after crop and bin) needs at its peak, by part.

    ``load_bytes``: what the loader says it allocates (``DatasetInfo.load_bytes``) when known;
    otherwise the float32 stack. Positions are taken as the nominal raster of the config's
    step and rotation.
    """
    ny, nx = (int(v) for v in scan_shape)
    ky, kx = (int(v) for v in pattern_shape)
    n = ny * nx
    double = config.engine.precision is Precision.DOUBLE
    real_item = 8 if double else 4
    complex_item = 2 * real_item
    upsample = config.engine.max_upsample  # auto: the worst case, decided only on the data
    detector = max(ky, kx)
    window = detector * upsample
    pixel_invA = config.experiment.pixel_invA * config.data.detector_bin
    pixel_A = real_space_pixel_A(detector, pixel_invA) / upsample

    stack = n * ky * kx * _FLOAT32
    loaded = int(load_bytes) if load_bytes is not None and load_bytes > 0 else stack
    beside = n * ky * kx * real_item if double else 0  # float32 amplitudes are made in place
    if config.calibration.enabled:  # its float64 blocks hold whole patterns, at most the stack
        block_values = min(n * ky * kx, max(CALIBRATION_WORK_BYTES // 16, ky * kx))
        beside += 16 * block_values
    patterns = max(loaded, stack + beside)

    ey, ex = _extent_A(config, (ny, nx))
    extent_px = max(ey, ex) / pixel_A
    margin = _MARGIN_PX + math.ceil(_MARGIN_FRACTION * extent_px)
    pad = window + 2 * (margin + _HALO_PX) + 2
    shape = (math.ceil(ey / pixel_A) + pad, math.ceil(ex / pixel_A) + pad)
    obj = OBJECT_COPIES * shape[0] * shape[1] * complex_item

    engine_config = config.engine
    if engine_config.device is Device.CPU:
        host = True
    elif engine_config.device is Device.GPU:  # the batch arrays are device memory
        host = False
    else:
        raise ConfigError(f"engine.device: unknown device {engine_config.device!r}",
                          field="engine.device")
    if engine_config.update is UpdateMode.SEQUENTIAL:
        capacity = max(1, _BATCH_ELEMENTS // (window * window))
        buffers = _sequential_buffers
    elif engine_config.update is UpdateMode.SIMULTANEOUS:
        capacity = max(1, _SIMULTANEOUS_ELEMENTS // (window * window))
        buffers = _simultaneous_buffers
        if host:  # the object update's float64 sums; on a GPU they are device memory
            obj += SIMULTANEOUS_OBJECT_BYTES * shape[0] * shape[1]
    else:
        raise ConfigError(f"engine.update: unknown mode {engine_config.update!r}",
                          field="engine.update")
    if engine_config.batch_size is not None:
        capacity = min(capacity, int(engine_config.batch_size))
    capacity = min(capacity, n)
    work = buffers(capacity, window, detector, complex_item, real_item) if host else 0
    # Per position: the pass's sub-pixel ramps and its views, and the block they are made in.
    positions = n * (window * ramp_bytes_per_pixel(complex_item) + POSITION_OBJECT_BYTES)
    engine = (
        PROBE_COPIES * window * window * complex_item + work + positions + RAMP_WORK_BYTES
    )
    if config.mode is Mode.ICGD and config.hpf.enabled:  # beside the plan's buffers
        engine += n * min(n // 48, HPF_MAX_FIT_PEAKS) * HPF_FIT_BYTES

    return MemoryEstimate(
        patterns=int(patterns),
        object=int(obj),
        engine=int(engine),
        base=PROCESS_BASE_BYTES,
        object_shape=(int(shape[0]), int(shape[1])),
        pixel_size_A=float(pixel_A),
        field_of_view_A=(float(ey), float(ex)),
    )


def estimate_job_memory_bytes(
    config: ReconstructionConfig,
    scan_shape: tuple[int, int],
    pattern_shape: tuple[int, int],
    *,
    load_bytes: int | None = None,
) -> int:
    """:func:`estimate_job_memory`'s total, in bytes."""
    return estimate_job_memory(config, scan_shape, pattern_shape, load_bytes=load_bytes).total


def _gib(n: float) -> str:
    return f"{n / _GIB:.3g} GiB"


def check_job_memory(
    config: ReconstructionConfig,
    scan_shape: tuple[int, int],
    pattern_shape: tuple[int, int],
    limit_bytes: int,
    *,
    load_bytes: int | None = None,
) -> MemoryEstimate:
    """The estimate, or :class:`ConfigError` naming the field to change when it exceeds
    ``limit_bytes``: ``experiment.scan_step_A`` (or ``engine.upsample``) when the object over
    the field of view dominates, ``data.detector_bin`` when the patterns do, ``engine.upsample``
    (or ``data.detector_bin``) when the probe window's buffers do. ``engine.upsample = auto``
    is estimated at the finest grid it may choose; when only the detector's grid fits, the
    error names ``engine.upsample``, else the field that the detector's grid needs changed."""
    est = estimate_job_memory(config, scan_shape, pattern_shape, load_bytes=load_bytes)
    if est.total <= limit_bytes:
        return est
    if isinstance(config.engine.upsample, Upsample):  # auto: would the detector's grid fit?
        coarse = config.model_copy(
            update={"engine": config.engine.model_copy(update={"upsample": 1})}
        )
        fine = est
        est = estimate_job_memory(coarse, scan_shape, pattern_shape, load_bytes=load_bytes)
        if est.total <= limit_bytes:
            raise ConfigError(
                f"engine.upsample: the job needs about {_gib(fine.total)} of memory if "
                f"engine.upsample = auto chooses {config.engine.max_upsample} but a job may use "
                f"at most {_gib(limit_bytes)} here: set engine.upsample = 1 "
                f"({_gib(est.total)})",
                field="engine.upsample",
            )
        config = coarse  # it does not fit on any grid: name what else to change
    ny, nx = scan_shape
    need = (
        f"the job needs about {_gib(est.total)} of memory (patterns {_gib(est.patterns)}, "
        f"object {_gib(est.object)}, probe and buffers {_gib(est.engine)}) but a job may use at "
        f"most {_gib(limit_bytes)} here"
    )
    upsample = config.engine.max_upsample
    lower = f"lower engine.upsample (now {upsample})"
    largest = max(
        ("patterns", est.patterns),
        ("object", est.object),
        ("engine", est.engine),
        key=lambda part: part[1],
    )[0]
    if largest == "object":
        ey, ex = est.field_of_view_A
        h, w = est.object_shape
        view = (
            f"the field of view ({ny}×{nx} positions at {config.experiment.scan_step_A:g} Å = "
            f"{ey:.4g} × {ex:.4g} Å) is a {h}×{w}-pixel object at {est.pixel_size_A:.3g} Å"
        )
        if upsample > 1:
            raise ConfigError(
                f"engine.upsample: {need}; {view}: {lower}",
                field="engine.upsample",
            )
        raise ConfigError(
            f"experiment.scan_step_A: {need}; {view}: check the scan step (in Å) and the scan "
            "shape, or reconstruct a smaller part of the scan",
            field="experiment.scan_step_A",
        )
    if largest == "engine" and upsample > 1:
        raise ConfigError(
            f"engine.upsample: {need}; the {upsample}× finer grid makes each probe window "
            f"{upsample * max(pattern_shape)} px: {lower}",
            field="engine.upsample",
        )
    raise ConfigError(
        f"data.detector_bin: {need}; {ny * nx} patterns of {pattern_shape[0]}×{pattern_shape[1]} "
        "pixels: bin the detector (data.detector_bin) or crop it (data.detector_crop_px)",
        field="data.detector_bin",
    )


def _cgroup_limit_bytes() -> int | None:
    """The memory limit of this process's cgroup (v2 ``memory.max`` or v1), if any."""
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path) as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 2**60:
            return int(text)
    return None


def default_memory_limit_bytes(fraction: float = 0.75) -> int | None:
    """``fraction`` of this machine's physical memory (or of its cgroup's limit, when lower);
    none when the platform does not say."""
    try:
        physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        physical = None
    limits = [v for v in (physical, _cgroup_limit_bytes()) if v]
    return int(fraction * min(limits)) if limits else None
