"""The arithmetic of one ePIE pass (:mod:`.epie`): per-position and per-batch kernels.

:class:`EpiePass` holds the working set of one pass (object copy, probe spectrum, Fourier
ramps, the plan's work buffers and fixed views of them) and runs its batches in order.

Cost per position (``K × K`` windows): four FFTs with the probe update (shifted probe, exit
wave there and back, un-shifting the probe update), three without. Four is the least for an
exact sequential probe update: the next position's shifted probe ``S_f'[P + S₋f[Δ]]`` moves
the update by the sub-pixel ``f' − f``, a Fourier pair per position. What this module saves is
the rest, which in a dense scan (one position per batch) is mostly call overhead: the FFTs skip
``scipy.fft``'s dispatch (:func:`icgd_core.fft.fft2_inplace`); a position works on contiguous
copies of its patch (an operation on a strided window loops per row) with one 2D ramp that
serves the shift and, conjugated, the un-shift; the object step rides on the real modulus
factor, not on the complex ``χ``; both central differences of the object gradient are one
subtraction; and with the probe fixed the shifted probes of consecutive one-position batches
are made ahead by batched FFTs (:data:`_PROBE_BLOCK_ELEMENTS`). :meth:`EpiePass.single` and
:meth:`EpiePass.batch` round alike: with the probe fixed, a pass split into batches of one
gives the object of the same pass in larger batches to the bit.
"""

from collections.abc import Sequence

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from icgd_core.fft import fft2_inplace, fftfreq

from .gradient import gradient_terms
from .grid import HALO_PX
from .noise import modulus_factor

__all__ = ["EpiePass"]

_PROBE_BLOCK_ELEMENTS = 1 << 18
"""With the probe fixed: window pixels (B·K²) of shifted probes made at once, ahead of a run
of one-position batches (one batched FFT instead of one call per position)."""

_RAMP_BLOCK_ELEMENTS = 1 << 16
"""Complex128 phases ``(B, 2, K)`` (B·2·K elements, 1 MiB) made at a time by :func:`_ramps`:
the only temporary beside the two ramp arrays it fills (:mod:`icgd_core.memory` copies it)."""


def _ramps(fractions: np.ndarray, window_px: int, dtype) -> tuple[np.ndarray, np.ndarray]:
    """1D Fourier ramps ``(N, K)`` per axis that move a window's content by ``+fractions`` px.

    Their outer product is :func:`icgd_core.physics.shift_ramps`. The phases and their
    exponential are complex128 (then rounded to ``dtype``), made in blocks of positions into one
    reused buffer of :data:`_RAMP_BLOCK_ELEMENTS`, so the only arrays of ``N`` rows are the two
    results; each element is what one full-size expression gives, to the bit. The conjugates
    (the un-shift) are formed where they are used.
    """
    n = fractions.shape[0]
    freq = fftfreq(window_px)
    ramp_y = np.empty((n, window_px), dtype)
    ramp_x = np.empty((n, window_px), dtype)
    rows = max(1, min(n, _RAMP_BLOCK_ELEMENTS // (2 * window_px)))
    phase = np.empty((rows, 2, window_px), np.complex128)
    for first in range(0, n, rows):
        last = min(first + rows, n)
        block = phase[: last - first]
        np.multiply(-2j * np.pi * fractions[first:last, :, None], freq[None, None, :], out=block)
        np.exp(block, out=block)
        ramp_y[first:last] = block[:, 0]  # rounded to dtype, as astype rounds
        ramp_x[first:last] = block[:, 1]
    return ramp_y, ramp_x


class EpiePass:
    """The working set of one pass: object copy, probe spectrum, ramps, buffers and views.

    :meth:`single` handles a batch of one position (every batch of a dense scan) on fixed
    views with scalar step sizes; :meth:`batch` handles several at once with gathers and
    scatters. Both do the same arithmetic (:mod:`.epie`). ``χ`` is computed already multiplied
    by the object step ``α / max|P|²`` (``scale``); the EQ5 sums are rescaled in
    :meth:`finish`.
    """

    def __init__(self, plan, state, win, capacity: int, *, update_object: bool,
                 update_probe: bool, gd: bool):
        k = plan.window_px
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
        self.ramp_x = ramp_x  # (N, K); the conjugates (un-shift) are made per batch
        # Per-position views, made once: indexing a list is cheaper than making a view.
        self.ramp_y_rows, self.ramp_x_rows = list(self.ramp_y), list(ramp_x)
        self.amplitude_rows = list(plan.amplitudes)
        self.probe_hat = np.array(state.probe, dtype=cdt, order="C", copy=True)
        fft2_inplace(self.probe_hat, forward=True, workers=1)
        self.probe_input = state.probe
        self.tiny = float(np.finfo(rdt).tiny)
        # The detector's pixels in the window (an upsampled model), as an index of its last two
        # axes; none when the window is the detector.
        index = plan.measured_index
        self.measured = None if plan.upsample == 1 else (..., index[:, None], index[None, :])
        # ePIE's object step α / max|P|², with the probe's peak at the start of the pass; χ
        # carries it whenever something is updated (the EQ5 sums are divided by it again).
        object_step = plan.alpha / max(float(np.max(np.abs(state.probe))) ** 2, self.tiny)
        self.scale = object_step if (update_object or update_probe) else 1.0
        self.scale_real = rdt.type(self.scale)
        beta = plan.beta_moving if gd else plan.beta
        self.probe_step = beta / self.scale  # × 1 / max|O_i|² per position
        n = plan.n_positions
        # Raw sums of 2g (see gradient.py); every position's rows, when GD runs (else empty).
        self.num = np.zeros((n if gd else 0, 2), rdt)
        self.den = np.zeros((n if gd else 0, 2), rdt)
        self.num_rows = list(self.num)
        self.den_rows = list(self.den.reshape(-1, 2, 1, 1))
        self.residual_sum = 0.0
        self.block = max(1, min(plan.max_batch, _PROBE_BLOCK_ELEMENTS // (k * k)))
        if not update_probe:
            capacity = max(capacity, self.block)
        self.ws = plan._workspace_for(capacity)
        kh = k + 2 * HALO_PX
        self.halo_windows = sliding_window_view(self.obj, (kh, kh))
        self.object_windows = sliding_window_view(self.obj, (k, k), writeable=update_object)

    def run(self, batches: Sequence[np.ndarray]) -> None:
        """Every batch in order. With the probe fixed, the shifted probes of each run of
        one-position batches are made ahead in blocks (batched FFTs)."""
        if self.update_probe:
            for index in batches:
                if index.size == 1:
                    self.single(int(index[0]), None)
                else:
                    self.batch(index)
            return
        run: list[int] = []
        for index in batches:
            if index.size == 1:
                run.append(int(index[0]))
                if len(run) == self.block:
                    self._fixed_probe_run(run)
                    run = []
                continue
            self._fixed_probe_run(run)
            run = []
            self.batch(index)
        self._fixed_probe_run(run)

    def _fixed_probe_run(self, run: list[int]) -> None:
        """One-position batches with the probe fixed: their shifted probes at once, then each."""
        if not run:
            return
        if len(run) == 1:
            self.single(run[0], None)
            return
        size = len(run)
        index = np.asarray(run, dtype=np.intp)
        probes = self.ws.probe[:size]
        self._shift_probes(index, probes, self.ws.aux[:size])
        for slot, i in enumerate(run):
            self.single(i, probes[slot])

    def _shift_probes(self, index: np.ndarray, out: np.ndarray, scratch: np.ndarray) -> None:
        """Shifted probes ``P_s`` of the positions ``index`` into ``out`` ``(B, K, K)``, as
        :meth:`single` makes them (2D ramp first: the same rounding); ``scratch`` alike."""
        np.multiply(self.ramp_y[index], self.ramp_x[index][:, None, :], out=scratch)
        np.multiply(self.probe_hat, scratch, out=out)
        fft2_inplace(out, forward=False, workers=self.plan.fft_workers(index.size))

    def _modulus_step(self, wave, amplitude, modulus, residual, factor) -> None:
        """``Ψ`` (``wave``) → ``Ψ f · scale``, the Fourier-space correction; adds to the error.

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
        np.multiply(residual, self.scale_real, out=residual)
        if measured is not None:
            factor[measured] = residual
        np.multiply(wave, factor, out=wave)

    def single(self, i: int, shifted: np.ndarray | None) -> None:
        """One position: the arithmetic of :meth:`batch` on fixed, contiguous buffers, steps
        as scalars, with as few NumPy calls as it takes (at 64² their overhead rivals the
        arithmetic, and an operation on a strided window costs a loop per row).

        ``shifted``: the position's shifted probe made ahead (probe fixed), or none to make it.
        """
        k = self.k
        y, x = self.start_list[i]
        ws = self.ws
        wave, aux, patch = ws.wave1, ws.aux1, ws.patch1
        np.copyto(ws.halo1, self.obj[y - HALO_PX : y + k + HALO_PX, x - HALO_PX : x + k + HALO_PX])
        np.copyto(patch, ws.halo_window1)  # the object before this position, contiguous
        ramp = ws.ramp1
        if shifted is None:
            probe = ws.probe1
            np.multiply(self.ramp_y_rows[i], self.ramp_x_rows[i], out=ramp)  # the 2D ramp
            np.multiply(self.probe_hat, ramp, out=probe)
            fft2_inplace(probe, forward=False)  # P_s
        else:
            probe = shifted
        np.multiply(probe, patch, out=wave)
        fft2_inplace(wave, forward=True)  # Ψ
        self._modulus_step(wave, self.amplitude_rows[i], ws.modulus1, ws.residual1, ws.factor1)
        fft2_inplace(wave, forward=False)  # χ · scale
        if self.gd:
            np.subtract(ws.ahead1, ws.behind1, out=ws.difference1_rows)  # both axes at once
            np.multiply(ws.difference1, probe, out=ws.gradient1)  # 2 g, both axes
            # Re Σ conj(a) b is the dot product of the (re, im) float views.
            np.matmul(ws.gradient1_rows, ws.wave1_floats, out=self.num_rows[i])
            np.matmul(ws.gradient1_lhs, ws.gradient1_rhs, out=self.den_rows[i])
        # Both updates use the estimates from before this position.
        if self.update_probe:
            np.conjugate(patch, out=aux)
            peak = float(np.abs(aux, out=ws.window_real1).max())
            np.multiply(aux, wave, out=aux)
            fft2_inplace(aux, forward=True)
            if shifted is not None:  # the ramp was made ahead: make it here
                np.multiply(self.ramp_y_rows[i], self.ramp_x_rows[i], out=ramp)
            np.conjugate(ramp, out=ramp)
            np.multiply(aux, ramp, out=aux)  # un-shifted
            np.multiply(aux, self.probe_step / max(peak * peak, self.tiny), out=aux)
            np.add(self.probe_hat, aux, out=self.probe_hat)
        if self.update_object:
            np.conjugate(probe, out=probe)
            np.multiply(probe, wave, out=probe)
            np.add(patch, probe, out=patch)
            np.copyto(self.obj[y : y + k, x : x + k], patch)

    def batch(self, index: np.ndarray) -> None:
        """Several positions whose windows do not overlap, at once."""
        size = index.size
        plan = self.plan
        sy, sx = self.starts[index, 0], self.starts[index, 1]
        halo = self.halo_windows[sy - HALO_PX, sx - HALO_PX]  # a copy: the object before
        patch = halo[:, HALO_PX:-HALO_PX, HALO_PX:-HALO_PX]
        ws = self.ws
        probe, wave, aux = ws.probe[:size], ws.wave[:size], ws.aux[:size]
        self._shift_probes(index, probe, aux)  # P_s
        workers = plan.fft_workers(size)
        np.multiply(probe, patch, out=wave)
        fft2_inplace(wave, forward=True, workers=workers)  # Ψ
        self._modulus_step(wave, plan.amplitudes[index], ws.modulus[:size], ws.residual[:size],
                           ws.factor[:size])
        fft2_inplace(wave, forward=False, workers=workers)
        chi = wave  # (ψ' − ψ) · scale
        if self.gd:
            num, den = gradient_terms(halo, probe, chi, ws.difference[:size],
                                      ws.gradient[:size])
            self.num[index] = 2 * num  # keep the raw sums of 2g, as single() does
            self.den[index] = 4 * den
        if self.update_probe:
            patch_modulus = np.abs(patch, out=ws.window_real[:size])
            peak = patch_modulus.reshape(size, -1).max(axis=1).astype(np.float64) ** 2
            step = self.probe_step / np.maximum(peak, self.tiny)
            np.conjugate(patch, out=aux)
            aux *= chi
            fft2_inplace(aux, forward=True, workers=workers)
            # The un-shift: the gathered ramps (copies) conjugated in place.
            scaled_x, unramp_y = self.ramp_x[index], self.ramp_y[index]
            np.conjugate(scaled_x, out=scaled_x)
            scaled_x *= step.astype(plan.real_dtype)[:, None]
            np.conjugate(unramp_y, out=unramp_y)
            unramp = ws.gradient[:size, 0]  # free after the GD sums
            np.multiply(unramp_y, scaled_x[:, None, :], out=unramp)
            aux *= unramp
            self.probe_hat += aux.sum(axis=0)
        if self.update_object:
            np.conjugate(probe, out=probe)
            probe *= chi
            probe += patch
            self.object_windows[sy, sx] = probe

    def finish(self):
        """(object, probe, Σ(|Ψ| − √I)², EQ5 numerators, denominators) of the pass."""
        if self.update_probe:
            fft2_inplace(self.probe_hat, forward=False, workers=1)
            probe = self.probe_hat
        else:
            probe = self.probe_input
        num = den = None
        if self.gd:  # the sums were of 2g (and χ of χ · scale): rescale to g and χ
            num = self.num.astype(np.float64) * (0.5 / self.scale)
            den = self.den.astype(np.float64) * 0.25
        return self.obj, probe, self.residual_sum, num, den
