"""What a calibration returns: the affine, the decision and its evidence, and its errors."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from icgd_core.calibration.decompose import AffineParameters
from icgd_core.calibration.sign import SignEvidence
from icgd_core.calibration.uncertainty import AffineUncertainty
from icgd_core.config import CalibrationMethod

__all__ = [
    "CalibrationDiagnostics",
    "CalibrationError",
    "CalibrationResult",
    "CalibrationUndetermined",
]


class CalibrationError(ValueError):
    """The data cannot be calibrated; the message says why and what to do."""


class CalibrationUndetermined(CalibrationError):
    """The data do not determine the affine (no contrast, no gradient field, degenerate fit).

    Not the user's mistake: the workflow keeps the nominal raster and records the message.
    """


@dataclass(frozen=True)
class CalibrationDiagnostics:
    """How well the data determined the affine.

    ``residual_ratio``: smallest / second-smallest singular value of the stacked equations
    (< 0.01 on clean simulated MoS2, ≈ 0.1 with scan noise; above 0.3 calibration declines);
    ``curl_ratio``: RMS curl over RMS divergence of ``Aᵀ c`` smoothed over one scan step
    (≈ 0.002 clean, 0.1–0.25 with scan noise; above 0.5 calibration refuses);
    ``icom_skewness``: skewness of the iCoM with the chosen sign (≈ 1 for in-focus MoS2; near
    0 defocused, where it does not decide); ``n_equations``: rows in the fit;
    ``decomposition_misfit``: max |compose(decomposition) − matrix| / max |matrix|, ~1e-16
    where the parameters are exact; larger next to the fold of the parametrisation
    (rotations near ±45°, ±135°, see :mod:`.decompose`), where they are only the nearest
    member and ill-conditioned: use ``matrix`` there. ``shot_noise_invA``: RMS Poisson noise
    of a CoM component (none: not counted data); ``com_snr``: CoM signal over that noise
    (none: noise-free); ``correction_rms_A``: RMS displacement of the scan points the
    estimate would apply.
    """

    method: CalibrationMethod
    residual_ratio: float
    curl_ratio: float
    icom_skewness: float
    n_equations: int
    decomposition_misfit: float
    shot_noise_invA: float | None = None
    com_snr: float | None = None
    correction_rms_A: float = 0.0


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """The calibrated scan affine, and whether to use it.

    ``matrix``: 2×2 float64 (read-only), the estimate, ``offsets_calibrated = offsets_nominal
    @ matrix``, (y, x) in Å; ``decomposition``: its PtychoShelves parameters (exact unless
    ``diagnostics.decomposition_misfit`` says otherwise); ``transpose_detected``: the
    detector axes are swapped relative to the scan and the patterns must be transposed
    (:func:`apply_to_patterns`) before reconstructing with these positions; ``applied``:
    the checks passed and the estimate is to be used (else keep the nominal raster and the
    patterns as they are); ``reason``: why, in words; ``uncertainty``: the bootstrap spread;
    ``sign``: how the 180° sign was chosen.
    """

    matrix: np.ndarray
    decomposition: AffineParameters
    transpose_detected: bool
    diagnostics: CalibrationDiagnostics
    applied: bool = True
    reason: str = ""
    uncertainty: AffineUncertainty | None = None
    sign: SignEvidence | None = None

    @property
    def applied_matrix(self) -> np.ndarray:
        """``matrix`` if applied, else the identity (the nominal raster)."""
        return self.matrix if self.applied else np.eye(2)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (for result attributes): the decision and its evidence."""
        d = self.diagnostics
        return {
            "applied": bool(self.applied),
            "reason": self.reason,
            "convention": "offsets_calibrated = offsets_nominal @ matrix; rows (y, x) in Å",
            "matrix": self.matrix.tolist(),
            "decomposition": self.decomposition.as_dict(),
            "transpose_detected": bool(self.transpose_detected),
            "uncertainty": None if self.uncertainty is None else self.uncertainty.as_dict(),
            "sign": None if self.sign is None else self.sign.as_dict(),
            "diagnostics": {
                "method": d.method.value,
                "residual_ratio": _finite(d.residual_ratio),
                "curl_ratio": _finite(d.curl_ratio),
                "icom_skewness": _finite(d.icom_skewness),
                "n_equations": d.n_equations,
                "decomposition_misfit": _finite(d.decomposition_misfit),
                "shot_noise_invA": _finite(d.shot_noise_invA),
                "com_snr": _finite(d.com_snr),
                "correction_rms_A": _finite(d.correction_rms_A),
            },
        }


def _finite(value: float | None) -> float | None:
    """``value`` as a float, or none if absent or not finite (JSON has no NaN)."""
    return float(value) if value is not None and math.isfinite(value) else None
