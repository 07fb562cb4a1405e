"""Ground-truth tests of the object deformation (paper EQ8)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import RegularGridInterpolator

from icgd_core.constraints import Boundary, deform_object, displacement_field_A

PIXEL_A = 0.25
SHAPE = (128, 128)
ORIGIN_A = np.array([-1.0, 2.0])  # (y, x) of object pixel (0, 0)
SCAN_SHAPE = (16, 16)
STEP_A = 1.5


def raster() -> np.ndarray:
    """Scan positions (N, 2) (y, x) in Å, well inside the object (margin ~ 7 Å)."""
    iy, ix = np.divmod(np.arange(SCAN_SHAPE[0] * SCAN_SHAPE[1]), SCAN_SHAPE[1])
    start = ORIGIN_A + 7.0
    return np.column_stack([start[0] + iy * STEP_A, start[1] + ix * STEP_A])


def pixel_grid_A() -> tuple[np.ndarray, np.ndarray]:
    iy, ix = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]].astype(np.float64)
    return ORIGIN_A[0] + iy * PIXEL_A, ORIGIN_A[1] + ix * PIXEL_A


def gaussian_blob(centre_A, sigma_px=1.5) -> np.ndarray:
    y, x = pixel_grid_A()
    s = sigma_px * PIXEL_A
    return np.exp(-((y - centre_A[0]) ** 2 + (x - centre_A[1]) ** 2) / (2 * s**2))


def centroid_A(image: np.ndarray, around_A, radius_A=2.0) -> np.ndarray:
    y, x = pixel_grid_A()
    w = image * (np.hypot(y - around_A[0], x - around_A[1]) < radius_A)
    return np.array([np.sum(w * y), np.sum(w * x)]) / np.sum(w)


def test_uniform_displacement_is_a_subpixel_fourier_shift():
    # band-limited periodic object: 1 + a few plane waves on FFT pixels, |k| <= 0.09 cycles/px
    rng = np.random.default_rng(0)
    n = SHAPE[0]
    waves = [((3, 5), 0.3), ((-7, 9), 0.2), ((11, -2), 0.25), ((0, 12), 0.15)]
    iy, ix = np.mgrid[0:n, 0:n]
    obj = np.ones(SHAPE, np.complex128)
    for (my, mx), amp in waves:
        obj += (
            amp
            * np.exp(1j * rng.uniform(0, 2 * np.pi))
            * np.exp(2j * np.pi * (my * iy + mx * ix) / n)
        )
    shift_A = np.array([0.37, -0.61])
    pos = raster()
    d = np.broadcast_to(shift_A, pos.shape)

    out = deform_object(obj.astype(np.complex64), PIXEL_A, ORIGIN_A, pos, d, SCAN_SHAPE)

    # o'(r) = o(r - d)  <=>  O'(k) = O(k) exp(-2 pi i k.d)
    ky, kx = np.fft.fftfreq(n)[:, None], np.fft.fftfreq(n)[None, :]
    d_px = shift_A / PIXEL_A
    expected = np.fft.ifft2(np.fft.fft2(obj) * np.exp(-2j * np.pi * (ky * d_px[0] + kx * d_px[1])))
    # Cubic-spline interpolation error <= 5/384 h^4 |f''''| per axis (Hall 1968), summed over
    # the two axes of the tensor spline, for each wave: 5/384 |a| ((2 pi k_y)^4 + (2 pi k_x)^4)
    # with k in cycles/pixel; x2 for real + imaginary parts sharing the bound; interior only
    # (16 px from the edges, where the boundary's influence has decayed by 0.27^16).
    tol = (
        2
        * sum(
            5 / 384 * amp * ((2 * np.pi * my / n) ** 4 + (2 * np.pi * mx / n) ** 4)
            for (my, mx), amp in waves
        )
        + 1e-6
    )  # float32 output
    inner = (slice(16, -16), slice(16, -16))
    assert tol < 0.01  # the test means something: a 0.4 px shift changes o by ~0.3
    assert np.abs(expected - obj)[inner].max() > 0.1
    assert np.abs(out[inner] - expected[inner]).max() < tol


def test_affine_displacement_moves_point_features_to_their_predicted_places():
    pos = raster()
    centre = pos.mean(axis=0)
    jac = np.array([[0.03, -0.02], [0.015, -0.04]])  # du/dr, (y, x) x (y, x)
    t = np.array([0.6, -0.45])

    def u(r):
        return (r - centre) @ jac.T + t

    d = u(pos)
    # one feature in the scan, one at its corner, one outside the scan (extrapolation)
    features = [centre + np.array([1.3, -2.1]), pos[-1] + [0.4, 0.2], pos[0] - [3.5, 4.0]]
    obj = np.ones(SHAPE, np.complex64)
    for f in features:
        obj += 0.5j * gaussian_blob(f)

    out = deform_object(obj, PIXEL_A, ORIGIN_A, pos, d, SCAN_SHAPE)

    # For an affine map T the centroid of f(T^-1 r) is exactly T(centroid of f); what is left
    # is the cubic interpolation of a sigma = 1.5 px Gaussian (relative error
    # <= 5/384 * 3 / 1.5^4 = 0.8 %), well below 0.05 px in the centroid.
    for f in features:
        moved = centroid_A(np.abs(out - 1), f + u(f))
        np.testing.assert_allclose(moved, f + u(f), atol=0.05 * PIXEL_A)
        assert np.linalg.norm(u(f)) > PIXEL_A  # the features really moved


@settings(max_examples=20, deadline=None)
@given(
    jac=st.lists(st.floats(-0.05, 0.05), min_size=4, max_size=4),
    offset=st.lists(st.floats(-1, 1), min_size=2, max_size=2),
)
def test_affine_displacement_gives_exactly_affine_field_everywhere(jac, offset):
    pos = raster()
    centre = pos.mean(axis=0) + np.array([0.3, -0.2])
    jac = np.array(jac).reshape(2, 2)
    d = (pos - centre) @ jac.T + np.array(offset)

    field = displacement_field_A(SHAPE, PIXEL_A, ORIGIN_A, pos, d, SCAN_SHAPE)

    y, x = pixel_grid_A()
    r = np.stack([y, x], axis=-1)
    expected = ((r - centre) @ jac.T + np.array(offset)).transpose(2, 0, 1)
    np.testing.assert_allclose(field, expected, atol=1e-12)


def test_smooth_field_interpolates_the_shifts_and_moves_features_with_them():
    rng = np.random.default_rng(1)
    jitter = rng.normal(0, 0.05, (256, 2))
    pos = raster() + jitter  # positions already a little off the raster
    span = STEP_A * (SCAN_SHAPE[0] - 1)

    def u(r):  # smooth non-uniform distortion (an LPF-like field), 0.4 Å peak
        s = (r - pos.mean(axis=0)) / span
        return np.column_stack(
            [0.3 * np.sin(np.pi * s[:, 1]), 0.4 * np.exp(-8 * (s**2).sum(axis=1))]
        )

    d = u(pos)
    field = displacement_field_A(SHAPE, PIXEL_A, ORIGIN_A, pos, d, SCAN_SHAPE)

    # The residual (non-affine) shifts sit on the raster fitted to the positions, so the
    # field at r_i is u at a point off by the jitter: error <= |grad u| * max|jitter|, with
    # |grad u| <= (0.3 pi + 0.4 * 16 * 0.25 * exp(-1/2)) / span (sine + Gaussian part).
    # Reading the field back at r_i (cubic, 0.25 Å grid of a field varying over ~5 Å) adds
    # < 1e-4 Å.
    grad = (0.3 * np.pi + 0.4 * 16 * 0.25 * np.exp(-0.5)) / span
    tol = grad * np.linalg.norm(jitter, axis=1).max() + 1e-4
    assert tol < 0.05 * np.abs(d).max()  # the test means something
    y, x = pixel_grid_A()
    interp = [RegularGridInterpolator((y[:, 0], x[0]), f, method="cubic") for f in field]
    at_pos = np.column_stack([g(pos) for g in interp])
    np.testing.assert_allclose(at_pos, d, atol=tol)

    i = 5 * 16 + 7
    obj = np.ones(SHAPE, np.complex64) + 0.5j * gaussian_blob(pos[i])
    out = deform_object(obj, PIXEL_A, ORIGIN_A, pos, d, SCAN_SHAPE)
    # the blob (sigma 0.375 Å) under r_i lands under r_i + d_i, to the field's accuracy
    # above; the field's curvature over the blob adds ~ |u''| sigma^2 ~ 1e-3 Å
    np.testing.assert_allclose(
        centroid_A(np.abs(out - 1), pos[i] + d[i]), pos[i] + d[i], atol=tol + 2e-3
    )


@pytest.mark.parametrize("boundary", list(Boundary))
def test_zero_displacement_is_identity_and_inputs_are_untouched(boundary):
    rng = np.random.default_rng(2)
    obj = (rng.normal(size=SHAPE) + 1j * rng.normal(size=SHAPE)).astype(np.complex64)
    pos = raster()
    d = np.zeros_like(pos)
    obj0, pos0 = obj.copy(), pos.copy()

    out = deform_object(obj, PIXEL_A, ORIGIN_A, pos, d, SCAN_SHAPE, boundary=boundary)

    assert out.dtype == np.complex64
    assert out.shape == SHAPE
    np.testing.assert_allclose(out, obj, atol=1e-5)  # spline through its own samples
    np.testing.assert_array_equal(obj, obj0)
    np.testing.assert_array_equal(pos, pos0)
    assert out is not obj


def test_bad_input_is_named():
    pos = raster()
    obj = np.ones(SHAPE, np.complex64)
    with pytest.raises(ValueError, match="displacement_A has 255 rows but 256"):
        deform_object(obj, PIXEL_A, ORIGIN_A, pos, np.zeros((255, 2)), SCAN_SHAPE)
    with pytest.raises(ValueError, match="pixel_size_A must be a positive length"):
        deform_object(obj, 0.0, ORIGIN_A, pos, np.zeros_like(pos), SCAN_SHAPE)
    with pytest.raises(ValueError, match="object_origin_A"):
        deform_object(obj, PIXEL_A, [1.0], pos, np.zeros_like(pos), SCAN_SHAPE)
    with pytest.raises(ValueError, match="2D raster"):
        deform_object(obj, PIXEL_A, ORIGIN_A, pos[:16], np.zeros((16, 2)), (1, 16))
    bad = obj.copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match="obj contains NaN"):
        deform_object(bad, PIXEL_A, ORIGIN_A, pos, np.zeros_like(pos), SCAN_SHAPE)
