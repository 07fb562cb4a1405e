"""Atom columns in a phase image: the peak search, the Gaussian fits and the weak phase.

:func:`find_column_guesses` finds local maxima of the phase (pixel accuracy) at least
``min_separation_A`` apart; :func:`fit_columns` refines each by a least-squares fit of a 2D
Gaussian plus a constant inside a circular window, then subtracts the neighbours' fitted
Gaussians and refits (``neighbour_passes`` times), which turns the independent fits into the
joint fit of a sum of Gaussians (the tails of columns 1.8 Å apart overlap). Positions are
``(y, x)`` Å in the frame of ``origin_A`` (the position of pixel ``(0, 0)``).
"""

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import ndimage, optimize

from icgd_core.analysis._checks import check_frame, check_phase, check_positions

__all__ = ["ColumnFit", "ColumnFitOptions", "find_column_guesses", "fit_columns", "weak_phase_rad"]

# a neighbour farther than this many widths beyond the window cannot reach it (exp(−8) ≈ 3e-4)
_NEIGHBOUR_REACH_SIGMAS = 4.0
_MIN_FIT_PIXELS = 9

_F64 = npt.NDArray[np.float64]
_Window = tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], _F64, _F64, bool]
"""Row and column indices, ``y`` and ``x`` (Å) of a fit window's pixels, and whether the
window lay wholly inside the image."""


@dataclass(frozen=True)
class ColumnFitOptions:
    """How :func:`fit_columns` refines each column. Lengths in Å."""

    window_radius_A: float = 1.0
    """Radius of the circular fit window around each guess (≈ 2.5 σ of a MoS2 column)."""
    sigma_guess_A: float = 0.4
    """Starting Gaussian width σ of each fit."""
    max_shift_A: float = 0.5
    """A fit that lands farther than this from its guess is flagged."""
    min_amplitude_rad: float = 0.02
    """A fitted peak must rise this far above its background (the weakest MoS2 column,
    S2, peaks at 0.35 rad); flat or noise-only windows fall below it."""
    neighbour_passes: int = 4
    """Refits with the neighbours' fitted Gaussians subtracted; 0 = independent fits. Each pass
    cuts the overlap bias by the tail fraction (~0.1 for MoS2); columns near the image edge
    keep the bias of their unseen neighbours."""

    def __post_init__(self) -> None:
        for name in ("window_radius_A", "sigma_guess_A", "max_shift_A"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ColumnFitOptions.{name} must be a finite length > 0 Å, "
                                 f"got {value}")
        if not (math.isfinite(self.min_amplitude_rad) and self.min_amplitude_rad > 0):
            raise ValueError(f"ColumnFitOptions.min_amplitude_rad must be a finite phase > 0 "
                             f"rad, got {self.min_amplitude_rad}")
        if self.max_shift_A > self.window_radius_A:
            raise ValueError(f"ColumnFitOptions.max_shift_A ({self.max_shift_A}) must be ≤ "
                             f"window_radius_A ({self.window_radius_A}): a fit cannot be "
                             "trusted beyond its window")
        if not 0 <= self.neighbour_passes <= 20:
            raise ValueError(f"ColumnFitOptions.neighbour_passes must be in [0, 20], "
                             f"got {self.neighbour_passes}")


@dataclass(frozen=True)
class ColumnFit:
    """Fitted columns; rows of flagged columns (``ok`` false) hold NaN, never a guess."""

    positions_A: np.ndarray
    """float64 ``(M, 2)`` ``(y, x)`` Å."""
    amplitudes_rad: np.ndarray
    """float64 ``(M,)`` peak phase of each Gaussian above its background."""
    sigmas_A: np.ndarray
    """float64 ``(M,)`` Gaussian width σ."""
    backgrounds_rad: np.ndarray
    """float64 ``(M,)`` constant under each column."""
    ok: np.ndarray
    """bool ``(M,)``: the fit converged inside the image, near its guess, with a clear peak."""



def weak_phase_rad(object_: npt.ArrayLike) -> _F64:
    """Phase (rad, float64) of a complex object, referenced to its mean so it does not wrap.

    A reconstruction carries an arbitrary global phase; dividing by the mean's phase factor puts
    the background near zero, so a weak phase object's columns stay inside (−π, π].
    """
    values = np.asarray(object_)
    mean = np.mean(values)
    reference = mean / abs(mean) if abs(mean) > 0 else 1.0
    phase: _F64 = np.angle(values / reference).astype(np.float64)
    return phase


def _gaussian(params: _F64, y: _F64, x: _F64) -> _F64:
    y0, x0, amplitude, sigma, background = params
    g: _F64 = amplitude * np.exp(-((y - y0) ** 2 + (x - x0) ** 2) / (2 * sigma**2)) + background
    return g


def _gaussian_jacobian(params: _F64, y: _F64, x: _F64) -> _F64:
    y0, x0, amplitude, sigma, _ = params
    dy, dx = y - y0, x - x0
    g = np.exp(-(dy**2 + dx**2) / (2 * sigma**2))
    ag = amplitude * g
    return np.stack(
        [ag * dy / sigma**2, ag * dx / sigma**2, g, ag * (dy**2 + dx**2) / sigma**3,
         np.ones_like(g)],
        axis=1,
    )


def _window(
    guess_A: _F64, shape: tuple[int, ...], pixel: float, origin: _F64, radius_A: float
) -> _Window | None:
    """Pixel indices and coordinates (Å) of the circular window around ``guess_A``, clipped to
    the image, and whether it lay wholly inside; None when too few pixels remain."""
    centre = (np.asarray(guess_A) - origin) / pixel
    reach = radius_A / pixel
    lo = np.floor(centre - reach).astype(int)
    hi = np.ceil(centre + reach).astype(int)
    complete = bool(np.all(lo >= 0) and hi[0] < shape[0] and hi[1] < shape[1])
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, np.asarray(shape) - 1)
    if np.any(hi < lo):
        return None
    iy, ix = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1),
                         indexing="ij")
    y = origin[0] + iy * pixel
    x = origin[1] + ix * pixel
    inside = (y - guess_A[0]) ** 2 + (x - guess_A[1]) ** 2 <= radius_A**2
    if np.count_nonzero(inside) < _MIN_FIT_PIXELS:
        return None
    return iy[inside], ix[inside], y[inside], x[inside], complete


def _fit_one(
    values: _F64, y: _F64, x: _F64, guess_A: _F64, options: ColumnFitOptions
) -> _F64 | None:
    """Fitted ``(y0, x0, amplitude, sigma, background)`` or None when the fit is rejected."""
    background = float(np.min(values))
    start = np.array([guess_A[0], guess_A[1], max(float(np.max(values)) - background, 1e-6),
                      options.sigma_guess_A, background])
    r = options.window_radius_A
    lower = [guess_A[0] - r, guess_A[1] - r, 0.0, 0.05 * options.sigma_guess_A, -np.inf]
    upper = [guess_A[0] + r, guess_A[1] + r, np.inf, 2.0 * r, np.inf]
    start = np.clip(start, np.nextafter(lower, np.inf), np.nextafter(upper, -np.inf))

    def residuals(p: _F64) -> _F64:
        return _gaussian(p, y, x) - values

    def jacobian(p: _F64) -> _F64:
        return _gaussian_jacobian(p, y, x)

    result = optimize.least_squares(
        residuals,
        start,
        jac=jacobian,
        bounds=(lower, upper),
        method="trf",
        x_scale=np.array([0.1, 0.1, max(start[2], 1e-3), 0.1, max(start[2], 1e-3)]),
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
        max_nfev=200,
    )
    p: _F64 = result.x
    shift = math.hypot(p[0] - guess_A[0], p[1] - guess_A[1])
    at_bound = p[3] >= 0.999 * upper[3] or p[3] <= 1.001 * lower[3]
    weak = not p[2] >= options.min_amplitude_rad
    if not result.success or weak or shift > options.max_shift_A or at_bound:
        return None
    return p


def fit_columns(
    phase: npt.ArrayLike,
    pixel_size_A: float,
    origin_A: npt.ArrayLike,
    guesses_A: npt.ArrayLike,
    *,
    options: ColumnFitOptions | None = None,
) -> ColumnFit:
    """Refine each guessed column by a 2D Gaussian + constant fit to ``phase`` (rad).

    A column is flagged (``ok`` false, NaN values) when its window leaves the image (it is still
    fitted on the clipped window, so that its tail is removed from its neighbours), the fit
    does not converge, the peak is below ``options.min_amplitude_rad``, the width ends at a
    bound, or the centre moves more than ``options.max_shift_A`` from the guess. The guesses
    must be distinct columns (as :func:`find_column_guesses` gives): two guesses of one column
    would subtract each other.
    """
    options = ColumnFitOptions() if options is None else options
    phase = check_phase(phase)
    pixel, origin = check_frame(pixel_size_A, origin_A)
    guesses = check_positions(guesses_A, "guesses_A")
    windows = [_window(g, phase.shape, pixel, origin, options.window_radius_A) for g in guesses]
    params = np.full((len(guesses), 5), np.nan)
    for sweep in range(options.neighbour_passes + 1):
        previous = params.copy()
        good = np.flatnonzero(np.all(np.isfinite(previous), axis=1))
        for j, (guess, win) in enumerate(zip(guesses, windows, strict=True)):
            if win is None:
                continue
            iy, ix, y, x, _ = win
            values = phase[iy, ix]
            if sweep > 0:
                if not np.all(np.isfinite(previous[j])):
                    continue
                values = values - _neighbours(previous, good, j, y, x, options)
            fitted = _fit_one(values, y, x, guess, options)
            params[j] = np.nan if fitted is None else fitted
    # columns cut by the image edge were fitted only to remove their tails from the neighbours
    complete = np.array([win is not None and win[4] for win in windows], dtype=bool)
    params[~complete] = np.nan
    ok = np.all(np.isfinite(params), axis=1)
    return ColumnFit(
        positions_A=params[:, :2].copy(),
        amplitudes_rad=params[:, 2].copy(),
        sigmas_A=params[:, 3].copy(),
        backgrounds_rad=params[:, 4].copy(),
        ok=ok,
    )


def _neighbours(
    params: _F64, good: npt.NDArray[np.intp], j: int, y: _F64, x: _F64, options: ColumnFitOptions
) -> _F64:
    """Sum of the fitted Gaussians (no background) of the columns near column ``j``."""
    others = good[good != j]
    centre = params[j, :2]
    distance = np.hypot(*(params[others, :2] - centre).T)
    reach = options.window_radius_A + _NEIGHBOUR_REACH_SIGMAS * params[others, 3]
    total = np.zeros_like(y)
    for i in others[distance < reach]:
        total += _gaussian(np.append(params[i, :4], 0.0), y, x)
    return total


def find_column_guesses(
    phase: npt.ArrayLike,
    pixel_size_A: float,
    origin_A: npt.ArrayLike,
    min_separation_A: float,
    *,
    threshold_fraction: float = 0.3,
) -> np.ndarray:
    """Local maxima of ``phase`` (pixel accuracy) as ``(M, 2)`` ``(y, x)`` Å, brightest first.

    A maximum must lie off the image border, exceed ``min + threshold_fraction·(max − min)``
    and lie at least
    ``min_separation_A`` from every brighter one kept (non-maximum suppression).
    """
    phase = check_phase(phase)
    pixel, origin = check_frame(pixel_size_A, origin_A)
    if not (math.isfinite(min_separation_A) and min_separation_A > 0):
        raise ValueError(f"min_separation_A must be a finite length > 0 Å, got "
                         f"{min_separation_A}")
    if not 0 <= threshold_fraction < 1:
        raise ValueError(f"threshold_fraction must be in [0, 1), got {threshold_fraction}")
    lo, hi = float(phase.min()), float(phase.max())
    threshold = lo + threshold_fraction * (hi - lo)
    # a maximum on the border may be the flank of a column outside: the border never counts
    peaks = (phase == ndimage.maximum_filter(phase, size=3, mode="constant", cval=np.inf)) & (
        phase > threshold
    )
    iy, ix = np.nonzero(peaks)
    order = np.argsort(-phase[iy, ix], kind="stable")
    candidates = origin + np.stack([iy[order], ix[order]], axis=1) * pixel
    kept: list[np.ndarray] = []
    for c in candidates:
        if all(math.hypot(*(c - k)) >= min_separation_A for k in kept):
            kept.append(c)
    return np.array(kept, dtype=np.float64).reshape(-1, 2)
