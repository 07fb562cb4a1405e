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
without probe update.

Positions are processed in batches whose windows (with the one-pixel halo of the GD object
gradient) do not overlap (:mod:`.batches`), so a batch's object update equals the sequential
one. The probe is updated once per batch.
"""

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.fft
from numpy.lib.stride_tricks import sliding_window_view

from icgd_core.config import (
    ConfigError,
    Device,
    EngineConfig,
    NoiseModel,
    PositionsConfig,
    Precision,
    Upsample,
)
from icgd_core.fft import default_workers

from ._workspace import Workspace
from .batches import make_batches, windows_disjoint
from .gradient import gd_step, gradient_terms
from .grid import HALO_PX, check_inside, windows
from .noise import POISSON_FLOOR_FRACTION, modulus_factor
from .state import EngineState

__all__ = ["EpiePlan", "IterationResult", "epie_iteration"]

_BUFFER_ELEMENTS = 1 << 20
"""Largest batch, in window pixels (B·K²): about 80 MiB of complex64 work buffers in all."""

_CHUNK_PATTERNS = 256
"""Patterns checked and converted at a time when a plan is built."""

_THREADED_FFT_ELEMENTS = 1 << 18
"""Batched FFTs smaller than this (B·K² elements) run on one thread: faster on small ones."""


def _plan_upsample(config: EngineConfig) -> int:
    """The plan's factor: ``engine.upsample``, with ``auto`` as 1. ``auto`` is decided on the
    data by the workflow (:func:`.upsampling.choose_upsample`), which then builds the plan with
    the chosen integer; a plan built directly from an ``auto`` config runs the detector's grid,
    as the states of :func:`.state.initial_state`'s default do."""
    if isinstance(config.upsample, Upsample):
        if config.upsample is Upsample.AUTO:
            return 1
        raise ConfigError(f"engine.upsample: unknown choice {config.upsample!r}")
    return int(config.upsample)


def _resolve_noise_model(model: NoiseModel, counted: bool) -> NoiseModel:
    """``auto`` becomes ``poisson`` for whole-number (counted) intensities, else ``amplitude``."""
    if model is NoiseModel.AUTO:
        return NoiseModel.POISSON if counted else NoiseModel.AMPLITUDE
    elif model in (NoiseModel.AMPLITUDE, NoiseModel.POISSON):
        return model
    else:
        raise ConfigError(f"engine.noise_model: unknown model {model!r}")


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

    ``overwrite``: the caller hands ``patterns`` over (nobody reads them afterwards): when they
    are a writeable C-contiguous array of the engine's real dtype, the amplitudes ``√I`` are
    computed into that array, so the plan holds the one pattern-sized array there is; the
    caller's intensities are then gone. Otherwise (or without ``overwrite``) the amplitudes
    are a new array and ``patterns`` are left as they are. The values are the same either way.
    """

    def __init__(self, patterns: np.ndarray, config: EngineConfig, *, overwrite: bool = False):
        if config.device is Device.CPU:
            pass
        elif config.device is Device.GPU:
            raise ConfigError(
                "engine.device: the GPU engine is not part of this build; set engine.device "
                "to 'cpu'"
            )
        else:
            raise ConfigError(f"engine.device: unknown device {config.device!r}")
        if config.precision is Precision.SINGLE:
            self.complex_dtype, self.real_dtype = np.dtype(np.complex64), np.dtype(np.float32)
        elif config.precision is Precision.DOUBLE:
            self.complex_dtype, self.real_dtype = np.dtype(np.complex128), np.dtype(np.float64)
        else:
            raise ConfigError(f"engine.precision: unknown precision {config.precision!r}")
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
        counted = config.noise_model is NoiseModel.AUTO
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
        self.workers = int(config.workers) if config.workers is not None else default_workers()
        self.upsample = _plan_upsample(config)
        detector = patterns.shape[1]
        k = detector * self.upsample
        # Index of each detector frequency (in the amplitudes' FFT order) in the model window.
        self.measured_index = np.mod(
            np.round(np.fft.fftfreq(detector) * detector).astype(np.intp), k
        )
        self.max_batch = max(1, _BUFFER_ELEMENTS // (k * k))
        if config.batch_size is not None:
            self.max_batch = min(self.max_batch, int(config.batch_size))
        self._workspace: Workspace | None = None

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


def _fft_inplace(a: np.ndarray, *, forward: bool, workers: int) -> None:
    """Orthonormal 2D FFT of the last two axes of ``a``, written into ``a``."""
    transform = scipy.fft.fft2 if forward else scipy.fft.ifft2
    out = transform(a, norm="ortho", overwrite_x=True, workers=workers)
    if not np.may_share_memory(out, a):  # scipy did not reuse the buffer: copy back
        a[...] = out


def _ramps(fractions: np.ndarray, window_px: int, dtype) -> tuple[np.ndarray, np.ndarray]:
    """1D Fourier ramps ``(N, K)`` per axis that move a window's content by ``+fractions`` px.

    Their outer product is :func:`icgd_core.physics.shift_ramps`.
    """
    freq = np.fft.fftfreq(window_px)
    phase = -2j * np.pi * fractions[:, :, None] * freq[None, None, :]
    ramps = np.exp(phase).astype(dtype)
    return np.ascontiguousarray(ramps[:, 0]), np.ascontiguousarray(ramps[:, 1])


def _check_batches(batches: Sequence[np.ndarray], starts: np.ndarray, separation: int):
    order = np.concatenate([np.asarray(b, dtype=np.int64).ravel() for b in batches])
    n = starts.shape[0]
    if order.size != n or not np.array_equal(np.sort(order), np.arange(n)):
        raise ValueError(f"batches: need every position index 0..{n - 1} exactly once")
    for i, b in enumerate(batches):
        if not windows_disjoint(starts[np.asarray(b)], separation):
            raise ValueError(f"batches[{i}]: holds positions whose object windows overlap")
    return tuple(np.asarray(b, dtype=np.int64).ravel() for b in batches)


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
    skips it. ``batches``: process exactly these index arrays in this order instead (each
    batch's windows must not overlap), e.g. one position per batch for a sequential pass.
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
    separation = k + HALO_PX
    if batches is None:
        batches = make_batches(win.starts, separation, rng, max_batch=plan.max_batch)
    else:
        batches = _check_batches(batches, win.starts, separation)
    work = _Pass(plan, state, win, max(b.size for b in batches),
                 update_object=update_object, update_probe=update_probe,
                 gd=position_step is not None)
    for index in batches:
        if index.size == 1:
            work.single(int(index[0]))
        else:
            work.batch(index)
    obj, probe, residual_sum, num, den = work.finish()
    new_state = EngineState(
        object=obj,
        probe=probe,
        positions_A=state.positions_A,
        object_origin_A=state.object_origin_A,
        pixel_size_A=state.pixel_size_A,
    )
    shifts = None
    if position_step is not None:
        shifts = gd_step(num, den, position_step) * state.pixel_size_A
    return IterationResult(
        state=new_state, error=residual_sum / plan.total_intensity, shifts_A=shifts,
        gd_denominator=den if position_step is not None else None,
    )


class _Pass:
    """The working set of one pass: object copy, probe spectrum, ramps, buffers and views.

    :meth:`single` handles a batch of one position (every batch of a dense scan) with
    precomputed views and scalar step sizes; :meth:`batch` handles several at once with
    gathers and scatters. Both do the same arithmetic (module docstring).
    """

    def __init__(self, plan: EpiePlan, state: EngineState, win, capacity: int, *,
                 update_object: bool, update_probe: bool, gd: bool):
        k = plan.window_px
        kh = k + 2 * HALO_PX
        cdt, rdt = plan.complex_dtype, plan.real_dtype
        self.k = k
        self.plan = plan
        self.update_object = update_object
        self.update_probe = update_probe
        self.gd = gd
        if update_object:
            self.obj = np.array(state.object, dtype=cdt, order="C", copy=True)
        else:
            self.obj = np.asarray(state.object, dtype=cdt)
        self.starts = win.starts
        self.start_list = win.starts.tolist()
        ramp_y, ramp_x = _ramps(win.fractions, k, cdt)
        self.ramp_y = ramp_y[:, :, None]  # (N, K, 1): broadcasts along x
        self.ramp_x = ramp_x  # (N, K)
        self.unramp_y = np.conjugate(self.ramp_y)
        self.unramp_x = np.conjugate(ramp_x)
        self.probe_hat = np.array(state.probe, dtype=cdt, order="C", copy=True)
        _fft_inplace(self.probe_hat, forward=True, workers=1)
        self.probe_input = state.probe
        self.tiny = float(np.finfo(rdt).tiny)
        # The detector's pixels in the window (an upsampled model), as an index of its last two
        # axes; none when the window is the detector.
        index = plan.measured_index
        self.measured = None if plan.upsample == 1 else (..., index[:, None], index[None, :])
        # ePIE's object step α / max|P|², with the probe's peak at the start of the pass.
        self.object_step = plan.alpha / max(float(np.max(np.abs(state.probe))) ** 2, self.tiny)
        n = plan.n_positions
        self.num = np.zeros((n, 2), rdt) if gd else None  # raw sums of 2g (see gradient.py)
        self.den = np.zeros((n, 2), rdt) if gd else None
        self.residual_sum = 0.0

        ws = plan._workspace_for(capacity)
        self.ws = ws
        self.halo_windows = sliding_window_view(self.obj, (kh, kh))
        self.object_windows = (
            sliding_window_view(self.obj, (k, k), writeable=True) if update_object else None
        )

    def _fft(self, a: np.ndarray, forward: bool, size: int) -> None:
        _fft_inplace(a, forward=forward, workers=self.plan.fft_workers(size))

    def _modulus_step(self, wave, amplitude, modulus, residual, factor) -> None:
        """``Ψ`` (``wave``) → ``Ψ f``, the Fourier-space correction; adds to the error sum.

        ``modulus``, ``residual`` and ``amplitude`` are the detector's pixels; ``factor`` is
        ``residual`` itself, or (upsampling) the window-sized factor, zero off the detector.
        """
        plan = self.plan
        measured = self.measured
        np.abs(wave if measured is None else wave[measured], out=modulus)
        np.subtract(amplitude, modulus, out=residual)  # √I − |Ψ|
        self.residual_sum += float(np.vdot(residual, residual))
        modulus_factor(amplitude, modulus, residual, model=plan.noise_model,
                       modulus_floor=plan.modulus_floor, intensity_floor=plan.intensity_floor)
        if measured is not None:
            factor[measured] = residual
        wave *= factor

    def single(self, i: int) -> None:
        """One position: the arithmetic of :meth:`batch` on (K, K) views, steps as scalars."""
        k = self.k
        y, x = self.start_list[i]
        ws = self.ws
        halo1, patch = ws.halo1, ws.patch1
        probe, wave, aux = ws.probe[0], ws.wave[0], ws.aux[0]
        modulus, residual = ws.modulus[0], ws.residual[0]
        np.copyto(halo1, self.obj[y - HALO_PX : y + k + HALO_PX, x - HALO_PX : x + k + HALO_PX])
        np.multiply(self.probe_hat, self.ramp_y[i], out=probe)
        probe *= self.ramp_x[i]
        _fft_inplace(probe, forward=False, workers=1)  # P_s
        np.multiply(probe, patch, out=wave)
        _fft_inplace(wave, forward=True, workers=1)  # Ψ
        self._modulus_step(wave, self.plan.amplitudes[i], modulus, residual, ws.factor[0])
        _fft_inplace(wave, forward=False, workers=1)
        chi = wave  # ψ' − ψ
        if self.gd:
            for ahead, behind, out in ws.differences1:
                np.subtract(ahead, behind, out=out)
            np.multiply(ws.difference1, probe, out=ws.gradient1)  # 2 g, both axes
            rows = ws.gradient1_rows  # Re Σ conj(a) b = dot of the (re, im) float views
            np.matmul(rows, chi.reshape(-1).view(rows.dtype), out=self.num[i])
            den = self.den[i]
            den[0] = np.dot(rows[0], rows[0])
            den[1] = np.dot(rows[1], rows[1])
        if not (self.update_probe or self.update_object):
            return
        # Both updates use the estimates from before this position. χ carries the object
        # step; the probe step β / max|O_i|² (relative to it) rides on the un-shifting ramp.
        chi *= self.object_step
        if self.update_probe:
            peak = max(float(np.abs(patch, out=ws.window_real[0]).max()) ** 2, self.tiny)
            np.conjugate(patch, out=aux)
            aux *= chi
            _fft_inplace(aux, forward=True, workers=1)
            aux *= self.unramp_y[i] * (self.plan.beta / peak / self.object_step)
            aux *= self.unramp_x[i]
            self.probe_hat += aux
        if self.update_object:
            np.conjugate(probe, out=probe)
            probe *= chi
            self.obj[y : y + k, x : x + k] += probe

    def batch(self, index: np.ndarray) -> None:
        """Several positions whose windows do not overlap, at once."""
        size = index.size
        plan = self.plan
        sy, sx = self.starts[index, 0], self.starts[index, 1]
        halo = self.halo_windows[sy - HALO_PX, sx - HALO_PX]  # a copy: the object before
        patch = halo[:, HALO_PX:-HALO_PX, HALO_PX:-HALO_PX]
        ws = self.ws
        probe, wave, aux = ws.probe[:size], ws.wave[:size], ws.aux[:size]
        modulus, residual = ws.modulus[:size], ws.residual[:size]
        np.multiply(self.probe_hat, self.ramp_y[index], out=probe)
        probe *= self.ramp_x[index][:, None, :]
        self._fft(probe, False, size)  # P_s
        np.multiply(probe, patch, out=wave)
        self._fft(wave, True, size)  # Ψ
        self._modulus_step(wave, plan.amplitudes[index], modulus, residual, ws.factor[:size])
        self._fft(wave, False, size)
        chi = wave  # ψ' − ψ
        if self.gd:
            num, den = gradient_terms(halo, probe, chi, ws.difference[:size],
                                      ws.gradient[:size])
            self.num[index] = 2 * num  # keep the raw sums of 2g, as single() does
            self.den[index] = 4 * den
        if not (self.update_probe or self.update_object):
            return
        chi *= self.object_step
        if self.update_probe:
            patch_modulus = np.abs(patch, out=ws.window_real[:size])
            peak = patch_modulus.reshape(size, -1).max(axis=1).astype(np.float64) ** 2
            step = plan.beta / np.maximum(peak, self.tiny) / self.object_step
            np.conjugate(patch, out=aux)
            aux *= chi
            self._fft(aux, True, size)
            aux *= self.unramp_y[index] * step.astype(plan.real_dtype)[:, None, None]
            aux *= self.unramp_x[index][:, None, :]
            self.probe_hat += aux.sum(axis=0)
        if self.update_object:
            np.conjugate(probe, out=probe)
            probe *= chi
            probe += patch
            self.object_windows[sy, sx] = probe

    def finish(self):
        """(object, probe, Σ(|Ψ| − √I)², EQ5 numerators, denominators) of the pass."""
        if self.update_probe:
            _fft_inplace(self.probe_hat, forward=False, workers=1)
            probe = self.probe_hat
        else:
            probe = self.probe_input
        num = den = None
        if self.gd:  # the sums were of 2g: rescale to g
            num = self.num.astype(np.float64) * 0.5
            den = self.den.astype(np.float64) * 0.25
        return self.obj, probe, self.residual_sum, num, den
