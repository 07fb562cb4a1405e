"""The engine's fast paths against independent references: the in-place FFT entry point, the
fixed-probe pass (shifted probes made ahead in blocks), the fused modulus step, and the field
named by its errors."""

import dataclasses

import numba
import numpy as np
import pytest
import scipy.fft
from test_engine import _reference_pass, _sparse_problem

from icgd_core.config import ConfigError, Device, EngineConfig, NoiseModel, PositionsConfig
from icgd_core.engine import (
    HALO_PX,
    EpiePlan,
    epie_iteration,
    gpu_unavailable_reason,
    make_batches,
    windows,
)
from icgd_core.engine import _kernels as kernels
from icgd_core.engine.noise import modulus_factor
from icgd_core.fft import fft2_inplace


@pytest.mark.parametrize("dtype", [np.complex64, np.complex128])
@pytest.mark.parametrize("forward", [True, False], ids=["forward", "inverse"])
def test_fft2_inplace_equals_scipy_on_batches_and_strided_windows(dtype, forward):
    rng = np.random.default_rng(1)
    data = (rng.normal(size=(3, 12, 12)) + 1j * rng.normal(size=(3, 12, 12))).astype(dtype)
    transform = scipy.fft.fft2 if forward else scipy.fft.ifft2
    tolerance = 1e-5 if dtype == np.complex64 else 1e-12

    batch = data.copy()
    fft2_inplace(batch, forward=forward, workers=2)
    np.testing.assert_allclose(batch, transform(data, norm="ortho"), atol=tolerance)

    padded = np.zeros((12, 14), dtype)  # a window with a column either side, left untouched
    padded[:, 1:-1] = data[0]
    fft2_inplace(padded[:, 1:-1], forward=forward)
    np.testing.assert_allclose(padded[:, 1:-1], transform(data[0], norm="ortho"), atol=tolerance)
    assert not np.any(padded[:, [0, -1]])


def test_fft2_inplace_round_trip_keeps_parseval():
    rng = np.random.default_rng(2)
    wave = (rng.normal(size=(16, 16)) + 1j * rng.normal(size=(16, 16))).astype(np.complex64)
    work = wave.copy()
    fft2_inplace(work, forward=True)
    assert np.sum(np.abs(work) ** 2) == pytest.approx(np.sum(np.abs(wave) ** 2), rel=1e-5)
    fft2_inplace(work, forward=False)
    np.testing.assert_allclose(work, wave, atol=1e-5)


@pytest.fixture(scope="module")
def sparse():
    patterns, start, truth = _sparse_problem()
    state = dataclasses.replace(start, object=(0.5 * truth + 0.5).astype(np.complex64))
    return patterns, state, EpiePlan(patterns, EngineConfig())


def _one_per_batch(state, plan, seed: int):
    starts = windows(state.positions_A, state.object_origin_A, state.pixel_size_A,
                     plan.window_px).starts
    batches = make_batches(starts, plan.window_px + HALO_PX, np.random.default_rng(seed))
    return [np.array([i]) for b in batches for i in b]


def test_fixed_probe_pass_matches_the_reference(sparse):
    """With the probe fixed, the shifted probes of one-position batches are made ahead in
    blocks; the pass still equals the float64 one-position-at-a-time reference."""
    patterns, state, plan = sparse
    batches = _one_per_batch(state, plan, seed=3)
    result = epie_iteration(plan, state, rng=np.random.default_rng(0), update_object=True,
                            update_probe=False, position_step=PositionsConfig(max_step_px=None),
                            batches=batches)
    obj, _, error, _, _ = _reference_pass(
        state, np.sqrt(patterns.astype(np.float64)), batches, plan.alpha, plan.beta,
        update_object=True, update_probe=False,
    )
    change = np.max(np.abs(obj - state.object))
    assert change > 1e-3  # the pass does change the object
    assert np.max(np.abs(result.state.object - obj)) < 1e-4 * change
    np.testing.assert_array_equal(result.state.probe, state.probe)
    assert result.error == pytest.approx(error, rel=1e-5)


def test_fixed_probe_blocks_equal_batches_of_one_made_each(sparse):
    """The block path (probe fixed) and the per-position path (probe updated, here with
    β = 0 so that it stays fixed) do the same arithmetic: the same object to the bit."""
    patterns, state, plan = sparse
    frozen = EpiePlan(patterns, EngineConfig(beta=0.0))
    batches = _one_per_batch(state, plan, seed=5)
    common = dict(rng=np.random.default_rng(0), update_object=True,
                  position_step=PositionsConfig(max_step_px=None), batches=batches)
    ahead = epie_iteration(frozen, state, update_probe=False, **common)
    each = epie_iteration(frozen, state, update_probe=True, **common)
    np.testing.assert_array_equal(ahead.state.object, each.state.object)
    np.testing.assert_array_equal(ahead.shifts_A, each.shifts_A)


def test_engine_config_errors_name_their_field(sparse):
    """The GPU refused where it cannot run (engine.device), and where it can, the sequential
    update it does not run (engine.update)."""
    patterns, _, _ = sparse
    field = "engine.device" if gpu_unavailable_reason() is not None else "engine.update"
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")) as raised:
        EpiePlan(patterns, EngineConfig(device=Device.GPU))
    assert raised.value.field == field


@pytest.mark.parametrize("model", [NoiseModel.AMPLITUDE, NoiseModel.POISSON])
@pytest.mark.parametrize("window", [16, 32], ids=["detector-window", "upsampled-window"])
def test_fused_modulus_step_equals_the_noise_model_factor(model, window):
    """The sequential pass's one-loop modulus step against :func:`modulus_factor` in NumPy:
    the detector's frequencies of ``Ψ`` scaled by ``f · scale``, the others (upsampling) set
    to zero, the error ``Σ(√I − |Ψ|)²``; and it reads no pixel beyond the detector's."""
    detector = 16
    rng = np.random.default_rng(7)
    wave = (rng.normal(size=(window, window)) + 1j * rng.normal(size=(window, window)))
    wave = wave.astype(np.complex64)
    wave[0, 0] = 0  # a dark model pixel: the floors keep it finite
    amplitude = np.abs(rng.normal(size=(detector, detector))).astype(np.float32)
    index = np.mod(np.round(np.fft.fftfreq(detector) * detector).astype(np.intp), window)
    floor, scale = np.float32(0.05), np.float32(0.7)

    psi = wave[np.ix_(index, index)].astype(np.complex128)
    modulus = np.abs(psi)
    residual = amplitude - modulus
    expected_error = float(np.sum(residual**2))
    factor = residual.copy()
    modulus_factor(amplitude.astype(np.float64), modulus.copy(), factor, model=model,
                   modulus_floor=float(floor), intensity_floor=float(floor))
    expected = np.zeros((window, window), np.complex128)
    expected[np.ix_(index, index)] = psi * factor * float(scale)

    work = wave.copy()
    factors = np.zeros((window, window) if window > detector else (1, 1), np.float32)
    error = kernels.modulus_step(work, amplitude, factors, index, model is NoiseModel.POISSON,
                                 floor, scale)
    assert error == pytest.approx(expected_error, rel=1e-5)
    np.testing.assert_allclose(work, expected, rtol=1e-5, atol=1e-6 * np.abs(expected).max())
    assert np.isfinite(work).all()


def test_kernels_compile_where_numba_cannot_cache():
    """A function whose source has no place for Numba's cache (here: code with no file, as a
    read-only install without a writable home has none) is compiled per process instead of
    failing at import, and computes the same."""
    namespace: dict = {}
    exec(compile("def twice(a):\n    return 2 * a\n", "<no file>", "exec"), namespace)
    with pytest.raises(RuntimeError, match="cannot cache"):
        numba.njit(cache=True)(namespace["twice"])
    twice = kernels.compiled()(namespace["twice"])
    np.testing.assert_array_equal(twice(np.arange(3.0)), [0.0, 2.0, 4.0])
