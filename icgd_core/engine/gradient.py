"""The conventional gradient-descent position update (paper EQ4–EQ5), per-axis least squares.

For position ``i`` with shifted probe ``P_s``, object patch ``O_i`` (before this batch's object
update) and exit-wave correction ``χ_i = ψ'_i − ψ_i``: ``g = P_s ∂O_i/∂u`` for ``u`` in
``(y, x)`` (central differences, in object pixels), and the step is
``d_u = α_pos Re Σ conj(g) χ / Σ |g|²``. The position moves by ``+d``: if the true position is
``r + d``, the measured wave is ``P_s O_i(· + d) ≈ ψ + d g``, and the modulus constraint turns
the model towards it.

With ``engine.upsample > 1`` the window holds frequencies beyond the detector, where ``χ`` is
zero (the modulus constraint acts on the measured ones only), so EQ5's least-squares step is
``Re Σ conj(ĝ) χ̂ / Σ_measured |ĝ|²``: the denominator counts ``g``'s measured frequencies
only. :func:`measured_fraction` estimates that share of ``Σ|g|²`` for a pass.
"""

import numpy as np

from icgd_core.config import PositionsConfig
from icgd_core.fft import fft2, ifft2
from icgd_core.physics import shift_ramps

from ._kernels import gd_sums
from .grid import HALO_PX

__all__ = ["gd_step", "gradient_terms", "measured_fraction"]

_DENOMINATOR_FLOOR = 1e-4
"""Relative floor on Σ|g|² (fraction of its mean): no step where the object is flat."""


def gradient_terms(
    object_halo: np.ndarray,
    probe_shifted: np.ndarray,
    chi: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Numerator ``Re Σ conj(g) χ`` and denominator ``Σ|g|²`` of EQ5, each ``(B, 2)`` (y, x).

    ``object_halo``: ``(B, K+2, K+2)`` object patches with a one-pixel halo; ``probe_shifted``
    and ``chi``: ``(B, K, K)``, all of one complex dtype. The sums are the sequential pass's
    (:func:`._kernels.gd_sums`, accumulated in float64).
    """
    b = object_halo.shape[0]
    num, den = np.empty((b, 2)), np.empty((b, 2))
    for i in range(b):
        gd_sums(object_halo[i], HALO_PX, HALO_PX, probe_shifted[i], chi[i], num[i], den[i])
    return num * 0.5, den * 0.25


_FRACTION_SAMPLES = 16
"""Windows (spread evenly over the scan order) that estimate :func:`measured_fraction`: 48 FFTs
a pass (16 ms at 128² windows, 3 % of a pass over the shared files' 1024 positions; 72 ms at
256²), against four per position for the pass itself. On the shared MoS2 scan at 1e6 e/Å²
(upsample 2) the share is 0.78 over all 1024 windows and 0.76–0.80 over any 16 spread over
the scan; between single windows it varies by ±0.15."""


def measured_fraction(
    obj: np.ndarray,
    probe: np.ndarray,
    starts: np.ndarray,
    fractions: np.ndarray,
    measured_index: np.ndarray,
) -> np.ndarray:
    """The share ``(2,)`` (y, x) of ``Σ|g|²`` in the measured frequencies, over sample windows.

    ``obj``: the object (with room for the one-pixel halo around every window); ``probe``:
    ``(K, K)`` unshifted; ``starts``, ``fractions``: every position's window start and
    sub-pixel shift (:func:`.grid.windows`); ``measured_index``: the detector's frequencies as
    indices into the ``K``-point FFT axis. ``g`` is as in EQ5 (shifted probe times the central
    difference of the object). Returns ones where every frequency is measured.
    """
    k = probe.shape[0]
    if measured_index.size == k:
        return np.ones(2)
    n = starts.shape[0]
    sample = np.unique(np.linspace(0, n - 1, min(n, _FRACTION_SAMPLES)).round().astype(np.intp))
    spectrum = fft2(probe.astype(np.complex128))
    band, total = np.zeros(2), np.zeros(2)
    g = np.empty((2, k, k), np.complex128)
    for i in sample:
        shifted = ifft2(spectrum * shift_ramps(fractions[i : i + 1], k)[0])
        y, x = starts[i]
        g[0] = obj[y + 1 : y + 1 + k, x : x + k] - obj[y - 1 : y - 1 + k, x : x + k]
        g[1] = obj[y : y + k, x + 1 : x + 1 + k] - obj[y : y + k, x - 1 : x - 1 + k]
        g *= shifted
        power = np.abs(fft2(g)) ** 2
        band += power[:, measured_index][:, :, measured_index].sum(axis=(1, 2))
        total += power.sum(axis=(1, 2))
    share: np.ndarray = np.where(total > 0, band / np.maximum(total, np.finfo(np.float64).tiny),
                                 1.0)
    return share


def gd_step(num: np.ndarray, den: np.ndarray, config: PositionsConfig) -> np.ndarray:
    """The raw GD shifts ``(N, 2)`` in object pixels from the EQ5 sums of every position.

    The denominator is floored at a small fraction of its mean (flat object: no step); each
    component is clipped to ``config.max_step_px`` when set.
    """
    floor = _DENOMINATOR_FLOOR * np.mean(den, axis=0)
    d = config.alpha_pos * num / np.maximum(den, np.maximum(floor, np.finfo(np.float64).tiny))
    if config.max_step_px is not None:
        np.clip(d, -config.max_step_px, config.max_step_px, out=d)
    return d
