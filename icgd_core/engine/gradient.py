"""The conventional gradient-descent position update (paper EQ4–EQ5), per-axis least squares.

For position ``i`` with shifted probe ``P_s``, object patch ``O_i`` (before this batch's object
update) and exit-wave correction ``χ_i = ψ'_i − ψ_i``: ``g = P_s ∂O_i/∂u`` for ``u`` in
``(y, x)`` (central differences, in object pixels), and the step is
``d_u = α_pos Re Σ conj(g) χ / Σ |g|²``. The position moves by ``+d``: if the true position is
``r + d``, the measured wave is ``P_s O_i(· + d) ≈ ψ + d g``, and the modulus constraint turns
the model towards it.
"""

import numpy as np

from icgd_core.config import PositionsConfig

__all__ = ["gd_step", "gradient_terms"]

_DENOMINATOR_FLOOR = 1e-4
"""Relative floor on Σ|g|² (fraction of its mean): no step where the object is flat."""


def gradient_terms(
    object_halo: np.ndarray,
    probe_shifted: np.ndarray,
    chi: np.ndarray,
    difference: np.ndarray,
    gradient: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Numerator ``Re Σ conj(g) χ`` and denominator ``Σ|g|²`` of EQ5, each ``(B, 2)`` (y, x).

    ``object_halo``: C-contiguous ``(B, K+2, K+2)`` object patches with a one-pixel halo;
    ``probe_shifted`` and ``chi``: C-contiguous ``(B, K, K)``. Work buffers (overwritten), both
    C-contiguous complex: ``difference`` ``(B, 2, K, K+2)`` and ``gradient`` ``(B, 2, K, K)``.
    """
    b, kh, _ = object_halo.shape
    k = kh - 2
    length = k * kh
    flat = object_halo.reshape(b, kh * kh)
    rows = difference.reshape(b, 2, length)
    # Central differences on the flattened halo: rows 1..K of the halo, all columns, are one
    # contiguous run, so each difference is one contiguous subtraction; the window's columns
    # are columns 1..K of the result.
    for axis, step in enumerate((kh, 1)):
        ahead = flat[:, kh + step : kh + step + length]
        behind = flat[:, kh - step : kh - step + length]
        np.subtract(ahead, behind, out=rows[:, axis])
    np.multiply(difference[..., 1:-1], probe_shifted[:, None], out=gradient)  # 2 g
    # Re Σ conj(a) b is the dot product of the interleaved (re, im) float views.
    g = gradient.reshape(b, 2, k * k).view(gradient.real.dtype)
    c = chi.reshape(b, k * k).view(chi.real.dtype)
    num = np.matmul(g, c[:, :, None])[:, :, 0]
    den = np.einsum("bij,bij->bi", g, g)
    return num.astype(np.float64) * 0.5, den.astype(np.float64) * 0.25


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
