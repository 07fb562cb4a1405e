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

from ._kernels import gd_sums
from .grid import HALO_PX

__all__ = ["gd_step", "gradient_terms"]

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
