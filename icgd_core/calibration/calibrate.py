"""Stage 0: the global scan affine from the diffraction centre of mass (DESIGN.md §4.5).

:func:`calibrate` measures the CoM maps, fits ``B = A⁻¹`` up to a real factor (Jacobian or
Fourier variant, see :mod:`.jacobian` and :mod:`.fourier`), and fixes what the CoM cannot
see directly:

- **Handedness.** Symmetry of ``J B`` is a statement in the detector frame. If the detector
  axes are swapped relative to the scan axes, the measured CoM is ``P c`` (``P`` the swap)
  and the fit returns ``B' = B P`` with ``det B' < 0``: a mirror, which no scan can produce.
  Then ``transpose_detected`` is set, the CoM components are swapped back and
  ``A = P B'⁻¹``; the workflow must transpose the detector axes of the patterns
  (:func:`apply_to_patterns`). A flipped detector axis is the same mirror times a rotation,
  so transposing fixes it too, the rotation going into the matrix. With the right
  handedness the field ``Aᵀ c`` is curl-free; ``curl_ratio`` reports what is left.
- **Scale.** Gradient fields stay gradient fields under any scaling, so the scale comes
  from Ning's assumption that the fast-scan (x) step is right: ``|A e_x| = scan_step_A``.
  An error of the fast step itself (an isotropic scale error) is invisible here.
- **Sign (180°).** ``A`` and ``−A`` fit equally well. ``Aᵀ c(u)`` is the gradient of the
  probe-smoothed phase ``Φ(A u)`` in scan coordinates; its integral (iCoM) must show atom
  columns as positive peaks (an electron's phase shift in a specimen is positive), so the
  sign that gives the iCoM a positive skewness is kept. This needs atomic contrast with a
  fairly flat background (thin, in-focus, atom-resolved data).

``matrix`` is in the row-vector convention of PtyRAD / PtychoShelves (see :mod:`.decompose`):
``offsets_calibrated = offsets_nominal @ matrix`` for ``(y, x)`` offsets in Å from a common
centre; positions are in the detector's frame, the frame the reconstruction uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from icgd_core.calibration.com import com_maps
from icgd_core.calibration.decompose import (
    AffineParameters,
    compose_affine,
    fit_affine_parameters,
)
from icgd_core.calibration.fourier import fit_inverse_affine_fourier
from icgd_core.calibration.jacobian import InverseAffineFit, com_jacobian, fit_inverse_affine
from icgd_core.config import CalibrationConfig, CalibrationMethod

__all__ = [
    "CalibrationDiagnostics",
    "CalibrationError",
    "CalibrationResult",
    "apply_to_patterns",
    "apply_to_positions",
    "calibrate",
    "calibrate_com",
]

_SWAP = np.array([[0.0, 1.0], [1.0, 0.0]])
# |det B| / |B|_F² is 1/2 for a similarity; 0.05 is an axis ratio of about 10:1.
_MIN_DET_RATIO = 0.05
# Relative RMS misfit of positions_nominal_A to an affine raster that still counts as one.
_RASTER_TOLERANCE = 1e-3
# Gaussian σ (scan steps) for the Jacobian fit and the curl check, against scan noise.
_SMOOTHING_STEPS = 1.0
# RMS curl / RMS divergence of the smoothed Aᵀc above which the CoM is no gradient field: a
# random field gives ≈ 0.8, simulated MoS2 ≈ 0.002 clean and 0.1–0.25 with 0.1 Å jitter,
# flags and skips (the shared multislice "mixture" data: 0.16).
_MAX_CURL_RATIO = 0.5
# CoM variation (in detector pixels) below which the maps are flat (vacuum, float rounding).
_MIN_COM_VARIATION_PX = 1e-4


class CalibrationError(ValueError):
    """The data cannot be calibrated; the message says why and what to do."""


@dataclass(frozen=True)
class CalibrationDiagnostics:
    """How well the data determined the affine.

    ``residual_ratio``: smallest / second-smallest singular value of the stacked equations
    (< 0.01 on clean simulated MoS2, ≈ 0.1 with scan noise); ``curl_ratio``: RMS curl over
    RMS divergence of ``Aᵀ c`` smoothed over one scan step (≈ 0.002 clean, 0.1–0.25 with
    scan noise; above 0.5 calibration refuses); ``icom_skewness``: skewness of the iCoM with the
    chosen sign (≈ 1 for MoS2; near 0 the 180° choice is unreliable); ``n_equations``: rows
    in the fit; ``decomposition_misfit``: max |compose(decomposition) − matrix| / max |matrix|,
    ~1e-16 where the parameters are exact; larger next to the fold of the parametrisation
    (rotations near ±45°, ±135°, see :mod:`.decompose`), where they are only the nearest
    member and ill-conditioned: use ``matrix`` there.
    """

    method: CalibrationMethod
    residual_ratio: float
    curl_ratio: float
    icom_skewness: float
    n_equations: int
    decomposition_misfit: float


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """The calibrated scan affine.

    ``matrix``: 2×2 float64 (read-only), ``offsets_calibrated = offsets_nominal @ matrix``,
    (y, x) in Å; ``decomposition``: its PtychoShelves parameters (exact unless
    ``diagnostics.decomposition_misfit`` says otherwise); ``transpose_detected``: the
    detector axes are swapped relative to the scan and the patterns must be transposed
    (:func:`apply_to_patterns`) before reconstructing with these positions.
    """

    matrix: np.ndarray
    decomposition: AffineParameters
    transpose_detected: bool
    diagnostics: CalibrationDiagnostics

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (for result attributes)."""
        d = self.diagnostics
        return {
            "convention": "offsets_calibrated = offsets_nominal @ matrix; rows (y, x) in Å",
            "matrix": self.matrix.tolist(),
            "decomposition": self.decomposition.as_dict(),
            "transpose_detected": bool(self.transpose_detected),
            "diagnostics": {
                "method": d.method.value,
                "residual_ratio": d.residual_ratio,
                "curl_ratio": d.curl_ratio,
                "icom_skewness": d.icom_skewness,
                "n_equations": d.n_equations,
                "decomposition_misfit": d.decomposition_misfit,
            },
        }


def _fit(com: np.ndarray, method: CalibrationMethod) -> InverseAffineFit:
    if method is CalibrationMethod.JACOBIAN:
        return fit_inverse_affine(com, smoothing_steps=_SMOOTHING_STEPS)
    elif method is CalibrationMethod.FOURIER:
        return fit_inverse_affine_fourier(com)
    else:
        raise ValueError(f"calibration.method: unknown method {method!r}")


def _integrate_gradient(grad: np.ndarray) -> np.ndarray:
    """``Ψ`` from ``∇Ψ`` (Ny, Nx, 2) on the grid, by FFT on the even mirror extension."""
    gy, gx = grad[..., 0], grad[..., 1]
    ny, nx = gy.shape
    gy_ext = np.block([[gy, gy[:, ::-1]], [-gy[::-1, :], -gy[::-1, ::-1]]])
    gx_ext = np.block([[gx, -gx[:, ::-1]], [gx[::-1, :], -gx[::-1, ::-1]]])
    ky = np.fft.fftfreq(2 * ny)[:, None]
    kx = np.fft.fftfreq(2 * nx)[None, :]
    k2 = ky**2 + kx**2
    k2[0, 0] = 1.0
    spectrum = (ky * np.fft.fft2(gy_ext) + kx * np.fft.fft2(gx_ext)) / (2j * np.pi * k2)
    spectrum[0, 0] = 0.0
    return np.fft.ifft2(spectrum).real[:ny, :nx]


def _skewness(values: np.ndarray) -> float:
    v = values.ravel() - values.mean()
    sd = math.sqrt(float(np.mean(v**2)))
    return float(np.mean(v**3)) / sd**3 if sd > 0 else 0.0


def _curl_ratio(grad: np.ndarray) -> float:
    jac, weight = com_jacobian(grad, smoothing_steps=_SMOOTHING_STEPS)
    w2 = weight**2
    curl = jac[..., 1, 0] - jac[..., 0, 1]
    div = jac[..., 0, 0] + jac[..., 1, 1]
    denominator = float(np.sum(w2 * div**2))
    return math.sqrt(float(np.sum(w2 * curl**2)) / denominator) if denominator > 0 else math.inf


def _raster_matrix(positions_A: np.ndarray, ny: int, nx: int, scan_step_A: float) -> np.ndarray:
    """``N`` with ``positions ≈ centre + u @ N``, ``u`` the centred (iy, ix) indices."""
    iy, ix = np.divmod(np.arange(ny * nx), nx)
    u = np.stack([iy - (ny - 1) / 2, ix - (nx - 1) / 2], axis=1)
    design = np.concatenate([u, np.ones((u.shape[0], 1))], axis=1)
    coef, *_ = np.linalg.lstsq(design, positions_A, rcond=None)
    misfit = math.sqrt(float(np.mean(np.sum((design @ coef - positions_A) ** 2, axis=1))))
    if misfit > _RASTER_TOLERANCE * scan_step_A:
        raise CalibrationError(
            f"positions_nominal_A: not an affine raster of scan_shape {(ny, nx)} in row-major "
            f"order (RMS misfit {misfit:.3g} Å); pass the nominal raster positions"
        )
    raster = coef[:2]
    fast = float(np.linalg.norm(raster[1]))
    if abs(fast - scan_step_A) > 1e-2 * scan_step_A:
        raise CalibrationError(
            f"scan_step_A: {scan_step_A} Å, but positions_nominal_A step {fast:.6g} Å along the "
            "fast (x) axis; make them agree"
        )
    return raster


def _check_inputs(
    positions_nominal_A: np.ndarray, scan_shape: tuple[int, int], scan_step_A: float
) -> tuple[np.ndarray, int, int]:
    try:
        ny, nx = (int(v) for v in scan_shape)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"scan_shape: expected (Ny, Nx), got {scan_shape!r}") from exc
    if ny < 5 or nx < 5:
        raise CalibrationError(f"scan_shape: {(ny, nx)}; calibration needs at least 5 × 5 points")
    positions = np.asarray(positions_nominal_A, dtype=np.float64)
    if positions.shape != (ny * nx, 2) or not np.all(np.isfinite(positions)):
        raise CalibrationError(
            f"positions_nominal_A: expected finite (N, 2) with N = {ny * nx}, "
            f"got shape {positions.shape}"
        )
    if not (math.isfinite(scan_step_A) and scan_step_A > 0):
        raise CalibrationError(f"scan_step_A: must be a positive length in Å, got {scan_step_A}")
    return positions, ny, nx


def calibrate_com(
    com: np.ndarray,
    positions_nominal_A: np.ndarray,
    scan_step_A: float,
    method: CalibrationMethod,
) -> CalibrationResult:
    """:func:`calibrate` from CoM maps ``(Ny, Nx, 2)`` (1/Å, detector axes) instead of patterns."""
    c = np.asarray(com, dtype=np.float64)
    if c.ndim != 3 or c.shape[2] != 2:
        raise CalibrationError(f"com: expected (Ny, Nx, 2), got shape {c.shape}")
    positions, ny, nx = _check_inputs(positions_nominal_A, c.shape[:2], scan_step_A)
    raster = _raster_matrix(positions, ny, nx, scan_step_A)
    try:
        fit = _fit(c, method)
    except ValueError as exc:
        raise CalibrationError(str(exc)) from exc
    s = fit.singular_values
    inverse = fit.inverse
    det_ratio = float(np.linalg.det(inverse))  # |B|_F = 1
    if not s[2] > 1e-9 * s[0] or abs(det_ratio) < _MIN_DET_RATIO:
        raise CalibrationError(
            "calibration: the CoM maps do not determine the scan affine (no atomic contrast, "
            f"or too few directions: singular values {s.tolist()}); disable calibration"
        )
    transposed = det_ratio < 0
    a_idx = np.linalg.inv(inverse)
    if transposed:
        a_idx = _SWAP @ a_idx
        c = c[..., ::-1]
    a_idx *= scan_step_A / np.linalg.norm(a_idx[:, 1])
    grad = c @ a_idx
    curl_ratio = _curl_ratio(grad)
    if not curl_ratio <= _MAX_CURL_RATIO:
        raise CalibrationError(
            f"calibration: the CoM maps are no gradient field under the best affine (curl "
            f"ratio {curl_ratio:.2f} > {_MAX_CURL_RATIO}): no atomic contrast, too much noise, "
            "or not a thin in-focus specimen; disable calibration"
        )
    skew = _skewness(_integrate_gradient(grad))
    if skew < 0:
        a_idx, skew = -a_idx, -skew
    matrix = np.linalg.solve(raster, a_idx.T)
    try:
        decomposition = fit_affine_parameters(matrix)
    except ValueError as exc:
        raise CalibrationError(f"calibration: fitted matrix {matrix.tolist()}: {exc}") from exc
    matrix.setflags(write=False)
    misfit = float(np.abs(compose_affine(decomposition) - matrix).max() / np.abs(matrix).max())
    diagnostics = CalibrationDiagnostics(
        method=method,
        residual_ratio=fit.residual_ratio,
        curl_ratio=curl_ratio,
        icom_skewness=skew,
        n_equations=fit.n_equations,
        decomposition_misfit=misfit,
    )
    return CalibrationResult(matrix, decomposition, bool(transposed), diagnostics)


def calibrate(
    patterns: np.ndarray,
    scan_shape: tuple[int, int],
    positions_nominal_A: np.ndarray,
    scan_step_A: float,
    pixel_invA: float,
    config: CalibrationConfig,
) -> CalibrationResult:
    """The global scan affine from the patterns' centre of mass (module docstring).

    ``patterns``: ``(N, K, K)`` or ``(Ny, Nx, K, K)`` intensities, zero frequency at pixel
    ``(0, 0)`` (the loaded layout), scan order row-major; ``scan_shape``: ``(Ny, Nx)``;
    ``positions_nominal_A``: ``(N, 2)`` the nominal raster, (y, x) Å; ``scan_step_A``: the
    fast-axis step, taken as right; ``pixel_invA``: detector pixel in 1/Å; ``config``: the
    method (``config.enabled`` is the caller's switch; this always calibrates). Raises
    :class:`CalibrationError` when the data cannot determine the affine.
    """
    positions, ny, nx = _check_inputs(positions_nominal_A, scan_shape, scan_step_A)
    try:
        com = com_maps(patterns, (ny, nx), pixel_invA)
    except ValueError as exc:
        raise CalibrationError(str(exc)) from exc
    variation_px = float(np.sqrt(np.mean((com - com.mean(axis=(0, 1))) ** 2))) / pixel_invA
    if variation_px < _MIN_COM_VARIATION_PX:
        raise CalibrationError(
            f"patterns: the centre of mass does not vary over the scan (RMS {variation_px:.1e} "
            "detector pixels): vacuum or no specimen contrast; disable calibration"
        )
    return calibrate_com(com, positions, scan_step_A, config.method)


def apply_to_positions(
    positions_nominal_A: np.ndarray, centre_A: np.ndarray, result: CalibrationResult
) -> np.ndarray:
    """Calibrated positions ``centre + (nominal − centre) @ matrix``, (N, 2) float64 Å."""
    positions = np.asarray(positions_nominal_A, dtype=np.float64)
    centre = np.asarray(centre_A, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"positions_nominal_A: expected (N, 2), got shape {positions.shape}")
    if centre.shape != (2,):
        raise ValueError(f"centre_A: expected (y, x), got shape {centre.shape}")
    return centre + (positions - centre) @ result.matrix


def apply_to_patterns(patterns: np.ndarray, result: CalibrationResult) -> np.ndarray:
    """The patterns with their detector axes swapped if ``result.transpose_detected``.

    Returns a new C-contiguous array when transposing, the input itself otherwise. Works for
    either layout (zero frequency at ``(0, 0)`` or at ``(K//2, K//2)``, square detector).
    """
    if not result.transpose_detected:
        return patterns
    data = np.asarray(patterns)
    if data.ndim < 2 or data.shape[-1] != data.shape[-2]:
        raise ValueError(
            f"patterns: transposing the detector needs square patterns, got shape {data.shape}"
        )
    return np.ascontiguousarray(np.swapaxes(data, -1, -2))
