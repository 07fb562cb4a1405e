"""Precision of atom-column positions in a reconstructed phase (DESIGN §4.7, paper Fig. 8).

Pipeline of :func:`precision_analysis`:

1. :func:`find_column_guesses` — local maxima of the phase above a threshold, at least
   ``min_separation_A`` apart (pixel accuracy), so no atomic model is needed.
2. :func:`fit_columns` — each guess refined by a least-squares fit of a 2D Gaussian plus a
   constant inside a circular window. The fitted Gaussians of the neighbours are then
   subtracted and every column refitted (``neighbour_passes`` times): the tails of columns
   1.8 Å apart overlap, and this turns the independent fits into the joint fit of a sum of
   Gaussians, exact for an image that is one.
3. :func:`classify_species` — the species by fitted peak amplitude: the bond graph of the
   honeycomb is split into its two sublattices and the brighter one takes the first label
   (Mo: 0.55 rad against 0.35 rad for S2 in the simulated phase object; in multislice data
   the two are within ~10 %, too close to split column by column).
4. :func:`bond_statistics` — distances and bond angles between the two species of ``pair``.
   For 1H-MoS2 the projected Mo–S2 distance is ``a/√3`` (1.8244 Å for ``a`` = 3.16 Å) and the
   S2–Mo–S2 angles are 120°.
5. :func:`lattice_displacements` — the ideal lattice (two basis vectors, an origin and one
   offset per species) fitted by linear least squares to every column, and each column's
   displacement from it.

Positions are ``(y, x)`` Å in the frame of ``origin_A``, the position of image pixel
``(0, 0)``; pixel ``(iy, ix)`` sits at ``origin_A + (iy, ix) * pixel_size_A``.
"""

import math
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import ndimage, optimize

from icgd_core._arrays import readonly

__all__ = [
    "BondStatistics",
    "ColumnFit",
    "ColumnFitOptions",
    "LatticeFit",
    "PrecisionOptions",
    "PrecisionReport",
    "bond_statistics",
    "classify_species",
    "find_column_guesses",
    "fit_columns",
    "lattice_displacements",
    "precision_analysis",
    "weak_phase_rad",
]

# a neighbour farther than this many widths beyond the window cannot reach it (exp(−8) ≈ 3e-4)
_NEIGHBOUR_REACH_SIGMAS = 4.0
_MIN_FIT_PIXELS = 9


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

    def __post_init__(self):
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


@dataclass(frozen=True)
class BondStatistics:
    """Bonds from columns of ``pair[0]`` to columns of ``pair[1]``."""

    pair: tuple[str, str]
    distances_A: np.ndarray
    """float64 ``(K,)`` bond lengths, Å."""
    bonds: np.ndarray
    """int ``(K, 2)`` indices ``(centre, neighbour)`` into the positions."""
    angles_deg: np.ndarray
    """float64 ``(L,)`` angles between every two bonds of one centre column, degrees."""
    distance_mean_A: float
    distance_std_A: float
    angle_mean_deg: float
    angle_std_deg: float


@dataclass(frozen=True)
class LatticeFit:
    """The ideal lattice ``r = origin + n·basis + offset[species]`` and the departures from it."""

    origin_A: np.ndarray
    """float64 ``(2,)`` position of the reference column of cell ``(0, 0)``."""
    basis_A: np.ndarray
    """float64 ``(2, 2)``: rows are the basis vectors ``b1, b2`` ``(y, x)`` Å."""
    offsets_A: dict[str, np.ndarray]
    """Offset ``(2,)`` of each species from the reference species (zero for it)."""
    indices: np.ndarray
    """int64 ``(M, 2)`` cell indices ``n`` of each column."""
    displacements_A: np.ndarray
    """float64 ``(M, 2)`` position minus ideal position."""
    rms_A: float
    """RMS length of the displacements."""


@dataclass(frozen=True)
class PrecisionOptions:
    """Settings of :func:`precision_analysis`; MoS2 defaults. Lengths in Å."""

    fit: ColumnFitOptions = field(default_factory=ColumnFitOptions)
    """How each column is fitted."""
    min_separation_A: float = 1.2
    """Closest two guesses may be (MoS2 columns are 1.82 Å apart)."""
    threshold_fraction: float = 0.3
    """A guess must exceed ``min + fraction·(max − min)`` of the phase."""
    pair: tuple[str, str] = ("Mo", "S2")
    """Species labels, brighter first; bonds run from the first to the second."""
    max_bond_A: float = 2.5
    """Longest bond counted (MoS2: nearest Mo–S2 1.82 Å, next 3.65 Å)."""
    region_lo_A: tuple[float, float] | None = None
    """Lower ``(y, x)`` corner of the analysed box; none = the whole image."""
    region_hi_A: tuple[float, float] | None = None
    """Upper ``(y, x)`` corner of the analysed box; none = the whole image."""

    def __post_init__(self):
        for name in ("min_separation_A", "max_bond_A"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"PrecisionOptions.{name} must be a finite length > 0 Å, "
                                 f"got {value}")
        if not 0 <= self.threshold_fraction < 1:
            raise ValueError(f"PrecisionOptions.threshold_fraction must be in [0, 1), "
                             f"got {self.threshold_fraction}")
        if len(self.pair) != 2 or self.pair[0] == self.pair[1]:
            raise ValueError(f"PrecisionOptions.pair must be two different labels, "
                             f"got {self.pair}")
        if (self.region_lo_A is None) != (self.region_hi_A is None):
            raise ValueError("PrecisionOptions.region_lo_A and region_hi_A must be given "
                             "together (or neither)")
        if self.region_lo_A is not None and not all(
            lo < hi for lo, hi in zip(self.region_lo_A, self.region_hi_A, strict=True)
        ):
            raise ValueError(f"PrecisionOptions.region_lo_A {self.region_lo_A} must be below "
                             f"region_hi_A {self.region_hi_A} on both axes")


@dataclass(frozen=True)
class PrecisionReport:
    """What a precision analysis measured. Arrays are read-only."""

    pair: tuple[str, str]
    n_columns: int
    """Columns fitted successfully inside the region."""
    n_flagged: int
    """Columns inside the region whose fit was rejected."""
    species_counts: tuple[tuple[str, int], ...]
    n_bonds: int
    distance_mean_pm: float
    """Mean ``pair`` distance, pm (MoS2: a/√3 = 182.44 pm)."""
    distance_std_pm: float
    n_angles: int
    angle_mean_deg: float
    angle_std_deg: float
    displacement_rms_pm: float
    """RMS displacement of the columns from the fitted ideal lattice, pm."""
    lattice_basis_A: tuple[tuple[float, float], tuple[float, float]]
    positions_A: np.ndarray
    """float64 ``(M, 2)`` fitted positions of the successful columns."""
    labels: np.ndarray
    """str ``(M,)`` species of each column."""
    amplitudes_rad: np.ndarray
    displacements_A: np.ndarray
    distances_A: np.ndarray
    angles_deg: np.ndarray

    def as_dict(self, *, include_arrays: bool = False) -> dict:
        """The numbers as JSON-ready Python types; arrays as lists when asked."""
        out = {}
        for key, value in asdict(self).items():
            if isinstance(value, np.ndarray):
                if include_arrays:
                    out[key] = value.tolist()
            elif key == "species_counts":
                out[key] = dict(value)
            else:
                out[key] = value
        return out


# -- validation ------------------------------------------------------------------------------


def _check_phase(phase: np.ndarray) -> np.ndarray:
    phase = np.asarray(phase)
    if phase.ndim != 2 or min(phase.shape) < 3:
        raise ValueError(f"phase must be a 2D image of at least 3×3 pixels, got shape "
                         f"{phase.shape}: pass one phase slice (e.g. weak_phase_rad(object))")
    if np.iscomplexobj(phase):
        raise ValueError("phase must be real (rad): pass weak_phase_rad(object), not the "
                         "complex object")
    phase = phase.astype(np.float64)
    if not np.all(np.isfinite(phase)):
        raise ValueError(f"phase holds {int(np.sum(~np.isfinite(phase)))} non-finite pixels: "
                         "crop or fill them before the analysis")
    return phase


def _check_frame(pixel_size_A: float, origin_A) -> tuple[float, np.ndarray]:
    pixel = float(pixel_size_A)
    if not (math.isfinite(pixel) and pixel > 0):
        raise ValueError(f"pixel_size_A must be a finite length > 0 Å, got {pixel_size_A}")
    origin = np.asarray(origin_A, dtype=np.float64)
    if origin.shape != (2,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"origin_A must be the finite (y, x) Å of pixel (0, 0), got "
                         f"{origin_A!r}")
    return pixel, origin


def _check_positions(positions_A, name: str) -> np.ndarray:
    positions = np.asarray(positions_A, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"{name} must be an (M, 2) array of (y, x) Å, got shape "
                         f"{positions.shape}")
    if not np.all(np.isfinite(positions)):
        raise ValueError(f"{name} holds non-finite rows: drop flagged columns (ok false) "
                         "first")
    return positions


def _check_labels(labels, n: int) -> np.ndarray:
    labels = np.asarray(labels)
    if labels.shape != (n,):
        raise ValueError(f"labels must give one species per position ({n}), got shape "
                         f"{labels.shape}")
    return labels


# -- helpers ---------------------------------------------------------------------------------


def weak_phase_rad(object_: np.ndarray) -> np.ndarray:
    """Phase (rad, float64) of a complex object, referenced to its mean so it does not wrap.

    A reconstruction carries an arbitrary global phase; dividing by the mean's phase factor puts
    the background near zero, so a weak phase object's columns stay inside (−π, π].
    """
    object_ = np.asarray(object_)
    mean = np.mean(object_)
    reference = mean / abs(mean) if abs(mean) > 0 else 1.0
    return np.angle(object_ / reference).astype(np.float64)


def _gaussian(params: np.ndarray, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    y0, x0, amplitude, sigma, background = params
    return amplitude * np.exp(-((y - y0) ** 2 + (x - x0) ** 2) / (2 * sigma**2)) + background


def _gaussian_jacobian(params: np.ndarray, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    y0, x0, amplitude, sigma, _ = params
    dy, dx = y - y0, x - x0
    g = np.exp(-(dy**2 + dx**2) / (2 * sigma**2))
    ag = amplitude * g
    return np.stack(
        [ag * dy / sigma**2, ag * dx / sigma**2, g, ag * (dy**2 + dx**2) / sigma**3,
         np.ones_like(g)],
        axis=1,
    )


def _window(guess_A, shape, pixel, origin, radius_A):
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


def _fit_one(values, y, x, guess_A, options: ColumnFitOptions):
    """Fitted ``(y0, x0, amplitude, sigma, background)`` or None when the fit is rejected."""
    background = float(np.min(values))
    start = np.array([guess_A[0], guess_A[1], max(float(np.max(values)) - background, 1e-6),
                      options.sigma_guess_A, background])
    r = options.window_radius_A
    lower = [guess_A[0] - r, guess_A[1] - r, 0.0, 0.05 * options.sigma_guess_A, -np.inf]
    upper = [guess_A[0] + r, guess_A[1] + r, np.inf, 2.0 * r, np.inf]
    start = np.clip(start, np.nextafter(lower, np.inf), np.nextafter(upper, -np.inf))
    result = optimize.least_squares(
        lambda p: _gaussian(p, y, x) - values,
        start,
        jac=lambda p: _gaussian_jacobian(p, y, x),
        bounds=(lower, upper),
        method="trf",
        x_scale=np.array([0.1, 0.1, max(start[2], 1e-3), 0.1, max(start[2], 1e-3)]),
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
        max_nfev=200,
    )
    p = result.x
    shift = math.hypot(p[0] - guess_A[0], p[1] - guess_A[1])
    at_bound = p[3] >= 0.999 * upper[3] or p[3] <= 1.001 * lower[3]
    weak = not p[2] >= options.min_amplitude_rad
    if not result.success or weak or shift > options.max_shift_A or at_bound:
        return None
    return p


def fit_columns(
    phase: np.ndarray,
    pixel_size_A: float,
    origin_A,
    guesses_A: np.ndarray,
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
    phase = _check_phase(phase)
    pixel, origin = _check_frame(pixel_size_A, origin_A)
    guesses = _check_positions(guesses_A, "guesses_A")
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


def _neighbours(params, good, j, y, x, options: ColumnFitOptions) -> np.ndarray:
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
    phase: np.ndarray,
    pixel_size_A: float,
    origin_A,
    min_separation_A: float,
    *,
    threshold_fraction: float = 0.3,
) -> np.ndarray:
    """Local maxima of ``phase`` (pixel accuracy) as ``(M, 2)`` ``(y, x)`` Å, brightest first.

    A maximum must lie off the image border, exceed ``min + threshold_fraction·(max − min)``
    and lie at least
    ``min_separation_A`` from every brighter one kept (non-maximum suppression).
    """
    phase = _check_phase(phase)
    pixel, origin = _check_frame(pixel_size_A, origin_A)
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


def _two_means(amplitudes: np.ndarray) -> np.ndarray:
    """True for the bright cluster of the exact 1D 2-means split (least within-cluster SS)."""
    order = np.argsort(amplitudes, kind="stable")
    a = amplitudes[order]
    n = a.size
    k = np.arange(1, n)  # size of the dim cluster
    s1 = np.cumsum(a)[:-1]
    s2 = np.cumsum(a**2)[:-1]
    total, total2 = a.sum(), np.sum(a**2)
    within = (s2 - s1**2 / k) + ((total2 - s2) - (total - s1) ** 2 / (n - k))
    split = int(np.argmin(within)) + 1
    bright = np.zeros(n, dtype=bool)
    bright[order[split:]] = True
    return bright


def _sublattices(positions: np.ndarray, max_bond_A: float) -> list[tuple[np.ndarray, ...]]:
    """Two-colour each connected component of the bond graph (bonds ≤ ``max_bond_A``).

    Returns one ``(side_a, side_b)`` pair of index arrays per bipartite component and a
    one-tuple of all its indices for a component with an odd cycle.
    """
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    adjacent = (distance <= max_bond_A) & ~np.eye(len(positions), dtype=bool)
    colour = np.full(len(positions), -1)
    components = []
    for seed in range(len(positions)):
        if colour[seed] >= 0:
            continue
        colour[seed] = 0
        queue, members, bipartite = [seed], [seed], True
        while queue:
            i = queue.pop()
            for j in np.flatnonzero(adjacent[i]):
                if colour[j] < 0:
                    colour[j] = 1 - colour[i]
                    queue.append(j)
                    members.append(j)
                elif colour[j] == colour[i]:
                    bipartite = False
        members = np.array(members)
        if bipartite:
            components.append((members[colour[members] == 0], members[colour[members] == 1]))
        else:
            components.append((members,))
    return components


def classify_species(
    amplitudes_rad: np.ndarray,
    labels: tuple[str, str],
    *,
    positions_A: np.ndarray | None = None,
    max_bond_A: float | None = None,
) -> np.ndarray:
    """Split columns into two species by peak amplitude; the brighter get ``labels[0]``.

    Without positions each column is classified alone (exact 1D 2-means of the amplitudes).
    With ``positions_A`` and ``max_bond_A`` the bonds between the two species form a
    bipartite graph (the MoS2 honeycomb): each connected part is split into its two
    sublattices and the sublattice of higher mean amplitude gets ``labels[0]``. This holds
    where single columns differ too little to split (multislice phases of Mo and S2 are within
    ~10 % of each other); a part with an odd cycle, or a lone column, falls back to 2-means.
    """
    amplitudes = np.asarray(amplitudes_rad, dtype=np.float64)
    if amplitudes.ndim != 1 or amplitudes.size < 2 or not np.all(np.isfinite(amplitudes)):
        raise ValueError(f"amplitudes_rad must be ≥ 2 finite values, got shape "
                         f"{amplitudes.shape}: drop flagged columns (ok false) first")
    bright = _two_means(amplitudes)
    if positions_A is not None:
        positions = _check_positions(positions_A, "positions_A")
        if positions.shape[0] != amplitudes.size:
            raise ValueError(f"positions_A must have one row per amplitude "
                             f"({amplitudes.size}), got {positions.shape[0]}")
        if max_bond_A is None or not (math.isfinite(max_bond_A) and max_bond_A > 0):
            raise ValueError(f"max_bond_A must be a finite length > 0 Å with positions_A, "
                             f"got {max_bond_A}")
        for sides in _sublattices(positions, max_bond_A):
            if len(sides) == 2 and len(sides[0]) and len(sides[1]):
                a_brighter = amplitudes[sides[0]].mean() >= amplitudes[sides[1]].mean()
                bright[sides[0]] = a_brighter
                bright[sides[1]] = not a_brighter
    out = np.empty(amplitudes.size, dtype=np.asarray(labels).dtype)
    out[bright] = labels[0]
    out[~bright] = labels[1]
    return out


def bond_statistics(
    positions_A: np.ndarray,
    labels,
    *,
    pair: tuple[str, str] = ("Mo", "S2"),
    max_distance_A: float,
) -> BondStatistics:
    """Bond lengths (Å) from every ``pair[0]`` column to the ``pair[1]`` columns within
    ``max_distance_A``, and the angles (degrees) between every two bonds of one centre."""
    positions = _check_positions(positions_A, "positions_A")
    labels = _check_labels(labels, len(positions))
    if not (math.isfinite(max_distance_A) and max_distance_A > 0):
        raise ValueError(f"max_distance_A must be a finite length > 0 Å, got {max_distance_A}")
    centres = np.flatnonzero(labels == pair[0])
    partners = np.flatnonzero(labels == pair[1])
    distances, bonds, angles = [], [], []
    for c in centres:
        vectors = positions[partners] - positions[c]
        length = np.hypot(vectors[:, 0], vectors[:, 1])
        near = length <= max_distance_A
        distances.extend(length[near])
        bonds.extend((c, p) for p in partners[near])
        unit = vectors[near] / length[near, None]
        for i in range(len(unit)):
            for j in range(i + 1, len(unit)):
                cosine = np.clip(unit[i] @ unit[j], -1.0, 1.0)
                angles.append(math.degrees(math.acos(cosine)))
    if not distances:
        raise ValueError(f"no {pair[0]}–{pair[1]} bond shorter than max_distance_A "
                         f"({max_distance_A} Å): check the labels or raise max_distance_A")
    distances = np.asarray(distances)
    angles = np.asarray(angles, dtype=np.float64)
    return BondStatistics(
        pair=tuple(pair),
        distances_A=distances,
        bonds=np.asarray(bonds, dtype=np.int64).reshape(-1, 2),
        angles_deg=angles,
        distance_mean_A=float(distances.mean()),
        distance_std_A=float(distances.std()),
        angle_mean_deg=float(angles.mean()) if angles.size else math.nan,
        angle_std_deg=float(angles.std()) if angles.size else math.nan,
    )


def _initial_basis(reference: np.ndarray) -> np.ndarray:
    """Two shortest non-parallel lattice vectors, each averaged over its parallel copies."""
    diff = reference[None, :, :] - reference[:, None, :]
    length = np.hypot(diff[..., 0], diff[..., 1])
    np.fill_diagonal(length, np.inf)
    nearest = float(np.median(length.min(axis=1)))
    candidates = diff[length < 1.25 * nearest]
    cos_parallel = math.cos(math.radians(15.0))
    basis = []
    for _ in range(2):
        if len(candidates) == 0:
            raise ValueError("the reference columns do not span two lattice directions: "
                             "analyse a larger region")
        v0 = candidates[0]
        cos = (candidates @ v0) / (np.hypot(*candidates.T) * np.hypot(*v0))
        parallel = np.abs(cos) > cos_parallel
        basis.append(np.mean(candidates[parallel] * np.sign(cos[parallel])[:, None], axis=0))
        candidates = candidates[~parallel]
    return np.array(basis)


def lattice_displacements(
    positions_A: np.ndarray, labels, *, reference: str | None = None
) -> LatticeFit:
    """Fit ``r = origin + n·basis + offset[species]`` to all columns; return the departures.

    The basis starts from the shortest vectors between ``reference`` columns (default: the most
    common label); each column gets the cell index that rounds its coordinates in that basis,
    and origin, basis and offsets follow by linear least squares (twice, re-indexing between).
    """
    positions = _check_positions(positions_A, "positions_A")
    labels = _check_labels(labels, len(positions))
    species, counts = np.unique(labels, return_counts=True)
    if reference is None:
        reference = str(species[np.argmax(counts)])
    ref = labels == reference
    if np.count_nonzero(ref) < 3:
        raise ValueError(f"lattice_displacements needs ≥ 3 columns of the reference species "
                         f"{reference!r}, got {int(np.count_nonzero(ref))}: analyse a larger "
                         "region or pick another reference")
    others = [str(s) for s in species if s != reference]
    n_params = 6 + 2 * len(others)
    if 2 * len(positions) <= n_params:
        raise ValueError(f"lattice_displacements needs more than {n_params // 2} columns for "
                         f"{len(species)} species, got {len(positions)}")
    basis = _initial_basis(positions[ref])
    origin = positions[np.flatnonzero(ref)[0]]
    offsets = {reference: np.zeros(2)}
    for _ in range(2):
        frac = np.linalg.solve(basis.T, (positions - origin).T).T
        shift = np.zeros_like(frac)
        for s in others:
            mine = labels == s
            # circular mean of the fractional coordinates: the species' offset in the cell
            mean = np.angle(np.mean(np.exp(2j * np.pi * frac[mine]), axis=0)) / (2 * np.pi)
            shift[mine] = mean
        indices = np.rint(frac - shift).astype(np.int64)
        design = np.zeros((len(positions), 2, n_params))
        design[:, 0, 0] = design[:, 1, 1] = 1.0
        for axis in range(2):
            design[:, axis, 2 + axis] = indices[:, 0]
            design[:, axis, 4 + axis] = indices[:, 1]
        for k, s in enumerate(others):
            mine = labels == s
            design[mine, 0, 6 + 2 * k] = design[mine, 1, 7 + 2 * k] = 1.0
        solution, *_ = np.linalg.lstsq(design.reshape(-1, n_params), positions.ravel(),
                                       rcond=None)
        origin = solution[:2]
        basis = np.array([solution[2:4], solution[4:6]])
        offsets = {reference: np.zeros(2)}
        offsets.update({s: solution[6 + 2 * k: 8 + 2 * k] for k, s in enumerate(others)})
    displacements = positions - (design.reshape(-1, n_params) @ solution).reshape(-1, 2)
    return LatticeFit(
        origin_A=origin,
        basis_A=basis,
        offsets_A=offsets,
        indices=indices,
        displacements_A=displacements,
        rms_A=float(np.sqrt(np.mean(np.sum(displacements**2, axis=1)))),
    )


# -- entry point -----------------------------------------------------------------------------


def precision_analysis(
    phase: np.ndarray,
    pixel_size_A: float,
    origin_A,
    *,
    guesses_A: np.ndarray | None = None,
    options: PrecisionOptions | None = None,
) -> PrecisionReport:
    """Find, fit and classify the columns of ``phase`` (rad); measure bonds and lattice order.

    ``guesses_A`` (e.g. an atomic model) replaces the peak search. Every column of the image is
    fitted (so that each has its neighbours' tails removed); only the successful fits inside the
    options' region are measured.
    """
    options = PrecisionOptions() if options is None else options
    phase = _check_phase(phase)
    pixel, origin = _check_frame(pixel_size_A, origin_A)
    if guesses_A is None:
        guesses = find_column_guesses(phase, pixel, origin, options.min_separation_A,
                                      threshold_fraction=options.threshold_fraction)
    else:
        guesses = _check_positions(guesses_A, "guesses_A")
    fit = fit_columns(phase, pixel, origin, guesses, options=options.fit)
    inside = np.ones(len(guesses), dtype=bool)
    if options.region_lo_A is not None:
        lo, hi = np.asarray(options.region_lo_A), np.asarray(options.region_hi_A)
        inside = np.all((guesses >= lo) & (guesses <= hi), axis=1)
    use = fit.ok & inside
    n_ok = int(np.count_nonzero(use))
    if n_ok < 6:
        raise ValueError(f"only {n_ok} of {int(inside.sum())} columns in the region were fitted "
                         "(need ≥ 6): enlarge the region, lower threshold_fraction or check "
                         "pixel_size_A")
    positions = fit.positions_A[use]
    amplitudes = fit.amplitudes_rad[use]
    labels = classify_species(amplitudes, options.pair, positions_A=positions,
                              max_bond_A=options.max_bond_A)
    bonds = bond_statistics(positions, labels, pair=options.pair,
                            max_distance_A=options.max_bond_A)
    lattice = lattice_displacements(positions, labels, reference=options.pair[0])
    names, counts = np.unique(labels, return_counts=True)
    return PrecisionReport(
        pair=tuple(options.pair),
        n_columns=n_ok,
        n_flagged=int(inside.sum()) - n_ok,
        species_counts=tuple((str(s), int(c)) for s, c in zip(names, counts, strict=True)),
        n_bonds=len(bonds.distances_A),
        distance_mean_pm=100.0 * bonds.distance_mean_A,
        distance_std_pm=100.0 * bonds.distance_std_A,
        n_angles=len(bonds.angles_deg),
        angle_mean_deg=bonds.angle_mean_deg,
        angle_std_deg=bonds.angle_std_deg,
        displacement_rms_pm=100.0 * lattice.rms_A,
        lattice_basis_A=tuple(tuple(float(v) for v in row) for row in lattice.basis_A),
        positions_A=readonly(positions, copy=True),
        labels=readonly(labels, copy=True),
        amplitudes_rad=readonly(amplitudes, copy=True),
        displacements_A=readonly(lattice.displacements_A, copy=True),
        distances_A=readonly(bonds.distances_A, copy=True),
        angles_deg=readonly(bonds.angles_deg, copy=True),
    )
