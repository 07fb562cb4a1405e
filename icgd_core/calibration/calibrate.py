"""Stage 0: the global scan affine from the diffraction centre of mass (DESIGN.md §4.5).

:func:`calibrate` measures the CoM maps, fits ``B = A⁻¹`` up to a real factor (Jacobian or
Fourier variant, see :mod:`.jacobian` and :mod:`.fourier`), fixes what the CoM cannot see
directly, and then decides whether the result is good enough to use:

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
- **Sign (180°).** ``A`` and ``−A`` fit the CoM equally at any focus. The rule that holds at
  any defocus is a short ePIE fit of both signs with the configured probe (it is not its own
  conjugate reflection unless in focus), and in focus the positivity of the reconstructed
  phase; see :mod:`.sign` for the derivation. Without the experiment (``experiment=None``,
  or :func:`calibrate_com`) only the old rule is left, positive iCoM skewness, which assumes
  in-focus data and declines when the skewness is not clear.
- **Decision.** The estimate is applied only if every check passes, else the nominal raster
  is kept and ``reason`` says why (``applied``/``reason`` on the result): the CoM stands
  above its shot noise (counted data, :func:`.com.com_shot_noise`); the fit's smallest
  singular value is clear of the next (``residual_ratio``); the sign is determined; the
  bootstrap uncertainty (:mod:`.uncertainty`), times a coverage factor, is within the
  tolerance a calibrated raster must meet; and the correction is significant against that
  uncertainty. A calibration that can make positions worse is worse than none: an affine
  that is left alone here is still found by the iterative affine constraint of stage 2.

Data that cannot be fitted at all (vacuum, no gradient field, a degenerate fit) raise
:class:`CalibrationUndetermined`, a :class:`CalibrationError` the workflow records as a
declined calibration; inconsistent inputs raise a plain :class:`CalibrationError`.

``matrix`` is in the row-vector convention of PtyRAD / PtychoShelves (see :mod:`.decompose`):
``offsets_calibrated = offsets_nominal @ matrix`` for ``(y, x)`` offsets in Å from a common
centre; positions are in the detector's frame, the frame the reconstruction uses. It holds
the estimate even when it is not applied; :attr:`CalibrationResult.applied_matrix` is what
:func:`apply_to_positions` uses (the identity when declined).
"""

from __future__ import annotations

import math

import numpy as np

from icgd_core.calibration.com import com_maps, com_shot_noise
from icgd_core.calibration.decompose import (
    compose_affine,
    fit_affine_parameters,
)
from icgd_core.calibration.fourier import fit_inverse_affine_fourier
from icgd_core.calibration.jacobian import (
    InverseAffineFit,
    com_jacobian,
    jacobian_rows,
    robust_null_vector,
)
from icgd_core.calibration.result import (
    CalibrationDiagnostics,
    CalibrationError,
    CalibrationResult,
    CalibrationUndetermined,
)
from icgd_core.calibration.sign import SignEvidence, epie_sign_trial, resolve_sign, skewness
from icgd_core.calibration.uncertainty import AffineUncertainty, affine_spread, bootstrap_inverse
from icgd_core.config import CalibrationConfig, CalibrationMethod, ExperimentConfig
from icgd_core.fft import fft2, fftfreq, ifft2

__all__ = [
    "CalibrationDiagnostics",
    "CalibrationError",
    "CalibrationResult",
    "CalibrationUndetermined",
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
# CoM signal (RMS variation, shot noise removed) over its RMS shot noise below which the maps
# are mostly noise; the Jacobian, a derivative of them, is noisier still.
_MIN_COM_SNR = 3.0
# Smallest over second-smallest singular value above which B is only loosely pinned down
# (clean simulated MoS2 < 0.01; jitter, flags, skips or 1e4–1e6 e/Å²: 0.03–0.1).
_MAX_RESIDUAL_RATIO = 0.3
# Bootstrap: replicates (the spread's own relative precision is ≈ 1/√(2·100) = 7 %) and tile
# side in scan steps (twice the ~2-step correlation length of the smoothed derivatives).
_BOOTSTRAP_REPLICATES = 100
_BOOTSTRAP_TILE_STEPS = 4
# Replicates allowed to give no affine (a mirror or a singular fit) before the fit counts as
# undetermined.
_MAX_FAILED_FRACTION = 0.05
# The tolerance a calibrated raster must meet to be applied (issue #11: rotation 0.3°,
# stretch and shear 0.5 %), and the factor on the bootstrap spread that must fit inside it
# (true error / spread: RMS ≈ 1, at most 2.5 on simulated scans, see .uncertainty).
_TOLERANCE_ROTATION_DEG = 0.3
_TOLERANCE_LINEAR = 0.005
_COVERAGE = 3.0
# The correction (RMS displacement of the scan points, Å) must exceed its own bootstrap
# uncertainty this many times to be applied.
_MIN_SIGNIFICANCE = 3.0
# Seed of the generator used when the caller gives none (bootstrap, trial batch order).
_DEFAULT_SEED = 20230711


def _fit(
    com: np.ndarray, jacobian_fit: InverseAffineFit, method: CalibrationMethod
) -> InverseAffineFit:
    """The fit of ``method``; the Jacobian one is always made (the bootstrap resamples it)."""
    if method is CalibrationMethod.JACOBIAN:
        return jacobian_fit
    elif method is CalibrationMethod.FOURIER:
        return fit_inverse_affine_fourier(com)
    else:
        raise CalibrationError(f"calibration.method: unknown method {method!r}")


def _integrate_gradient(grad: np.ndarray) -> np.ndarray:
    """``Ψ`` from ``∇Ψ`` (Ny, Nx, 2) on the grid, by FFT on the even mirror extension."""
    gy, gx = grad[..., 0], grad[..., 1]
    ny, nx = gy.shape
    gy_ext = np.block([[gy, gy[:, ::-1]], [-gy[::-1, :], -gy[::-1, ::-1]]])
    gx_ext = np.block([[gx, -gx[:, ::-1]], [gx[::-1, :], -gx[::-1, ::-1]]])
    ky = fftfreq(2 * ny)[:, None]
    kx = fftfreq(2 * nx)[None, :]
    k2 = ky**2 + kx**2
    k2[0, 0] = 1.0
    spectrum = (ky * fft2(gy_ext) + kx * fft2(gx_ext)) / (2j * np.pi * k2)
    spectrum[0, 0] = 0.0
    return ifft2(spectrum).real[:ny, :nx]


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
    raster: np.ndarray = coef[:2]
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


def _signal_to_noise(com: np.ndarray, shot_noise_invA: float | None) -> float | None:
    """RMS CoM variation per component, shot noise removed, over the shot noise."""
    if shot_noise_invA is None:
        return None
    variance = float(np.mean((com - com.mean(axis=(0, 1))) ** 2))
    signal2 = max(variance - shot_noise_invA**2, 0.0)
    return math.sqrt(signal2) / shot_noise_invA if shot_noise_invA > 0 else math.inf


def _index_affine(inverse: np.ndarray, transposed: bool, scan_step_A: float) -> np.ndarray:
    """``A`` (Å per step, detector frame, candidate sign) from a fitted ``B``."""
    a_idx = np.linalg.inv(inverse)
    if transposed:
        a_idx = _SWAP @ a_idx
    scaled: np.ndarray = a_idx * (scan_step_A / np.linalg.norm(a_idx[:, 1]))
    return scaled


def _decide(
    sign: SignEvidence,
    uncertainty: AffineUncertainty,
    diagnostics: CalibrationDiagnostics,
) -> tuple[bool, str]:
    """Apply or not, and why (every failed check, in the order of the module docstring)."""
    failed = []
    snr = diagnostics.com_snr
    if snr is not None and snr < _MIN_COM_SNR:
        failed.append(
            f"the CoM signal is {snr:.1f}× its shot noise ({diagnostics.shot_noise_invA:.2g} "
            f"1/Å), below {_MIN_COM_SNR:g}: too little contrast for the dose"
        )
    if not diagnostics.residual_ratio <= _MAX_RESIDUAL_RATIO:
        failed.append(
            f"the fit's residual ratio {diagnostics.residual_ratio:.2f} exceeds "
            f"{_MAX_RESIDUAL_RATIO:g}: the CoM does not pin the affine down"
        )
    if sign.sign == 0:
        failed.append(sign.reason)
    u = uncertainty
    if u.failed_fraction > _MAX_FAILED_FRACTION:
        failed.append(f"{100 * u.failed_fraction:.0f} % of the bootstrap resamples give no affine")
    if _COVERAGE * u.rotation_deg > _TOLERANCE_ROTATION_DEG or _COVERAGE * u.linear > (
        _TOLERANCE_LINEAR
    ):
        failed.append(
            f"the uncertainty (rotation ±{u.rotation_deg:.2g}°, stretch ±"
            f"{100 * max(u.stretch_y, u.stretch_x):.2g} %, shear ±{100 * u.shear:.2g} %; "
            f"×{_COVERAGE:g}) exceeds the tolerance ({_TOLERANCE_ROTATION_DEG:g}°, "
            f"{100 * _TOLERANCE_LINEAR:g} %)"
        )
    correction = diagnostics.correction_rms_A
    if not correction >= _MIN_SIGNIFICANCE * u.position_rms_A:
        failed.append(
            f"the correction ({correction:.3g} Å RMS) is not significant against its "
            f"uncertainty ({u.position_rms_A:.2g} Å RMS; need ×{_MIN_SIGNIFICANCE:g})"
        )
    if failed:
        return False, "declined, nominal raster kept: " + "; ".join(failed)
    return True, (
        f"applied: correction {correction:.3g} Å RMS, {correction / u.position_rms_A:.0f}× its "
        f"uncertainty; rotation ±{u.rotation_deg:.2g}°, stretch ±"
        f"{100 * max(u.stretch_y, u.stretch_x):.2g} %, shear ±{100 * u.shear:.2g} %; sign by "
        f"{sign.rule}"
    )


def _calibrate(
    com: np.ndarray,
    positions: np.ndarray,
    scan_step_A: float,
    method: CalibrationMethod,
    rng: np.random.Generator,
    *,
    patterns: np.ndarray | None = None,
    pixel_invA: float | None = None,
    experiment: ExperimentConfig | None = None,
    shot_noise_invA: float | None = None,
) -> CalibrationResult:
    """The shared body of :func:`calibrate` and :func:`calibrate_com`."""
    ny, nx = com.shape[:2]
    raster = _raster_matrix(positions, ny, nx, scan_step_A)
    try:
        rows = jacobian_rows(com, smoothing_steps=_SMOOTHING_STEPS)
        jacobian_fit = robust_null_vector(rows.reshape(-1, 4))
        fit = _fit(com, jacobian_fit, method)
    except CalibrationError:
        raise
    except ValueError as exc:
        raise CalibrationUndetermined(str(exc)) from exc
    s = fit.singular_values
    det_ratio = float(np.linalg.det(fit.inverse))  # |B|_F = 1
    if not s[2] > 1e-9 * s[0] or abs(det_ratio) < _MIN_DET_RATIO:
        raise CalibrationUndetermined(
            "calibration: the CoM maps do not determine the scan affine (no atomic contrast, "
            f"or too few directions: singular values {s.tolist()}); disable calibration"
        )
    transposed = det_ratio < 0
    c = com[..., ::-1] if transposed else com
    a_idx = _index_affine(fit.inverse, transposed, scan_step_A)
    grad = c @ a_idx
    curl_ratio = _curl_ratio(grad)
    if not curl_ratio <= _MAX_CURL_RATIO:
        raise CalibrationUndetermined(
            f"calibration: the CoM maps are no gradient field under the best affine (curl "
            f"ratio {curl_ratio:.2f} > {_MAX_CURL_RATIO}): no atomic contrast, too much noise, "
            "or not a thin specimen; disable calibration"
        )
    icom_skew = skewness(_integrate_gradient(grad))
    candidate = np.linalg.solve(raster, a_idx.T)
    trial = None
    if experiment is not None and patterns is not None and pixel_invA is not None:
        trial_patterns = np.swapaxes(patterns, -1, -2) if transposed else patterns
        trial = epie_sign_trial(
            trial_patterns, (ny, nx), positions, candidate, pixel_invA, experiment, rng
        )
    sign = resolve_sign(icom_skew, trial)
    factor = -1.0 if sign.sign < 0 else 1.0
    matrix = factor * candidate
    try:
        decomposition = fit_affine_parameters(matrix)
    except ValueError as exc:
        raise CalibrationUndetermined(
            f"calibration: fitted matrix {matrix.tolist()}: {exc}"
        ) from exc
    misfit = float(np.abs(compose_affine(decomposition) - matrix).max() / np.abs(matrix).max())

    def to_matrix(inverse: np.ndarray) -> np.ndarray | None:
        if (float(np.linalg.det(inverse)) < 0) != transposed:
            return None  # the resample flips the handedness: no affine of this scan
        a = _index_affine(inverse, transposed, scan_step_A)
        return np.linalg.solve(raster, factor * a.T)

    replicates, n_tiles = bootstrap_inverse(
        rows,
        fit.inverse,  # the sign the replicates take (the Fourier fit's may be the opposite)
        rng,
        replicates=_BOOTSTRAP_REPLICATES,
        tile_steps=_BOOTSTRAP_TILE_STEPS,
    )
    offsets = positions - positions.mean(axis=0)
    # For the Fourier method the spread of the Jacobian replicates about the Fourier estimate
    # holds both the Jacobian's scatter and the two methods' disagreement.
    uncertainty = affine_spread(
        matrix,
        replicates,
        to_matrix,
        offsets,
        n_tiles=n_tiles,
        n_requested=_BOOTSTRAP_REPLICATES,
    )
    diagnostics = CalibrationDiagnostics(
        method=method,
        residual_ratio=fit.residual_ratio,
        curl_ratio=curl_ratio,
        icom_skewness=factor * icom_skew,
        n_equations=fit.n_equations,
        decomposition_misfit=misfit,
        shot_noise_invA=shot_noise_invA,
        com_snr=_signal_to_noise(com, shot_noise_invA),
        correction_rms_A=float(np.sqrt(np.mean(np.sum((offsets @ (matrix - np.eye(2))) ** 2, 1)))),
    )
    applied, reason = _decide(sign, uncertainty, diagnostics)
    if applied and transposed:
        reason += (
            "; the detector axes are swapped relative to the scan: the patterns are transposed "
            "for this run (set data.detector_transform = 'transpose' to read them so)"
        )
    matrix.setflags(write=False)
    return CalibrationResult(
        matrix,
        decomposition,
        bool(transposed),
        diagnostics,
        applied=applied,
        reason=reason,
        uncertainty=uncertainty,
        sign=sign,
    )


def calibrate_com(
    com: np.ndarray,
    positions_nominal_A: np.ndarray,
    scan_step_A: float,
    method: CalibrationMethod,
    *,
    rng: np.random.Generator | None = None,
) -> CalibrationResult:
    """:func:`calibrate` from CoM maps ``(Ny, Nx, 2)`` (1/Å, detector axes) instead of patterns.

    Without patterns there is neither an ePIE sign trial nor a shot-noise estimate: the sign
    comes from the iCoM skewness, which assumes in-focus data (module docstring).
    """
    c = np.asarray(com, dtype=np.float64)
    if c.ndim != 3 or c.shape[2] != 2:
        raise CalibrationError(f"com: expected (Ny, Nx, 2), got shape {c.shape}")
    positions, _, _ = _check_inputs(positions_nominal_A, c.shape[:2], scan_step_A)
    rng = np.random.default_rng(_DEFAULT_SEED) if rng is None else rng
    return _calibrate(c, positions, scan_step_A, method, rng)


def calibrate(
    patterns: np.ndarray,
    scan_shape: tuple[int, int],
    positions_nominal_A: np.ndarray,
    scan_step_A: float,
    pixel_invA: float,
    config: CalibrationConfig,
    *,
    experiment: ExperimentConfig | None = None,
    rng: np.random.Generator | None = None,
) -> CalibrationResult:
    """The global scan affine from the patterns' centre of mass, and whether to apply it.

    ``patterns``: ``(N, K, K)`` or ``(Ny, Nx, K, K)`` intensities, zero frequency at pixel
    ``(0, 0)`` (the loaded layout), scan order row-major; ``scan_shape``: ``(Ny, Nx)``;
    ``positions_nominal_A``: ``(N, 2)`` the nominal raster, (y, x) Å; ``scan_step_A``: the
    fast-axis step, taken as right; ``pixel_invA``: detector pixel in 1/Å; ``config``: the
    method (``config.enabled`` is the caller's switch; this always calibrates);
    ``experiment``: energy, aperture and aberrations of the probe, for the sign trial that
    holds at any defocus (none: the data are taken as in focus); ``rng``: bootstrap and
    trial order (none: a fixed seed). Raises :class:`CalibrationError` for inconsistent
    inputs and :class:`CalibrationUndetermined` when the data cannot determine the affine;
    otherwise the result says in ``applied`` / ``reason`` whether to use it.
    """
    positions, ny, nx = _check_inputs(positions_nominal_A, scan_shape, scan_step_A)
    try:
        com = com_maps(patterns, (ny, nx), pixel_invA)
    except ValueError as exc:
        raise CalibrationError(str(exc)) from exc
    variation_px = float(np.sqrt(np.mean((com - com.mean(axis=(0, 1))) ** 2))) / pixel_invA
    if variation_px < _MIN_COM_VARIATION_PX:
        raise CalibrationUndetermined(
            f"patterns: the centre of mass does not vary over the scan (RMS {variation_px:.1e} "
            "detector pixels): vacuum or no specimen contrast; disable calibration"
        )
    noise = com_shot_noise(patterns, (ny, nx), pixel_invA)
    rng = np.random.default_rng(_DEFAULT_SEED) if rng is None else rng
    return _calibrate(
        com,
        positions,
        scan_step_A,
        config.method,
        rng,
        patterns=patterns,
        pixel_invA=pixel_invA,
        experiment=experiment,
        shot_noise_invA=noise,
    )


def apply_to_positions(
    positions_nominal_A: np.ndarray, centre_A: np.ndarray, result: CalibrationResult
) -> np.ndarray:
    """Calibrated positions ``centre + (nominal − centre) @ result.applied_matrix``, (N, 2) Å.

    A declined result gives the nominal positions back (as a new array).
    """
    positions = np.asarray(positions_nominal_A, dtype=np.float64)
    centre = np.asarray(centre_A, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"positions_nominal_A: expected (N, 2), got shape {positions.shape}")
    if centre.shape != (2,):
        raise ValueError(f"centre_A: expected (y, x), got shape {centre.shape}")
    calibrated: np.ndarray = centre + (positions - centre) @ result.applied_matrix
    return calibrated


def apply_to_patterns(patterns: np.ndarray, result: CalibrationResult) -> np.ndarray:
    """The patterns with their detector axes swapped if the result is applied and transposed.

    Returns a new C-contiguous array when transposing, the input itself otherwise (a declined
    result leaves the patterns as they are). Works for either layout (zero frequency at
    ``(0, 0)`` or at ``(K//2, K//2)``, square detector).
    """
    if not (result.transpose_detected and result.applied):
        return patterns
    data = np.asarray(patterns)
    if data.ndim < 2 or data.shape[-1] != data.shape[-2]:
        raise ValueError(
            f"patterns: transposing the detector needs square patterns, got shape {data.shape}"
        )
    return np.ascontiguousarray(np.swapaxes(data, -1, -2))
