"""Oracle tests of :func:`icgd_core.engine.keep_quadratic_phase`: a probe update's change of
defocus and two-fold astigmatism is taken off, every other change is kept."""

import numpy as np
import pytest

from icgd_core.engine import keep_quadratic_phase
from icgd_core.physics import Aberrations, make_probe, real_space_pixel_A

WINDOW_PX, ENERGY_EV, SEMIANGLE_MRAD, PIXEL_INVA = 64, 80_000.0, 30.0, 0.03
PIXEL_A = real_space_pixel_A(WINDOW_PX, PIXEL_INVA)


def _probe(**aberrations) -> np.ndarray:
    return make_probe(WINDOW_PX, ENERGY_EV, SEMIANGLE_MRAD, PIXEL_INVA,
                      Aberrations(**aberrations))


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


BEFORE = {"C10_A": -150.0, "C30_A": 1e4}


@pytest.mark.parametrize("change", [
    {"C10_A": -140.0},
    {"C10_A": -160.0, "C12_A": 5.0, "C12_angle_deg": 30.0},
])
def test_a_change_of_defocus_and_astigmatism_is_taken_off(change):
    before, after = _probe(**BEFORE), _probe(**{**BEFORE, **change})
    assert _relative(after, before) > 0.1  # the change is large
    kept = keep_quadratic_phase(before, after, PIXEL_A)
    assert _relative(kept, before) < 1e-5  # float32 probes
    assert kept.dtype == after.dtype
    assert np.sum(np.abs(kept) ** 2) == pytest.approx(np.sum(np.abs(after) ** 2), rel=1e-5)


def test_other_aberrations_and_a_shift_are_kept():
    before = _probe(**BEFORE)
    trefoil = _probe(**BEFORE, C23_A=300.0)
    assert _relative(keep_quadratic_phase(before, trefoil, PIXEL_A), trefoil) < 1e-5
    # a shift of 0.3 pixel, about what one pass may move the probe (a phase ramp of at most
    # 0.7 rad over the aperture)
    kx = np.fft.fftfreq(WINDOW_PX)[None, :]
    spectrum = np.fft.fft2(np.fft.ifftshift(before)) * np.exp(-2j * np.pi * 0.3 * kx)
    shifted = np.fft.fftshift(np.fft.ifft2(spectrum)).astype(np.complex64)
    assert _relative(keep_quadratic_phase(before, shifted, PIXEL_A), shifted) < 1e-5


def test_a_change_too_large_to_read_is_left_as_it_is():
    """A shift of four pixels wraps the spectrum's phase difference several times: no smooth
    fit explains it, so nothing is taken off rather than a wrong quadratic phase."""
    before = _probe(**BEFORE)
    shifted = np.roll(before, 4, axis=1)
    np.testing.assert_array_equal(keep_quadratic_phase(before, shifted, PIXEL_A), shifted)


def test_mismatched_probes_are_refused():
    with pytest.raises(ValueError, match="one shape"):
        keep_quadratic_phase(np.ones((8, 8), np.complex64), np.ones((8, 9), np.complex64), 0.1)
