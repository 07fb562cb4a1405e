"""Ground-truth tests of the iCGD constraints (affine, line, LPF, HPF, automatic k_l)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.fft
from hypothesis import given, settings
from hypothesis import strategies as st

from icgd_core.constraints import (
    HpfMethod,
    affine_component,
    affine_field,
    bragg_cutoff_invA,
    hpf_component,
    hpf_maps,
    line_component,
    lpf_component,
    lpf_maps,
)

MOS2_A = 3.16  # Å, lattice constant of 1H-MoS2
K_BRAGG_MOS2 = 2.0 / (math.sqrt(3.0) * MOS2_A)  # 1/Å, first-order {100} reflections


def raster(ny: int, nx: int, step: float, origin=(2.0, 3.0)) -> np.ndarray:
    """Nominal raster positions (N, 2) (y, x) in Å, flat index n = iy * Nx + ix."""
    iy, ix = np.divmod(np.arange(ny * nx), nx)
    return np.column_stack([origin[0] + iy * step, origin[1] + ix * step]).astype(np.float64)


def to_maps(d: np.ndarray, ny: int, nx: int) -> np.ndarray:
    return d.T.reshape(2, ny, nx)


# ---------------------------------------------------------------------------- affine


@settings(max_examples=30, deadline=None)
@given(
    matrix=st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6),
    weight=st.floats(0.1, 8.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_affine_returns_weighted_exact_affine_field_and_its_matrix(matrix, weight, seed):
    rng = np.random.default_rng(seed)
    pos = raster(9, 11, 0.5) + rng.normal(0, 0.05, (99, 2))
    center = pos.mean(axis=0)
    a_true = np.array(matrix).reshape(3, 2)
    centred = pos - center
    dx = a_true[0, 0] * centred[:, 1] + a_true[1, 0] * centred[:, 0] + a_true[2, 0]
    dy = a_true[0, 1] * centred[:, 1] + a_true[1, 1] * centred[:, 0] + a_true[2, 1]
    d = np.column_stack([dy, dx])

    out = affine_component(d, pos, center, weight)

    np.testing.assert_allclose(out.matrix, a_true, atol=1e-12)
    np.testing.assert_allclose(out.shift_A, weight * d, atol=1e-12)
    np.testing.assert_allclose(affine_field(pos, center, out.matrix), d, atol=1e-12)


def test_affine_of_field_without_affine_part_is_zero():
    rng = np.random.default_rng(1)
    pos = raster(12, 10, 0.4)
    center = pos.mean(axis=0)
    basis = np.column_stack([pos[:, 1] - center[1], pos[:, 0] - center[0], np.ones(len(pos))])
    q, _ = np.linalg.qr(basis)
    d = rng.normal(0, 0.3, (len(pos), 2))
    d -= q @ (q.T @ d)  # orthogonal to span{x, y, 1}

    out = affine_component(d, pos, center, 4.0)

    assert np.abs(out.shift_A).max() < 1e-12
    assert np.abs(out.matrix).max() < 1e-12


def test_affine_x_compression_appears_in_dx_proportional_to_x():
    pos = raster(10, 14, 0.6)
    center = pos.mean(axis=0)
    compression = 0.05  # 5 % along x (the fast axis), as in the paper's Fig. 1
    d = np.zeros_like(pos)
    d[:, 1] = -compression * (pos[:, 1] - center[1])

    out = affine_component(d, pos, center, 1.0)

    expected = np.zeros((3, 2))
    expected[0, 0] = -compression  # row x, column dx
    np.testing.assert_allclose(out.matrix, expected, atol=1e-14)
    np.testing.assert_allclose(out.shift_A[:, 0], 0.0, atol=1e-14)  # no dy
    np.testing.assert_allclose(out.shift_A[:, 1], -compression * (pos[:, 1] - center[1]))


def test_affine_leaves_inputs_alone_and_rejects_bad_shapes():
    pos = raster(4, 5, 1.0)
    d = np.random.default_rng(2).normal(size=pos.shape)
    pos0, d0 = pos.copy(), d.copy()
    affine_component(d, pos, pos.mean(axis=0), 2.0)
    np.testing.assert_array_equal(pos, pos0)
    np.testing.assert_array_equal(d, d0)
    with pytest.raises(ValueError, match="d_A has 19 rows"):
        affine_component(d[:-1], pos, pos.mean(axis=0), 2.0)
    with pytest.raises(ValueError, match="scan_center_A"):
        affine_component(d, pos, (1.0, 2.0, 3.0), 2.0)
    bad = d.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="d_A contains NaN or Inf \\(first at row 3\\)"):
        affine_component(bad, pos, pos.mean(axis=0), 2.0)


# ------------------------------------------------------------------------------ line


def test_line_with_one_piece_is_row_mean_times_weight():
    ny, nx, weight = 7, 13, 0.5
    d = np.random.default_rng(3).normal(size=(ny * nx, 2))

    out = line_component(d, (ny, nx), 1, weight)

    for iy in range(ny):
        row = slice(iy * nx, (iy + 1) * nx)
        np.testing.assert_allclose(out[row], np.broadcast_to(weight * d[row].mean(axis=0), (nx, 2)))


def test_line_reproduces_piecewise_constant_rows_at_piece_centres():
    ny, nx, n_pieces, weight = 4, 15, 3, 0.5  # pieces of 5 samples, centres at ix = 2, 7, 12
    rng = np.random.default_rng(4)
    values = rng.normal(size=(ny, n_pieces, 2))
    maps = np.repeat(values, 5, axis=1)  # (ny, nx, 2)
    d = maps.reshape(ny * nx, 2)

    out = line_component(d, (ny, nx), n_pieces, weight).reshape(ny, nx, 2)

    np.testing.assert_allclose(out[:, [2, 7, 12]], weight * values, atol=1e-14)
    np.testing.assert_allclose(out[:, :3], np.repeat(weight * values[:, :1], 3, axis=1), atol=1e-14)


@settings(max_examples=40, deadline=None)
@given(
    nx=st.integers(2, 40),
    pieces=st.integers(2, 40),
    slope=st.floats(-1, 1),
    offset=st.floats(-1, 1),
)
def test_line_reproduces_linear_rows_between_outer_centres(nx, pieces, slope, offset):
    pieces = min(pieces, nx)
    ny = 3
    ix = np.arange(nx, dtype=np.float64)
    row = offset + slope * ix
    d = np.stack([np.tile(row, ny), np.tile(-row, ny)], axis=1)

    out = line_component(d, (ny, nx), pieces, 1.0).reshape(ny, nx, 2)

    bounds = np.linspace(0, nx, pieces + 1).round().astype(int)
    first = 0.5 * (bounds[0] + bounds[1] - 1)
    last = 0.5 * (bounds[-2] + bounds[-1] - 1)
    expected = offset + slope * np.clip(ix, first, last)  # constant beyond the outer centres
    np.testing.assert_allclose(out[:, :, 0], np.broadcast_to(expected, (ny, nx)), atol=1e-12)
    np.testing.assert_allclose(out[:, :, 1], -np.broadcast_to(expected, (ny, nx)), atol=1e-12)


def test_line_rejects_impossible_piece_counts():
    d = np.zeros((12, 2))
    with pytest.raises(ValueError, match="n_pieces must be between 1 and the row length Nx=4"):
        line_component(d, (3, 4), 5, 0.5)
    with pytest.raises(ValueError, match="n_pieces"):
        line_component(d, (3, 4), 0, 0.5)
    with pytest.raises(ValueError, match="d_A has 12 rows but 15 are expected"):
        line_component(d, (3, 5), 1, 0.5)


# ------------------------------------------------------------------------------- LPF


def dct_mode(ny: int, nx: int, my: int, mx: int) -> np.ndarray:
    iy, ix = np.mgrid[0:ny, 0:nx]
    return np.cos(np.pi * my * (2 * iy + 1) / (2 * ny)) * np.cos(
        np.pi * mx * (2 * ix + 1) / (2 * nx)
    )


def test_lpf_keeps_plane_plus_modes_below_cut_exactly_and_is_a_projection():
    ny, nx, step, k_cut = 32, 40, 0.5, 0.18
    iy, ix = np.mgrid[0:ny, 0:nx]
    # DCT modes (my, mx) at |k| = hypot(my / (2 ny step), mx / (2 nx step)) < 0.18 1/Å
    dy = 0.3 * dct_mode(ny, nx, 2, 3) + 0.01 * iy - 0.02 * ix + 0.4
    dx = -0.2 * dct_mode(ny, nx, 4, 1) + 0.1 * dct_mode(ny, nx, 0, 5)
    d = np.column_stack([dy.ravel(), dx.ravel()])

    out = lpf_component(d, (ny, nx), step, k_cut)

    np.testing.assert_allclose(out, d, atol=1e-12)
    noise = np.random.default_rng(8).normal(size=d.shape)
    once = lpf_component(noise, (ny, nx), step, k_cut)
    np.testing.assert_allclose(lpf_component(once, (ny, nx), step, k_cut), once, atol=1e-12)
    np.testing.assert_allclose(np.sum(once * (noise - once)), 0.0, atol=1e-9)  # orthogonal


def test_lpf_keeps_smooth_gaussian_displacement_within_edge_kink_bound():
    # the paper's Fig. 5 case: Gaussian-shaped x displacement, sigma 7 Å, 0.5 Å amplitude
    ny, nx, step, k_cut = 48, 48, 0.8, 0.5 * K_BRAGG_MOS2
    pos = raster(ny, nx, step, origin=(0.0, 0.0))
    centre = pos.mean(axis=0)
    amplitude, sigma = 0.5, 7.0
    r2 = np.sum((pos - centre) ** 2, axis=1)
    d = np.zeros_like(pos)
    d[:, 1] = amplitude * np.exp(-r2 / (2 * sigma**2))

    out = lpf_component(d, (ny, nx), step, k_cut)

    # Its spectrum above k_cut is ~exp(-2 (pi sigma k_cut)^2) ~ 1e-14; what is lost is the
    # kink that the mirror extension puts at the edges: a slope jump 2|f'| filtered at k_cut
    # deviates by |f'| / (pi^2 k_cut) at the edge (f' in Å/Å; the symmetric bump has no plane).
    field = to_maps(d, ny, nx)[1]
    edge_slope = (
        max(np.abs(field[:, 1] - field[:, 0]).max(), np.abs(field[1, :] - field[0, :]).max()) / step
    )
    tolerance = 2.0 * edge_slope / (math.pi**2 * k_cut)
    assert tolerance < 0.02 * amplitude  # the test means something
    assert np.abs(out - d).max() < tolerance


def dirichlet(alpha: np.ndarray, n: int) -> np.ndarray:
    """|sum_{j<n} exp(i alpha j)| = |sin(n alpha / 2) / sin(alpha / 2)|."""
    num, den = np.abs(np.sin(n * alpha / 2)), np.abs(np.sin(alpha / 2))
    return np.where(den < 1e-12, n, num / np.maximum(den, 1e-300))


def test_lpf_removes_lattice_frequency_above_cut():
    ny, nx, step = 40, 64, 0.4
    k_cut = 0.5 * K_BRAGG_MOS2
    amplitude, phase0 = 0.2, 0.7
    omega = 2 * np.pi * K_BRAGG_MOS2 * step  # rad per sample along x
    ix = np.arange(nx)
    row = amplitude * np.cos(omega * ix + phase0)
    d = np.zeros((ny * nx, 2))
    d[:, 1] = np.tile(row, ny)

    out = lpf_component(d, (ny, nx), step, k_cut)

    # The filter is the orthogonal projection onto V = {DCT modes below k_cut} + {planes}.
    # f depends on x only, so only my = 0 and the x ramp matter (the y ramp less its band
    # part has zero mean along y): ||out|| = sqrt(ny) ||P_V row|| <= sqrt(ny) (||P_L row|| +
    # |<row, e>|), e the unit ramp direction orthogonal to L.  Mode mx of cos(omega n + phi)
    # has |c| <= s_m A/2 (D(omega + theta) + D(omega - theta)), theta = pi mx / nx, D the
    # Dirichlet kernel, s_0 = 1/sqrt(nx), s_m = sqrt(2/nx).
    kept = np.arange(nx)[np.arange(nx) / (2 * nx * step) < k_cut]
    theta = np.pi * kept / nx
    scale = np.where(kept == 0, math.sqrt(1 / nx), math.sqrt(2 / nx))
    coef_bound = (
        scale * amplitude / 2 * (dirichlet(omega + theta, nx) + dirichlet(omega - theta, nx))
    )
    lp_bound = np.sqrt(np.sum(coef_bound**2))
    basis = np.cos(np.pi * kept[None, :] * (2 * ix[:, None] + 1) / (2 * nx))
    q, _ = np.linalg.qr(np.column_stack([basis, ix]))
    ramp_term = abs(q[:, -1] @ row)
    bound = math.sqrt(ny) * (lp_bound + ramp_term)
    norm_in = np.linalg.norm(d[:, 1])
    assert bound < 0.3 * norm_in  # the test means something
    assert np.linalg.norm(out) <= bound
    # and the output is that projection (oracle: explicit basis + QR)
    np.testing.assert_allclose(out[:, 1], np.tile(q @ (q.T @ row), ny), atol=1e-12)
    assert np.abs(out[:, 0]).max() < 1e-13  # nothing leaks into the other component


def test_lpf_rejects_bad_frequency_and_step():
    d = np.zeros((12, 2))
    with pytest.raises(ValueError, match="k_cut_invA must be a positive spatial frequency"):
        lpf_component(d, (3, 4), 0.5, 0.0)
    with pytest.raises(ValueError, match="scan_step_A must be positive"):
        lpf_component(d, (3, 4), -0.5, 0.2)


# ------------------------------------------------------------------------------- HPF


def lattice_maps(ny, nx, step, rng, amplitude, envelope):
    """Correlation-effect-like pattern: first and second order of a hexagonal lattice."""
    iy, ix = np.mgrid[0:ny, 0:nx]
    y, x = iy * step, ix * step
    maps = np.zeros((2, ny, nx))
    freqs = []
    for j in range(3):
        angle = 0.23 + j * np.pi / 3
        for order in (1.0, math.sqrt(3.0)):
            k = order * K_BRAGG_MOS2 * np.array([np.sin(angle), np.cos(angle)])
            k = k if (k[0] > 0 or (k[0] == 0 and k[1] > 0)) else -k
            freqs.append(k)
            arg = 2 * np.pi * (k[0] * y + k[1] * x)
            maps[0] += amplitude * envelope * np.cos(arg + rng.uniform(0, 2 * np.pi))
            maps[1] += amplitude * envelope * np.cos(arg + rng.uniform(0, 2 * np.pi))
    return maps, np.array(freqs)


def test_hpf_removes_lattice_pattern_and_keeps_noise():
    rng = np.random.default_rng(5)
    ny, nx, step, sigma = 64, 64, 0.4, 0.05
    k_cut = 0.5 * K_BRAGG_MOS2
    noise = rng.normal(0, sigma, (2, ny, nx))
    ix = np.arange(nx)[None, :]
    lattice, freqs = lattice_maps(ny, nx, step, rng, 0.2, envelope=0.6 + 0.8 * ix / nx)
    d = (noise + lattice).reshape(2, -1).T

    out = hpf_component(d, (ny, nx), step, k_cut, threshold=5.0)
    found = hpf_maps(noise + lattice, step, k_cut, 5.0).peaks_invA

    # every injected frequency is found within one zero-padded Fourier pixel
    pixel = 1.0 / (2 * nx * step)
    dist = np.linalg.norm(found[:, None, :] - freqs[None, :, :], axis=2)
    assert np.all(dist.min(axis=0) < pixel)
    # what remains is the high-passed noise, less its projection on the 12 J fitted basis
    # functions (sigma * sqrt(12 J / N) rms per component); margin 1.5 covers the chi-square
    # spread of that projection (12 J >= 72 degrees of freedom: < 20 % in power).
    noise_high = noise - lpf_maps(noise, step, k_cut)
    err = np.sqrt(np.mean((to_maps(out, ny, nx) - noise_high) ** 2))
    before = np.sqrt(np.mean((noise + lattice - noise_high) ** 2))
    assert before > 5 * sigma
    assert err < 1.5 * sigma * math.sqrt(12 * len(found) / (ny * nx))


@pytest.mark.parametrize("method", list(HpfMethod))
def test_hpf_keeps_white_noise_at_its_radial_power(method):
    rng = np.random.default_rng(6)
    ny, nx, step, sigma = 64, 64, 0.4, 0.1
    k_cut = 0.5 * K_BRAGG_MOS2
    noise = rng.normal(0, sigma, (2, ny, nx))

    out = hpf_maps(noise, step, k_cut, 5.0, method=method).maps

    # Orthonormal DCT: each mode of white noise has summed power sigma^2 chi^2_2, mean
    # 2 sigma^2, std 2 sigma^2; a bin of M modes has a mean within 5 / sqrt(M) (5 std).
    power = np.sum(scipy.fft.dctn(out, norm="ortho", axes=(1, 2)) ** 2, axis=0)
    ky = np.arange(ny)[:, None] / (2 * ny * step)
    kx = np.arange(nx)[None, :] / (2 * nx * step)
    radius = np.hypot(ky, kx)
    assert np.all(power[radius < k_cut] < 1e-20)
    edges = np.linspace(k_cut, radius.max(), 9)
    for lo, hi in itertools.pairwise(edges):
        sel = (radius >= lo) & (radius < hi)
        m = int(sel.sum())
        assert abs(power[sel].mean() / (2 * sigma**2) - 1) < 5 / math.sqrt(m), (lo, hi, m)


def test_hpf_removes_content_below_cut():
    ny, nx, step = 32, 48, 0.5
    k_cut = 0.5 * K_BRAGG_MOS2
    iy, ix = np.mgrid[0:ny, 0:nx]
    smooth = np.stack(
        [0.3 * dct_mode(ny, nx, 3, 2) + 0.05 * iy + 1.0, -0.2 * dct_mode(ny, nx, 1, 6) + 0.02 * ix]
    )
    for method in HpfMethod:
        out = hpf_maps(smooth, step, k_cut, 5.0, method=method)
        assert np.abs(out.maps).max() < 1e-12
        assert len(out.peaks_invA) == 0


def test_hpf_rescale_sets_flagged_power_to_bin_mean_with_phase_kept():
    rng = np.random.default_rng(7)
    ny = nx = 64
    step, sigma = 0.4, 0.05
    k_cut = 0.3
    # lattice on FFT pixels of the 64 x 64 grid: (m_y, m_x) = (5, 20) and (18, -7)
    iy, ix = np.mgrid[0:ny, 0:nx]
    high = rng.normal(0, sigma, (2, ny, nx))
    for my, mx in ((5, 20), (18, -7)):
        high += 0.3 * np.cos(2 * np.pi * (my * iy / ny + mx * ix / nx) + rng.uniform(0, 6.3))
    high -= lpf_maps(high, step, k_cut)  # the rescale works on what the DCT split leaves

    out = hpf_maps(high, step, k_cut, 5.0, method=HpfMethod.RESCALE)

    pix = {(round(k[0] * ny * step), round(k[1] * nx * step)) for k in out.peaks_invA}
    assert {(5, 20), (18, -7)} <= pix
    f_in, f_out = np.fft.fft2(high), np.fft.fft2(out.maps)
    p_out = np.sum(np.abs(f_out) ** 2, axis=0)
    for my, mx in ((5, 20), (18, -7)):
        # the replaced power is no larger than the threshold times what is left in the bin
        fy, fx = np.fft.fftfreq(ny, step), np.fft.fftfreq(nx, step)
        radius = np.hypot(fy[:, None], fx[None, :])
        r0 = radius[my, mx]
        ring = np.abs(radius - r0) < 0.5 / (nx * step)
        assert p_out[my, mx] < 5.0 * p_out[ring].mean()
        ratio = f_out[:, my, mx] / f_in[:, my, mx]
        assert np.allclose(ratio.imag, 0, atol=1e-9)
        assert np.all(ratio.real > 0)
        assert np.allclose(ratio.real, ratio.real[0])


def test_hpf_rejects_threshold_below_one():
    with pytest.raises(ValueError, match=r"threshold .* must exceed 1"):
        hpf_component(np.zeros((16, 2)), (4, 4), 0.5, 0.2, 0.5)


# ---------------------------------------------------------------------- automatic k_l


def mos2_like_phase(shape, pixel_A, angle, sigma_A=0.35, w_mo=1.0, w_s2=0.8, support=0.7):
    """Honeycomb of Gaussian columns (Mo and S2 sites), lattice only inside a central square."""
    ny, nx = shape
    yy, xx = np.mgrid[0:ny, 0:nx] * pixel_A
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    a1 = rot @ np.array([0.0, MOS2_A])
    a2 = rot @ np.array([MOS2_A * math.sqrt(3) / 2, MOS2_A / 2])
    size = np.array([ny, nx]) * pixel_A
    lo, hi = size * (1 - support) / 2, size * (1 + support) / 2
    n = int(max(size) / MOS2_A) + 4
    phase = np.zeros(shape)
    for i in range(-n, n + 1):
        for j in range(-n, n + 1):
            for offset, weight in ((np.zeros(2), w_mo), ((a1 + a2) / 3, w_s2)):
                p = i * a1 + j * a2 + offset
                if np.all(p > lo) and np.all(p < hi):
                    phase += weight * np.exp(
                        -((yy - p[0]) ** 2 + (xx - p[1]) ** 2) / (2 * sigma_A**2)
                    )
    return phase


@pytest.mark.parametrize(
    ("angle", "pixel_A", "shape"), [(0.0, 0.15, (200, 200)), (0.41, 0.12, (180, 220))]
)
def test_bragg_cutoff_finds_first_mos2_peak(angle, pixel_A, shape):
    # Mo : S2 = 1 : 0.8 makes the (110) peak at sqrt(3) |k_100| brighter than (100):
    # |1 + 0.8 exp(2 pi i / 3)| exp(-2 pi^2 s^2 k1^2) = 0.63 < 1.8 exp(-2 pi^2 s^2 k2^2) = 0.68,
    # so "strongest peak" would be wrong; the first (nearest) Bragg peak is wanted.
    obj = np.exp(0.4j * mos2_like_phase(shape, pixel_A, angle)).astype(np.complex64)

    result = bragg_cutoff_invA(obj, pixel_A, 0.5)

    fourier_pixel = 1.0 / (min(shape) * pixel_A)
    assert abs(result.k_bragg_invA - K_BRAGG_MOS2) < fourier_pixel
    assert result.k_cut_invA == pytest.approx(0.5 * result.k_bragg_invA)


def test_bragg_cutoff_rejects_featureless_object():
    with pytest.raises(ValueError, match="no Bragg peak"):
        bragg_cutoff_invA(np.ones((64, 64), np.complex64), 0.2, 0.5)
    with pytest.raises(ValueError, match="fraction must be in"):
        bragg_cutoff_invA(np.ones((64, 64), np.complex64), 0.2, 1.5)
