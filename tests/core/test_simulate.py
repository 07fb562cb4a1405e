"""The simulator: error fields of the requested classes and magnitudes, physics of the patterns."""

import dataclasses
import json

import h5py
import numpy as np
import pytest

from icgd.cli import main
from icgd_core.config import ConfigError, DataConfig, check_geometry
from icgd_core.fft import fft2
from icgd_core.io import load_dataset, raster_positions, rotation_matrix
from icgd_core.physics import shift_ramps
from icgd_core.simulate import (
    CrystalParams,
    ErrorCase,
    ScanErrorParams,
    SimulationParams,
    column_positions,
    diffraction_patterns,
    phase_rad,
    scan_errors,
    simulate,
)

CENTRE = (0.0, 0.0)


def _errors(case, scan_shape=(32, 32), seed=0, params=None):
    params = ScanErrorParams() if params is None else params
    nominal = raster_positions(scan_shape, 0.3)
    errs = scan_errors(case, nominal, scan_shape, CENTRE, params, np.random.default_rng(seed))
    return nominal, errs, errs.apply(nominal)


# ---- the raster -------------------------------------------------------------------------------
def test_raster_is_centred_row_major_with_x_fast():
    pos = raster_positions((3, 4), 0.5)
    np.testing.assert_allclose(pos.mean(axis=0), 0.0, atol=1e-15)
    np.testing.assert_allclose(pos[1] - pos[0], [0.0, 0.5])  # x (column 1) is fast
    np.testing.assert_allclose(pos[4] - pos[0], [0.5, 0.0])
    rotated = raster_positions((3, 4), 0.5, rotation_deg=30.0, centre_A=(1.0, 2.0))
    np.testing.assert_allclose(rotated, pos @ rotation_matrix(30.0).T + [1.0, 2.0])


# ---- error fields -----------------------------------------------------------------------------
def test_none_leaves_the_raster():
    nominal, _, true = _errors(ErrorCase.NONE)
    np.testing.assert_array_equal(true, nominal)


def test_compression_scales_about_the_centre():
    nominal, _, true = _errors(ErrorCase.COMPRESS)
    np.testing.assert_allclose(true - CENTRE, 0.95 * (nominal - CENTRE), atol=1e-14)


def test_shear_moves_x_by_gamma_y():
    nominal, _, true = _errors(ErrorCase.SHEAR)
    np.testing.assert_allclose(true[:, 0], nominal[:, 0], atol=1e-14)
    np.testing.assert_allclose(true[:, 1], nominal[:, 1] + 0.03 * nominal[:, 0], atol=1e-14)


def test_rotation_keeps_distances_and_turns_by_two_degrees():
    nominal, _, true = _errors(ErrorCase.ROTATION)
    np.testing.assert_allclose(np.linalg.norm(true, axis=1), np.linalg.norm(nominal, axis=1))
    angle = np.arctan2(true[:, 0], true[:, 1]) - np.arctan2(nominal[:, 0], nominal[:, 1])
    angle = (angle + np.pi) % (2 * np.pi) - np.pi
    # R = [[c, -s], [s, c]] on (y, x) turns the x axis toward -y: atan2(y, x) falls by θ
    # (counter-clockwise in an image displayed with y down)
    np.testing.assert_allclose(angle, -np.deg2rad(2.0), atol=1e-12)


def test_flags_and_skips_shift_whole_rows_by_the_requested_magnitudes():
    nominal, errs, true = _errors(ErrorCase.FLAGS_SKIPS, scan_shape=(40, 32))
    d = (true - nominal).reshape(40, 32, 2)
    assert len(errs.flag_rows) == len(errs.skip_rows) == 4  # 10 % of 40 rows each
    assert not set(errs.flag_rows) & set(errs.skip_rows)
    for row, shift in zip(errs.flag_rows, errs.flag_shifts_A, strict=True):
        np.testing.assert_allclose(d[row, :, 1], shift)
        np.testing.assert_array_equal(d[row, :, 0], 0.0)
        assert 0.2 <= abs(shift) <= 0.5
    for row, shift in zip(errs.skip_rows, errs.skip_shifts_A, strict=True):
        np.testing.assert_allclose(d[row, :, 0], shift)
        np.testing.assert_array_equal(d[row, :, 1], 0.0)
        assert 0.2 <= abs(shift) <= 0.5
    others = sorted(set(range(40)) - set(errs.flag_rows) - set(errs.skip_rows))
    np.testing.assert_array_equal(d[others], 0.0)


def test_gaussian_displacement_along_x_peaks_at_the_centre():
    nominal, _, true = _errors(ErrorCase.GAUSSIAN)
    d = true - nominal
    np.testing.assert_array_equal(d[:, 0], 0.0)
    r2 = np.sum(nominal**2, axis=1)
    np.testing.assert_allclose(d[:, 1], 0.5 * np.exp(-r2 / (2 * 7.0**2)), atol=1e-14)
    # the four points nearest the centre are 0.15·√2 Å away: 0.5·exp(-0.045/98) Å
    assert d[:, 1].max() == pytest.approx(0.5 * np.exp(-0.045 / 98), rel=1e-9)


def test_jitter_has_the_requested_sigma():
    nominal, _, true = _errors(ErrorCase.NOISE, scan_shape=(64, 64))
    d = true - nominal
    n = d.shape[0]
    # sample std of n normal draws: relative standard error 1/sqrt(2n); allow 4 of them
    np.testing.assert_allclose(d.std(axis=0), 0.1, rtol=4 / np.sqrt(2 * n))
    np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=4 * 0.1 / np.sqrt(n))


def test_mixture_is_the_sum_of_the_classes_with_the_same_draws():
    nominal, mix, true = _errors(ErrorCase.MIXTURE, seed=5)
    _, line, _ = _errors(ErrorCase.FLAGS_SKIPS, seed=5)
    _, noise, _ = _errors(ErrorCase.NOISE, seed=5)
    _, gauss, _ = _errors(ErrorCase.GAUSSIAN, seed=5)
    expected_matrix = rotation_matrix(2.0) @ np.array([[1.0, 0.0], [0.03, 1.0]]) * 0.95
    np.testing.assert_allclose(mix.matrix, expected_matrix, atol=1e-15)
    # the shared multislice data used the same affine convention
    np.testing.assert_allclose(
        mix.matrix, [[0.94842665, -0.03315452], [0.06163716, 0.94942129]], atol=1e-8
    )
    np.testing.assert_array_equal(mix.line_A, line.line_A)
    np.testing.assert_array_equal(mix.jitter_A, noise.jitter_A)
    np.testing.assert_array_equal(mix.smooth_A, gauss.smooth_A)
    expected = nominal @ expected_matrix.T + line.line_A + gauss.smooth_A + noise.jitter_A
    np.testing.assert_allclose(true, expected, atol=1e-14)


def test_error_params_are_validated():
    with pytest.raises(ValueError, match="line_shift"):
        ScanErrorParams(line_shift_min_A=0.6, line_shift_max_A=0.5)
    with pytest.raises(ValueError, match="jitter_sigma_A"):
        ScanErrorParams(jitter_sigma_A=-1.0)
    with pytest.raises(ValueError, match="scan"):
        scan_errors(
            ErrorCase.NONE,
            np.zeros((5, 2)),
            (2, 2),
            CENTRE,
            ScanErrorParams(),
            np.random.default_rng(0),
        )


# ---- the object -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "crystal",
    [
        CrystalParams(),
        CrystalParams(rotation_deg=17.0, origin_A=(0.4, -1.1), column_sigma_A=0.7),
        CrystalParams(flake_radius_A=5.0),
    ],
)
def test_lattice_phase_equals_the_brute_force_sum_over_columns(crystal):
    rng = np.random.default_rng(3)
    points = rng.uniform(-6, 6, size=(400, 2))
    cols, species = column_positions(crystal, (-12, -12), (12, 12))
    peaks = np.where(species == "Mo", crystal.mo_phase_rad, crystal.s2_phase_rad)
    d2 = np.sum((points[:, None, :] - cols[None]) ** 2, axis=-1)
    brute = np.sum(peaks * np.exp(-d2 / (2 * crystal.column_sigma_A**2)), axis=1)
    np.testing.assert_allclose(phase_rad(points, crystal), brute, atol=1e-7)


def test_lattice_is_periodic_with_mo_and_s2_peaks():
    c = CrystalParams()
    a = c.lattice_constant_A
    a1, a2 = np.array([0.0, a]), np.array([a * np.sqrt(3) / 2, a / 2])
    points = np.random.default_rng(4).uniform(-5, 5, size=(200, 2))
    np.testing.assert_allclose(phase_rad(points + a1, c), phase_rad(points, c), atol=1e-12)
    np.testing.assert_allclose(phase_rad(points - 3 * a2, c), phase_rad(points, c), atol=1e-12)
    # neighbours 1.82 Å away add exp(-1.82²/(2·0.4²)) ≈ 3e-5 of their peak
    assert phase_rad(np.zeros(2), c) == pytest.approx(0.55, abs=1e-3)
    assert phase_rad((a1 + a2) / 3, c) == pytest.approx(0.35, abs=1e-3)
    assert np.linalg.norm((a1 + a2) / 3) == pytest.approx(a / np.sqrt(3))


# ---- patterns ---------------------------------------------------------------------------------
def test_noise_free_patterns_sum_to_one(sim_mixture_24):
    sums = sim_mixture_24.patterns.sum(axis=(2, 3), dtype=np.float64)
    # a phase object keeps the norm (Parseval) and the periodic window loses nothing
    np.testing.assert_allclose(sums, 1.0, atol=1e-5)
    assert sim_mixture_24.patterns.dtype == np.float32
    assert sim_mixture_24.patterns.shape == (24, 24, 64, 64)


def test_poisson_patterns_sum_to_the_dose(sim_mixture_24_dose, sim_mixture_24):
    ne = 1e5 * 0.3**2
    assert sim_mixture_24_dose.params.electrons_per_position == pytest.approx(ne)
    sums = sim_mixture_24_dose.patterns.sum(axis=(2, 3), dtype=np.float64).ravel()
    n = sums.size
    # each sum is Poisson(ne): mean within 5 standard errors, variance ratio within 5 of its
    # standard errors sqrt(2/(n-1))
    assert abs(sums.mean() - ne) < 5 * np.sqrt(ne / n)
    assert abs(sums.var(ddof=1) / ne - 1) < 5 * np.sqrt(2 / (n - 1))
    counts = sim_mixture_24_dose.patterns
    np.testing.assert_array_equal(counts, np.round(counts))
    # same positions as the noise-free run with the same seed
    np.testing.assert_array_equal(
        sim_mixture_24_dose.positions_true_A, sim_mixture_24.positions_true_A
    )
    np.testing.assert_allclose(np.sum(np.abs(sim_mixture_24_dose.probe_true) ** 2), ne, rtol=1e-5)


def test_vacuum_pattern_is_the_probe_spectrum():
    # A 3 Å flake at the scan centre; the outer positions (±30 Å) see vacuum in their whole
    # 22 Å window.
    params = SimulationParams(
        scan_shape=(1, 3), scan_step_A=30.0, crystal=CrystalParams(flake_radius_A=3.0)
    )
    sim = simulate(ErrorCase.NONE, params, np.random.default_rng(0))
    vacuum = np.fft.fftshift(np.abs(fft2(sim.probe_true.astype(np.complex128))) ** 2)
    np.testing.assert_allclose(sim.patterns[0, 0], vacuum, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(sim.patterns[0, 2], vacuum, rtol=1e-5, atol=1e-9)
    # the bright-field disc is centred on the zero frequency at (K//2, K//2)
    yy, xx = np.mgrid[:64, :64]
    centroid = [np.sum(yy * sim.patterns[0, 0]), np.sum(xx * sim.patterns[0, 0])]
    np.testing.assert_allclose(np.array(centroid) / sim.patterns[0, 0].sum(), 32.0, atol=1e-4)
    # the flake scatters: the centre pattern differs by far more than round-off
    assert np.abs(sim.patterns[0, 1] - vacuum).sum() > 0.05


def test_patterns_equal_the_gridded_forward_model(sim_mixture_24):
    sim = sim_mixture_24
    k, dx = sim.params.detector_px, sim.pixel_size_A
    origin = np.asarray(sim.object_origin_A)
    probe = sim.probe_true.astype(np.complex128)
    # 1) at a position on an object pixel the two routes sample the same points
    c = np.array([40, 37])
    r = origin + c * dx
    direct = diffraction_patterns(r[None], sim.probe_true, dx, sim.params.crystal)[0]
    window = sim.object_true[c[0] - k // 2 : c[0] + k // 2, c[1] - k // 2 : c[1] + k // 2]
    gridded = np.fft.fftshift(np.abs(fft2(probe * window)) ** 2)
    np.testing.assert_allclose(direct, gridded, rtol=1e-4, atol=1e-9)
    # 2) at the true positions the engine's route (integer window, sub-pixel probe ramp, see
    # icgd_core.conventions) agrees to the object's band limit: σ = 0.4 Å columns keep
    # exp(-2π²σ²k²) ≈ 1e-3 at the window's Nyquist frequency
    patterns = sim.patterns.reshape(-1, k, k)
    for n in range(0, patterns.shape[0], 37):
        cpos = (sim.positions_true_A[n] - origin) / dx
        f = np.floor(cpos).astype(int)
        win = sim.object_true[f[0] - k // 2 : f[0] - k // 2 + k, f[1] - k // 2 : f[1] - k // 2 + k]
        shifted = np.fft.ifft2(fft2(probe) * shift_ramps((cpos - f)[None], k)[0], norm="ortho")
        model = np.fft.fftshift(np.abs(fft2(shifted * win)) ** 2)
        assert np.abs(model - patterns[n]).sum() / patterns[n].sum() < 2e-3


def test_object_grid_covers_every_window(sim_mixture_24):
    sim = sim_mixture_24
    k = sim.params.detector_px
    for pos in (sim.positions_nominal_A, sim.positions_true_A):
        c = np.floor((pos - np.asarray(sim.object_origin_A)) / sim.pixel_size_A).astype(int)
        assert (c - k // 2).min() >= 0
        assert np.all(c - k // 2 + k <= np.array(sim.object_true.shape))
    phase = np.angle(sim.object_true)
    assert 0.3 < phase.max() < 0.6
    assert phase.min() > -1e-6
    assert sim.object_true.dtype == np.complex64


def test_simulation_is_deterministic_for_a_seed():
    params = SimulationParams(scan_shape=(6, 6), detector_px=48, dose_e_per_A2=1e4)
    a = simulate(ErrorCase.MIXTURE, params, np.random.default_rng(11))
    b = simulate(ErrorCase.MIXTURE, params, np.random.default_rng(11))
    c = simulate(ErrorCase.MIXTURE, params, np.random.default_rng(12))
    np.testing.assert_array_equal(a.patterns, b.patterns)
    np.testing.assert_array_equal(a.positions_true_A, b.positions_true_A)
    assert not np.array_equal(a.positions_true_A, c.positions_true_A)
    assert not np.array_equal(a.patterns, c.patterns)
    assert not a.patterns.flags.writeable


def test_to_config_matches_the_experiment(sim_compress_16):
    sim = sim_compress_16
    config = sim.to_config()
    exp = config.experiment
    assert (exp.energy_eV, exp.semiangle_mrad, exp.scan_step_A) == (80e3, 30.0, 0.3)
    assert exp.detector_pixel_mrad == sim.params.detector_pixel_mrad
    geometry = check_geometry(config, (48, 48))
    assert geometry.pixel_size_A == pytest.approx(sim.pixel_size_A)


def _lost_fraction(oversample, column_sigma_A):
    params = SimulationParams(scan_shape=(4, 4), detector_px=48,
                              detector_pixel_mrad=1.8975 * 64 / 48, oversample=oversample,
                              crystal=CrystalParams(column_sigma_A=column_sigma_A))
    sim = simulate(ErrorCase.NONE, params, np.random.default_rng(0))
    assert sim.patterns.shape == (4, 4, 48, 48)
    return sim, 1.0 - sim.patterns.sum(axis=(2, 3), dtype=np.float64)


def test_oversampled_detector_loses_what_scatters_beyond_its_edge():
    # One window per detector: every scattered electron is aliased back in, nothing is lost.
    _, lost = _lost_fraction(1, 0.15)
    np.testing.assert_allclose(lost, 0.0, atol=1e-5)
    # A sharp column (σ 0.15 Å) scatters beyond the 1.45 1/Å detector edge (its spectrum
    # exp(−2π²σ²k²) is still 0.4 there): a wider window loses that part, most on a column.
    _, lost = _lost_fraction(2, 0.15)
    assert np.all(lost > -1e-5)
    assert lost.max() > 2e-3
    # A smooth column (σ 0.4 Å, spectrum 10⁻³ at the edge) loses next to nothing, and the
    # patterns are those of the plain window but for what that window aliases back in (its
    # outer dark field, 10⁻⁶ against a 3·10⁻³ peak).
    wide, lost = _lost_fraction(2, 0.4)
    np.testing.assert_allclose(lost, 0.0, atol=1e-4)
    plain, _ = _lost_fraction(1, 0.4)
    np.testing.assert_allclose(wide.patterns, plain.patterns, atol=2e-3 * plain.patterns.max())


def test_impossible_simulations_are_refused():
    with pytest.raises(ConfigError, match="semiangle"):  # a 15.8 px disc on a 16 px detector
        simulate(ErrorCase.NONE, SimulationParams(detector_px=16), np.random.default_rng(0))
    with pytest.raises(ValueError, match="dose"):
        SimulationParams(dose_e_per_A2=0.0)
    with pytest.raises(ValueError, match="scan_shape"):
        SimulationParams(scan_shape=(0, 4))
    with pytest.raises(ValueError, match="oversample"):
        SimulationParams(oversample=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        SimulationParams().scan_step_A = 1.0


# ---- the command line -------------------------------------------------------------------------
def test_cli_case_list_matches_the_enum():
    from icgd.cli._cmd_simulate import CASES

    assert tuple(c.value for c in ErrorCase) == CASES


def _assert_file_holds(out, expected, frames: int):
    """The file at ``out`` loads (default data config) to the patterns of ``expected``, a
    simulation of ``frames`` 64-px patterns; the dataset."""
    ds = load_dataset(out, DataConfig(), expected.params.experiment())
    np.testing.assert_array_equal(
        np.fft.fftshift(ds.patterns, axes=(1, 2)), expected.patterns.reshape(frames, 64, 64)
    )
    return ds


def test_cli_writes_a_loadable_file(tmp_path, capsys):
    out = tmp_path / "sub" / "rot.h5"
    rc = main(
        [
            "simulate",
            "--case",
            "rotation",
            "--out",
            str(out),
            "--scan",
            "6",
            "--seed",
            "3",
            "--dose",
            "2e4",
        ]
    )
    assert rc == 0
    assert str(out) in capsys.readouterr().out
    expected = simulate(
        ErrorCase.ROTATION,
        SimulationParams(scan_shape=(6, 6), dose_e_per_A2=2e4),
        np.random.default_rng(3),
    )
    ds = _assert_file_holds(out, expected, 36)
    np.testing.assert_allclose(ds.positions_true_A, expected.positions_true_A)


def test_cli_writes_sharp_oversampled_data(tmp_path):
    out = tmp_path / "sharp.h5"
    args = ["simulate", "--case", "none", "--out", str(out), "--scan", "3",
            "--column-sigma", "0.15", "--oversample", "2"]
    assert main(args) == 0
    expected = simulate(
        ErrorCase.NONE,
        SimulationParams(scan_shape=(3, 3), oversample=2,
                         crystal=CrystalParams(column_sigma_A=0.15)),
        np.random.default_rng(0),
    )
    _assert_file_holds(out, expected, 9)
    with h5py.File(out) as f:
        assert f.attrs["oversample"] == 2
        assert json.loads(f.attrs["crystal_json"])["column_sigma_A"] == 0.15


def test_cli_writes_defocused_data(tmp_path, capsys):
    out = tmp_path / "df.h5"
    args = ["simulate", "--case", "none", "--out", str(out), "--scan", "3", "--defocus", "150"]
    assert main(args) == 0
    assert "150 Å defocus" in capsys.readouterr().out
    expected = simulate(
        ErrorCase.NONE, SimulationParams(scan_shape=(3, 3), defocus_A=150.0),
        np.random.default_rng(0),
    )
    _assert_file_holds(out, expected, 9)
    with h5py.File(out) as f:
        assert f.attrs["defocus_A"] == 150.0
        assert f.attrs["C10_A"] == -150.0


def test_cli_rejects_bad_arguments(tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--case", "wobble", "--out", str(tmp_path / "x.h5")])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--case", "none", "--out", str(tmp_path / "x.h5"), "--scan", "0"])
    assert exc.value.code == 2
