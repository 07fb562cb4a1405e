"""Fused window loops of the sequential pass (:mod:`._pass`), compiled with Numba.

At 64² a NumPy call on one window costs 1–7 µs against about 20 µs for its FFT, and an exact
sequential position needs some thirty such steps beside its four FFTs: done as NumPy calls
they take longer than the FFTs. Each function here is one loop over the window doing the work
of several of them, reading and writing the object in place (a NumPy operation on a strided
window loops per row, so NumPy code copies each patch first). The arithmetic is the engine's
(:mod:`.epie`); a batch of windows that do not overlap runs the same function per window, so
one-position batches and larger ones round alike.

The sums over a window may be reordered (``reassoc``: vectorised), and each row is summed in
the arrays' real dtype before the rows are added in float64. ``cache=True`` keeps the compiled
code beside this file (or in the user's cache directory where that is read-only), so a
process compiles each signature once per installation; with no writable place at all each
process compiles its own (:func:`compiled`).
"""

import numba
import numpy as np

__all__ = [
    "compiled",
    "exit_wave",
    "exit_waves",
    "gd_sums",
    "gd_sums_batch",
    "modulus_step",
    "modulus_steps",
    "probe_update",
    "probe_updates",
    "shift_spectra",
    "shift_spectrum",
    "unshift_add",
    "unshift_add_batch",
    "update_windows",
    "update_windows_batch",
]


def compiled(**options):
    """``numba.njit(nogil=True, error_model="numpy", cache=True, **options)``, compiled in each
    process instead where Numba finds nowhere to write its cache (a read-only install with no
    writable home or ``NUMBA_CACHE_DIR``), where ``cache=True`` alone fails at import."""

    def decorate(function):
        try:
            return numba.njit(nogil=True, error_model="numpy", cache=True, **options)(function)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            return numba.njit(nogil=True, error_model="numpy", **options)(function)

    return decorate


_jit = compiled()
_reduce = compiled(fastmath={"reassoc"})
"""For the loops that sum over the window: the sums may be reordered (vectorised)."""
_peak = compiled(fastmath={"nnan", "nsz"})
"""For the row maximum of ``|O|²`` (vectorised: no NaN in a finite object)."""


@_jit
def shift_spectrum(spectrum, ramp_y, ramp_x, out):
    """``out = spectrum · (ramp_y ⊗ ramp_x)`` ``(K, K)``: the spectrum of a window moved by the
    sub-pixel fraction whose 1D Fourier ramps are ``ramp_y``, ``ramp_x`` ``(K,)``."""
    k = spectrum.shape[0]
    for i in range(k):
        ry, row, target = ramp_y[i], spectrum[i], out[i]
        for j in range(k):
            target[j] = row[j] * (ry * ramp_x[j])


@_jit
def unshift_add(spectrum, update, ramp_y, ramp_x, step):
    """``spectrum += step · update · conj(ramp_y ⊗ ramp_x)``: a window's update moved back by the
    fraction :func:`shift_spectrum` moved it, added (``step`` real)."""
    k = spectrum.shape[0]
    for i in range(k):
        ry, row, change = ramp_y[i], spectrum[i], update[i]
        for j in range(k):
            ramp = ry * ramp_x[j]
            row[j] += change[j] * (ramp.conjugate() * step)


@_jit
def exit_wave(probe, obj, y, x, out):
    """``out = probe · O[y : y + K, x : x + K]`` ``(K, K)``: the exit wave of the window at
    ``(y, x)`` (object pixels)."""
    k = probe.shape[0]
    for i in range(k):
        o, p, target = obj[y + i, x : x + k], probe[i], out[i]
        for j in range(k):
            target[j] = p[j] * o[j]


@_jit
def _zero(like):
    """Zero of the type of ``like`` (a row's sums stay in the arrays' real dtype)."""
    return like - like


@_peak
def _row_peak(row):
    """``max |o|²`` over a 1D complex row."""
    peak = _zero(row[0].real)
    for j in range(row.shape[0]):
        o = row[j]
        peak = max(peak, o.real * o.real + o.imag * o.imag)
    return peak


@_jit
def _factor(amp, m, poisson, floor, scale):
    """The modulus factor ``f · scale`` of one pixel: ``amp = √I``, ``m = |Ψ|``."""
    residual = amp - m
    if poisson:
        return residual * (amp + m) / (m * m + m * m + floor) * scale
    return residual / max(m, floor) * scale


@_reduce
def modulus_step(wave, amplitude, factor, index, poisson, floor, scale):
    """The modulus constraint on the spectrum ``wave`` ``(K, K)``, in place: ``Ψ → Ψ f · scale``.

    ``amplitude`` ``(D, D)`` is ``√I`` on the detector, whose pixels are ``index`` ``(D,)`` of
    each window axis. ``f`` is ``(√I − |Ψ|) / max(|Ψ|, floor)`` (amplitude model) or
    ``(I − |Ψ|²) / (2|Ψ|² + floor)`` (``poisson``; :mod:`.noise`). When the window is larger
    than the detector (upsampling) ``factor`` ``(K, K)`` takes ``f`` at the detector's pixels
    (zero elsewhere, where nothing is ever written) and multiplies the whole window. Returns
    ``Σ(√I − |Ψ|)²`` in float64. ``floor`` and ``scale`` are of the wave's real dtype.
    """
    k = wave.shape[0]
    d = index.shape[0]
    total = 0.0
    if d == k:  # the window is the detector
        for i in range(k):
            row, amplitudes = wave[i], amplitude[i]
            row_total = _zero(floor)
            for j in range(k):
                w = row[j]
                m = np.sqrt(w.real * w.real + w.imag * w.imag)
                amp = amplitudes[j]
                row_total += (amp - m) * (amp - m)
                row[j] = w * _factor(amp, m, poisson, floor, scale)
            total += row_total
        return total
    for a in range(d):
        r = index[a]
        row_total = _zero(floor)
        for b in range(d):
            c = index[b]
            w = wave[r, c]
            m = np.sqrt(w.real * w.real + w.imag * w.imag)
            amp = amplitude[a, b]
            row_total += (amp - m) * (amp - m)
            factor[r, c] = _factor(amp, m, poisson, floor, scale)
        total += row_total
    for i in range(k):
        row, factors = wave[i], factor[i]
        for j in range(k):
            row[j] = row[j] * factors[j]
    return total


@_reduce
def gd_sums(obj, y, x, probe, chi, num, den):
    """The raw EQ5 sums of the window at ``(y, x)``: ``num[u] = Re Σ conj(2g_u) χ`` and
    ``den[u] = Σ |2g_u|²`` for ``u`` in (y, x), with ``2g_u = P (O(· + e_u) − O(· − e_u))``
    (central differences in object pixels, from the object's pixels around the window)."""
    k = probe.shape[0]
    ny = nx = dy2 = dx2 = 0.0
    for i in range(k):
        below, above = obj[y + i + 1, x : x + k], obj[y + i - 1, x : x + k]
        right, left = obj[y + i, x + 1 : x + k + 1], obj[y + i, x - 1 : x + k - 1]
        probes, chis = probe[i], chi[i]
        row_ny = row_nx = row_dy2 = row_dx2 = _zero(probes[0].real)  # a row in the real dtype
        for j in range(k):
            p = probes[j]
            c = chis[j]
            ay = below[j] - above[j]
            ax = right[j] - left[j]
            gyr = ay.real * p.real - ay.imag * p.imag
            gyi = ay.real * p.imag + ay.imag * p.real
            gxr = ax.real * p.real - ax.imag * p.imag
            gxi = ax.real * p.imag + ax.imag * p.real
            row_ny += gyr * c.real + gyi * c.imag
            row_nx += gxr * c.real + gxi * c.imag
            row_dy2 += gyr * gyr + gyi * gyi
            row_dx2 += gxr * gxr + gxi * gxi
        ny += row_ny
        nx += row_nx
        dy2 += row_dy2
        dx2 += row_dx2
    num[0] = ny
    num[1] = nx
    den[0] = dy2
    den[1] = dx2


@_jit
def update_windows(obj, y, x, probe, chi, probe_update, update_probe):
    """ePIE's updates from the window at ``(y, x)``, both from the object before it:
    ``O += conj(P) χ`` in place (``χ`` already carries the object step) and, when
    ``update_probe``, ``probe_update = conj(O) χ`` ``(K, K)``. Returns ``max |O|²`` over the
    window when ``update_probe`` (else 0)."""
    k = probe.shape[0]
    peak = _zero(obj[0, 0].real)
    for i in range(k):
        row, probes, chis, updates = obj[y + i, x : x + k], probe[i], chi[i], probe_update[i]
        if update_probe:
            peak = max(peak, _row_peak(row))
            for j in range(k):
                o, c = row[j], chis[j]
                updates[j] = o.conjugate() * c
                row[j] = o + probes[j].conjugate() * c
        else:
            for j in range(k):
                row[j] = row[j] + probes[j].conjugate() * chis[j]
    return np.float64(peak)


@_jit
def probe_update(obj, y, x, chi, out):
    """``out = conj(O) χ`` ``(K, K)`` of the window at ``(y, x)``, the object left as it is;
    returns ``max |O|²`` over the window."""
    k = chi.shape[0]
    peak = _zero(obj[0, 0].real)
    for i in range(k):
        row, chis, target = obj[y + i, x : x + k], chi[i], out[i]
        peak = max(peak, _row_peak(row))
        for j in range(k):
            target[j] = row[j].conjugate() * chis[j]
    return np.float64(peak)


@_jit
def shift_spectra(spectrum, ramp_y, ramp_x, index, out):
    """:func:`shift_spectrum` for the positions ``index`` ``(B,)`` (rows of the ``(N, K)`` ramps)
    into ``out`` ``(B, K, K)``."""
    for slot in range(index.shape[0]):
        i = index[slot]
        shift_spectrum(spectrum, ramp_y[i], ramp_x[i], out[slot])


@_jit
def exit_waves(probes, obj, starts, index, out):
    """:func:`exit_wave` of the windows of the positions ``index`` (``starts`` ``(N, 2)``)."""
    for slot in range(index.shape[0]):
        i = index[slot]
        exit_wave(probes[slot], obj, starts[i, 0], starts[i, 1], out[slot])


@_jit
def modulus_steps(waves, amplitudes, factors, index, detector_index, poisson, floor, scale):
    """:func:`modulus_step` of each window of ``waves`` ``(B, K, K)``, the position ``index[b]``'s
    amplitudes (rows of ``amplitudes`` ``(N, D, D)``); returns the sum of the errors."""
    total = 0.0
    for slot in range(index.shape[0]):
        total += modulus_step(waves[slot], amplitudes[index[slot]], factors[slot],
                              detector_index, poisson, floor, scale)
    return total


@_jit
def gd_sums_batch(obj, starts, index, probes, chis, num, den):
    """:func:`gd_sums` of the positions ``index`` into their rows of ``num``, ``den`` ``(N, 2)``."""
    for slot in range(index.shape[0]):
        i = index[slot]
        gd_sums(obj, starts[i, 0], starts[i, 1], probes[slot], chis[slot], num[i], den[i])


@_jit
def update_windows_batch(obj, starts, index, probes, chis, probe_updates, update_probe, peaks):
    """:func:`update_windows` of the positions ``index``, whose windows (with their one-pixel
    halo) do not overlap; each window's ``max |O|²`` into ``peaks`` ``(B,)``."""
    for slot in range(index.shape[0]):
        i = index[slot]
        peaks[slot] = update_windows(obj, starts[i, 0], starts[i, 1], probes[slot], chis[slot],
                                     probe_updates[slot], update_probe)


@_jit
def probe_updates(obj, starts, index, chis, out, peaks):
    """:func:`probe_update` of the positions ``index``; each window's ``max |O|²`` into
    ``peaks``."""
    for slot in range(index.shape[0]):
        i = index[slot]
        peaks[slot] = probe_update(obj, starts[i, 0], starts[i, 1], chis[slot], out[slot])


@_jit
def unshift_add_batch(spectrum, updates, ramp_y, ramp_x, index, steps):
    """:func:`unshift_add` of each window's update in turn, with its own ``steps[b]``."""
    for slot in range(index.shape[0]):
        i = index[slot]
        unshift_add(spectrum, updates[slot], ramp_y[i], ramp_x[i], steps[slot])
