"""The precision analysis (DESIGN §4.7) recovers known column positions, bonds and displacements.

Ground truth: analytic MoS2 phase images (:func:`icgd_core.simulate.lattice.phase_rad`, or a sum
of Gaussians at displaced columns), whose columns are exactly the 2D Gaussians the fit models.
The joint fit (neighbours' tails subtracted) is then exact up to the bias that columns beyond
the image edge leave on its border, so fitted positions at least 3 Å inside the image are held
to 1e-3 Å (0.1 pm, 1/200 of a pixel; the interior converges to ~1e-5 Å in 4 passes).

MoS2 geometry: projected Mo–S2 distance d = a/√3 = 1.82442 Å (a = 3.16 Å), S2–Mo–S2 angle 120°.
With independent random displacements of σ per axis on every column, a bond changes by the
difference of its two ends projected on it (first order; the transverse term is σ²/d ≈ 2e-4 Å),
so its std is √2·σ; an angle between two bonds of one Mo changes by
(δS_b·n_b − δS_a·n_a − δMo·(n_b − n_a))/d with n the bond normals 120° apart, so its std is
√(1 + 1 + |n_b − n_a|²)·σ/d = √5·σ/d rad.
"""

import json
import math

import numpy as np
import pytest

from icgd_core.analysis import (
    ColumnFitOptions,
    PrecisionOptions,
    bond_statistics,
    classify_species,
    find_column_guesses,
    fit_columns,
    lattice_displacements,
    precision_analysis,
    weak_phase_rad,
)
from icgd_core.config import ReconstructionConfig
from icgd_core.io import rotation_matrix
from icgd_core.simulate import ErrorCase
from icgd_core.simulate.lattice import CrystalParams, column_positions, phase_rad
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import reconstruct

CRYSTAL = CrystalParams()
A = CRYSTAL.lattice_constant_A
BOND_A = A / math.sqrt(3.0)
POSITION_TOL_A = 1e-3
INSET_A = 3.0


def _grid(n: int, pixel_A: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(n, n, 2)`` Å of an image centred on the origin, and its origin."""
    origin = np.full(2, -(n // 2) * pixel_A)
    iy, ix = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    return origin + np.stack([iy, ix], axis=-1) * pixel_A, origin


def _gaussian_phase(points_A, positions_A, species) -> np.ndarray:
    """Σ_j φ_j exp(−|r − r_j|²/2σ²) with the crystal's peaks and width."""
    peaks = np.where(species == "Mo", CRYSTAL.mo_phase_rad, CRYSTAL.s2_phase_rad)
    out = np.zeros(points_A.shape[:-1])
    for r, peak in zip(positions_A, peaks, strict=True):
        d2 = np.sum((points_A - r) ** 2, axis=-1)
        out += peak * np.exp(-d2 / (2 * CRYSTAL.column_sigma_A**2))
    return out


def _interior(positions_A, origin, n, pixel_A, inset_A=INSET_A) -> np.ndarray:
    lo = origin + inset_A
    hi = origin + (n - 1) * pixel_A - inset_A
    return np.all((positions_A >= lo) & (positions_A <= hi), axis=1)


@pytest.mark.parametrize(
    ("pixel_A", "n", "rotation_deg"), [(0.2, 80, 0.0), (0.34, 48, 17.0)],
    ids=["0.2A", "0.34A-rotated"],
)
def test_perfect_lattice_recovered(pixel_A, n, rotation_deg):
    crystal = CrystalParams(rotation_deg=rotation_deg, origin_A=(0.11, -0.07))
    points, origin = _grid(n, pixel_A)
    phase = phase_rad(points, crystal)
    hi = origin + (n - 1) * pixel_A
    truth, species = column_positions(crystal, tuple(origin), tuple(hi))

    fit = fit_columns(phase, pixel_A, origin, truth)
    inner = _interior(truth, origin, n, pixel_A)
    assert inner.sum() >= 12
    assert fit.ok[inner].all()
    np.testing.assert_allclose(fit.positions_A[inner], truth[inner], atol=POSITION_TOL_A)
    # the fitted peaks are the model's (the neighbours' tails are removed)
    peaks = np.where(species == "Mo", crystal.mo_phase_rad, crystal.s2_phase_rad)
    np.testing.assert_allclose(fit.amplitudes_rad[inner], peaks[inner], atol=0.01)

    # without an atomic model: peak search, classification, bonds, lattice
    lo_region, hi_region = origin + INSET_A, hi - INSET_A
    options = PrecisionOptions(region_lo_A=tuple(lo_region), region_hi_A=tuple(hi_region))
    report = precision_analysis(phase, pixel_A, origin, options=options)
    in_region = np.all((truth >= lo_region) & (truth <= hi_region), axis=1)
    assert report.n_flagged == 0
    assert dict(report.species_counts) == {
        "Mo": int(np.sum(in_region & (species == "Mo"))),
        "S2": int(np.sum(in_region & (species == "S2"))),
    }
    assert report.distance_mean_pm == pytest.approx(100 * BOND_A, abs=0.1)
    assert report.distance_std_pm < 0.1
    assert report.n_angles >= 6
    assert report.angle_mean_deg == pytest.approx(120.0, abs=0.05)
    assert report.angle_std_deg < 0.05
    assert report.displacement_rms_pm < 0.1
    # the fitted basis has the lattice constant and the crystal's orientation
    basis = np.asarray(report.lattice_basis_A)
    np.testing.assert_allclose(np.hypot(basis[:, 0], basis[:, 1]), A, atol=1e-3)
    a1 = rotation_matrix(rotation_deg) @ np.array([0.0, A])
    angles = np.degrees(np.arctan2(basis[:, 0] * a1[1] - basis[:, 1] * a1[0], basis @ a1))
    off_lattice = (angles + 30.0) % 60.0 - 30.0  # a hexagonal lattice vector is at k·60°
    np.testing.assert_allclose(off_lattice, 0.0, atol=0.01)
    json.dumps(report.as_dict())


def _lattice_design(positions_A, species) -> np.ndarray:
    """Design matrix ``(2M, 8)`` of ``origin + n·basis + offset[S2]`` for the unrotated crystal,
    with the cell indices taken from the known ideal positions."""
    v = positions_A[:, 0] / (A * math.sqrt(3) / 2)
    u = positions_A[:, 1] / A - 0.5 * v
    s2 = species == "S2"
    n1 = np.rint(u - s2 / 3.0)
    n2 = np.rint(v - s2 / 3.0)
    design = np.zeros((len(positions_A), 2, 8))
    for axis in range(2):
        design[:, axis, axis] = 1.0
        design[:, axis, 2 + axis] = n1
        design[:, axis, 4 + axis] = n2
        design[:, axis, 6 + axis] = s2
    return design.reshape(-1, 8)


def test_injected_displacements_recovered():
    sigma_A = 0.02
    pixel_A, n = 0.2, 100
    points, origin = _grid(n, pixel_A)
    hi = origin + (n - 1) * pixel_A
    ideal, species = column_positions(CRYSTAL, tuple(origin - 1.0), tuple(hi + 1.0))
    rng = np.random.default_rng(11)
    delta = rng.normal(0.0, sigma_A, ideal.shape)
    inner = _interior(ideal, origin, n, pixel_A)
    # no ideal lattice can absorb the displacements of the analysed columns
    design = _lattice_design(ideal[inner], species[inner])
    d = delta[inner].ravel()
    d -= design @ np.linalg.lstsq(design, d, rcond=None)[0]
    delta[inner] = d.reshape(-1, 2)
    truth = ideal + delta
    phase = _gaussian_phase(points, truth, species)

    visible = np.all((truth >= origin) & (truth <= hi), axis=1)
    fit = fit_columns(phase, pixel_A, origin, truth[visible])
    fitted = np.full_like(truth, np.nan)
    fitted[visible] = fit.positions_A
    assert np.all(np.isfinite(fitted[inner]))
    np.testing.assert_allclose(fitted[inner], truth[inner], atol=POSITION_TOL_A)

    lattice = lattice_displacements(fitted[inner], species[inner], reference="Mo")
    np.testing.assert_allclose(lattice.displacements_A, delta[inner], atol=POSITION_TOL_A)
    expected_rms = np.sqrt(np.mean(np.sum(delta[inner] ** 2, axis=1)))
    assert lattice.rms_A == pytest.approx(expected_rms, abs=POSITION_TOL_A)
    np.testing.assert_allclose(np.hypot(*lattice.basis_A.T), A, atol=0.01)

    measured = bond_statistics(fitted[inner], species[inner], max_distance_A=2.5)
    exact = bond_statistics(truth[inner], species[inner], max_distance_A=2.5)
    assert len(measured.distances_A) >= 40
    assert measured.distance_mean_A == pytest.approx(exact.distance_mean_A, abs=POSITION_TOL_A)
    assert measured.distance_std_A == pytest.approx(exact.distance_std_A, abs=POSITION_TOL_A)
    assert measured.angle_std_deg == pytest.approx(exact.angle_std_deg, abs=0.05)
    # sampling error of a std over N ≈ 60 correlated samples ≈ 1/√(2N) ≈ 9 %: allow 30 %
    assert measured.distance_std_A == pytest.approx(math.sqrt(2) * sigma_A, rel=0.3)
    assert measured.angle_std_deg == pytest.approx(
        math.degrees(math.sqrt(5) * sigma_A / BOND_A), rel=0.3
    )
    assert measured.distance_mean_A == pytest.approx(BOND_A, abs=3 * sigma_A / 5)
    assert measured.angle_mean_deg == pytest.approx(120.0, abs=0.5)


def test_unreliable_columns_flagged():
    pixel_A, n = 0.2, 60
    points, origin = _grid(n, pixel_A)
    phase = phase_rad(points, CRYSTAL)
    guesses = np.array([
        [0.0, 0.0],  # a Mo column, well inside
        origin + 0.3,  # window leaves the image
        [0.0, 0.6],  # 0.6 Å from the Mo column: the fit runs off to it (> max_shift 0.5 Å)
    ])
    fit = fit_columns(phase, pixel_A, origin, guesses, options=ColumnFitOptions())
    assert fit.ok.tolist() == [True, False, False]
    assert np.all(np.isnan(fit.positions_A[1:]))
    assert np.all(np.isnan(fit.amplitudes_rad[1:]))
    # a flat image has no column: no peak rises min_amplitude_rad above the background
    flat = fit_columns(np.zeros((40, 40)), pixel_A, (0.0, 0.0), [[4.0, 4.0]])
    assert not flat.ok[0]


def test_peak_search_and_classification():
    pixel_A, n = 0.25, 64
    points, origin = _grid(n, pixel_A)
    phase = phase_rad(points, CRYSTAL)
    guesses = find_column_guesses(phase, pixel_A, origin, 1.2)
    hi = origin + (n - 1) * pixel_A
    truth, species = column_positions(CRYSTAL, tuple(origin), tuple(hi))
    # every guess is a column, within half a pixel diagonal; every column off the border found
    distance = np.linalg.norm(guesses[:, None] - truth[None], axis=-1)
    half_diagonal = pixel_A / math.sqrt(2) + 1e-9
    assert np.all(distance.min(axis=1) <= half_diagonal)
    inside = np.all((truth >= origin + pixel_A) & (truth <= hi - pixel_A), axis=1)
    assert np.all(distance[:, inside].min(axis=0) <= half_diagonal)
    assert len(guesses) <= len(truth)
    # per column: clusters 0.2 rad apart split exactly
    jitter = 0.01 * np.cos(np.arange(len(species)))
    labels = classify_species(np.where(species == "Mo", 0.55, 0.35) + jitter, ("Mo", "S2"))
    assert labels.tolist() == species.tolist()
    # by sublattice: Mo only 3 % brighter, with column-to-column spread larger than that
    # (as in multislice data), is still told apart by the sublattice means
    rng = np.random.default_rng(5)
    close = np.where(species == "Mo", 0.75, 0.73) + rng.normal(0.0, 0.02, len(species))
    assert classify_species(close, ("Mo", "S2")).tolist() != species.tolist()
    by_lattice = classify_species(close, ("Mo", "S2"), positions_A=truth, max_bond_A=2.5)
    assert by_lattice.tolist() == species.tolist()


def test_weak_phase_does_not_wrap():
    phase = np.full((8, 8), 0.1)
    phase[3, 3] = 0.6
    obj = np.exp(1j * (phase + 3.1))  # a global phase near π would wrap the columns
    recovered = weak_phase_rad(obj)
    assert np.ptp(recovered) == pytest.approx(0.5, abs=1e-6)


def test_bad_input_is_rejected():
    points, origin = _grid(40, 0.25)
    phase = phase_rad(points, CRYSTAL)
    guesses = np.array([[0.0, 0.0]])
    bad = phase.copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match="phase holds 1 non-finite"):
        precision_analysis(bad, 0.25, origin)
    with pytest.raises(ValueError, match="phase must be a 2D image"):
        fit_columns(phase[None], 0.25, origin, guesses)
    with pytest.raises(ValueError, match="phase must be real"):
        fit_columns(np.exp(1j * phase), 0.25, origin, guesses)
    with pytest.raises(ValueError, match="pixel_size_A must be"):
        fit_columns(phase, 0.0, origin, guesses)
    with pytest.raises(ValueError, match="origin_A must be"):
        fit_columns(phase, 0.25, (0.0, 0.0, 0.0), guesses)
    with pytest.raises(ValueError, match=r"guesses_A must be an \(M, 2\)"):
        fit_columns(phase, 0.25, origin, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="labels must give one species"):
        bond_statistics(np.zeros((4, 2)), ["Mo"] * 3, max_distance_A=2.5)
    with pytest.raises(ValueError, match="no Mo–S2 bond"):
        bond_statistics(np.array([[0.0, 0.0], [5.0, 0.0]]), ["Mo", "S2"], max_distance_A=2.5)
    with pytest.raises(ValueError, match="needs ≥ 3 columns of the reference"):
        lattice_displacements(np.array([[0.0, 0.0], [0.0, 3.16]]), ["Mo", "Mo"])
    with pytest.raises(ValueError, match="columns in the region were fitted"):
        precision_analysis(phase, 0.25, origin, options=PrecisionOptions(
            region_lo_A=(-1.0, -1.0), region_hi_A=(1.0, 1.0)))
    with pytest.raises(ValueError, match="window_radius_A must be"):
        ColumnFitOptions(window_radius_A=-1.0)
    with pytest.raises(ValueError, match="max_shift_A"):
        ColumnFitOptions(window_radius_A=0.5, max_shift_A=0.8)
    with pytest.raises(ValueError, match="region_lo_A and region_hi_A"):
        PrecisionOptions(region_lo_A=(0.0, 0.0))
    with pytest.raises(ValueError, match="pair must be two different"):
        PrecisionOptions(pair=("Mo", "Mo"))


def test_reconstruction_bond_length(make_simulation):
    """A short ePIE reconstruction (noise-free, true positions) keeps the Mo–S2 distance.

    Tolerance 1 % (1.8 pm): 30 iterations do not converge the object fully and its 0.34 Å pixels
    carry the 0.7 Å resolution of ptychography at 30 mrad (λ/2α), so the column shapes are not
    the model's Gaussians; the bias this leaves is far below 1 %, while a wrong pixel size,
    origin or species assignment would miss by more than 10 %.
    """
    sim = make_simulation(ErrorCase.NONE)
    dataset = dataset_from_simulation(sim)
    base = json.loads(sim.to_config().model_dump_json())
    base.update(mode="none", schedule={"A": 30, "B": 30, "C": 30, "final": 0},
                calibration={"enabled": False})
    result = reconstruct(dataset, ReconstructionConfig.model_validate(base))
    scan = result.positions_final_A
    # the probe (radius ≈ 1.5 Å at 30 mrad) reconstructs the object a little beyond the scan
    lo, hi = scan.min(axis=0) - 1.5, scan.max(axis=0) + 1.5
    options = PrecisionOptions(region_lo_A=tuple(lo), region_hi_A=tuple(hi))
    report = precision_analysis(weak_phase_rad(result.object), result.pixel_size_A,
                                result.object_origin_A, options=options)
    assert report.n_columns >= 6
    assert report.distance_mean_pm == pytest.approx(100 * BOND_A, rel=0.01)
    assert report.angle_mean_deg == pytest.approx(120.0, abs=1.5)
    # each fitted column is a model column of the same species, within a third of a pixel
    truth, species = column_positions(CRYSTAL, tuple(lo - 2.0), tuple(hi + 2.0))
    distance = np.linalg.norm(report.positions_A[:, None] - truth[None], axis=-1)
    nearest = distance.argmin(axis=1)
    assert np.all(distance.min(axis=1) < result.pixel_size_A / 3)
    assert report.labels.tolist() == species[nearest].tolist()
