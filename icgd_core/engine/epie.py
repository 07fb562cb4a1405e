"""Batched ePIE (Maiden & Rodenburg 2009) with the conventional GD position update (EQ5).

:class:`EpiePlan` is built once per dataset (SciPy ``_czt.py`` style): it holds the measured
amplitudes, the step sizes and reusable complex buffers. :func:`epie_iteration` runs one pass
over every position and returns a new :class:`EngineState` (object and probe updated,
positions unchanged) with the error metric and, when asked, the raw GD shift of every position;
the caller decides how positions move.

Forward model (:mod:`icgd_core.conventions`): the window of position ``r`` starts at
``floor(c) - K//2`` with ``c = (r - origin) / pixel``; the probe is moved by the remainder
``f = c - floor(c)`` with a Fourier phase ramp, ``P_s = F⁻¹[F[P] · ramp(f)]``;
``ψ = P_s · O_i``, ``Ψ = F[ψ]`` (orthonormal). Modulus constraint: ``χ = F⁻¹[Ψ (√I/|Ψ| − 1)]``
(``= ψ' − ψ``), or its Poisson-likelihood counterpart (:mod:`.noise`). Updates:
``O_i += α conj(P_s) χ / max|P|²`` and ``P += β S₋f[conj(O_i) χ] / max|O_i|²``, both from
the estimates before the batch; ``max|P|²`` is the probe's peak at the start of the pass (one
step size per pass), ``max|O_i|²`` the patch's. The probe is kept in Fourier space during the
pass, so un-shifting its update is a product with the conjugate ramp. With
``engine.upsample = u > 1`` the window (probe, object patch, model diffraction pattern) is
``u K`` pixels of ``pixel / u``: the modulus constraint acts on the detector's ``K × K``
frequencies only and leaves the rest of ``Ψ`` as the model has it. Error:
``Σ(|Ψ| − √I)² / Σ I``, accumulated over the pass (each position against the estimates it met).
Cost: four FFTs per position (exit wave there and back, shifted probe, probe update), three
without probe update; the kernels and what they save are in :mod:`._pass`.

With ``engine.update = sequential`` (the default) positions are processed in batches whose
windows (with the one-pixel halo of the GD object gradient) do not overlap (:mod:`.batches`),
so a batch's object update equals the sequential one. The probe is updated once per batch: a
dense scan, whose windows all overlap, runs one position per batch, each position meeting the
object and probe that every earlier one left. With ``simultaneous`` the batches are random
mini-batches whose windows may overlap and whose summed updates are normalised by the summed
illumination (:mod:`._simultaneous`): one implementation on the plan's array module
(:mod:`.arrays`), NumPy on the CPU or CuPy for ``engine.device = "gpu"``; the state crosses to
the device and back once per pass.
"""

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from icgd_core.config import (
    ConfigError,
    EngineConfig,
    Geometry,
    NoiseModel,
    PositionsConfig,
    Precision,
    StepDenominator,
    UpdateMode,
    Upsample,
)
from icgd_core.fft import default_workers, fftfreq

from ._pass import EpiePass
from ._simultaneous import SimultaneousPass, simultaneous_batches
from ._workspace import Workspace
from .arrays import ArrayModule, array_module
from .batches import make_batches, windows_disjoint
from .gradient import gd_step, measured_fraction
from .grid import HALO_PX, check_inside, windows
from .noise import POISSON_FLOOR_FRACTION
from .state import EngineState

__all__ = ["EpiePlan", "IterationResult", "epie_iteration"]

_BUFFER_ELEMENTS = 1 << 20
"""Largest batch, in window pixels (B·K²): about 80 MiB of complex64 work buffers in all."""

_SIMULTANEOUS_CPU_ELEMENTS = 1 << 17
"""Default simultaneous batch on the CPU, in window pixels (32 windows of 64², 8 of 128²): its
batch arrays stay in cache, fastest per iteration on 2 cores (64² windows: 0.19 s per pass
at 16–64 windows, 0.31 s at 256; 128²: 3.4 s at 8, 5.7 s at 64)."""

_DEVICE_BUFFER_ELEMENTS = 1 << 28
"""Largest batch on a GPU, in window pixels (all 16384 windows of 128² of a 128² scan): 2 GiB
per complex64 batch array; some ten such arrays live at the simultaneous kernel's peak, an
estimate of 20 GiB of device memory (not yet measured on a device)."""

_CHUNK_PATTERNS = 256
"""Patterns checked and converted at a time when a plan is built."""

_THREADED_FFT_ELEMENTS = 1 << 18
"""Batched FFTs smaller than this (B·K² elements) run on one thread: faster on small ones."""


def _plan_upsample(config: EngineConfig, geometry: Geometry | None, detector_px: int) -> int:
    """The plan's factor: ``geometry``'s (:func:`icgd_core.config.check_geometry` of the run's
    config, ``engine.upsample`` resolved), or without one the detector's grid. An integer
    ``engine.upsample`` other than the geometry's is refused: the window is derived once."""
    factor = 1 if geometry is None else geometry.upsample
    if geometry is not None and geometry.detector_px != detector_px:
        raise ValueError(
            f"geometry: made for a {geometry.detector_px}-px detector, the patterns have "
            f"{detector_px} px"
        )
    if isinstance(config.upsample, Upsample):
        if config.upsample is Upsample.AUTO:
            return factor
        raise ConfigError(f"engine.upsample: unknown choice {config.upsample!r}",
                          field="engine.upsample")
    if int(config.upsample) != factor:
        raise ValueError(
            f"engine.upsample = {config.upsample}: pass the Geometry of check_geometry for it "
            f"(the plan's window is the geometry's, here {factor} × the detector)"
        )
    return factor


def _plan_arrays(config: EngineConfig) -> ArrayModule:
    """The device's array module; ``gpu`` runs the simultaneous update only."""
    arrays = array_module(config.device)
    if config.update is UpdateMode.SEQUENTIAL:
        if not arrays.on_host:
            raise ConfigError(
                "engine.update = 'sequential' runs on the CPU only (one position at a time "
                "cannot fill a GPU); set engine.update to 'simultaneous' for engine.device = "
                "'gpu'",
                field="engine.update",
            )
    elif config.update is UpdateMode.SIMULTANEOUS:
        pass
    else:
        raise ConfigError(f"engine.update: unknown mode {config.update!r}",
                          field="engine.update")
    return arrays


def _probe_step_follows_counts(config: EngineConfig) -> bool:
    """Whether the probe step may follow the counts (:attr:`EngineConfig.probe_electrons`)."""
    return (config.probe_electrons is not None and config.beta > 0
            and config.update is UpdateMode.SEQUENTIAL)


def _probe_step(config: EngineConfig, counted: bool,
                electrons_per_pattern: float) -> tuple[float, str | None]:
    """The sequential probe step β for these data, and why it is below ``beta`` (or none)."""
    beta = float(config.beta)
    electrons = config.probe_electrons
    if not counted or electrons is None or not _probe_step_follows_counts(config):
        return beta, None
    capped = 2 * electrons_per_pattern / (electrons_per_pattern + electrons)
    if capped >= beta:
        return beta, None
    return capped, (
        f"engine.probe_electrons: the probe step is {capped:.3g} instead of {beta:g}, so that "
        f"the probe averages {electrons:.3g} electrons at {electrons_per_pattern:.3g} per "
        "pattern"
    )


def _resolve_noise_model(model: NoiseModel, counted: bool) -> NoiseModel:
    """``auto`` becomes ``poisson`` for whole-number (counted) intensities, else ``amplitude``."""
    if model is NoiseModel.AUTO:
        return NoiseModel.POISSON if counted else NoiseModel.AMPLITUDE
    elif model in (NoiseModel.AMPLITUDE, NoiseModel.POISSON):
        return model
    else:
        raise ConfigError(f"engine.noise_model: unknown model {model!r}",
                          field="engine.noise_model")


@dataclass(frozen=True)
class IterationResult:
    """One ePIE pass: the new state, the error metric and the raw GD shifts ``(N, 2)`` in Å.

    ``gd_denominator``: with the shifts, EQ5's ``Σ|g|²`` ``(N, 2)`` (y, x) per position in the
    data's intensity units per object pixel² (the local position information).
    """

    state: EngineState
    error: float
    shifts_A: np.ndarray | None
    gd_denominator: np.ndarray | None = None


class EpiePlan:
    """Everything that stays fixed between ePIE passes over one dataset.

    ``patterns``: measured intensities ``(N, K, K)``, zero frequency at ``[0, 0]`` (ifftshifted,
    as :func:`icgd_core.io.load_dataset` returns them); negative values (background subtraction)
    count as zero. The plan owns reusable buffers, so one plan serves one pass at a time.
    ``geometry`` (:func:`icgd_core.config.check_geometry` of the config with ``engine.upsample``
    resolved) sets the model's window; without it the window is the detector's.

    ``overwrite``: the caller hands ``patterns`` over (nobody reads them afterwards): when they
    are a writeable C-contiguous array of the engine's real dtype, the amplitudes ``√I`` are
    computed into that array, so the plan holds the one pattern-sized array there is; the
    caller's intensities are then gone. Otherwise (or without ``overwrite``) the amplitudes
    are a new array and ``patterns`` are left as they are. The values are the same either way.
    """

    def __init__(self, patterns: np.ndarray, config: EngineConfig, *,
                 geometry: Geometry | None = None, overwrite: bool = False):
        self.arrays = _plan_arrays(config)
        """The device's array module (:mod:`.arrays`): NumPy, or CuPy for ``gpu``."""
        self.update = config.update
        self.complex_dtype: np.dtype[Any]
        self.real_dtype: np.dtype[Any]
        if config.precision is Precision.SINGLE:
            self.complex_dtype, self.real_dtype = np.dtype(np.complex64), np.dtype(np.float32)
        elif config.precision is Precision.DOUBLE:
            self.complex_dtype, self.real_dtype = np.dtype(np.complex128), np.dtype(np.float64)
        else:
            raise ConfigError(f"engine.precision: unknown precision {config.precision!r}",
                              field="engine.precision")
        patterns = np.asarray(patterns)
        if patterns.ndim != 3 or patterns.shape[1] != patterns.shape[2] or patterns.shape[0] < 1:
            raise ValueError(
                f"patterns: need a (N, K, K) stack of diffraction intensities, got shape "
                f"{patterns.shape}"
            )
        if not np.issubdtype(patterns.dtype, np.floating) and not np.issubdtype(
            patterns.dtype, np.integer
        ):
            raise ValueError(f"patterns: need real intensities, got dtype {patterns.dtype}")
        # In chunks of patterns, so that checking and converting need little memory beyond
        # the amplitudes themselves.
        in_place = (
            overwrite
            and patterns.dtype == self.real_dtype
            and patterns.flags.c_contiguous
            and patterns.flags.writeable
        )
        amplitudes = patterns if in_place else np.empty(patterns.shape, self.real_dtype)
        total = 0.0
        bad: list[int] = []
        counted = config.noise_model is NoiseModel.AUTO or _probe_step_follows_counts(config)
        for first in range(0, patterns.shape[0], _CHUNK_PATTERNS):
            chunk = slice(first, first + _CHUNK_PATTERNS)
            finite = np.isfinite(patterns[chunk]).all(axis=(1, 2))
            bad.extend((first + np.flatnonzero(~finite)).tolist())
            if counted:
                counted = bool(np.all(np.mod(patterns[chunk], 1) == 0))
            np.maximum(patterns[chunk], 0, out=amplitudes[chunk], casting="same_kind")
            total += float(np.sum(amplitudes[chunk], dtype=np.float64))
            np.sqrt(amplitudes[chunk], out=amplitudes[chunk])
        if bad:
            raise ValueError(
                f"patterns[{bad[0]}]: holds NaN or Inf ({len(bad)} patterns do); clean or drop "
                "those frames"
            )
        if total <= 0:
            raise ValueError("patterns: every intensity is zero; check the dataset")
        amplitudes.flags.writeable = False
        self.amplitudes = amplitudes
        # Floor of |Ψ| in the modulus constraint: small against the data but large enough that
        # (√I − |Ψ|) / |Ψ| cannot overflow where the model wave vanishes (counted data reach
        # √I ~ 10², and 10² / float32's tiny overflows to inf, then 0 · inf is NaN).
        self.modulus_floor = max(
            float(np.max(amplitudes)) * 1e-10, float(np.finfo(self.real_dtype).tiny)
        )
        self.total_intensity = total
        """``Σ I`` over every pattern (negative values as zero), in the data's units."""
        self.noise_model = _resolve_noise_model(config.noise_model, counted)
        self.intensity_floor = POISSON_FLOOR_FRACTION * total / amplitudes.size
        self.alpha = float(config.alpha)
        self.beta = float(config.beta)
        """The probe step while the positions are fixed."""
        self.beta_moving, self.probe_step_note = _probe_step(config, counted,
                                                             self.mean_intensity)
        """The probe step while GD moves the positions (:attr:`EngineConfig.probe_electrons`)."""
        self.workers = int(config.workers) if config.workers is not None else default_workers()
        self.upsample = _plan_upsample(config, geometry, patterns.shape[1])
        detector = patterns.shape[1]
        k = detector * self.upsample
        # Index of each detector frequency (in the amplitudes' FFT order) in the model window.
        self.measured_index = np.mod(
            np.round(fftfreq(detector) * detector).astype(np.intp), k
        )
        if not self.arrays.on_host:
            budget = _DEVICE_BUFFER_ELEMENTS
        elif self.update is UpdateMode.SIMULTANEOUS:
            budget = _SIMULTANEOUS_CPU_ELEMENTS
        else:
            budget = _BUFFER_ELEMENTS
        self.max_batch = max(1, budget // (k * k))
        if config.batch_size is not None:
            self.max_batch = min(self.max_batch, int(config.batch_size))
        self._workspace: Workspace | None = None
        self.device_amplitudes = self.arrays.to_device(amplitudes)
        """The amplitudes on the plan's device (``amplitudes`` itself on the CPU)."""

    @property
    def detector_px(self) -> int:
        """``K``: detector side in pixels."""
        return int(self.amplitudes.shape[1])

    @property
    def window_px(self) -> int:
        """``upsample × K``: probe window (and model diffraction window) side in pixels."""
        return self.detector_px * self.upsample

    @property
    def mean_intensity(self) -> float:
        """``Σ I / N``: a pattern's mean total intensity (electrons, on counted data)."""
        return self.total_intensity / self.n_positions

    @property
    def n_positions(self) -> int:
        """Number of diffraction patterns ``N``."""
        return int(self.amplitudes.shape[0])

    def fft_workers(self, batch_len: int) -> int:
        """FFT threads for a batch of ``batch_len`` windows (one thread for small batches)."""
        threaded = max(1, _THREADED_FFT_ELEMENTS // self.window_px**2)
        return self.workers if batch_len >= threaded else 1

    def state_from(self, source) -> EngineState:
        """An :class:`EngineState` from anything with its five fields (e.g. a checkpoint)."""
        return EngineState(
            object=source.object,
            probe=source.probe,
            positions_A=source.positions_A,
            object_origin_A=source.object_origin_A,
            pixel_size_A=source.pixel_size_A,
        )

    def _workspace_for(self, capacity: int) -> "Workspace":
        if self._workspace is None or self._workspace.capacity < capacity:
            self._workspace = Workspace(
                capacity, self.window_px, self.detector_px, self.complex_dtype, self.real_dtype
            )
        return self._workspace


def _check_batches(batches: Sequence[np.ndarray], starts: np.ndarray, separation: int | None):
    """``batches`` as int64 index arrays: every position once and, with a ``separation``
    (sequential update), no two windows of one batch closer than that."""
    order = np.concatenate([np.asarray(b, dtype=np.int64).ravel() for b in batches])
    n = starts.shape[0]
    if order.size != n or not np.array_equal(np.sort(order), np.arange(n)):
        raise ValueError(f"batches: need every position index 0..{n - 1} exactly once")
    if separation is not None:
        for i, b in enumerate(batches):
            if not windows_disjoint(starts[np.asarray(b)], separation):
                raise ValueError(f"batches[{i}]: holds positions whose object windows overlap")
    return tuple(np.asarray(b, dtype=np.int64).ravel() for b in batches)


def _denominator_share(denominator: StepDenominator, state: EngineState, win,
                       measured_index: np.ndarray) -> np.ndarray:
    """The factor ``(2,)`` on EQ5's ``Σ|g|²`` for ``positions.denominator``; ``auto`` (which
    the workflow resolves by mode) is ``measured`` here."""
    if denominator is StepDenominator.WINDOW:
        return np.ones(2)
    elif denominator in (StepDenominator.MEASURED, StepDenominator.AUTO):
        return measured_fraction(state.object, state.probe, win.starts, win.fractions,
                                 measured_index)
    else:
        raise ConfigError(f"positions.denominator: unknown choice {denominator!r}",
                          field="positions.denominator")


def epie_iteration(
    plan: EpiePlan,
    state: EngineState,
    *,
    rng: np.random.Generator,
    update_object: bool,
    update_probe: bool,
    position_step: PositionsConfig | None,
    batches: Sequence[np.ndarray] | None = None,
) -> IterationResult:
    """One ePIE pass over every position (see the module docstring); ``state`` is not changed.

    ``rng`` orders the batches. ``position_step``: compute the raw EQ5 shift of every position
    (returned in ``shifts_A``; positions in the returned state are those of ``state``); none
    skips it. ``batches``: process exactly these index arrays in this order instead (with
    ``engine.update = sequential`` each batch's windows must not overlap, e.g. one position
    per batch for a sequential pass; with ``simultaneous`` they may).
    """
    k = plan.window_px
    if state.window_px != k:
        raise ValueError(
            f"state.probe: a {state.probe.shape} probe does not match the plan's {k}×{k} patterns"
        )
    n = plan.n_positions
    if state.n_positions != n:
        raise ValueError(
            f"state.positions_A: {state.n_positions} positions for {n} diffraction patterns"
        )
    win = windows(state.positions_A, state.object_origin_A, state.pixel_size_A, k)
    check_inside(win.starts, state.object.shape, k)
    gd = position_step is not None
    work: EpiePass | SimultaneousPass
    if plan.update is UpdateMode.SEQUENTIAL:
        separation = k + HALO_PX
        if batches is None:
            batches = make_batches(win.starts, separation, rng, max_batch=plan.max_batch)
        else:
            batches = _check_batches(batches, win.starts, separation)
        work = EpiePass(plan, state, win, max(b.size for b in batches),
                        update_object=update_object, update_probe=update_probe, gd=gd)
    elif plan.update is UpdateMode.SIMULTANEOUS:
        if batches is None:
            batches = simultaneous_batches(n, plan.max_batch, rng)
        else:
            batches = _check_batches(batches, win.starts, None)
        work = SimultaneousPass(plan, state, win, update_object=update_object,
                                update_probe=update_probe, gd=gd)
    else:
        raise ConfigError(f"engine.update: unknown mode {plan.update!r}", field="engine.update")
    work.run(batches)
    obj, probe, residual_sum, num, den = work.finish()
    new_state = EngineState(
        object=obj,
        probe=probe,
        positions_A=state.positions_A,
        object_origin_A=state.object_origin_A,
        pixel_size_A=state.pixel_size_A,
    )
    shifts = None
    if position_step is not None and num is not None and den is not None:  # both with GD
        den = den * _denominator_share(position_step.denominator, state, win,
                                       plan.measured_index)
        shifts = gd_step(num, den, position_step) * state.pixel_size_A
    return IterationResult(
        state=new_state, error=residual_sum / plan.total_intensity, shifts_A=shifts,
        gd_denominator=den if position_step is not None else None,
    )
