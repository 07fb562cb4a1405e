"""Scan-position error fields of each class the iCGD protocol separates (DESIGN.md §1).

``true = centre + (nominal − centre) @ matrix.T + line + smooth + jitter`` with

- ``matrix`` the uniform affine ``R(θ) S(γ) (1 − c)`` about the scan centre: ``(1 − c)`` a
  uniform compression by the fraction ``c``, ``S(γ) = [[1, 0], [γ, 1]]`` a shear that moves x by
  ``γ · y``, and ``R(θ)`` the rotation of :func:`icgd_core.io.positions.rotation_matrix`
  (all acting on ``(y, x)`` column vectors, the convention of the shared multislice data);
- ``line``: flags (a whole row shifted along x, the fast axis) and skips (along y) on a fraction
  of the rows, each by a magnitude drawn uniformly in ``[min, max]`` Å with a random sign;
- ``smooth``: a Gaussian-shaped displacement along x, ``A exp(−|r − centre|² / 2σ²)`` at the
  nominal position ``r`` (the non-uniform distortion of the paper's Fig. 5);
- ``jitter``: independent normal scan noise of σ Å per axis.

The random components draw from generators spawned from the caller's generator in a fixed order,
so a seed gives the same flags, skips and jitter in their own case and in the mixture.
"""

import json
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from icgd_core.conventions import POSITION
from icgd_core.io.positions import rotation_matrix

__all__ = [
    "ErrorCase",
    "LineErrors",
    "ScanErrorParams",
    "ScanErrors",
    "affine_matrix",
    "gaussian_displacement",
    "line_errors",
    "scan_errors",
]


class ErrorCase(StrEnum):
    """Which scan-position errors a simulation carries."""

    NONE = "none"
    COMPRESS = "compress"
    SHEAR = "shear"
    ROTATION = "rotation"
    FLAGS_SKIPS = "flags_skips"
    GAUSSIAN = "gaussian"
    NOISE = "noise"
    MIXTURE = "mixture"


@dataclass(frozen=True)
class ScanErrorParams:
    """Magnitudes of each error class (defaults: the paper's test cases)."""

    compression: float = 0.05
    """Uniform compression fraction ``c`` (0.05: true − centre = 0.95 (nominal − centre))."""
    shear: float = 0.03
    """Shear ``γ``: x moves by ``γ · (y − centre_y)``."""
    rotation_deg: float = 2.0
    """Rotation of the scan about its centre, degrees."""
    line_row_fraction: float = 0.1
    """Fraction of the rows that flag, and (other rows) that skip."""
    line_shift_min_A: float = 0.2
    """Smallest flag/skip magnitude, Å."""
    line_shift_max_A: float = 0.5
    """Largest flag/skip magnitude, Å."""
    gaussian_sigma_A: float = 7.0
    """Width σ of the Gaussian displacement along x, Å."""
    gaussian_amplitude_A: float = 0.5
    """Peak of the Gaussian displacement along x (at the scan centre), Å."""
    jitter_sigma_A: float = 0.1
    """Standard deviation of the scan noise per axis, Å."""

    def __post_init__(self) -> None:
        if not -1.0 < self.compression < 1.0:
            raise ValueError(f"compression must be in (-1, 1), got {self.compression}")
        if not 0.0 <= self.line_row_fraction <= 0.5:
            raise ValueError(f"line_row_fraction must be in [0, 0.5], got {self.line_row_fraction}")
        if not 0.0 <= self.line_shift_min_A <= self.line_shift_max_A:
            raise ValueError("need 0 ≤ line_shift_min_A ≤ line_shift_max_A")
        if not self.gaussian_sigma_A > 0:
            raise ValueError(f"gaussian_sigma_A must be > 0, got {self.gaussian_sigma_A}")
        if not self.jitter_sigma_A >= 0:
            raise ValueError(f"jitter_sigma_A must be ≥ 0, got {self.jitter_sigma_A}")


@dataclass(frozen=True)
class ScanErrors:
    """The error field of one simulation, split by class (all ``(N, 2)`` ``(y, x)`` Å)."""

    case: ErrorCase
    centre_A: tuple[float, float]
    matrix: np.ndarray
    """``(2, 2)`` affine about ``centre_A`` acting on ``(y, x)`` column vectors."""
    line_A: np.ndarray
    smooth_A: np.ndarray
    jitter_A: np.ndarray
    flag_rows: tuple[int, ...] = ()
    flag_shifts_A: tuple[float, ...] = ()
    skip_rows: tuple[int, ...] = ()
    skip_shifts_A: tuple[float, ...] = ()
    params: ScanErrorParams = field(default_factory=ScanErrorParams)

    def apply(self, nominal_A: np.ndarray) -> np.ndarray:
        """True positions ``(N, 2)`` for the nominal ones."""
        centre = np.asarray(self.centre_A, dtype=POSITION)
        affine = (nominal_A - centre) @ self.matrix.T + centre
        true: np.ndarray = affine + self.line_A + self.smooth_A + self.jitter_A
        return true

    def description(self) -> str:
        """One line saying what was applied."""
        p = self.params
        parts = {
            ErrorCase.NONE: "no errors: true = nominal",
            ErrorCase.COMPRESS: f"true = c + {1 - p.compression:g} (nominal - c)",
            ErrorCase.SHEAR: f"true = c + S({p.shear:g} shear, x += γ y) (nominal - c)",
            ErrorCase.ROTATION: f"true = c + R({p.rotation_deg:g} deg) (nominal - c)",
            ErrorCase.FLAGS_SKIPS: (
                f"flags (rows {list(self.flag_rows)} along x) and skips "
                f"(rows {list(self.skip_rows)} along y), "
                f"{p.line_shift_min_A:g}-{p.line_shift_max_A:g} A"
            ),
            ErrorCase.GAUSSIAN: (
                f"Gaussian displacement along x, sigma {p.gaussian_sigma_A:g} A, "
                f"peak {p.gaussian_amplitude_A:g} A at the scan centre"
            ),
            ErrorCase.NOISE: f"normal jitter, sigma {p.jitter_sigma_A:g} A per axis",
            ErrorCase.MIXTURE: (
                f"mixture: true = c + R({p.rotation_deg:g} deg) S({p.shear:g}) "
                f"{1 - p.compression:g} (nominal - c) + flags/skips + Gaussian + jitter"
            ),
        }
        return parts[self.case]

    def params_json(self) -> str:
        """The drawn parameters as JSON (the ``error_params_json`` attribute of the files)."""
        p = self.params
        return json.dumps(
            {
                "case": self.case.value,
                "centre_A": list(self.centre_A),
                "matrix": self.matrix.tolist(),
                "flag_rows": list(self.flag_rows),
                "flag_shift_fast_axis_A": list(self.flag_shifts_A),
                "skip_rows": list(self.skip_rows),
                "skip_shift_slow_axis_A": list(self.skip_shifts_A),
                "compression": p.compression if _has_affine(self.case) else 0.0,
                "gauss_sigma_A": p.gaussian_sigma_A,
                "gauss_amplitude_A": p.gaussian_amplitude_A if _has_smooth(self.case) else 0.0,
                "noise_sigma_A": p.jitter_sigma_A if _has_jitter(self.case) else 0.0,
            }
        )


def _has_affine(case: ErrorCase) -> bool:
    return case in (ErrorCase.COMPRESS, ErrorCase.SHEAR, ErrorCase.ROTATION, ErrorCase.MIXTURE)


def _has_smooth(case: ErrorCase) -> bool:
    return case in (ErrorCase.GAUSSIAN, ErrorCase.MIXTURE)


def _has_jitter(case: ErrorCase) -> bool:
    return case in (ErrorCase.NOISE, ErrorCase.MIXTURE)


def affine_matrix(compression: float, shear: float, rotation_deg: float) -> np.ndarray:
    """``R(θ) S(γ) (1 − c)`` as a ``(2, 2)`` matrix on ``(y, x)`` column vectors."""
    shear_m = np.array([[1.0, 0.0], [shear, 1.0]])
    matrix: np.ndarray = rotation_matrix(rotation_deg) @ shear_m * (1.0 - compression)
    return matrix


@dataclass(frozen=True)
class LineErrors:
    """Flags and skips: the field ``(N, 2)`` Å and what was drawn."""

    line_A: np.ndarray
    flag_rows: tuple[int, ...]
    flag_shifts_A: tuple[float, ...]
    skip_rows: tuple[int, ...]
    skip_shifts_A: tuple[float, ...]


def line_errors(
    scan_shape: tuple[int, int], params: ScanErrorParams, rng: np.random.Generator
) -> LineErrors:
    """Flags (rows shifted along x) and skips (other rows shifted along y), ``(N, 2)`` Å."""
    ny, nx = scan_shape
    n_rows = round(params.line_row_fraction * ny)
    if params.line_row_fraction > 0:
        n_rows = max(1, n_rows)
    n_rows = min(n_rows, ny // 2)
    rows = rng.choice(ny, size=2 * n_rows, replace=False)
    magnitudes = rng.uniform(params.line_shift_min_A, params.line_shift_max_A, size=2 * n_rows)
    signs = rng.choice(np.array([-1.0, 1.0]), size=2 * n_rows)
    shifts = magnitudes * signs
    flag_order = np.argsort(rows[:n_rows])
    skip_order = np.argsort(rows[n_rows:])
    flag_rows = rows[:n_rows][flag_order]
    flag_shifts = shifts[:n_rows][flag_order]
    skip_rows = rows[n_rows:][skip_order]
    skip_shifts = shifts[n_rows:][skip_order]
    field = np.zeros((ny, nx, 2), dtype=POSITION)
    field[flag_rows, :, 1] = flag_shifts[:, None]
    field[skip_rows, :, 0] = skip_shifts[:, None]
    return LineErrors(
        line_A=field.reshape(-1, 2),
        flag_rows=tuple(int(r) for r in flag_rows),
        flag_shifts_A=tuple(float(s) for s in flag_shifts),
        skip_rows=tuple(int(r) for r in skip_rows),
        skip_shifts_A=tuple(float(s) for s in skip_shifts),
    )


def gaussian_displacement(
    nominal_A: np.ndarray, centre_A: tuple[float, float], sigma_A: float, amplitude_A: float
) -> np.ndarray:
    """Displacement ``(N, 2)`` along x, ``A exp(−|r − centre|² / 2σ²)`` at the nominal ``r``."""
    r2 = np.sum((nominal_A - np.asarray(centre_A)) ** 2, axis=1)
    out = np.zeros_like(nominal_A, dtype=POSITION)
    out[:, 1] = amplitude_A * np.exp(-r2 / (2.0 * sigma_A**2))
    return out


def scan_errors(
    case: ErrorCase,
    nominal_A: np.ndarray,
    scan_shape: tuple[int, int],
    centre_A: tuple[float, float],
    params: ScanErrorParams,
    rng: np.random.Generator,
) -> ScanErrors:
    """The error field of ``case`` for the raster ``nominal_A`` (N, 2) about ``centre_A``."""
    n = nominal_A.shape[0]
    if n != scan_shape[0] * scan_shape[1]:
        raise ValueError(f"{n} positions do not fill a {scan_shape} scan")
    rng_line, rng_jitter = rng.spawn(2)
    zeros = np.zeros((n, 2), dtype=POSITION)
    identity = np.eye(2)
    line = LineErrors(zeros, (), (), (), ())
    matrix, smooth, jitter = identity, zeros, zeros
    if case is ErrorCase.NONE:
        pass
    elif case is ErrorCase.COMPRESS:
        matrix = affine_matrix(params.compression, 0.0, 0.0)
    elif case is ErrorCase.SHEAR:
        matrix = affine_matrix(0.0, params.shear, 0.0)
    elif case is ErrorCase.ROTATION:
        matrix = affine_matrix(0.0, 0.0, params.rotation_deg)
    elif case is ErrorCase.FLAGS_SKIPS:
        line = line_errors(scan_shape, params, rng_line)
    elif case is ErrorCase.GAUSSIAN:
        smooth = gaussian_displacement(
            nominal_A, centre_A, params.gaussian_sigma_A, params.gaussian_amplitude_A
        )
    elif case is ErrorCase.NOISE:
        jitter = rng_jitter.normal(0.0, params.jitter_sigma_A, size=(n, 2))
    elif case is ErrorCase.MIXTURE:
        matrix = affine_matrix(params.compression, params.shear, params.rotation_deg)
        line = line_errors(scan_shape, params, rng_line)
        smooth = gaussian_displacement(
            nominal_A, centre_A, params.gaussian_sigma_A, params.gaussian_amplitude_A
        )
        jitter = rng_jitter.normal(0.0, params.jitter_sigma_A, size=(n, 2))
    else:
        raise ValueError(f"unknown error case {case!r}")
    return ScanErrors(
        case=case,
        centre_A=(float(centre_A[0]), float(centre_A[1])),
        matrix=matrix,
        line_A=line.line_A,
        smooth_A=smooth,
        jitter_A=jitter,
        flag_rows=line.flag_rows,
        flag_shifts_A=line.flag_shifts_A,
        skip_rows=line.skip_rows,
        skip_shifts_A=line.skip_shifts_A,
        params=params,
    )
