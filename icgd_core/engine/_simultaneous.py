"""The simultaneous (mini-batch) update of one pass, written once against ``xp`` (NumPy or CuPy).

``engine.update = simultaneous``: the positions are split into batches in random order whose
windows may overlap. Every member of a batch meets the object ``O`` and probe ``P`` the batch
starts from; with ``P_i`` the shifted probe, ``O_i`` the object patch and ``χ_i = ψ'_i − ψ_i``
of position ``i`` (the modulus constraint and noise model of :mod:`.epie`), the batch ends with

``O += α Σ_i conj(P_i) χ_i / ((1 − γ) Σ_i |P_i|² + γ max Σ_i |P_i|²)``

``P += β Σ_i S₋f_i[conj(O_i) χ_i] / ((1 − γ) Σ_i |O_i|² + γ max Σ_i |O_i|²)``

(sums over the batch, scattered onto the object grid resp. the probe window; ``S₋f`` un-shifts
by the position's sub-pixel remainder, in Fourier space). This is the mini-batch ("compact")
object and probe update of LSQ-ML (Odstrčil, Menzel & Guizar-Sicairos, Opt. Express 26 (2018)
3108; here with fixed steps α, β instead of its line search) with the rPIE regulariser of
Maiden, Johnson & Li, Optica 4 (2017) 736: ``γ`` (:data:`REGULARISATION`) blends the per-pixel
illumination with its peak, so dim pixels get a bounded step. With one position per batch and
``γ = 1`` the object step is ePIE's (with the shifted probe's peak). The probe's weight
``Σ|O_i|²`` is taken without the sub-pixel shift (a preconditioner: it scales the step, the
direction is exact).

The GD position sums (EQ5, :mod:`.gradient`) are those of the sequential pass for the estimates
the batch starts from. Cost per position: four batched FFTs (shifted probe, exit wave there and
back, probe update), plus one per batch for the probe's spectrum; gathers and scatters
(``bincount``) are whole-batch operations, so the Python overhead is per batch, not per
position, which is what fills a GPU.
"""

from collections.abc import Sequence
from typing import Any

import numpy as np

from ._pass import _ramps
from .grid import HALO_PX
from .noise import modulus_factor

__all__ = ["REGULARISATION", "SimultaneousPass", "simultaneous_batches"]

REGULARISATION = 0.1
"""``γ`` of the simultaneous update, [0, 1]: the weight of the peak illumination in its
normaliser (rPIE's α). 0 divides by the local illumination alone (unbounded where the probe's
tail is dim), 1 by its peak (ePIE's step, slow at the scan's edges)."""


def simultaneous_batches(
    n: int, max_batch: int, rng: np.random.Generator
) -> tuple[np.ndarray, ...]:
    """The ``n`` positions in a random order drawn from ``rng``, cut into the fewest batches of
    at most ``max_batch``, of nearly equal size (int64 index arrays)."""
    if n < 1 or max_batch < 1:
        raise ValueError(f"need n ≥ 1 positions and max_batch ≥ 1, got {n} and {max_batch}")
    count = -(-n // max_batch)
    return tuple(np.array_split(rng.permutation(n).astype(np.int64), count))


class SimultaneousPass:
    """The working set of one simultaneous pass on the plan's device: object, probe, ramps.

    ``plan``: an :class:`~icgd_core.engine.EpiePlan` (its ``arrays`` name the device);
    ``state`` holds host arrays, which are copied to the device here and back in
    :meth:`finish`; ``win``: the positions' windows (:func:`~icgd_core.engine.windows`).
    """

    def __init__(self, plan: Any, state: Any, win: Any, *, update_object: bool,
                 update_probe: bool, gd: bool):
        arrays = plan.arrays
        xp = arrays.xp
        cdt, rdt = plan.complex_dtype, plan.real_dtype
        self.arrays, self.xp, self.plan = arrays, xp, plan
        self.k = k = plan.window_px
        self.update_object, self.update_probe, self.gd = update_object, update_probe, gd
        self.obj = arrays.to_device(state.object, cdt, copy=True)
        self.probe = arrays.to_device(state.probe, cdt, copy=True)
        self._probe_hat: Any = None
        ramp_y, ramp_x = _ramps(win.fractions, k, cdt)
        self.ramp_y, self.ramp_x = arrays.to_device(ramp_y), arrays.to_device(ramp_x)
        self.starts = arrays.to_device(win.starts, np.int64)
        self.width = int(state.object.shape[1])
        halo_px = xp.arange(k + 2 * HALO_PX, dtype=np.int64)
        # Flat object offsets of a halo window's pixels from its first pixel (K+2, K+2).
        self.halo_offsets = halo_px[:, None] * self.width + halo_px[None, :]
        index = plan.measured_index
        measured = arrays.to_device(index, np.int64)
        self.measured = None if plan.upsample == 1 else (slice(None), measured[:, None],
                                                          measured[None, :])
        self.tiny = float(np.finfo(rdt).tiny)
        self.real_dtype = rdt
        n = plan.n_positions
        self.num = xp.zeros((n if gd else 0, 2), np.float64)
        self.den = xp.zeros((n if gd else 0, 2), np.float64)
        self.residual_sums: list[Any] = []

    def run(self, batches: Sequence[np.ndarray]) -> None:
        """Every batch in order, each from the estimates the previous one left."""
        for index in batches:
            self.batch(np.asarray(index, dtype=np.int64))

    def _probe_spectrum(self) -> Any:
        """``F[P]`` of the current probe (kept while the probe does not change)."""
        if self._probe_hat is None:
            self._probe_hat = self.arrays.fft2(self.xp.array(self.probe, copy=True),
                                               forward=True)
        return self._probe_hat

    def _exit_wave_correction(self, idx: Any, probes: Any, patch: Any, workers: int) -> Any:
        """``χ = ψ' − ψ`` ``(B, K, K)`` of the batch; adds ``Σ(|Ψ| − √I)²`` to the error."""
        xp, plan, arrays = self.xp, self.plan, self.arrays
        wave = arrays.fft2(probes * patch, forward=True, workers=workers)  # Ψ
        measured = self.measured
        modulus = xp.abs(wave if measured is None else wave[measured])
        amplitude = plan.device_amplitudes[idx]
        residual = amplitude - modulus  # √I − |Ψ|
        self.residual_sums.append(xp.sum(residual * residual, dtype=np.float64))
        modulus_factor(amplitude, modulus, residual, model=plan.noise_model,
                       modulus_floor=plan.modulus_floor, intensity_floor=plan.intensity_floor,
                       xp=xp)
        if measured is None:
            factor = residual
        else:  # the frequencies beyond the detector keep the model's values: factor 0
            factor = xp.zeros(wave.shape, self.real_dtype)
            factor[measured] = residual
        wave *= factor
        return arrays.fft2(wave, forward=False, workers=workers)

    def _gd_sums(self, idx: Any, halo: Any, probes: Any, chi: Any) -> None:
        """EQ5's ``Re Σ conj(g) χ`` and ``Σ|g|²`` per axis (:mod:`.gradient`) into row ``idx``."""
        xp, size, rdt = self.xp, probes.shape[0], self.real_dtype
        # Re Σ conj(a) b is the dot product of the interleaved (re, im) float views.
        chi_columns = chi.reshape(size, -1).view(rdt)[:, :, None]  # (B, 2 K², 1)
        # (ahead, behind) per axis: 2 ∂O/∂y, 2 ∂O/∂x as central differences, one at a time
        pairs = ((halo[:, 2:, 1:-1], halo[:, :-2, 1:-1]), (halo[:, 1:-1, 2:], halo[:, 1:-1, :-2]))
        for axis, (ahead, behind) in enumerate(pairs):
            g = xp.ascontiguousarray((ahead - behind) * probes)  # 2 g
            g_rows = g.reshape(size, -1).view(rdt)[:, None, :]  # (B, 1, 2 K²)
            num = xp.matmul(g_rows, chi_columns)[:, 0, 0]
            den = xp.matmul(g_rows, g_rows.transpose(0, 2, 1))[:, 0, 0]
            self.num[idx, axis] = 0.5 * num.astype(np.float64)
            self.den[idx, axis] = 0.25 * den.astype(np.float64)

    def _regularised(self, weight: Any) -> Any:
        """``(1 − γ) w + γ max w``, floored at the dtype's tiny: the update's normaliser."""
        peak = self.xp.max(weight)
        return self.xp.maximum((1 - REGULARISATION) * weight + REGULARISATION * peak, self.tiny)

    def batch(self, index: np.ndarray) -> None:
        """One batch of positions (windows may overlap), all from the same estimates."""
        xp, arrays, plan = self.xp, self.arrays, self.plan
        workers = plan.fft_workers(index.size)
        idx = arrays.to_device(index, np.int64)
        first = (self.starts[idx, 0] - HALO_PX) * self.width + self.starts[idx, 1] - HALO_PX
        flat = first[:, None, None] + self.halo_offsets  # (B, K+2, K+2) flat object pixels
        halo = self.obj.reshape(-1)[flat]  # a copy: the object before the batch
        patch = halo[:, HALO_PX:-HALO_PX, HALO_PX:-HALO_PX]
        ramp = self.ramp_y[idx][:, :, None] * self.ramp_x[idx][:, None, :]
        probes = arrays.fft2(self._probe_spectrum() * ramp, forward=False, workers=workers)
        chi = self._exit_wave_correction(idx, probes, patch, workers)
        if self.gd:
            self._gd_sums(idx, halo, probes, chi)
        if self.update_probe:
            spectrum = arrays.fft2(xp.conj(patch) * chi, forward=True, workers=workers)
            spectrum *= xp.conj(ramp)  # un-shifted by each position's sub-pixel remainder
            delta = arrays.fft2(spectrum.sum(axis=0), forward=False)
            weight = xp.sum(patch.real * patch.real + patch.imag * patch.imag, axis=0)
            probe_step = plan.beta / self._regularised(weight)
            self.probe += (delta * probe_step).astype(self.probe.dtype)
            self._probe_hat = None
        if self.update_object:
            pixels = flat[:, HALO_PX:-HALO_PX, HALO_PX:-HALO_PX].reshape(-1)
            update = (xp.conj(probes) * chi).reshape(-1)
            size = self.obj.size
            illumination = xp.bincount(
                pixels, weights=(probes.real ** 2 + probes.imag ** 2).reshape(-1), minlength=size
            )
            step = plan.alpha / self._regularised(illumination)
            total = xp.bincount(pixels, weights=update.real, minlength=size) * step
            total_imag = xp.bincount(pixels, weights=update.imag, minlength=size) * step
            flat_obj = self.obj.reshape(-1)  # a view: the object is C-contiguous
            flat_obj += (total + 1j * total_imag).astype(flat_obj.dtype)

    def finish(self) -> tuple[np.ndarray, np.ndarray, float, np.ndarray | None,
                              np.ndarray | None]:
        """(object, probe, Σ(|Ψ| − √I)², EQ5 numerators, denominators) of the pass, on the host."""
        arrays = self.arrays
        residual = float(sum(float(v) for v in self.residual_sums))
        num = den = None
        if self.gd:
            num, den = arrays.to_host(self.num), arrays.to_host(self.den)
        return arrays.to_host(self.obj), arrays.to_host(self.probe), residual, num, den
