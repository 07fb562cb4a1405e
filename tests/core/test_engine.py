"""The batched ePIE engine: conventions, batching, an oracle pass, reconstruction quality."""

import dataclasses

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from icgd_core.config import (
    ConfigError,
    DataConfig,
    Device,
    EngineConfig,
    ExperimentConfig,
    PositionsConfig,
    Precision,
    ReconstructionConfig,
    StepDenominator,
    check_geometry,
)
from icgd_core.engine import (
    HALO_PX,
    EngineState,
    EpiePlan,
    check_inside,
    ensure_margin,
    epie_iteration,
    fourier_error,
    gd_step,
    gpu_unavailable_reason,
    initial_state,
    make_batches,
    object_grid,
    phase_correlation,
    scan_mask,
    windows,
    windows_disjoint,
)
from icgd_core.physics import Aberrations, fourier_shift, make_probe, wavelength_A
from icgd_core.simulate import ErrorCase, SimulationParams, simulate

# -- a small sparse problem whose windows fall into many-position batches --------------------

K_SMALL = 32
PIXEL_A = 0.4


def _geometry(experiment, detector_px, upsample=1, data=None):
    """The run's geometry, as the workflow derives it, for a ``detector_px`` detector."""
    config = ReconstructionConfig(experiment=experiment, data=data or DataConfig(),
                                  engine=EngineConfig(upsample=upsample))
    return check_geometry(config, (detector_px, detector_px))


def _small_experiment():
    """The small synthetic problems' experiment: ``K_SMALL`` pixels of ``PIXEL_A`` on the object
    grid, an 8-pixel aperture."""
    pixel_invA = 1.0 / (K_SMALL * PIXEL_A)
    semiangle_mrad = 8.0 * pixel_invA * wavelength_A(80e3) * 1e3
    return ExperimentConfig(energy_eV=80e3, semiangle_mrad=semiangle_mrad,
                            detector_pixel_invA=pixel_invA, scan_step_A=0.5)

MULTISLICE_ITERATIONS = 30


def _sparse_problem(seed: int = 0, step_px: float = 14.0, n_side: int = 5):
    """Random smooth object, physical probe, 5×5 positions 14 px apart (sub-pixel jitter).

    Patterns are computed with :func:`fourier_shift` (independent of the engine's ramps).
    """
    rng = np.random.default_rng(seed)
    pixel_invA = 1.0 / (K_SMALL * PIXEL_A)
    semiangle = 8.0 * pixel_invA * wavelength_A(80e3) * 1e3  # an 8-pixel aperture
    probe = make_probe(K_SMALL, 80e3, semiangle, pixel_invA, Aberrations(C10_A=-40.0),
                       total_intensity=1.0)
    iy, ix = np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij")
    positions = np.stack([iy.ravel(), ix.ravel()], axis=1) * step_px * PIXEL_A
    positions += rng.uniform(-0.5, 0.5, positions.shape) * PIXEL_A
    grid = object_grid(positions, PIXEL_A, K_SMALL, margin_px=3)
    smooth = np.fft.ifft2(np.fft.fft2(rng.normal(size=grid.shape))
                          * np.exp(-0.5 * (np.hypot(*np.meshgrid(
                              np.fft.fftfreq(grid.shape[0]), np.fft.fftfreq(grid.shape[1]),
                              indexing="ij")) / 0.08) ** 2)).real
    truth = np.exp(1j * 0.5 * smooth / smooth.std()).astype(np.complex64)
    win = windows(positions, grid.origin_A, PIXEL_A, K_SMALL)
    patterns = np.empty((positions.shape[0], K_SMALL, K_SMALL), np.float32)
    for n, ((y, x), frac) in enumerate(zip(win.starts, win.fractions, strict=True)):
        psi = fourier_shift(probe, tuple(frac)) * truth[y : y + K_SMALL, x : x + K_SMALL]
        patterns[n] = np.abs(np.fft.fft2(psi, norm="ortho")) ** 2
    start = EngineState(np.ones(grid.shape, np.complex64), probe, positions, grid.origin_A,
                        PIXEL_A)
    return patterns, start, truth


def _reference_pass(state: EngineState, amplitudes, batches, alpha, beta, *, update_object,
                    update_probe):
    """Plain float64 ePIE + EQ5 sums, one position at a time within each batch.

    ``amplitudes`` may cover fewer frequencies than the window (an upsampled model): the
    modulus constraint then acts on those only and the rest of ``Ψ`` is kept.
    """
    obj = state.object.astype(np.complex128)
    probe = state.probe.astype(np.complex128)
    k = probe.shape[0]
    amplitudes, measured = _embed(amplitudes, k)
    c = (state.positions_A - state.object_origin_A) / state.pixel_size_A
    starts = np.floor(c).astype(int) - k // 2
    frac = c - np.floor(c)
    peak_probe = np.max(np.abs(probe)) ** 2
    n = len(amplitudes)
    num, den = np.zeros((n, 2)), np.zeros((n, 2))
    error = 0.0
    for batch in batches:
        object_updates, probe_update = [], np.zeros_like(probe)
        for i in batch:
            y, x = starts[i]
            patch, shifted, chi, residual, num[i], den[i] = _reference_position(
                obj, probe, (y, x), frac[i], amplitudes[i], measured
            )
            error += residual
            object_updates.append((y, x, alpha * np.conj(shifted) * chi / peak_probe))
            probe_update += beta * fourier_shift(np.conj(patch) * chi, tuple(-frac[i])) / (
                np.max(np.abs(patch)) ** 2
            )
        if update_object:
            for y, x, update in object_updates:
                obj[y : y + k, x : x + k] += update
        if update_probe:
            probe += probe_update
    return obj, probe, error / np.sum(amplitudes**2), num, den


def _reference_position(obj, probe, start, fraction, amplitude, measured):
    """One position of the float64 reference: the object ``patch`` at ``start``, the probe
    ``shifted`` by ``fraction`` px, the exit-wave correction ``chi`` of the modulus constraint
    (on the ``measured`` frequencies only), its ``Σ(|Ψ| − √I)²``, and EQ5's numerator and
    denominator per axis (2,)."""
    num, den = np.zeros(2), np.zeros(2)
    k = probe.shape[0]
    y, x = start
    patch = obj[y : y + k, x : x + k].copy()
    shifted = fourier_shift(probe, tuple(fraction))
    psi = shifted * patch
    big_psi = np.fft.fft2(psi, norm="ortho")
    residual = np.sum(((np.abs(big_psi) - amplitude) ** 2)[measured])
    constrained = np.where(measured, amplitude * np.exp(1j * np.angle(big_psi)), big_psi)
    chi = np.fft.ifft2(constrained, norm="ortho") - psi
    halo = obj[y - 1 : y + k + 1, x - 1 : x + k + 1]
    for axis, derivative in enumerate(
        ((halo[2:, 1:-1] - halo[:-2, 1:-1]) / 2, (halo[1:-1, 2:] - halo[1:-1, :-2]) / 2)
    ):
        g = shifted * derivative
        num[axis] = np.sum(np.conj(g) * chi).real
        den[axis] = np.sum(np.abs(g) ** 2)
    return patch, shifted, chi, residual, num, den


def _reference_measured_share(state: EngineState, detector_px: int) -> np.ndarray:
    """The share (2,) (y, x) of EQ5's ``Σ|g|²`` over every position that lies in the detector's
    ``detector_px²`` frequencies of the window, from ``state``: the denominator of the
    least-squares step over the measured frequencies is this share of ``Σ|g|²`` (1 when the
    window is the detector's)."""
    obj = state.object.astype(np.complex128)
    k = state.probe.shape[0]
    _, measured = _embed(np.zeros((1, detector_px, detector_px)), k)
    c = (state.positions_A - state.object_origin_A) / state.pixel_size_A
    starts = np.floor(c).astype(int) - k // 2
    band, total = np.zeros(2), np.zeros(2)
    for (y, x), fraction in zip(starts, c - np.floor(c), strict=True):
        shifted = fourier_shift(state.probe.astype(np.complex128), tuple(fraction))
        halo = obj[y - 1 : y + k + 1, x - 1 : x + k + 1]
        for axis, derivative in enumerate(
            (halo[2:, 1:-1] - halo[:-2, 1:-1], halo[1:-1, 2:] - halo[1:-1, :-2])
        ):
            power = np.abs(np.fft.fft2(shifted * derivative)) ** 2
            band[axis] += power[measured].sum()
            total[axis] += power.sum()
    share: np.ndarray = band / total
    return share


def _embed(amplitudes: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Detector amplitudes ``(N, K_d, K_d)`` (FFT order) placed in a ``k × k`` window by
    frequency, and the mask of the measured frequencies."""
    kd = amplitudes.shape[-1]
    freq = np.round(np.fft.fftfreq(kd) * kd).astype(int) % k
    full = np.zeros((*amplitudes.shape[:-2], k, k))
    full[..., freq[:, None], freq[None, :]] = amplitudes
    measured = np.zeros((k, k), bool)
    measured[freq[:, None], freq[None, :]] = True
    return full, measured


@pytest.fixture(scope="module")
def sparse():
    patterns, start, truth = _sparse_problem()
    return patterns, start, truth, EpiePlan(patterns, EngineConfig())


# -- conventions ------------------------------------------------------------------------------


def test_window_starts_and_fractions_follow_the_conventions():
    origin = np.array([-3.0, 2.0])
    pixel = 0.5
    c = np.array([[40.25, 17.0], [40.999, 16.5]])
    positions = origin + c * pixel
    win = windows(positions, origin, pixel, 16)
    np.testing.assert_array_equal(win.starts, np.floor(c).astype(int) - 8)
    np.testing.assert_allclose(win.fractions, c - np.floor(c), atol=1e-9)


def test_object_grid_holds_every_window_with_halo_and_margin():
    rng = np.random.default_rng(1)
    positions = rng.uniform(-5, 5, (40, 2))
    grid = object_grid(positions, 0.3, 24, margin_px=4)
    starts = windows(positions, grid.origin_A, 0.3, 24).starts
    check_inside(starts, grid.shape, 24)
    assert starts.min() == 4 + HALO_PX
    assert np.all(grid.shape - (starts.max(axis=0) + 24 + HALO_PX) == 4)
    moved = windows(positions + 4 * 0.3, grid.origin_A, 0.3, 24).starts
    check_inside(moved, grid.shape, 24)  # the margin absorbs 4 px of movement
    with pytest.raises(ValueError, match=r"positions_A\[\d+\].*larger margin"):
        check_inside(windows(positions + 6 * 0.3, grid.origin_A, 0.3, 24).starts, grid.shape, 24)


def test_ensure_margin_pads_with_ones_and_keeps_pixels_in_place(sparse):
    _, start, truth, _ = sparse
    state = dataclasses.replace(start, object=truth)
    assert ensure_margin(state, 3) is state  # the grid was built with a 3-px margin
    moved = dataclasses.replace(state, positions_A=state.positions_A + np.array([-2.6, 1.7]))
    with pytest.raises(ValueError, match="larger margin"):
        check_inside(windows(moved.positions_A, moved.object_origin_A, PIXEL_A,
                             K_SMALL).starts, moved.object.shape, K_SMALL)
    grown = ensure_margin(moved, 3)
    starts = windows(grown.positions_A, grown.object_origin_A, PIXEL_A, K_SMALL).starts
    assert starts.min() == 3 + HALO_PX
    check_inside(starts, grown.object.shape, K_SMALL)
    offset = np.rint((state.object_origin_A - grown.object_origin_A) / PIXEL_A).astype(int)
    h, w = truth.shape
    np.testing.assert_array_equal(grown.object[offset[0] : offset[0] + h,
                                               offset[1] : offset[1] + w], truth)
    assert np.sum(grown.object != 1) == np.sum(truth != 1)  # the rest is ones


def test_error_metric_matches_an_independent_forward_model(sparse):
    patterns, start, truth, plan = sparse
    state = dataclasses.replace(start, object=truth)
    result = epie_iteration(plan, state, rng=np.random.default_rng(0), update_object=False,
                            update_probe=False, position_step=None)
    assert result.error < 1e-10  # the data were made with this object: only round-off
    offset = dataclasses.replace(state, positions_A=state.positions_A + 0.3 * PIXEL_A)
    shifted = epie_iteration(plan, offset, rng=np.random.default_rng(0), update_object=False,
                             update_probe=False, position_step=None)
    win = windows(offset.positions_A, offset.object_origin_A, PIXEL_A, K_SMALL)
    model = np.stack([
        np.abs(np.fft.fft2(fourier_shift(state.probe, tuple(f)) * truth[y : y + K_SMALL,
                                                                        x : x + K_SMALL],
                           norm="ortho"))
        for (y, x), f in zip(win.starts, win.fractions, strict=True)
    ])
    expected = fourier_error(np.sqrt(patterns), model)
    assert expected > 1e-4
    assert shifted.error == pytest.approx(expected, rel=1e-4)


# -- batching ---------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    points=st.lists(st.tuples(st.integers(0, 300), st.integers(0, 300)), min_size=1,
                    max_size=60),
    separation=st.integers(1, 80),
    max_batch=st.one_of(st.none(), st.integers(1, 7)),
    seed=st.integers(0, 2**32 - 1),
)
def test_batches_partition_positions_into_disjoint_windows(points, separation, max_batch, seed):
    starts = np.array(points, dtype=np.int64)
    batches = make_batches(starts, separation, np.random.default_rng(seed), max_batch=max_batch)
    order = np.concatenate(batches)
    np.testing.assert_array_equal(np.sort(order), np.arange(len(points)))
    for b in batches:
        assert windows_disjoint(starts[b], separation)
        if max_batch is not None:
            assert b.size <= max_batch


def test_batch_count_on_a_sparse_raster_is_near_the_clique_bound():
    iy, ix = np.meshgrid(np.arange(12), np.arange(12), indexing="ij")
    starts = np.stack([iy.ravel(), ix.ravel()], axis=1) * 20
    batches = make_batches(starts, 65, np.random.default_rng(0))
    # Any 4×4 block of the raster (≤ 60 px apart) conflicts pairwise: at least 16 batches.
    # The cell colouring with 17-px cells (m = 4) gives one position per cell and 25 colours.
    assert 16 <= len(batches) <= 25


def test_dense_scan_gives_one_position_per_batch_in_random_order():
    starts = np.random.default_rng(0).integers(0, 20, (50, 2))
    first = make_batches(starts, 64, np.random.default_rng(5))
    again = make_batches(starts, 64, np.random.default_rng(5))
    other = make_batches(starts, 64, np.random.default_rng(6))
    assert all(b.size == 1 for b in first)
    assert len(first) == 50
    assert [int(b[0]) for b in first] == [int(b[0]) for b in again]
    assert [int(b[0]) for b in first] != [int(b[0]) for b in other]


# -- one pass against the plain reference -----------------------------------------------------


@pytest.mark.parametrize("batched", [True, False], ids=["batched", "one-per-batch"])
def test_pass_matches_the_reference(sparse, batched):
    patterns, start, truth, plan = sparse
    state = dataclasses.replace(start, object=(0.5 * truth + 0.5).astype(np.complex64))
    _check_pass_against_the_reference(patterns, state, plan, batched, seed=2)


def _check_pass_against_the_reference(patterns, state, plan, batched: bool, *, seed: int):
    """One engine pass (object, probe, GD sums) equals the float64 reference pass."""
    rng = np.random.default_rng(seed)
    k = plan.window_px
    starts = windows(state.positions_A, state.object_origin_A, state.pixel_size_A, k).starts
    batches = make_batches(starts, k + HALO_PX, rng)
    if batched:
        assert max(b.size for b in batches) > 1
    else:
        batches = [np.array([i]) for b in batches for i in b]
    result = epie_iteration(plan, state, rng=rng, update_object=True, update_probe=True,
                            position_step=PositionsConfig(max_step_px=None), batches=batches)
    obj, probe, error, num, den = _reference_pass(
        state, np.sqrt(patterns.astype(np.float64)), batches, plan.alpha, plan.beta,
        update_object=True, update_probe=True,
    )
    object_change = np.max(np.abs(obj - state.object))
    probe_change = np.max(np.abs(probe - state.probe))
    # float32 engine against float64 reference: agreement to ~1e-5 of the updates' size
    assert np.max(np.abs(result.state.object - obj)) < 1e-4 * object_change
    assert np.max(np.abs(result.state.probe - probe)) < 1e-4 * probe_change
    assert result.error == pytest.approx(error, rel=1e-5)
    # EQ5 as least squares over the measured frequencies (module docstring of gradient.py).
    den = den * _reference_measured_share(state, plan.detector_px)
    expected = gd_step(num, den, PositionsConfig(max_step_px=None)) * state.pixel_size_A
    np.testing.assert_allclose(result.shifts_A, expected, rtol=1e-3,
                               atol=1e-4 * np.abs(expected).max())


def test_batched_object_update_equals_sequential(sparse):
    patterns, start, _, plan = sparse
    rng = np.random.default_rng(4)
    starts = windows(start.positions_A, start.object_origin_A, PIXEL_A, K_SMALL).starts
    batches = make_batches(starts, K_SMALL + HALO_PX, rng)
    assert len(batches) < len(patterns)
    sequential = [np.array([i]) for b in batches for i in b]
    states = {}
    for name, order in (("batched", batches), ("sequential", sequential)):
        state, shifts = start, []
        for _ in range(2):
            result = epie_iteration(plan, state, rng=rng, update_object=True,
                                    update_probe=False, position_step=PositionsConfig(),
                                    batches=order)
            state = result.state
            shifts.append(result.shifts_A)
        states[name] = (state, np.array(shifts))
    a, b = states["batched"][0].object, states["sequential"][0].object
    assert np.max(np.abs(a - b)) <= 1e-5 * np.max(np.abs(b))
    np.testing.assert_allclose(states["batched"][1], states["sequential"][1], rtol=1e-4,
                               atol=1e-6 * PIXEL_A)


def test_overlapping_batches_are_refused(sparse):
    patterns, start, _, plan = sparse
    with pytest.raises(ValueError, match=r"batches\[0\].*overlap"):
        epie_iteration(plan, start, rng=np.random.default_rng(0), update_object=True,
                       update_probe=False, position_step=None,
                       batches=[np.arange(len(patterns))])
    with pytest.raises(ValueError, match="exactly once"):
        epie_iteration(plan, start, rng=np.random.default_rng(0), update_object=True,
                       update_probe=False, position_step=None, batches=[np.array([0])])


# -- determinism, inputs left alone -----------------------------------------------------------


def test_same_seed_same_result_and_input_untouched(sim_none_16):
    k = sim_none_16.probe_true.shape[0]
    patterns = np.fft.ifftshift(np.asarray(sim_none_16.patterns).reshape(-1, k, k), axes=(-2, -1))
    plan = EpiePlan(patterns, EngineConfig())
    exp = sim_none_16.params.experiment()
    state = initial_state(patterns, sim_none_16.positions_nominal_A, _geometry(exp, k), exp,
                          DataConfig())
    before = [np.array(a) for a in (state.object, state.probe, state.positions_A)]
    runs = []
    for seed in (11, 11, 12):
        s = state
        rng = np.random.default_rng(seed)
        for _ in range(2):
            r = epie_iteration(plan, s, rng=rng, update_object=True, update_probe=True,
                               position_step=PositionsConfig())
            s = r.state
        runs.append((s, r))
    for a, b in zip(before, (state.object, state.probe, state.positions_A), strict=True):
        np.testing.assert_array_equal(a, b)
    (s1, r1), (s2, r2), (s3, _) = runs
    np.testing.assert_array_equal(s1.object, s2.object)
    np.testing.assert_array_equal(s1.probe, s2.probe)
    np.testing.assert_array_equal(r1.shifts_A, r2.shifts_A)
    assert r1.error == r2.error
    assert not np.array_equal(s1.object, s3.object)  # another seed, another batch order
    np.testing.assert_array_equal(s1.positions_A, state.positions_A)  # the engine never moves
    with pytest.raises(ValueError, match="read-only"):
        s1.object[0, 0] = 0


def test_counted_data_give_the_same_reconstruction(sim_none_16):
    """ePIE is scale-equivariant: patterns in counts (×10⁷, as a detector records a high dose)
    reconstruct like fractions of the beam and stay finite where the model wave vanishes.

    Phase retrieval amplifies rounding (a 3e-7 relative change of the data moves the object by
    ~1e-2 after three passes), so the counted run is held to that rounding spread."""
    k = sim_none_16.probe_true.shape[0]
    patterns = np.fft.ifftshift(np.asarray(sim_none_16.patterns).reshape(-1, k, k), axes=(-2, -1))
    exp = sim_none_16.params.experiment()
    results = []
    for scale in (1.0, 1.0000003, 1e7):
        scaled = patterns * np.float32(scale)
        plan = EpiePlan(scaled, EngineConfig(workers=1))
        s = initial_state(scaled, sim_none_16.positions_nominal_A, _geometry(exp, k), exp,
                          DataConfig())
        rng = np.random.default_rng(3)
        for _ in range(3):
            r = epie_iteration(plan, s, rng=rng, update_object=True, update_probe=True,
                               position_step=PositionsConfig())
            s = r.state
        assert np.isfinite(s.object).all()
        assert np.isfinite(r.shifts_A).all()
        results.append((np.array(s.object), r.error))
    (o1, e1), (o_rounded, e_rounded), (o_counted, e_counted) = results
    rounding = np.abs(o_rounded - o1).max()
    assert np.abs(o_counted - o1).max() <= 3 * rounding + 1e-6
    # the error metric moves by 0.1–0.5 % under the same rounding chaos
    assert e_rounded == pytest.approx(e1, rel=0.02)
    assert e_counted == pytest.approx(e1, rel=0.02)


# -- reconstructions ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_defocused():
    """16×16 scan at 0.4 Å, 50 Å defocus, 48-px detector (0.344 Å pixel), noise-free."""
    params = SimulationParams(scan_shape=(16, 16), scan_step_A=0.4, defocus_A=50.0,
                              detector_px=48, detector_pixel_mrad=1.8975 * 64 / 48)
    return simulate(ErrorCase.NONE, params, np.random.default_rng(0))


def _evaluate(plan, state) -> float:
    """The error metric of a state (a pass without updates)."""
    return epie_iteration(plan, state, rng=np.random.default_rng(0), update_object=False,
                          update_probe=False, position_step=None).error


def test_epie_reconstructs_a_simulated_object(sim_defocused):
    sim = sim_defocused
    k = sim.probe_true.shape[0]
    patterns = np.fft.ifftshift(np.asarray(sim.patterns).reshape(-1, k, k), axes=(-2, -1))
    plan = EpiePlan(patterns, EngineConfig())
    exp = sim.params.experiment()
    state = initial_state(patterns, sim.positions_true_A, _geometry(exp, k), exp, DataConfig())
    assert state.pixel_size_A == pytest.approx(sim.pixel_size_A)
    initial = _evaluate(plan, state)
    rng = np.random.default_rng(0)
    for iteration in range(60):
        state = epie_iteration(plan, state, rng=rng, update_object=True,
                               update_probe=iteration >= 1, position_step=None).state
    assert initial / _evaluate(plan, state) >= 100
    # the truth on the reconstruction's grid (the simulator's grid has another origin)
    from icgd_core.simulate import transmission

    pixels = np.stack(np.indices(state.object.shape), axis=-1) * state.pixel_size_A
    truth = transmission(pixels + state.object_origin_A, sim.params.crystal)
    mask = scan_mask(state.object.shape, state.object_origin_A, state.pixel_size_A,
                     sim.positions_true_A)
    assert phase_correlation(np.angle(state.object), np.angle(truth), mask) >= 0.95


def test_epie_on_the_multislice_dataset(shared_mixture_path):
    with h5py.File(shared_mixture_path, "r") as f:
        cube = f["datacube"][...]
        true = f["positions_true"][...]
    patterns = np.fft.ifftshift(cube.reshape(-1, *cube.shape[-2:]), axes=(-2, -1))
    experiment = ExperimentConfig(energy_eV=80e3, semiangle_mrad=30.0,
                                  detector_pixel_mrad=1.8975, scan_step_A=0.3)
    state = initial_state(patterns, true, _geometry(experiment, patterns.shape[-1]), experiment,
                          DataConfig())
    assert state.pixel_size_A == pytest.approx(0.343848, rel=1e-5)
    # 1024 overlapping positions update the probe 1024 times per pass: a full step (β = 1)
    # makes it jitter around the multislice data's single-slice floor, so take β = 0.1.
    plan = EpiePlan(patterns, EngineConfig(beta=0.1))
    initial = _evaluate(plan, state)
    rng = np.random.default_rng(0)
    for iteration in range(MULTISLICE_ITERATIONS):
        state = epie_iteration(plan, state, rng=rng, update_object=True,
                               update_probe=iteration >= 1, position_step=None).state
    assert initial / _evaluate(plan, state) >= 30


# -- construction and bad input ---------------------------------------------------------------


def test_initial_state_from_physics():
    rng = np.random.default_rng(0)
    patterns = rng.random((9, 32, 32)).astype(np.float32)
    positions = np.stack(np.meshgrid(np.arange(3.0), np.arange(3.0), indexing="ij"), -1)
    positions = positions.reshape(-1, 2) * 0.5
    exp = ExperimentConfig(energy_eV=80e3, semiangle_mrad=20.0, detector_pixel_invA=0.06,
                           scan_step_A=0.5)
    binned = DataConfig(detector_bin=2)
    state = initial_state(patterns, positions, _geometry(exp, 32, data=binned), exp, binned)
    assert state.pixel_size_A == pytest.approx(1 / (32 * 0.12))
    assert np.sum(np.abs(state.probe) ** 2) == pytest.approx(patterns.sum((1, 2)).mean(),
                                                              rel=1e-5)
    expected = make_probe(32, 80e3, 20.0, 0.12, Aberrations(), total_intensity=1.0)
    np.testing.assert_allclose(np.abs(state.probe) / np.abs(state.probe).max(),
                               np.abs(expected) / np.abs(expected).max(), atol=1e-5)
    np.testing.assert_array_equal(state.object, np.ones(state.object.shape))
    check_inside(windows(positions, state.object_origin_A, state.pixel_size_A, 32).starts,
                 state.object.shape, 32)


def test_double_precision_plan(sparse):
    patterns, start, truth, _ = sparse
    plan = EpiePlan(patterns, EngineConfig(precision=Precision.DOUBLE))
    result = epie_iteration(plan, dataclasses.replace(start, object=truth),
                            rng=np.random.default_rng(0), update_object=True, update_probe=True,
                            position_step=None)
    assert result.state.object.dtype == np.complex128
    assert result.error < 1e-10  # the data's float32 round-off


@pytest.mark.parametrize(
    ("patterns", "match"),
    [
        (np.ones((4, 8, 6), np.float32), r"\(N, K, K\)"),
        (np.where(np.arange(4)[:, None, None] == 2, np.nan, np.ones((4, 8, 8))),
         r"patterns\[2\].*NaN"),
        (np.zeros((4, 8, 8)), "every intensity is zero"),
        (np.ones((4, 8, 8), complex), "real intensities"),
    ],
)
def test_plan_rejects_bad_patterns(patterns, match):
    with pytest.raises(ValueError, match=match):
        EpiePlan(patterns, EngineConfig())


@pytest.mark.skipif(gpu_unavailable_reason() is None, reason="CuPy and a CUDA device are present")
def test_gpu_device_is_refused_with_the_fix():
    with pytest.raises(ConfigError, match=r"engine\.device.*pip install 'icgd\[gpu\]'"):
        EpiePlan(np.ones((2, 8, 8)), EngineConfig(device=Device.GPU))


def test_state_must_fit_the_plan(sparse):
    _, start, _, plan = sparse
    with pytest.raises(ValueError, match=r"state\.probe"):
        epie_iteration(plan, dataclasses.replace(start, probe=np.ones((16, 16), np.complex64)),
                       rng=np.random.default_rng(0), update_object=True, update_probe=False,
                       position_step=None)
    with pytest.raises(ValueError, match=r"state\.positions_A"):
        epie_iteration(plan, dataclasses.replace(start, positions_A=start.positions_A[:3]),
                       rng=np.random.default_rng(0), update_object=True, update_probe=False,
                       position_step=None)
    with pytest.raises(ValueError, match=r"EngineState\.positions_A"):
        dataclasses.replace(start, positions_A=np.full((3, 2), np.nan))


# -- the upsampled model (engine.upsample) ------------------------------------------------------


def _band_limited_problem(upsample: int):
    """A sum of plane waves whose frequencies are whole multiples of the window's Δk, under an
    8-pixel aperture: the exit wave is periodic and band-limited inside the detector, so its
    samples on either grid give its spectrum exactly. Returns (patterns, state on the grid
    ``upsample`` times finer)."""
    rng = np.random.default_rng(5)
    window_A = K_SMALL * PIXEL_A
    pixel_invA = 1.0 / window_A
    semiangle = 8.0 * pixel_invA * wavelength_A(80e3) * 1e3
    waves = [(1.0, (0, 0)), (0.3, (3, 5)), (0.2j, (-6, 2)), (0.15, (4, -7))]

    def transmission(points):
        phase = 2j * np.pi / window_A
        return sum(a * np.exp(phase * (f[0] * points[..., 0] + f[1] * points[..., 1]))
                   for a, f in waves)

    def on_grid(grid, pixel):
        iy, ix = np.meshgrid(*(np.arange(n) for n in grid.shape), indexing="ij")
        return transmission(np.stack([iy, ix], -1) * pixel + grid.origin_A).astype(np.complex64)

    iy, ix = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
    positions = np.stack([iy.ravel(), ix.ravel()], axis=1) * 9.0 * PIXEL_A
    positions += rng.uniform(-0.5, 0.5, positions.shape) * PIXEL_A
    probe = make_probe(K_SMALL, 80e3, semiangle, pixel_invA, Aberrations(), total_intensity=1.0)
    grid = object_grid(positions, PIXEL_A, K_SMALL, margin_px=3)
    truth = on_grid(grid, PIXEL_A)
    win = windows(positions, grid.origin_A, PIXEL_A, K_SMALL)
    patterns = np.stack([
        np.abs(np.fft.fft2(fourier_shift(probe, tuple(f)) * truth[y : y + K_SMALL, x : x + K_SMALL],
                           norm="ortho")) ** 2
        for (y, x), f in zip(win.starts, win.fractions, strict=True)
    ]).astype(np.float32)
    k, pixel = K_SMALL * upsample, PIXEL_A / upsample
    fine = object_grid(positions, pixel, k, margin_px=3)
    state = EngineState(on_grid(fine, pixel),
                        make_probe(k, 80e3, semiangle, pixel_invA, Aberrations(),
                                   total_intensity=1.0),
                        positions, fine.origin_A, pixel)
    return patterns, state


@pytest.mark.parametrize("upsample", [1, 2, 3])
def test_upsampled_model_reproduces_band_limited_data(upsample):
    patterns, state = _band_limited_problem(upsample)
    plan = EpiePlan(patterns, EngineConfig(upsample=upsample),
                    geometry=_geometry(_small_experiment(), K_SMALL, upsample))
    assert plan.window_px == K_SMALL * upsample
    assert plan.detector_px == K_SMALL

    def error(s):
        return epie_iteration(plan, s, rng=np.random.default_rng(0), update_object=False,
                              update_probe=False, position_step=None).error

    assert error(state) < 1e-10  # only the float32 round-off of the data
    moved = dataclasses.replace(state, positions_A=state.positions_A + 0.3 * PIXEL_A)
    assert error(moved) > 1e-4  # the check can fail


def _upsampled_sparse_problem(width: float = 0.04):
    """The sparse problem's detector data, and a start state on a twice finer grid whose
    windows (2 K pixels) still fall into many-position batches; its object's phase is smooth
    over ``width`` cycles per fine pixel (the larger, the more of ``g`` lies beyond the
    detector)."""
    patterns, coarse, _ = _sparse_problem(step_px=40.0, n_side=4)
    k, pixel = 2 * K_SMALL, PIXEL_A / 2
    pixel_invA = 1.0 / (K_SMALL * PIXEL_A)
    semiangle = 8.0 * pixel_invA * wavelength_A(80e3) * 1e3
    grid = object_grid(coarse.positions_A, pixel, k, margin_px=3)
    rng = np.random.default_rng(8)
    phase = np.fft.ifft2(np.fft.fft2(rng.normal(size=grid.shape)) * np.exp(-0.5 * (np.hypot(
        *np.meshgrid(*(np.fft.fftfreq(n) for n in grid.shape), indexing="ij")) / width) ** 2)).real
    obj = np.exp(0.4j * phase / phase.std()).astype(np.complex64)
    probe = make_probe(k, 80e3, semiangle, pixel_invA, Aberrations(C10_A=-40.0),
                       total_intensity=1.0)
    return patterns, EngineState(obj, probe, coarse.positions_A, grid.origin_A, pixel)


@pytest.mark.parametrize("batched", [True, False], ids=["batched", "one-per-batch"])
def test_upsampled_pass_matches_the_reference(batched):
    patterns, state = _upsampled_sparse_problem()
    plan = EpiePlan(patterns, EngineConfig(upsample=2),
                    geometry=_geometry(_small_experiment(), K_SMALL, 2))
    _check_pass_against_the_reference(patterns, state, plan, batched, seed=3)


def test_upsampled_gd_step_is_least_squares_over_the_measured_frequencies():
    # A sharp object: much of g's energy lies beyond the detector, where χ is zero. EQ5's
    # denominator counts the measured part only (else the step is that share too short).
    patterns, state = _upsampled_sparse_problem(width=0.3)
    plan = EpiePlan(patterns, EngineConfig(upsample=2),
                    geometry=_geometry(_small_experiment(), K_SMALL, 2))
    share = _reference_measured_share(state, K_SMALL)
    assert np.all(share < 0.8), share  # the check can fail
    _check_pass_against_the_reference(patterns, state, plan, batched=True, seed=3)
    _check_pass_against_the_reference(patterns, state, plan, batched=False, seed=3)


def test_window_denominator_is_eq5_as_written(sparse):
    patterns, state = _upsampled_sparse_problem(width=0.3)
    plan = EpiePlan(patterns, EngineConfig(upsample=2),
                    geometry=_geometry(_small_experiment(), K_SMALL, 2))

    def shifts(problem_plan, start, denominator):
        step = PositionsConfig(max_step_px=None, denominator=denominator)
        return epie_iteration(problem_plan, start, rng=np.random.default_rng(3),
                              update_object=False, update_probe=False,
                              position_step=step).shifts_A

    share = _reference_measured_share(state, K_SMALL)
    window = shifts(plan, state, StepDenominator.WINDOW)
    np.testing.assert_allclose(window, shifts(plan, state, StepDenominator.MEASURED) * share,
                               rtol=1e-6)
    # On the detector's own window the two are one step, to the bit.
    patterns, start, _, coarse = sparse
    np.testing.assert_array_equal(shifts(coarse, start, StepDenominator.WINDOW),
                                  shifts(coarse, start, StepDenominator.MEASURED))


def test_upsampled_initial_state_and_geometry():
    patterns, state = _band_limited_problem(2)
    exp = ExperimentConfig(energy_eV=80e3, semiangle_mrad=20.0,
                           detector_pixel_invA=1 / (K_SMALL * PIXEL_A), scan_step_A=0.5)
    start = initial_state(patterns, state.positions_A, _geometry(exp, K_SMALL, 2), exp,
                          DataConfig())
    assert start.probe.shape == (2 * K_SMALL, 2 * K_SMALL)
    assert start.pixel_size_A == pytest.approx(PIXEL_A / 2)
    # The same aperture on the same Δk: the coarse probe's spectrum, zero-padded.
    coarse = initial_state(patterns, state.positions_A, _geometry(exp, K_SMALL), exp,
                           DataConfig())
    spectrum_fine = np.fft.fft2(start.probe, norm="ortho")
    spectrum_coarse = np.fft.fft2(coarse.probe, norm="ortho")
    freq = np.round(np.fft.fftfreq(K_SMALL) * K_SMALL).astype(int) % (2 * K_SMALL)
    np.testing.assert_allclose(np.abs(spectrum_fine[freq[:, None], freq[None, :]]),
                               np.abs(spectrum_coarse), atol=1e-6)
    # The window is derived once, by check_geometry: a geometry of another detector, or a plan
    # asked for a factor its geometry does not have, is refused.
    with pytest.raises(ValueError, match="geometry: made for a 64-px detector"):
        initial_state(patterns, state.positions_A, _geometry(exp, 2 * K_SMALL), exp, DataConfig())
    with pytest.raises(ValueError, match=r"engine\.upsample = 2: pass the Geometry"):
        EpiePlan(patterns, EngineConfig(upsample=2))
    with pytest.raises(ValueError, match=r"engine\.upsample = 2: pass the Geometry"):
        EpiePlan(patterns, EngineConfig(upsample=2), geometry=_geometry(exp, K_SMALL, 1))
