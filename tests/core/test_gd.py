"""The conventional GD position update (EQ5): sign, magnitude and guards.

Ground truth: noise-free patterns from the simulator's analytic forward model (probe centred,
object evaluated at the exact shifted sample points), so the engine's gridded model with a
Fourier-shifted probe differs from it only by discretisation (~1e-5 of the error metric).
"""

import numpy as np
import pytest

from icgd_core.config import EngineConfig, Mode, PositionsConfig, StepDenominator
from icgd_core.engine import EngineState, EpiePlan, epie_iteration, gd_step, gradient_terms
from icgd_core.physics import fourier_shift
from icgd_core.workflow_start import position_step

GD_ITERATIONS = 30
TOLERANCE_PX = 0.02


def _ifftshifted(sim) -> np.ndarray:
    k = sim.probe_true.shape[-1]
    return np.fft.ifftshift(np.asarray(sim.patterns).reshape(-1, k, k), axes=(-2, -1))


@pytest.fixture(scope="module")
def truth(sim_none_16):
    """(simulation, plan) with the true object and probe."""
    return sim_none_16, EpiePlan(_ifftshifted(sim_none_16), EngineConfig())


def _state(sim, positions_A) -> EngineState:
    return EngineState(
        object=sim.object_true,
        probe=sim.probe_true,
        positions_A=positions_A,
        object_origin_A=np.asarray(sim.object_origin_A),
        pixel_size_A=sim.pixel_size_A,
    )


def _gd_only(plan, state, config: PositionsConfig, iterations: int, seed: int = 0):
    """Iterate the GD step alone (object and probe fixed); returns the final positions."""
    rng = np.random.default_rng(seed)
    positions = np.array(state.positions_A)
    for _ in range(iterations):
        result = epie_iteration(
            plan,
            EngineState(state.object, state.probe, positions, state.object_origin_A,
                        state.pixel_size_A),
            rng=rng,
            update_object=False,
            update_probe=False,
            position_step=config,
        )
        positions = positions + result.shifts_A
    return positions


def _rms_px(positions_A, true_A, pixel_A) -> float:
    return float(np.sqrt(np.mean(np.sum((positions_A - true_A) ** 2, axis=1)))) / pixel_A


def test_true_positions_are_a_fixed_point(truth):
    sim, plan = truth
    result = epie_iteration(plan, _state(sim, sim.positions_true_A), rng=np.random.default_rng(0),
                            update_object=False, update_probe=False,
                            position_step=PositionsConfig())
    # Only the discretisation mismatch drives a step at the truth: far below the tolerance.
    assert _rms_px(result.shifts_A, 0.0, sim.pixel_size_A) < TOLERANCE_PX / 4


def test_uniform_offset_is_recovered_with_the_right_sign_and_size(truth):
    sim, plan = truth
    true = np.asarray(sim.positions_true_A)
    offset_px = np.array([0.3, -0.3])
    start = true + offset_px * sim.pixel_size_A
    first = epie_iteration(plan, _state(sim, start), rng=np.random.default_rng(0),
                           update_object=False, update_probe=False,
                           position_step=PositionsConfig()).shifts_A / sim.pixel_size_A
    # One least-squares step points back to the truth; since χ keeps only the part of the
    # position derivative that changes |Ψ|, it can undershoot but not overshoot (≤ 1 + slack).
    fraction = first.mean(axis=0) / -offset_px
    assert np.all(fraction > 0.1), fraction
    assert np.all(fraction < 1.05), fraction
    final = _gd_only(plan, _state(sim, start), PositionsConfig(), GD_ITERATIONS)
    assert _rms_px(final, true, sim.pixel_size_A) < TOLERANCE_PX


def test_random_offsets_are_recovered_per_position(truth):
    sim, plan = truth
    true = np.asarray(sim.positions_true_A)
    offsets_px = np.random.default_rng(7).normal(0.0, 0.2, true.shape)
    start = true + offsets_px * sim.pixel_size_A
    first = epie_iteration(plan, _state(sim, start), rng=np.random.default_rng(0),
                           update_object=False, update_probe=False,
                           position_step=PositionsConfig()).shifts_A / sim.pixel_size_A
    # Each position's own step points at its own error; the undershoot factor varies with the
    # local contrast, so the steps are strongly correlated with the errors, not proportional.
    for axis in range(2):
        assert np.corrcoef(first[:, axis], -offsets_px[:, axis])[0, 1] > 0.7
    final = _gd_only(plan, _state(sim, start), PositionsConfig(), GD_ITERATIONS)
    assert _rms_px(start, true, sim.pixel_size_A) > 0.2
    assert _rms_px(final, true, sim.pixel_size_A) < TOLERANCE_PX


def test_steps_are_clipped_to_max_step(truth):
    sim, plan = truth
    start = np.asarray(sim.positions_true_A) + 0.4 * sim.pixel_size_A
    clip = 0.05
    shifts = epie_iteration(plan, _state(sim, start), rng=np.random.default_rng(0),
                            update_object=False, update_probe=False,
                            position_step=PositionsConfig(max_step_px=clip)).shifts_A
    steps_px = np.abs(shifts) / sim.pixel_size_A
    assert steps_px.max() <= clip * (1 + 1e-12)
    assert np.mean(np.isclose(steps_px, clip)) > 0.5  # the 0.4 px error asks for more


def test_alpha_pos_scales_the_step(truth):
    sim, plan = truth
    start = np.asarray(sim.positions_true_A) + 0.1 * sim.pixel_size_A
    steps = [
        epie_iteration(plan, _state(sim, start), rng=np.random.default_rng(0),
                       update_object=False, update_probe=False,
                       position_step=PositionsConfig(alpha_pos=a, max_step_px=None)).shifts_A
        for a in (1.0, 2.5)
    ]
    np.testing.assert_allclose(steps[1], 2.5 * steps[0], rtol=1e-12, atol=0)


def test_gd_step_guards_a_flat_object():
    num = np.array([[1e-9, -1e-9], [0.3, 0.2], [0.0, 0.0]])
    den = np.array([[0.0, 0.0], [1.0, 2.0], [0.0, 0.0]])
    d = gd_step(num, den, PositionsConfig(max_step_px=None))
    assert np.all(np.isfinite(d))
    np.testing.assert_allclose(d[1], [0.3, 0.1])
    assert np.all(np.abs(d[[0, 2]]) < 1e-4)  # nothing to learn where Σ|g|² vanishes


def test_gradient_terms_match_a_direct_evaluation():
    rng = np.random.default_rng(3)
    b, k = 3, 12
    halo = (rng.normal(size=(b, k + 2, k + 2)) + 1j * rng.normal(size=(b, k + 2, k + 2)))
    probe = rng.normal(size=(b, k, k)) + 1j * rng.normal(size=(b, k, k))
    chi = rng.normal(size=(b, k, k)) + 1j * rng.normal(size=(b, k, k))
    halo, probe, chi = (a.astype(np.complex64) for a in (halo, probe, chi))
    num, den = gradient_terms(halo, probe, chi)
    h = halo.astype(np.complex128)
    d_dy = (h[:, 2:, 1:-1] - h[:, :-2, 1:-1]) / 2
    d_dx = (h[:, 1:-1, 2:] - h[:, 1:-1, :-2]) / 2
    for axis, derivative in enumerate((d_dy, d_dx)):
        g = probe * derivative
        np.testing.assert_allclose(num[:, axis], np.sum(np.conj(g) * chi, axis=(1, 2)).real,
                                   rtol=1e-4)
        np.testing.assert_allclose(den[:, axis], np.sum(np.abs(g) ** 2, axis=(1, 2)), rtol=1e-4)


def test_step_sign_on_a_single_feature():
    """One Gaussian blob, one position: the step points from the model towards the truth.

    Data and model are both built here with :func:`fourier_shift` (exact for this band-limited
    object), so the only difference is the position; the step along each axis must have the
    sign of ``true − model`` and at most its size.
    """
    k = 32
    yy, xx = np.indices((96, 96))
    blob = np.exp(1j * 0.8 * np.exp(-((yy - 48.0) ** 2 + (xx - 46.0) ** 2) / (2 * 2.5**2)))
    r = np.hypot(*np.meshgrid(np.fft.fftfreq(k), np.fft.fftfreq(k), indexing="ij"))
    probe = np.fft.fftshift(np.fft.ifft2((r < 0.2).astype(float)))
    probe = (probe / np.sqrt(np.sum(np.abs(probe) ** 2))).astype(np.complex64)
    pixel = 0.5
    origin = np.zeros(2)
    true_px = np.array([47.3, 45.6])
    window = np.floor(true_px).astype(int) - k // 2
    frac = true_px - np.floor(true_px)
    shifted = fourier_shift(probe, tuple(frac))
    patch = blob[window[0] : window[0] + k, window[1] : window[1] + k]
    intensity = np.abs(np.fft.fft2(shifted * patch, norm="ortho")) ** 2
    plan = EpiePlan(intensity[None].astype(np.float32), EngineConfig())
    for error_px in ([0.25, 0.0], [0.0, -0.25], [-0.2, 0.15]):
        model = (true_px + error_px)[None] * pixel
        state = EngineState(blob.astype(np.complex64), probe, model, origin, pixel)
        d = epie_iteration(plan, state, rng=np.random.default_rng(0), update_object=False,
                           update_probe=False,
                           position_step=PositionsConfig(max_step_px=None)).shifts_A[0] / pixel
        for axis in range(2):
            if error_px[axis] != 0:
                assert np.sign(d[axis]) == -np.sign(error_px[axis])
                assert abs(d[axis]) <= abs(error_px[axis]) * 1.05


@pytest.mark.parametrize(("mode", "resolved"), [
    ("icgd", StepDenominator.MEASURED),
    ("gd", StepDenominator.WINDOW),
    ("none", StepDenominator.MEASURED),
])
def test_auto_denominator_follows_the_mode(sim_none_16, mode, resolved):
    config = sim_none_16.to_config().model_copy(update={"mode": Mode(mode)})
    assert config.positions.denominator is StepDenominator.AUTO
    assert position_step(config).denominator is resolved
    # A choice made in the config is kept whatever the mode.
    chosen = config.model_copy(update={"positions": PositionsConfig(
        denominator=StepDenominator.MEASURED if mode == "gd" else StepDenominator.WINDOW)})
    assert position_step(chosen) == chosen.positions
