"""The probe's quadratic phase (defocus and two-fold astigmatism) kept through a probe update.

A change of the probe's defocus and a uniform scaling of the scan (with the object) give
nearly the same patterns once the probe is defocused beyond its depth of field, and a change
of its two-fold astigmatism likewise mimics an anisotropic stretch or a shear: the quadratic
phase ``c_yy k_y² + c_xx k_x² + c_yx k_y k_x`` of the probe's spectrum and the affine part of
the scan are one degenerate set. Where the affine constraint moves the scan, removing what a
probe update changed of that phase leaves the scan's affine part to the data alone, while the
rest of the probe (its amplitude, the higher aberrations, partial coherence) is still refined.
"""

from __future__ import annotations

import numpy as np

from icgd_core.fft import fft2, fftfreq_grid, fftshift, ifft2, ifftshift

__all__ = ["keep_quadratic_phase"]

_MAX_RESIDUAL_RAD = 0.5
"""Weighted RMS phase change (rad) that the fit may leave unexplained: beyond it the change is
not a small smooth one (or is wrapped), and removing a fitted quadratic could add one."""

_WEIGHT_FLOOR = 1e-3
"""Spectral power, as a fraction of its peak, below which a frequency does not enter the fit
(outside the aperture the phase is noise)."""


def keep_quadratic_phase(
    previous: np.ndarray, updated: np.ndarray, pixel_size_A: float
) -> np.ndarray:
    """``updated`` (K, K) with the change of its spectrum's quadratic phase since ``previous``
    removed; both centred at ``(K//2, K//2)`` (:func:`icgd_core.physics.make_probe`), on an
    object pixel of ``pixel_size_A`` Å.

    The phase difference of the two spectra is fitted, weighted by their joint power, with a
    constant, a tilt (a shift of the probe, left as it is) and the three quadratic terms, and
    the quadratic part is taken off the updated spectrum. Same dtype as ``updated``; the total
    intensity is unchanged (a phase factor on the spectrum). The change must be small (one
    pass's update: the phase difference is read modulo 2π); where the fit leaves more than
    :data:`_MAX_RESIDUAL_RAD` of it unexplained, ``updated`` is returned as it is.
    """
    before = np.asarray(previous)
    after = np.asarray(updated)
    if before.shape != after.shape or before.ndim != 2 or before.shape[0] != before.shape[1]:
        raise ValueError(f"need two (K, K) probes of one shape, got {before.shape}, {after.shape}")
    spectrum_before = fft2(ifftshift(before.astype(np.complex128)))
    spectrum_after = fft2(ifftshift(after.astype(np.complex128)))
    weight = np.abs(spectrum_before) * np.abs(spectrum_after)
    used = weight > _WEIGHT_FLOOR * float(weight.max())
    if np.count_nonzero(used) < 6:
        return after.copy()
    ky, kx = np.broadcast_arrays(*fftfreq_grid(before.shape, float(pixel_size_A)))
    change = np.angle(spectrum_after * np.conj(spectrum_before))
    quadratic = np.stack([ky**2, kx**2, ky * kx])
    design = np.column_stack([np.ones(np.count_nonzero(used)), ky[used], kx[used],
                              *(q[used] for q in quadratic)])
    root = np.sqrt(weight[used])
    coefficients, *_ = np.linalg.lstsq(design * root[:, None], change[used] * root, rcond=None)
    residual = change[used] - design @ coefficients
    if np.sqrt(np.sum(weight[used] * residual**2) / np.sum(weight[used])) > _MAX_RESIDUAL_RAD:
        return after.copy()
    phase = np.tensordot(coefficients[3:], quadratic, axes=1)
    kept = fftshift(ifft2(spectrum_after * np.exp(-1j * phase)))
    return kept.astype(after.dtype)
