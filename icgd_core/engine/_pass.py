"""The arithmetic of one ePIE pass (:mod:`.epie`): per-position and per-batch kernels.

:class:`EpiePass` holds the working set of one pass (object copy, probe spectrum, Fourier
ramps, the plan's work buffers) and runs its batches in order.

Cost per position (``K × K`` windows): four FFTs with the probe update (shifted probe, exit
wave there and back, un-shifting the probe update), three without. Four is the least for an
exact sequential probe update: the next position's shifted probe ``S_f'[P + S₋f[Δ]]`` moves
the update by the sub-pixel ``f' − f``, a Fourier pair per position. Everything else is five
fused loops over the window (:mod:`._kernels`: the shifted spectrum, the exit wave read from
the object in place, the modulus step with its error, the EQ5 sums, both updates, and the
un-shifted probe update), so in a dense scan (one position per batch) the FFTs are most of
the time; the FFTs skip ``scipy.fft``'s dispatch (:func:`icgd_core.fft.fft2_inplace`); with
the probe fixed the shifted probes of consecutive one-position batches are made ahead by
batched FFTs (:data:`_PROBE_BLOCK_ELEMENTS`). :meth:`EpiePass.single` and
:meth:`EpiePass.batch` run the same loops per window: with the probe fixed, a pass split into
batches of one gives the object of the same pass in larger batches to the bit.
"""

from collections.abc import Sequence

import numpy as np

from icgd_core.config import NoiseModel
from icgd_core.fft import fft2_inplace, fftfreq

from . import _kernels as kernels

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
    """The working set of one pass: object copy, probe spectrum, ramps and buffers.

    :meth:`single` handles a batch of one position (every batch of a dense scan) on fixed
    buffers; :meth:`batch` handles several at once with batched FFTs. Both do the same
    arithmetic (:mod:`.epie`, :mod:`._kernels`). ``χ`` is computed already multiplied by the
    object step ``α / max|P|²`` (``scale``); the EQ5 sums are rescaled in :meth:`finish`.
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
            self.obj = np.ascontiguousarray(state.object, dtype=cdt)
        self.starts = np.ascontiguousarray(win.starts, dtype=np.intp)
        self.start_list = self.starts.tolist()
        self.ramp_y, self.ramp_x = _ramps(win.fractions, k, cdt)  # (N, K) each
        # Per-position views, made once: indexing a list is cheaper than making a view.
        self.ramp_y_rows, self.ramp_x_rows = list(self.ramp_y), list(self.ramp_x)
        self.amplitudes = plan.amplitudes
        self.amplitude_rows = list(plan.amplitudes)
        self.probe_hat = np.array(state.probe, dtype=cdt, order="C", copy=True)
        fft2_inplace(self.probe_hat, forward=True, workers=1)
        self.probe_input = state.probe
        self.tiny = float(np.finfo(rdt).tiny)
        self.real = rdt.type
        # The detector's pixels along each window axis (all of them unless upsampled).
        self.detector_index = (np.arange(k, dtype=np.intp) if plan.upsample == 1
                               else np.ascontiguousarray(plan.measured_index, dtype=np.intp))
        model = plan.noise_model
        if model is NoiseModel.AMPLITUDE:
            self.poisson, floor = False, plan.modulus_floor
        elif model is NoiseModel.POISSON:
            self.poisson, floor = True, plan.intensity_floor
        else:
            raise ValueError(f"unknown noise model {model!r}; use a member of NoiseModel")
        self.floor = self.real(floor)
        # ePIE's object step α / max|P|², with the probe's peak at the start of the pass; χ
        # carries it whenever something is updated (the EQ5 sums are divided by it again).
        object_step = plan.alpha / max(float(np.max(np.abs(state.probe))) ** 2, self.tiny)
        self.scale = object_step if (update_object or update_probe) else 1.0
        self.scale_real = self.real(self.scale)
        beta = plan.beta_moving if gd else plan.beta
        self.probe_step = beta / self.scale  # × 1 / max|O_i|² per position
        n = plan.n_positions
        # Raw sums of 2g (see gradient.py); every position's rows, when GD runs (else empty).
        self.num = np.zeros((n if gd else 0, 2), np.float64)
        self.den = np.zeros((n if gd else 0, 2), np.float64)
        self.num_rows, self.den_rows = list(self.num), list(self.den)
        self.residual_sum = 0.0
        self.block = max(1, min(plan.max_batch, _PROBE_BLOCK_ELEMENTS // (k * k)))
        if not update_probe:
            capacity = max(capacity, self.block)
        self.ws = plan._workspace_for(capacity)
        self.peaks = np.zeros(capacity, np.float64)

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
        index = np.asarray(run, dtype=np.intp)
        probes = self.ws.probe[: len(run)]
        self._shift_probes(index, probes)
        for slot, i in enumerate(run):
            self.single(i, probes[slot])

    def _shift_probes(self, index: np.ndarray, out: np.ndarray) -> None:
        """Shifted probes ``P_s`` of the positions ``index`` into ``out`` ``(B, K, K)``, as
        :meth:`single` makes them."""
        kernels.shift_spectra(self.probe_hat, self.ramp_y, self.ramp_x, index, out)
        fft2_inplace(out, forward=False, workers=self.plan.fft_workers(index.size))

    def single(self, i: int, shifted: np.ndarray | None) -> None:
        """One position, on the workspace's first window, with as few calls as it takes (at 64²
        a call's overhead rivals the arithmetic).

        ``shifted``: the position's shifted probe made ahead (probe fixed), or none to make it.
        """
        y, x = self.start_list[i]
        ws = self.ws
        wave, obj = ws.wave1, self.obj
        if shifted is None:
            probe = ws.probe1
            kernels.shift_spectrum(self.probe_hat, self.ramp_y_rows[i], self.ramp_x_rows[i],
                                   probe)
            fft2_inplace(probe, forward=False)  # P_s
        else:
            probe = shifted
        kernels.exit_wave(probe, obj, y, x, wave)
        fft2_inplace(wave, forward=True)  # Ψ
        self.residual_sum += kernels.modulus_step(
            wave, self.amplitude_rows[i], ws.factor1, self.detector_index, self.poisson,
            self.floor, self.scale_real)
        fft2_inplace(wave, forward=False)  # χ · scale
        if self.gd:
            kernels.gd_sums(obj, y, x, probe, wave, self.num_rows[i], self.den_rows[i])
        # Both updates use the estimates from before this position.
        if self.update_object:
            peak = kernels.update_windows(obj, y, x, probe, wave, ws.aux1, self.update_probe)
        elif self.update_probe:
            peak = kernels.probe_update(obj, y, x, wave, ws.aux1)
        if self.update_probe:
            fft2_inplace(ws.aux1, forward=True)
            kernels.unshift_add(self.probe_hat, ws.aux1, self.ramp_y_rows[i],
                                self.ramp_x_rows[i], self.real(self._probe_step(peak)))

    def _probe_step(self, peak: float) -> float:
        """β / scale / max|O_i|² for a window whose ``max |O|²`` is ``peak``."""
        return self.probe_step / max(peak, self.tiny)

    def batch(self, index: np.ndarray) -> None:
        """Several positions whose windows (with their halo) do not overlap, at once."""
        size = index.size
        index = np.ascontiguousarray(index, dtype=np.intp)
        plan, ws, obj = self.plan, self.ws, self.obj
        probe, wave, aux = ws.probe[:size], ws.wave[:size], ws.aux[:size]
        self._shift_probes(index, probe)  # P_s
        workers = plan.fft_workers(size)
        kernels.exit_waves(probe, obj, self.starts, index, wave)
        fft2_inplace(wave, forward=True, workers=workers)  # Ψ
        self.residual_sum += kernels.modulus_steps(
            wave, self.amplitudes, ws.factor[:size], index, self.detector_index, self.poisson,
            self.floor, self.scale_real)
        fft2_inplace(wave, forward=False, workers=workers)  # χ · scale
        if self.gd:
            kernels.gd_sums_batch(obj, self.starts, index, probe, wave, self.num, self.den)
        peaks = self.peaks[:size]
        if self.update_object:
            kernels.update_windows_batch(obj, self.starts, index, probe, wave, aux,
                                         self.update_probe, peaks)
        elif self.update_probe:
            kernels.probe_updates(obj, self.starts, index, wave, aux, peaks)
        if self.update_probe:
            fft2_inplace(aux, forward=True, workers=workers)
            steps = (self.probe_step / np.maximum(peaks, self.tiny)).astype(plan.real_dtype)
            kernels.unshift_add_batch(self.probe_hat, aux, self.ramp_y, self.ramp_x, index,
                                      steps)

    def finish(self):
        """(object, probe, Σ(|Ψ| − √I)², EQ5 numerators, denominators) of the pass."""
        if self.update_probe:
            fft2_inplace(self.probe_hat, forward=False, workers=1)
            probe = self.probe_hat
        else:
            probe = self.probe_input
        num = den = None
        if self.gd:  # the sums were of 2g (and χ of χ · scale): rescale to g and χ
            num = self.num * (0.5 / self.scale)
            den = self.den * 0.25
        return self.obj, probe, self.residual_sum, num, den
