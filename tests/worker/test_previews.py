"""The PNG previews show what they claim: phase, amplitude, probe, corrections, error curve."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from PIL import Image

from icgd_core.workflow_types import ReconstructionResult
from worker.previews import (
    PREVIEW_NAMES,
    amplitude_image,
    curve_points,
    error_image,
    phase_image,
    positions_image,
    probe_image,
    quiver_geometry,
    to_uint8,
    write_previews,
)

RED = np.array([200, 30, 30])


def _grid(n: int = 5, step_A: float = 2.0) -> np.ndarray:
    iy, ix = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    return np.stack([iy.ravel(), ix.ravel()], axis=1).astype(np.float64) * step_A


def test_to_uint8_is_linear_and_ignores_outliers_and_nan() -> None:
    ramp = np.linspace(0.0, 1.0, 1001)
    with_outlier = np.append(ramp, [1e6, np.nan])
    out = to_uint8(with_outlier, clip_percent=0.5)
    assert out[0] == 0
    assert out[1000] >= 250  # the outlier does not squash the ramp
    assert np.all(np.diff(out[:995].astype(int)) >= 0)
    assert to_uint8(np.full((3, 3), 7.0)).tolist() == [[128] * 3] * 3
    assert to_uint8(np.array([np.nan, np.inf])).tolist() == [0, 0]


def test_phase_and_amplitude_images_show_the_object() -> None:
    phase = np.zeros((32, 64))
    phase[:, 32:] = 1.0  # rad
    amplitude = np.tile(np.linspace(0.5, 1.0, 64), (32, 1))
    obj = (amplitude * np.exp(1j * phase)).astype(np.complex64)
    ph = np.asarray(phase_image(obj))
    assert ph.shape == (32, 64)
    assert (ph[:, :32] == 0).all()
    assert (ph[:, 32:] == 255).all()
    am = np.asarray(amplitude_image(obj)).astype(int)
    assert (np.diff(am[0]) >= 0).all()
    assert am[0, 0] < 5
    assert am[0, -1] > 250


def test_large_objects_are_shrunk_to_1024_px() -> None:
    assert phase_image(np.ones((3000, 1500), dtype=np.complex64)).size == (512, 1024)


def test_probe_image_brightness_is_amplitude_and_hue_is_phase() -> None:
    yy, xx = np.mgrid[-16:16, -16:16]
    disc = (np.hypot(yy, xx) < 8).astype(float)
    probe = disc * np.exp(1j * np.where(xx < 0, np.pi / 2, -np.pi / 2))
    rgb = np.asarray(probe_image(probe)).astype(int)
    assert rgb.shape == (32, 32, 3)
    assert (rgb[0, 0] == 0).all()  # no amplitude: black
    left, right = rgb[16, 10], rgb[16, 22]
    assert left.max() == 255
    assert right.max() == 255
    assert np.abs(left - right).max() > 100  # opposite phases: different colours


@pytest.mark.parametrize(("shift_A", "direction"), [((0.0, 0.1), (1, 0)), ((0.1, 0.0), (0, 1))])
def test_quiver_arrows_point_along_the_correction(shift_A, direction) -> None:
    nominal = _grid()
    final = nominal + np.array(shift_A)
    tails, tips, magnification = quiver_geometry(nominal, final, 800, 48)
    px_per_A = (800 - 2 * 48) / 8.0  # 5 points 2 Å apart span 8 Å
    spacing_px = 2.0 * px_per_A
    arrows = tips - tails
    np.testing.assert_allclose(arrows, np.tile(0.8 * spacing_px * np.array(direction), (25, 1)))
    np.testing.assert_allclose(magnification, 0.8 * spacing_px / (0.1 * px_per_A))
    np.testing.assert_allclose(tails[0], [48, 48])  # x right, y down, from the first point


def test_positions_image_draws_arrows_on_the_right_side() -> None:
    nominal = _grid()
    image = np.asarray(positions_image(nominal, nominal + np.array([0.0, 0.1])))
    tails, tips, _ = quiver_geometry(nominal, nominal + np.array([0.0, 0.1]), 800, 48)
    (x0, y0), (x1, _) = tails[10], tips[10]  # row 2, first column: the margin is behind it
    assert x1 - x0 > 100
    ahead = image[round(y0), round((x0 + x1) / 2)]
    behind = image[round(y0), round(x0 - 20)]
    assert (ahead == RED).all()
    assert (behind == 255).all()


def test_quiver_without_corrections_draws_no_arrow() -> None:
    nominal = _grid()
    image = np.asarray(positions_image(nominal, nominal.copy()))
    assert not (image == RED).all(axis=-1).any()
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        quiver_geometry(nominal, nominal[:3], 800, 48)


def test_error_curve_goes_down_for_a_decreasing_error() -> None:
    error = [np.nan, *np.geomspace(1.0, 1e-3, 50)]
    points, (low, high) = curve_points(error, 800, 500, 48)
    assert len(points) == 50  # the NaN is left out
    ys = [y for _, y in points]
    assert all(b > a for a, b in itertools.pairwise(ys))  # lower on screen = smaller
    assert (points[0][1], points[-1][1]) == (48, 500 - 48)
    np.testing.assert_allclose((low, high), (1e-3, 1.0))
    image = np.asarray(error_image(error)).astype(int)
    blue = np.argwhere((image[:, :, 2] > 150) & (image[:, :, 0] < 100))
    first, last = blue[blue[:, 1].argmin()], blue[blue[:, 1].argmax()]
    assert first[0] < last[0]
    assert np.asarray(error_image([])).shape == (500, 800, 3)


def test_write_previews_writes_five_pngs_atomically(tmp_path) -> None:
    nominal = _grid(4)
    obj = np.exp(1j * np.random.default_rng(1).normal(size=(40, 40))).astype(np.complex64)
    result = ReconstructionResult(
        object=obj,
        probe=obj[:16, :16],
        object_origin_A=np.zeros(2),
        pixel_size_A=0.2,
        positions_nominal_A=nominal,
        positions_calibrated_A=nominal,
        positions_final_A=nominal + 0.05,
        positions_history={},
        shifts={},
        error=(0.3, 0.2, 0.1),
        position_update_rms_A=(0.0, 0.0, 0.0),
        calibration=None,
        k_cut_invA=None,
        config_json="{}",
        completed=True,
        stage="stage4",
        iteration=3,
    )
    paths = write_previews(result, tmp_path / "previews")
    assert sorted(paths) == sorted(PREVIEW_NAMES)
    assert sorted(p.name for p in (tmp_path / "previews").iterdir()) == sorted(
        f"{n}.png" for n in PREVIEW_NAMES
    )
    for path in paths.values():
        with Image.open(path) as png:
            png.verify()
