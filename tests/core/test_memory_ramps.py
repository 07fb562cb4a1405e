"""A pass's sub-pixel Fourier ramps: made in bounded blocks, to the bit of the full expression.

The ramps of ``N`` positions are two ``(N, K)`` arrays of the engine's complex dtype
(:func:`icgd_core.memory.ramp_bytes_per_pixel`); the float64 phases and their exponential are
made a block of positions at a time (:data:`icgd_core.memory.RAMP_WORK_BYTES`), never for all
``N`` at once, which in a dense 256² scan of 128² windows took some 0.8 GB.
"""

import tracemalloc

import numpy as np
import pytest

from icgd_core.engine._pass import _ramps
from icgd_core.fft import fftfreq
from icgd_core.memory import RAMP_WORK_BYTES, ramp_bytes_per_pixel
from icgd_core.physics import shift_ramps


def _fractions(n: int, seed: int) -> np.ndarray:
    """Sub-pixel remainders ``(n, 2)`` in ``[0, 1)`` px, as :func:`windows` gives them."""
    return np.random.default_rng(seed).uniform(0.0, 1.0, (n, 2))


@pytest.mark.parametrize("dtype", [np.complex64, np.complex128])
@pytest.mark.parametrize(("n", "k"), [(1, 16), (1500, 64), (700, 129)])
def test_blocked_ramps_equal_the_full_size_expression(dtype, n, k):
    fractions = _fractions(n, 1)
    # The expression that made all N at once (complex128, then rounded).
    full = np.exp(-2j * np.pi * fractions[:, :, None] * fftfreq(k)[None, None, :]).astype(dtype)
    ramp_y, ramp_x = _ramps(fractions, k, dtype)
    for ramp, axis in ((ramp_y, 0), (ramp_x, 1)):
        assert ramp.dtype == dtype
        assert ramp.shape == (n, k)
        assert ramp.flags.c_contiguous
        assert ramp.tobytes() == np.ascontiguousarray(full[:, axis]).tobytes()
    # Their outer product is the 2D ramp that moves a window by +fractions px.
    head = slice(0, 8)
    product = ramp_y[head, :, None] * ramp_x[head, None, :]
    np.testing.assert_allclose(product, shift_ramps(fractions[head], k), rtol=0, atol=1e-6)


@pytest.mark.parametrize("dtype", [np.complex64, np.complex128])
def test_making_the_ramps_allocates_the_two_arrays_and_one_block(dtype):
    n, k = 8192, 128  # 2²⁰ phases: 16 MiB of complex128 for each full-size temporary
    fractions = _fractions(n, 2)
    item = np.dtype(dtype).itemsize
    kept = n * k * ramp_bytes_per_pixel(item)
    tracemalloc.start()
    try:
        ramp_y, ramp_x = _ramps(fractions, k, dtype)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert ramp_y.nbytes + ramp_x.nbytes == kept
    # The results are traced; a full-size complex128 temporary (n·2·k·16 bytes) is not there.
    assert kept <= peak <= kept + RAMP_WORK_BYTES
    assert peak < kept + n * 2 * k * 16 // 4
