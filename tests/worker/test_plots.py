"""The matplotlib plots: each renders at its size and is not blank; the quivers show the shifts
of each class; the error plot marks the stage boundaries at the configured iterations."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import matplotlib
import numpy as np
import pytest
from matplotlib.quiver import Quiver
from PIL import Image

from icgd_core.config import ReconstructionConfig, example_config
from icgd_core.workflow import stage_plan
from icgd_core.workflow_types import ReconstructionResult, RunLog
from worker.plots import PLOT_NAMES, THUMB_PX, expected_size_px, figures_of, write_plots
from worker.plots.figures import (
    BOUNDARY_GID,
    downsample,
    error_figure,
    nice_length,
    positions_figure,
    quiver_subsample,
    stage_boundaries,
    stage_boundaries_from_json,
)

PIXEL_VARIANCE_FLOOR = 20.0  # grey levels²: a blank (single-colour) image has 0


def _grid(n: int, step_A: float = 2.0) -> np.ndarray:
    iy, ix = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    return np.stack([iy.ravel(), ix.ravel()], axis=1).astype(np.float64) * step_A


def _config(**schedule: int) -> ReconstructionConfig:
    data = example_config().model_dump(mode="json")
    data["schedule"] = {**data["schedule"], **schedule}
    return ReconstructionConfig.model_validate(data)


def make_result(*, n: int = 6, completed: bool = True, config_json: str | None = None,
                seed: int = 0) -> ReconstructionResult:
    rng = np.random.default_rng(seed)
    nominal = _grid(n)
    shifts = {k: rng.normal(scale=0.05, size=nominal.shape)
              for k in ("affine", "line", "lpf", "hpf", "unconstrained")}
    obj = (rng.uniform(0.8, 1.0, (60, 70)) * np.exp(1j * rng.normal(scale=0.3, size=(60, 70))))
    yy, xx = np.mgrid[-16:16, -16:16]
    probe = (np.hypot(yy, xx) < 8) * np.exp(1j * 0.05 * (yy**2 + xx**2))
    calibrated = nominal * 1.01
    final = calibrated + sum(shifts.values())
    iterations = 12
    return ReconstructionResult(
        object=obj.astype(np.complex64),
        probe=probe.astype(np.complex64),
        object_origin_A=np.array([-2.0, -2.0]),
        pixel_size_A=0.25,
        positions_nominal_A=nominal,
        positions_calibrated_A=calibrated,
        positions_final_A=final,
        log=RunLog(
            shifts=shifts,
            error=tuple(np.geomspace(1.0, 1e-2, iterations)),
            position_update_rms_A=tuple(rng.uniform(0.0, 0.1, iterations)),
            timings_s={"total": 1.5},
        ),
        calibration=None,
        k_cut_invA=None,
        config_json=config_json or _config(A=2, B=6, C=9, final=3).model_dump_json(),
        completed=completed,
        stage="stage4",
        iteration=iterations,
    )


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plots")
    return folder, write_plots(make_result(), folder)


def test_matplotlib_draws_on_agg():
    assert matplotlib.get_backend().lower() == "agg"


@pytest.mark.parametrize("name", PLOT_NAMES)
def test_every_plot_renders_at_its_size_and_is_not_blank(written, name):
    folder, paths = written
    assert paths[name] == folder / f"{name}.png"
    with Image.open(paths[name]) as png:
        assert png.format == "PNG"
        assert png.size == expected_size_px(name)
        grey = np.asarray(png.convert("L"), dtype=np.float64)
    assert grey.var() > PIXEL_VARIANCE_FLOOR
    svg = ET.parse(folder / f"{name}.svg").getroot()
    assert svg.tag.endswith("svg")
    with Image.open(folder / f"{name}.thumb.png") as thumb:
        assert max(thumb.size) == THUMB_PX
        assert np.asarray(thumb.convert("L"), dtype=np.float64).var() > PIXEL_VARIANCE_FLOOR
    leftovers = [p.name for p in folder.iterdir() if p.name.startswith(".")]
    assert leftovers == []  # written atomically: no temporary file stays behind


def test_object_plots_have_a_scale_bar_in_angstrom_and_a_colour_bar_in_radians():
    figures = figures_of(make_result())
    phase = figures["phase"]
    image_ax, colour_ax = phase.axes
    assert colour_ax.get_ylabel() == "phase (rad)"
    bars = [a for a in image_ax.artists if a.get_gid() == "scale-bar"]
    assert len(bars) == 1
    assert bars[0].txt_label.get_text().endswith(" Å")
    assert image_ax.get_xlabel() == "x (Å)"
    probe_labels = {ax.get_ylabel() for ax in figures["probe"].axes}
    assert {"amplitude (a.u.)", "phase (rad)"} <= probe_labels


def test_quivers_show_each_shift_class_with_a_scale_arrow_and_legend():
    result = make_result()
    figure = positions_figure(result.positions_nominal_A, result.positions_calibrated_A,
                              result.positions_final_A, result.shifts)
    titles = [ax.get_title(loc="left") or ax.get_title() for ax in figure.axes]
    assert titles[2:] == ["affine shifts", "line shifts", "LPF shifts", "HPF shifts"]
    for ax, name in zip(figure.axes[2:], ("affine", "line", "lpf", "hpf"), strict=True):
        (quiver,) = [c for c in ax.collections if isinstance(c, Quiver)]
        # arrows (u, v) = (x, y) components, at the calibrated positions
        np.testing.assert_allclose(quiver.U, result.shifts[name][:, 1])
        np.testing.assert_allclose(quiver.V, result.shifts[name][:, 0])
        np.testing.assert_allclose(quiver.X, result.positions_calibrated_A[:, 1])
        keys = [a for a in ax.artists if type(a).__name__ == "QuiverKey"]
        assert len(keys) == 1
        assert keys[0].text.get_text().endswith(" Å")
        assert ax.get_legend() is not None
        assert ax.yaxis_inverted()  # y down, as in the object image
    legend = [t.get_text() for t in figure.axes[0].get_legend().get_texts()]
    assert legend == ["nominal", "calibrated", "final"]


def test_a_missing_or_zero_shift_class_is_said_not_drawn():
    result = make_result()
    shifts = {"affine": np.zeros_like(result.positions_nominal_A)}
    figure = positions_figure(result.positions_nominal_A, result.positions_calibrated_A,
                              result.positions_final_A, shifts)
    texts = [[t.get_text() for t in ax.texts] for ax in figure.axes[2:]]
    assert texts[0] == ["no shift (all zero)"]
    assert texts[1] == ["not computed by this run"]


def test_stage_boundaries_are_the_configured_iterations():
    assert stage_boundaries(_config(A=50, B=1850, C=2150, final=100)) == (
        (50, "A"), (1850, "B"), (2150, "C"), (2250, "final"))
    assert stage_boundaries(_config(A=5, B=5, C=9, final=0)) == ((5, "A=B"), (9, "C=final"))
    no_hpf = example_config().model_dump(mode="json")
    no_hpf.update(mode="icgd", schedule={"A": 2, "B": 6, "C": 9, "final": 3},
                  hpf={**no_hpf["hpf"], "enabled": False})
    config = ReconstructionConfig.model_validate(no_hpf)
    assert stage_boundaries(config) == ((2, "A"), (6, "B=C"), (9, "final"))
    for cfg in (config, _config(A=2, B=6, C=9, final=3)):  # as the workflow runs them
        ends = {end for _stage, _first, end in stage_plan(cfg)}
        assert ends <= {end for end, _label in stage_boundaries(cfg)}
    assert stage_boundaries_from_json("{}") == ()
    assert stage_boundaries_from_json("not json") == ()


def test_error_plot_marks_the_boundaries_with_vertical_lines():
    config = _config(A=2, B=6, C=9, final=3)
    result = make_result(config_json=config.model_dump_json())
    figure = figures_of(result)["error"]
    top, bottom = figure.axes
    for ax in (top, bottom):
        lines = [line for line in ax.lines if line.get_gid() == BOUNDARY_GID]
        xs = [line.get_xdata()[0] for line in lines]
        assert all(len(set(line.get_xdata())) == 1 for line in lines)  # vertical
        assert xs == [2, 6, 9, 12]
    assert [t.get_text() for t in top.texts] == ["A", "B", "C", "final"]
    assert top.get_yscale() == "log"
    assert "RMS" in bottom.get_ylabel()
    # the curves: error against the iterations done (1..n)
    (curve,) = [line for line in top.lines if line.get_gid() != BOUNDARY_GID]
    np.testing.assert_array_equal(curve.get_xdata(), np.arange(1, 13))
    empty = error_figure([], [], ())
    assert [t.get_text() for t in empty.axes[0].texts] == ["no data"]


def test_helpers():
    assert nice_length(10.0) == 2.0
    assert nice_length(37.0) == 5.0
    assert nice_length(0.4) == pytest.approx(0.05)
    assert nice_length(float("nan")) == 1.0
    small, factor = downsample(np.ones((3000, 1500)))
    assert (small.shape, factor) == ((1000, 500), 3)
    assert downsample(np.ones((10, 10)))[1] == 1
    points = _grid(100, 1.0)
    keep = quiver_subsample(points, per_side=10)
    assert len(keep) == 100
    assert len(quiver_subsample(points[:50], per_side=10)) == 50


def test_a_result_without_a_valid_config_still_plots(tmp_path):
    paths = write_plots(make_result(config_json=json.dumps({})), tmp_path)
    assert sorted(paths) == sorted(PLOT_NAMES)
