"""The modulus constraint's per-pixel factor ``f`` in ``χ = F⁻¹[Ψ f]``, by noise model.

``amplitude`` (ePIE): ``f = √I/|Ψ| − 1 = (√I − |Ψ|) / |Ψ|``, the step that replaces ``|Ψ|`` by
``√I``. For Poisson counts ``n`` with mean ``λ ≪ 1`` (the dark field of dose-limited data),
``E[√n] ≈ λ`` is far below ``√λ``, so this step pulls the model's dark field down everywhere:
on simulated MoS2 at 9·10⁴ electrons per position the positions expand by 3 %.

``poisson``: ``f = (I − |Ψ|²) / (2|Ψ|² + ε)``, the Poisson log-likelihood gradient
``Ψ (I/|Ψ|² − 1)`` scaled by ``|Ψ|² / (|Ψ|² + ε/2)``. Its mean over Poisson draws at the truth
(``E[I] = |Ψ|²``) is exactly zero; for ``I ≈ |Ψ|² ≫ ε`` it equals the amplitude factor to
first order, and ``ε`` keeps it finite where the model is dark.
"""

from typing import Any

import numpy as np

from icgd_core.config import NoiseModel

__all__ = ["POISSON_FLOOR_FRACTION", "modulus_factor"]

POISSON_FLOOR_FRACTION = 0.025
"""ε of the ``poisson`` factor as a fraction of the data's mean pixel intensity (a count or so
for typical doses): small against the bright field, large against round-off."""


def modulus_factor(
    amplitude: np.ndarray,
    modulus: np.ndarray,
    residual: np.ndarray,
    *,
    model: NoiseModel,
    modulus_floor: float,
    intensity_floor: float,
    xp: Any = np,
) -> None:
    """Turn ``residual`` (``√I − |Ψ|`` on entry) into the factor ``f``, in place.

    ``amplitude`` is ``√I``; ``modulus`` (``|Ψ|``) is used as a work buffer and overwritten.
    ``modulus_floor`` guards the amplitude division; ``intensity_floor`` is the ``poisson`` ε
    in the data's intensity units. ``xp``: the arrays' module (NumPy or CuPy,
    :mod:`.arrays`).
    """
    if model is NoiseModel.AMPLITUDE:
        xp.maximum(modulus, modulus_floor, out=modulus)
        xp.divide(residual, modulus, out=residual)
    elif model is NoiseModel.POISSON:
        xp.add(modulus, amplitude, out=modulus)
        residual *= modulus  # I − |Ψ|²
        modulus -= amplitude
        xp.square(modulus, out=modulus)
        modulus *= 2
        modulus += intensity_floor
        xp.divide(residual, modulus, out=residual)
    else:
        raise ValueError(f"unknown noise model {model!r}; use a member of NoiseModel")
