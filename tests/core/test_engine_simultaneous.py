"""The simultaneous (mini-batch) update, on every array module there is: NumPy always, CuPy
where it imports and sees a CUDA device (skipped with the reason otherwise).

Oracles: a direct float64 NumPy reference of the batch update (exit waves, modulus constraint,
summed and normalised object and probe updates, EQ5 sums); the sequential pass's GD sums for
the same object and probe; a small simulation reconstructed with positions recovered.
"""

import dataclasses

import numpy as np
import pytest
from test_engine import (
    K_SMALL,
    _embed,
    _geometry,
    _reference_measured_share,
    _reference_position,
    _small_experiment,
    _sparse_problem,
)
from test_engine import _upsampled_sparse_problem as _upsampled_problem

from icgd_core.config import (
    DataConfig,
    Device,
    EngineConfig,
    PositionsConfig,
    ReconstructionConfig,
    UpdateMode,
    check_geometry,
)
from icgd_core.engine import (
    REGULARISATION,
    EngineState,
    EpiePlan,
    array_module,
    epie_iteration,
    gd_step,
    gpu_unavailable_reason,
    initial_state,
    phase_correlation,
    scan_mask,
)
from icgd_core.physics import fourier_shift
from icgd_core.simulate import transmission

SIMULTANEOUS = UpdateMode.SIMULTANEOUS


@pytest.fixture(params=[Device.CPU, Device.GPU], ids=["numpy", "cupy"])
def device(request) -> Device:
    """Each device whose array module runs here: the GPU one skips with the reason."""
    if request.param is Device.GPU:
        reason = gpu_unavailable_reason()
        if reason is not None:
            pytest.skip(f"no CuPy device: {reason}")
    return request.param


def _reference_simultaneous(state: EngineState, amplitudes, batches, alpha, beta):
    """Float64 NumPy, one position at a time: every member of a batch meets the estimates the
    batch starts from; the summed updates are normalised by the regularised illumination.
    Returns (object, probe, error, EQ5 numerators, denominators)."""
    obj = state.object.astype(np.complex128)
    probe = state.probe.astype(np.complex128)
    k = probe.shape[0]
    amplitudes, measured = _embed(amplitudes, k)
    c = (state.positions_A - state.object_origin_A) / state.pixel_size_A
    starts = np.floor(c).astype(int) - k // 2
    frac = c - np.floor(c)
    n = len(amplitudes)
    num, den = np.zeros((n, 2)), np.zeros((n, 2))
    error = 0.0
    gamma = REGULARISATION
    for batch in batches:
        object_sum, illumination = np.zeros_like(obj), np.zeros(obj.shape)
        probe_sum, weight = np.zeros_like(probe), np.zeros(probe.shape)
        for i in batch:
            y, x = starts[i]
            patch, shifted, chi, residual, num[i], den[i] = _reference_position(
                obj, probe, (y, x), frac[i], amplitudes[i], measured
            )
            error += residual
            object_sum[y : y + k, x : x + k] += np.conj(shifted) * chi
            illumination[y : y + k, x : x + k] += np.abs(shifted) ** 2
            probe_sum += fourier_shift(np.conj(patch) * chi, tuple(-frac[i]))
            weight += np.abs(patch) ** 2
        obj = obj + alpha * object_sum / ((1 - gamma) * illumination + gamma * illumination.max())
        probe = probe + beta * probe_sum / ((1 - gamma) * weight + gamma * weight.max())
    return obj, probe, error / np.sum(amplitudes**2), num, den


def _overlapping_problem():
    """Random smooth object, 5 × 5 positions 6 px apart under 32-px windows (each window
    overlaps its neighbours by 26 px), the object half-way between ones and the truth."""
    patterns, start, truth = _sparse_problem(step_px=6.0)
    state = dataclasses.replace(start, object=(0.5 * truth + 0.5).astype(np.complex64))
    return patterns, state


def _check_against_the_reference(patterns, state, plan, batches):
    result = epie_iteration(plan, state, rng=np.random.default_rng(0), update_object=True,
                            update_probe=True, position_step=PositionsConfig(max_step_px=None),
                            batches=batches)
    obj, probe, error, num, den = _reference_simultaneous(
        state, np.sqrt(patterns.astype(np.float64)), batches, plan.alpha, plan.beta
    )
    object_change = np.max(np.abs(obj - state.object))
    probe_change = np.max(np.abs(probe - state.probe))
    assert object_change > 1e-2
    assert probe_change > 1e-4
    # float32 engine against the float64 reference: ~1e-5 of the updates' size
    assert np.max(np.abs(result.state.object - obj)) < 1e-4 * object_change
    assert np.max(np.abs(result.state.probe - probe)) < 1e-4 * probe_change
    assert result.error == pytest.approx(error, rel=1e-5)
    den = den * _reference_measured_share(state, plan.detector_px)  # EQ5 over the measured
    expected = gd_step(num, den, PositionsConfig(max_step_px=None)) * state.pixel_size_A
    np.testing.assert_allclose(result.shifts_A, expected, rtol=1e-3,
                               atol=1e-4 * np.abs(expected).max())
    np.testing.assert_allclose(result.gd_denominator, den, rtol=1e-4)


@pytest.mark.parametrize("split", [1, 3], ids=["one-batch", "three-batches"])
def test_batches_of_overlapping_windows_match_the_reference(device, split):
    patterns, state = _overlapping_problem()
    plan = EpiePlan(patterns, EngineConfig(update=SIMULTANEOUS, device=device))
    order = np.random.default_rng(1).permutation(len(patterns))
    _check_against_the_reference(patterns, state, plan, np.array_split(order, split))


def test_upsampled_batch_matches_the_reference(device):
    """``engine.upsample = 2``: the modulus constraint acts on the detector's frequencies."""
    patterns, state = _upsampled_problem()
    plan = EpiePlan(patterns, EngineConfig(update=SIMULTANEOUS, device=device, upsample=2),
                    geometry=_geometry(_small_experiment(), K_SMALL, 2))
    _check_against_the_reference(patterns, state, plan, [np.arange(len(patterns))])


def test_gd_sums_equal_the_sequential_pass(device):
    """For a fixed object and probe, the EQ5 sums and the error are the sequential pass's; and
    a single batch meets exactly those estimates even while it updates them."""
    patterns, state = _overlapping_problem()
    step = PositionsConfig(max_step_px=None)
    sequential = epie_iteration(EpiePlan(patterns, EngineConfig()), state,
                                rng=np.random.default_rng(0), update_object=False,
                                update_probe=False, position_step=step)
    plan = EpiePlan(patterns, EngineConfig(update=SIMULTANEOUS, device=device, batch_size=7))
    fixed = epie_iteration(plan, state, rng=np.random.default_rng(0), update_object=False,
                           update_probe=False, position_step=step)
    np.testing.assert_array_equal(fixed.state.object, state.object)
    np.testing.assert_array_equal(fixed.state.probe, state.probe)
    one_batch = epie_iteration(plan, state, rng=np.random.default_rng(0), update_object=True,
                               update_probe=True, position_step=step,
                               batches=[np.arange(len(patterns))])
    assert np.max(np.abs(one_batch.state.object - state.object)) > 1e-2
    for result in (fixed, one_batch):
        scale = np.abs(sequential.shifts_A).max()
        np.testing.assert_allclose(result.shifts_A, sequential.shifts_A, rtol=1e-4,
                                   atol=1e-5 * scale)
        np.testing.assert_allclose(result.gd_denominator, sequential.gd_denominator, rtol=1e-4)
        assert result.error == pytest.approx(sequential.error, rel=1e-5)


def _reconstruct(sim, config: EngineConfig, start_A, iterations: int, fixed: int):
    """``iterations`` passes from ones and the physical probe at ``start_A``: object and probe
    updated (the probe from the second pass), GD shifts applied after the first ``fixed``."""
    k = sim.probe_true.shape[0]
    patterns = np.fft.ifftshift(np.asarray(sim.patterns).reshape(-1, k, k), axes=(-2, -1))
    experiment = sim.params.experiment()
    geometry = check_geometry(ReconstructionConfig(experiment=experiment, engine=config), (k, k))
    plan = EpiePlan(patterns, config, geometry=geometry)
    state = initial_state(patterns, start_A, geometry, experiment, DataConfig())
    rng = np.random.default_rng(0)
    for iteration in range(iterations):
        step = PositionsConfig() if iteration >= fixed else None
        result = epie_iteration(plan, state, rng=rng, update_object=True,
                                update_probe=iteration >= 1, position_step=step)
        state = result.state
        if result.shifts_A is not None:
            state = dataclasses.replace(state, positions_A=state.positions_A + result.shifts_A)
    return state


def _position_rms_px(state: EngineState, true_A) -> float:
    """RMS position error in pixels, the common offset removed (it moves the object along)."""
    d = state.positions_A - true_A
    d = d - d.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1)))) / state.pixel_size_A


def test_simultaneous_reconstructs_and_recovers_positions(device, sim_none_16):
    """16 × 16 noise-free scan, 0.4 px RMS position errors: 60 passes (GD after the tenth)
    reconstruct the object and bring the positions to the sequential engine's floor on this
    data (its rms after the same passes: the gridded model's mismatch with the simulator's
    analytic one), within a factor 2; the object's phase correlates with the truth like
    ePIE's (≥ 0.99)."""
    sim = sim_none_16
    true = np.asarray(sim.positions_true_A)
    start = true + np.random.default_rng(7).normal(0.0, 0.3, true.shape) * sim.pixel_size_A
    common = dict(iterations=60, fixed=10)
    sequential = _reconstruct(sim, EngineConfig(upsample=1), start, **common)
    state = _reconstruct(sim, EngineConfig(upsample=1, update=SIMULTANEOUS, device=device,
                                           batch_size=32), start, **common)
    start_rms = _position_rms_px(dataclasses.replace(state, positions_A=start), true)
    floor = _position_rms_px(sequential, true)
    assert start_rms > 0.35
    assert floor < 0.1 * start_rms  # the sequential reference does converge
    assert _position_rms_px(state, true) < 2 * floor
    pixels = np.stack(np.indices(state.object.shape), axis=-1) * state.pixel_size_A
    truth = transmission(pixels + state.object_origin_A, sim.params.crystal)
    mask = scan_mask(state.object.shape, state.object_origin_A, state.pixel_size_A, true)
    assert phase_correlation(np.angle(state.object), np.angle(truth), mask) >= 0.99


def test_the_numpy_module_runs_on_the_host():
    arrays = array_module(Device.CPU)
    host = np.arange(4.0)
    assert arrays.on_host
    assert arrays.to_host(arrays.to_device(host)) is host
    copied = arrays.to_device(host, np.complex64, copy=True)
    assert copied.dtype == np.complex64
    assert not np.shares_memory(copied, host)
