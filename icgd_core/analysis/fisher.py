"""Poisson Fisher information of the scan positions and their Cramér–Rao bounds (issue #11).

Forward model: the engine's (:mod:`icgd_core.conventions`, :mod:`icgd_core.engine.epie`). The
window of position ``r`` (Å) starts at object pixel ``floor(c) − Kw//2`` with ``c = (r − origin)
/ pixel``; the probe ``P`` (``Kw × Kw``) is moved by the remainder ``f = c − floor(c)`` with the
Fourier ramp ``exp(−2πi f·k)`` (``k`` in cycles per pixel), ``P_f = F⁻¹[F[P] · ramp]``;
``Ψ = F[P_f · O_i]`` (orthonormal FFT) and the expected counts on the detector are

    λ_k(r) = dose_scale · |Ψ_k|²,    k over the detector's K × K frequencies,

the central ``K × K`` frequencies of the ``Kw``-pixel window when the model grid is finer than
the detector (``engine.upsample = Kw / K``), all of them when ``Kw = K``. Arrays of counts are
in numpy's FFT layout (zero frequency at ``[0, 0]``), as the engine's patterns.

The derivative is exact for this band-limited periodic model: ``∂P_f/∂f_a = F⁻¹[F[P] · ramp ·
(−2πi k_a)]``, so ``∂Ψ/∂r_a = F[(∂P_f/∂f_a) · O_i] / pixel`` and ``∂λ/∂r = 2 dose_scale
Re(conj(Ψ) ∂Ψ/∂r)``. The Fisher information of position ``i`` for Poisson counts is the 2×2

    F_i = Σ_k (∂λ_k/∂r)(∂λ_k/∂r)ᵀ / λ_k = 4 dose_scale Σ_k g_k g_kᵀ,  g = Re(conj(Ψ) ∂Ψ)/|Ψ|,

(1/Å²; pixels with ``Ψ_k = 0`` exactly carry none), its Cramér–Rao bound ``diag(F_i⁻¹)`` (Å²).
For the global affine of the scan, ``r_i = s_i M + t`` (row vectors, ``s_i`` the nominal offsets
from the scan centre; the calibration's convention), the Fisher matrix of ``θ = (M11, M12, M21,
M22, t_y, t_x)`` is ``Σ_i J_iᵀ F_i J_i`` with ``J_i = ∂r_i/∂θ``.

Assumptions: object and probe known exactly (the bound of a joint reconstruction is larger),
positions independent, Poisson counts with no background, read noise or detector blur, and the
model's single-slice, periodic-window physics.
"""

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numpy.lib.stride_tricks import sliding_window_view

from icgd_core.fft import fft2, fftfreq, ifft2

__all__ = [
    "AffineBound",
    "ScanBound",
    "affine_bound",
    "affine_fisher",
    "counts_and_derivatives",
    "dose_scale",
    "expected_counts",
    "position_crb",
    "position_fisher",
    "rms_position_bound_A",
    "scan_bound",
]

_CHUNK_ELEMENTS = 1 << 17
"""Window pixels (positions × Kw²) handled at once: about 16 MiB of complex128 per array."""

_F64 = npt.NDArray[np.float64]
_C128 = npt.NDArray[np.complex128]
_Chunk = tuple[slice, _C128, _C128 | None]
"""Positions of a chunk, ``Ψ`` ``(m, K, K)`` and ``∂Ψ/∂f`` ``(m, 2, K, K)`` (or none)."""


def dose_scale(probe: np.ndarray, electrons_per_position: float) -> float:
    """Counts per unit ``|Ψ|²`` when ``electrons_per_position`` electrons pass the probe.

    ``electrons_per_position / Σ|P|²`` (the orthonormal FFT keeps ``Σ|Ψ|² = Σ|P|²`` for a
    unit-modulus object).
    """
    total = float(np.sum(np.abs(np.asarray(probe, dtype=np.complex128)) ** 2))
    if not (total > 0 and math.isfinite(total)):
        raise ValueError(f"probe: need a finite, non-zero probe, got Σ|P|² = {total}")
    if not (electrons_per_position > 0 and math.isfinite(electrons_per_position)):
        raise ValueError(
            f"electrons_per_position: need a positive dose, got {electrons_per_position}"
        )
    return float(electrons_per_position) / total


def _detector_index(window_px: int, detector_px: int | None) -> npt.NDArray[np.intp] | None:
    """Indices of the detector's frequencies in the window's FFT order (none: all of them)."""
    if detector_px is None or detector_px == window_px:
        return None
    if not (isinstance(detector_px, int | np.integer) and 1 <= detector_px < window_px):
        raise ValueError(
            f"detector_px: need a whole number of pixels ≤ the {window_px}-px probe window, "
            f"got {detector_px!r}"
        )
    index: npt.NDArray[np.intp] = np.mod(
        np.round(fftfreq(detector_px) * detector_px).astype(np.intp), window_px)
    return index


def _checked(
    object_: npt.ArrayLike,
    probe: npt.ArrayLike,
    positions_A: npt.ArrayLike,
    object_origin_A: npt.ArrayLike,
    pixel_size_A: float,
) -> tuple[np.ndarray, np.ndarray, _F64, npt.NDArray[np.int64], _F64, float]:
    obj = np.asarray(object_)
    p = np.asarray(probe)
    if obj.ndim != 2:
        raise ValueError(f"object_: need a 2D array, got shape {obj.shape}")
    if p.ndim != 2 or p.shape[0] != p.shape[1]:
        raise ValueError(f"probe: need a square (Kw, Kw) array, got shape {p.shape}")
    positions = np.asarray(positions_A, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2 or not np.all(np.isfinite(positions)):
        raise ValueError(
            f"positions_A: need a finite (N, 2) array of (y, x) in Å, got shape {positions.shape}"
        )
    origin = np.asarray(object_origin_A, dtype=np.float64).reshape(2)
    pixel = float(pixel_size_A)
    if not (pixel > 0 and math.isfinite(pixel)):
        raise ValueError(f"pixel_size_A: need a positive length in Å, got {pixel_size_A}")
    k = p.shape[0]
    c = (positions - origin) / pixel
    whole = np.floor(c)
    starts = whole.astype(np.int64) - k // 2
    bad = np.any(starts < 0, axis=1) | np.any(starts + k > np.asarray(obj.shape), axis=1)
    if np.any(bad):
        n = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"positions_A[{n}]: its {k}-px window (start pixel {tuple(starts[n].tolist())}) "
            f"leaves the {obj.shape} object ({int(bad.sum())} positions do); pad the object"
        )
    return obj, p, positions, starts, c - whole, pixel


def _chunks(n: int, window_px: int) -> Iterator[slice]:
    step = max(1, _CHUNK_ELEMENTS // (window_px * window_px))
    for first in range(0, n, step):
        yield slice(first, min(n, first + step))


def _waves(
    obj: _C128,
    probe_hat: _C128,
    starts: npt.NDArray[np.int64],
    fractions: _F64,
    *,
    derivatives: bool,
) -> tuple[_C128, _C128 | None]:
    """``Ψ`` (n, Kw, Kw) and, when asked, ``∂Ψ/∂f`` (n, 2, Kw, Kw) per pixel of shift."""
    k = probe_hat.shape[0]
    freq = fftfreq(k)
    ramp_y = np.exp(-2j * np.pi * fractions[:, 0, None] * freq[None, :])[:, :, None]
    ramp_x = np.exp(-2j * np.pi * fractions[:, 1, None] * freq[None, :])[:, None, :]
    shifted = probe_hat[None] * ramp_y * ramp_x  # F[P_f]
    if derivatives:
        stack = np.stack(
            [shifted, shifted * (-2j * np.pi * freq[:, None]),
             shifted * (-2j * np.pi * freq[None, :])], axis=1)
    else:
        stack = shifted[:, None]
    patches = sliding_window_view(obj, (k, k))[starts[:, 0], starts[:, 1]]
    exit_waves = ifft2(stack) * patches[:, None]
    waves: _C128 = fft2(exit_waves)
    return waves[:, 0], (waves[:, 1:] if derivatives else None)


def _restrict(a: _C128, index: npt.NDArray[np.intp] | None) -> _C128:
    return a if index is None else a[..., index[:, None], index[None, :]]


def expected_counts(
    object_: np.ndarray,
    probe: np.ndarray,
    positions_A: np.ndarray,
    object_origin_A: np.ndarray,
    pixel_size_A: float,
    *,
    dose_scale: float = 1.0,
    detector_px: int | None = None,
) -> np.ndarray:
    """Expected counts ``λ`` float64 ``(N, K, K)`` (FFT layout) at each position (module model).

    ``object_``: complex ``(H, W)``, pixel ``(iy, ix)`` at ``object_origin_A + (iy, ix) *
    pixel_size_A`` (Å); ``probe``: complex ``(Kw, Kw)`` centred at ``Kw//2``; ``detector_px``:
    ``K`` (default ``Kw``), the central frequencies that the detector records.
    """
    counts, _ = _evaluate(object_, probe, positions_A, object_origin_A, pixel_size_A,
                          dose_scale=dose_scale, detector_px=detector_px, derivatives=False)
    return counts


def counts_and_derivatives(
    object_: np.ndarray,
    probe: np.ndarray,
    positions_A: np.ndarray,
    object_origin_A: np.ndarray,
    pixel_size_A: float,
    *,
    dose_scale: float = 1.0,
    detector_px: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``λ`` ``(N, K, K)`` and ``∂λ/∂r`` ``(N, 2, K, K)`` (counts per Å, axis 1 = (y, x)).

    Arguments as :func:`expected_counts`; the derivative is exact for the band-limited model.
    """
    counts, slopes = _evaluate(object_, probe, positions_A, object_origin_A, pixel_size_A,
                               dose_scale=dose_scale, detector_px=detector_px, derivatives=True)
    assert slopes is not None  # computed: derivatives=True
    return counts, slopes


def _evaluate(
    object_: npt.ArrayLike,
    probe: npt.ArrayLike,
    positions_A: npt.ArrayLike,
    object_origin_A: npt.ArrayLike,
    pixel_size_A: float,
    *,
    dose_scale: float,
    detector_px: int | None,
    derivatives: bool,
) -> tuple[_F64, _F64 | None]:
    n, k, pixel, scale, parts = _detector_waves(
        object_, probe, positions_A, object_origin_A, pixel_size_A, dose_scale=dose_scale,
        detector_px=detector_px, derivatives=derivatives)
    counts = np.empty((n, k, k))
    slopes = np.empty((n, 2, k, k)) if derivatives else None
    for part, wave, dwave in parts:
        counts[part] = scale * (wave.real**2 + wave.imag**2)
        if slopes is not None and dwave is not None:  # both exactly when derivatives
            slopes[part] = (2.0 * scale / pixel) * np.real(np.conj(wave[:, None]) * dwave)
    return counts, slopes


def _detector_waves(
    object_: npt.ArrayLike,
    probe: npt.ArrayLike,
    positions_A: npt.ArrayLike,
    object_origin_A: npt.ArrayLike,
    pixel_size_A: float,
    *,
    dose_scale: float,
    detector_px: int | None,
    derivatives: bool,
) -> tuple[int, int, float, float, Iterator[_Chunk]]:
    """The checked arguments and the waves on the detector's frequencies, a chunk at a time.

    ``(n, K, pixel, dose_scale, parts)``: every argument is checked before this returns;
    ``parts`` yields ``(slice of positions, Ψ (m, K, K), ∂Ψ/∂f (m, 2, K, K) or None)``.
    """
    obj, p, positions, starts, fractions, pixel = _checked(
        object_, probe, positions_A, object_origin_A, pixel_size_A)
    scale = _checked_scale(dose_scale)
    kw = p.shape[0]
    index = _detector_index(kw, detector_px)
    k = kw if index is None else index.size
    n = positions.shape[0]
    obj = obj.astype(np.complex128, copy=False)
    probe_hat: _C128 = fft2(p.astype(np.complex128))

    def parts() -> Iterator[_Chunk]:
        for part in _chunks(n, kw):
            wave, dwave = _waves(obj, probe_hat, starts[part], fractions[part],
                                 derivatives=derivatives)
            yield part, _restrict(wave, index), (
                None if dwave is None else _restrict(dwave, index))

    return n, k, pixel, scale, parts()


def _checked_scale(value: float) -> float:
    scale = float(value)
    if not (scale > 0 and math.isfinite(scale)):
        raise ValueError(f"dose_scale: need a positive number of counts per |Ψ|², got {value}")
    return scale


def position_fisher(
    object_: np.ndarray,
    probe: np.ndarray,
    positions_A: np.ndarray,
    object_origin_A: np.ndarray,
    pixel_size_A: float,
    *,
    dose_scale: float = 1.0,
    detector_px: int | None = None,
) -> np.ndarray:
    """Poisson Fisher information ``(N, 2, 2)`` of each position's ``(y, x)``, 1/Å².

    Arguments as :func:`expected_counts`; it scales linearly with ``dose_scale``.
    """
    n, _, pixel, scale, parts = _detector_waves(
        object_, probe, positions_A, object_origin_A, pixel_size_A, dose_scale=dose_scale,
        detector_px=detector_px, derivatives=True)
    fisher = np.empty((n, 2, 2))
    for part, wave, dwave in parts:
        assert dwave is not None  # computed: derivatives=True
        modulus = np.abs(wave)
        # g = Re(conj Ψ ∂Ψ) / |Ψ| = ∂|Ψ|: bounded by |∂Ψ|, zero where Ψ vanishes exactly.
        g = np.divide(np.real(np.conj(wave[:, None]) * dwave), modulus[:, None],
                      out=np.zeros(dwave.shape), where=modulus[:, None] > 0)
        g = g.reshape(g.shape[0], 2, -1)
        fisher[part] = (4.0 * scale / pixel**2) * np.einsum("nap,nbp->nab", g, g)
    return fisher


def _inverse(fisher: np.ndarray) -> np.ndarray:
    """Inverses of ``(..., m, m)`` matrices; singular ones become ``inf`` (no bound)."""
    out = np.full(fisher.shape, np.inf)
    cond = np.linalg.cond(fisher)
    ok = np.isfinite(cond) & (cond < 1e12)
    if np.any(ok):
        out[ok] = np.linalg.inv(fisher[ok])
    return out


def position_crb(fisher: np.ndarray) -> np.ndarray:
    """Cramér–Rao bound ``diag(F_i⁻¹)`` ``(N, 2)``: the least variance of (y, x), Å².

    ``inf`` where ``F_i`` is singular (a direction the data do not constrain).
    """
    f = _checked_fisher(fisher)
    inv = _inverse(f)
    return np.stack([inv[:, 0, 0], inv[:, 1, 1]], axis=1)


def rms_position_bound_A(fisher: np.ndarray) -> float:
    """``sqrt(mean_i trace F_i⁻¹)``: the bound on the RMS position error, Å."""
    return _rms_bound(position_crb(fisher))


def _rms_bound(crb: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(crb, axis=1))))


def _checked_fisher(fisher: npt.ArrayLike) -> _F64:
    f = np.asarray(fisher, dtype=np.float64)
    if f.ndim != 3 or f.shape[1:] != (2, 2) or not np.all(np.isfinite(f)):
        raise ValueError(f"fisher: need finite (N, 2, 2) matrices, got shape {f.shape}")
    return f


def _offsets(nominal_A: npt.ArrayLike, centre_A: npt.ArrayLike | None, n: int) -> _F64:
    s = np.asarray(nominal_A, dtype=np.float64)
    if s.shape != (n, 2):
        raise ValueError(
            f"nominal_A: need ({n}, 2) positions, one per Fisher matrix, got {s.shape}"
        )
    centre = s.mean(axis=0) if centre_A is None else np.asarray(centre_A, dtype=np.float64)
    return s - centre


def affine_fisher(
    fisher: np.ndarray, nominal_A: np.ndarray, *, centre_A: np.ndarray | None = None
) -> np.ndarray:
    """Fisher matrix ``(6, 6)`` of ``θ = (M11, M12, M21, M22, t_y, t_x)`` for ``r_i = s_i M + t``.

    ``s_i = nominal_A − centre_A`` (Å; default centre: the nominal mean); ``M`` dimensionless,
    ``t`` Å. ``Σ_i J_iᵀ F_i J_i``, ``J_i = [[s_y, 0, s_x, 0, 1, 0], [0, s_y, 0, s_x, 0, 1]]``.
    """
    f = _checked_fisher(fisher)
    s = _offsets(nominal_A, centre_A, f.shape[0])
    n = f.shape[0]
    jac = np.zeros((n, 2, 6))
    jac[:, 0, 0] = jac[:, 1, 1] = s[:, 0]
    jac[:, 0, 2] = jac[:, 1, 3] = s[:, 1]
    jac[:, 0, 4] = jac[:, 1, 5] = 1.0
    info: _F64 = np.einsum("nai,nab,nbj->ij", jac, f, jac)
    return info


@dataclass(frozen=True)
class AffineBound:
    """Cramér–Rao bounds (standard deviations) on the global affine of the scan.

    ``covariance``: ``(6, 6)`` bound on ``θ = (M11, M12, M21, M22, t_y, t_x)``;
    ``rotation_deg``: on the rotation (°); ``scale_percent``: on the isotropic scale (%);
    ``translation_A``: on ``(t_y, t_x)`` (Å); ``matrix_std``: ``(2, 2)`` on each element of
    ``M`` (dimensionless). ``inf`` where the data leave it free.
    """

    covariance: np.ndarray
    rotation_deg: float
    scale_percent: float
    translation_A: tuple[float, float]
    matrix_std: np.ndarray

    def as_dict(self) -> dict[str, float | list[float] | list[list[float]]]:
        """Plain floats, for JSON."""
        return {"rotation_deg": self.rotation_deg, "scale_percent": self.scale_percent,
                "translation_A": list(self.translation_A),
                "matrix_std": self.matrix_std.tolist()}


def affine_bound(
    fisher: np.ndarray,
    nominal_A: np.ndarray,
    *,
    centre_A: np.ndarray | None = None,
    matrix: np.ndarray | None = None,
) -> AffineBound:
    """Bounds on rotation, isotropic scale and translation of ``r_i = s_i M + t``.

    Linearised about ``matrix`` (``M0``, default the identity): with ``E = M0⁻¹ δM`` the extra
    transformation after ``M0``, scale is ``(E11 + E22) / 2`` and rotation ``(E12 − E21) / 2``
    (rad; the rotation of :mod:`icgd_core.calibration.decompose`). Arguments as
    :func:`affine_fisher`.
    """
    info = affine_fisher(fisher, nominal_A, centre_A=centre_A)
    cov = _inverse(info[None])[0]
    m0 = np.eye(2) if matrix is None else np.asarray(matrix, dtype=np.float64)
    if m0.shape != (2, 2) or not np.all(np.isfinite(m0)):
        raise ValueError(f"matrix: need a finite 2×2 array, got shape {m0.shape}")
    w = np.linalg.inv(m0)
    g_rot = np.zeros(6)
    g_scale = np.zeros(6)
    for row in range(2):  # δM[row, col] is θ[2 row + col]; E = W δM
        g_rot[2 * row + 1] += 0.5 * w[0, row]  # E12
        g_rot[2 * row + 0] -= 0.5 * w[1, row]  # E21
        g_scale[2 * row + 0] += 0.5 * w[0, row]  # E11
        g_scale[2 * row + 1] += 0.5 * w[1, row]  # E22

    def std(g: np.ndarray) -> float:
        if not np.all(np.isfinite(cov)):
            return math.inf
        return float(math.sqrt(max(float(g @ cov @ g), 0.0)))

    diag = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return AffineBound(covariance=cov, rotation_deg=math.degrees(std(g_rot)),
                       scale_percent=100.0 * std(g_scale),
                       translation_A=(float(diag[4]), float(diag[5])),
                       matrix_std=diag[:4].reshape(2, 2))


@dataclass(frozen=True)
class ScanBound:
    """Cramér–Rao bounds of one scan: per position and for the global affine.

    ``fisher`` ``(N, 2, 2)`` 1/Å²; ``crb_A2`` ``(N, 2)`` variance bounds of (y, x), Å²;
    ``rms_A``: ``sqrt(mean trace F_i⁻¹)``, Å; ``affine``: :class:`AffineBound`.
    """

    fisher: np.ndarray
    crb_A2: np.ndarray
    rms_A: float
    affine: AffineBound


def scan_bound(
    object_: np.ndarray,
    probe: np.ndarray,
    positions_A: np.ndarray,
    nominal_A: np.ndarray,
    object_origin_A: np.ndarray,
    pixel_size_A: float,
    *,
    dose_scale: float = 1.0,
    detector_px: int | None = None,
    matrix: np.ndarray | None = None,
) -> ScanBound:
    """:func:`position_fisher` at ``positions_A`` and the bounds it implies (see
    :class:`ScanBound`); ``nominal_A`` (the raster, Å) defines the affine's ``s_i``."""
    fisher = position_fisher(object_, probe, positions_A, object_origin_A, pixel_size_A,
                             dose_scale=dose_scale, detector_px=detector_px)
    crb = position_crb(fisher)
    return ScanBound(
        fisher=fisher,
        crb_A2=crb,
        rms_A=_rms_bound(crb),
        affine=affine_bound(fisher, nominal_A, matrix=matrix),
    )
