"""Stage 0: non-iterative geometric calibration of the scan affine (DESIGN.md §4.5).

For a thin object in focus the diffraction centre of mass is a gradient field in the true
specimen coordinates; with true positions ``r = A u`` that makes ``J A⁻¹`` symmetric
(``J`` the CoM Jacobian over the scan), which fixes ``A`` up to a factor by SVD
(:mod:`.jacobian`), or, for a crystal, the CoM's Bragg waves are longitudinal
(:mod:`.fourier`). :func:`calibrate` adds the scale (the fast-scan step is right), the 180°
sign (a short ePIE fit of both signs, or phase positivity in focus: :mod:`.sign`) and the
handedness (a transposed detector), estimates its own uncertainty (:mod:`.uncertainty`) and
declines, keeping the nominal raster with a reason, when it is not sure.
"""

from icgd_core.calibration.calibrate import (
    CalibrationDiagnostics,
    CalibrationError,
    CalibrationResult,
    CalibrationUndetermined,
    apply_to_patterns,
    apply_to_positions,
    calibrate,
    calibrate_com,
)
from icgd_core.calibration.com import PatternLayout, com_maps, com_shot_noise
from icgd_core.calibration.decompose import (
    AffineParameters,
    compose_affine,
    decompose_affine,
    fit_affine_parameters,
)
from icgd_core.calibration.fourier import fit_inverse_affine_fourier
from icgd_core.calibration.jacobian import InverseAffineFit, fit_inverse_affine
from icgd_core.calibration.sign import SignEvidence, SignTrial
from icgd_core.calibration.uncertainty import AffineUncertainty

__all__ = [
    "AffineParameters",
    "AffineUncertainty",
    "CalibrationDiagnostics",
    "CalibrationError",
    "CalibrationResult",
    "CalibrationUndetermined",
    "InverseAffineFit",
    "PatternLayout",
    "SignEvidence",
    "SignTrial",
    "apply_to_patterns",
    "apply_to_positions",
    "calibrate",
    "calibrate_com",
    "com_maps",
    "com_shot_noise",
    "compose_affine",
    "decompose_affine",
    "fit_affine_parameters",
    "fit_inverse_affine",
    "fit_inverse_affine_fourier",
]
