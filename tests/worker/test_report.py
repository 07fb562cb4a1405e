"""The precision analysis as a job output (measured where it applies, declined with the reason
otherwise; stored in the results zarr) and the self-contained report.html."""

from __future__ import annotations

import base64
import dataclasses
import math
import re

import numpy as np
import pytest
import zarr
from test_plots import make_result

from icgd_core.config import AnalysisConfig, ReconstructionConfig
from icgd_core.results import write_results
from icgd_core.simulate.lattice import CrystalParams, phase_rad
from worker.plots import write_plots
from worker.report import (
    MAX_PIXEL_A,
    analyse_precision,
    analysis_config,
    analysis_region,
    render_report,
    write_report,
)

CRYSTAL = CrystalParams()
BOND_PM = 100 * CRYSTAL.lattice_constant_A / math.sqrt(3.0)
SECTIONS = ("summary", "calibration", "timings", "plots", "precision", "config")


def mos2_result(pixel_A: float = 0.2, side_A: float = 24.0, **changes):
    """A result whose object is the analytic MoS2 phase, scanned over its centre."""
    n = round(side_A / pixel_A)
    origin = np.full(2, -side_A / 2)
    iy, ix = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    points = origin + np.stack([iy, ix], axis=-1) * pixel_A
    obj = np.exp(1j * (phase_rad(points, CRYSTAL) + 2.0)).astype(np.complex64)
    scan = np.arange(-8.0, 8.01, 1.0)
    sy, sx = np.meshgrid(scan, scan, indexing="ij")
    positions = np.stack([sy.ravel(), sx.ravel()], axis=1)
    base = make_result()
    return dataclasses.replace(
        base, object=obj, object_origin_A=origin, pixel_size_A=pixel_A,
        positions_nominal_A=positions, positions_calibrated_A=positions,
        positions_final_A=positions, log=dataclasses.replace(base.log, shifts={}), **changes)


@pytest.fixture(scope="module")
def measured():
    result = mos2_result()
    return result, analyse_precision(result)


def test_precision_is_measured_on_an_atom_resolved_phase(measured):
    result, outcome = measured
    assert outcome.status == "measured", outcome.reason
    report = outcome.report
    assert report.n_columns >= 50
    assert report.distance_mean_pm == pytest.approx(BOND_PM, rel=0.01)
    assert report.angle_mean_deg == pytest.approx(120.0, abs=1.0)
    lo, hi = analysis_region(result)
    assert np.all(report.positions_A >= lo)
    assert np.all(report.positions_A <= hi)
    summary = outcome.summary()
    assert summary["status"] == "measured"
    assert summary["n_columns"] == report.n_columns
    assert summary["region_lo_A"] == [-8.0, -8.0]


def test_precision_is_stored_in_the_results_zarr(measured, tmp_path):
    result, outcome = measured
    path = write_results(result, tmp_path / "results.zarr",
                         attrs={"precision": outcome.summary()}, analysis=outcome.arrays())
    group = zarr.open_group(str(path), mode="r")
    positions = group["analysis/positions_A"]
    np.testing.assert_array_equal(positions[:], outcome.report.positions_A)
    assert positions.attrs["unit"] == "Å"
    species = group["analysis/species"]
    labels = np.array(species.attrs["labels"])[species[:]]
    assert labels.tolist() == outcome.report.labels.tolist()
    for key in ("amplitudes_rad", "displacements_A", "distances_A", "angles_deg"):
        assert group[f"analysis/{key}"].shape[0] > 0
    assert group.attrs["precision"]["status"] == "measured"
    assert group.attrs["precision"]["distance_mean_pm"] == pytest.approx(BOND_PM, rel=0.01)


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"completed": False}, "stopped before its end"),
        ({"pixel_A": 0.8}, "not atom-resolved"),
    ],
)
def test_precision_declines_where_it_does_not_apply(changes, reason, tmp_path):
    pixel = changes.pop("pixel_A", 0.2)
    outcome = analyse_precision(mos2_result(pixel_A=pixel, **changes))
    assert outcome.status == "declined"
    assert reason in outcome.reason
    assert outcome.arrays() == {}
    path = write_results(make_result(), tmp_path / "r.zarr",
                         attrs={"precision": outcome.summary()}, analysis=outcome.arrays())
    group = zarr.open_group(str(path), mode="r")
    assert "analysis" not in group
    assert group.attrs["precision"] == outcome.summary()
    assert MAX_PIXEL_A < 0.8


def test_the_analysis_refusal_becomes_the_reason():
    flat = dataclasses.replace(mos2_result(), object=np.ones((120, 120), dtype=np.complex64))
    outcome = analyse_precision(flat)
    assert outcome.status == "declined"
    assert outcome.reason.startswith("the precision analysis declined: ")
    small = mos2_result()
    small = dataclasses.replace(small, positions_final_A=small.positions_final_A[:3] * 0.1)
    assert "smaller than" in analyse_precision(small).reason


def _with_analysis(result, **analysis):
    config = ReconstructionConfig.model_validate_json(result.config_json)
    config = config.model_copy(update={"analysis": AnalysisConfig(**analysis)})
    return dataclasses.replace(result, config_json=config.model_dump_json())


def test_the_analysis_follows_the_jobs_analysis_section():
    off = analyse_precision(_with_analysis(mos2_result(), enabled=False))
    assert (off.status, off.reason) == ("declined", "analysis.enabled is false")
    named = analyse_precision(_with_analysis(mos2_result(), species=("W", "Se2")))
    assert named.status == "measured", named.reason
    assert named.report.pair == ("W", "Se2")
    # a bond limit below the Mo–S2 distance (1.82 Å) leaves no bond to measure
    short = analyse_precision(_with_analysis(mos2_result(), max_bond_A=1.0))
    assert short.status == "declined"
    assert "declined" in short.reason
    small = _with_analysis(mos2_result(), max_region_A=8.0)
    lo, hi = analysis_region(small, analysis_config(small).max_region_A)
    assert np.allclose(hi - lo, 8.0)


def test_a_defect_of_the_analysis_declines_instead_of_failing_the_job(monkeypatch, caplog):
    import icgd_core.analysis

    def broken(*args, **kwargs):
        raise KeyError("a bug, not the data")

    monkeypatch.setattr(icgd_core.analysis, "precision_analysis", broken)
    outcome = analyse_precision(mos2_result())
    assert outcome.status == "declined"
    assert "worker's log" in outcome.reason
    assert "KeyError" not in outcome.reason
    assert "a bug, not the data" in caplog.text


def test_the_report_is_self_contained_with_every_section(measured, tmp_path):
    result, outcome = measured
    calibration = {
        "applied": True,
        "reason": "significant correction",
        "matrix": [[1.02, 0.01], [-0.01, 0.98]],
        "decomposition": {"scale": 1.0, "asymmetry": 0.04, "rotation_deg": 0.5,
                          "shear_deg": 0.0},
        "transpose_detected": False,
    }
    timings = {"calibration": 1.25, "total": 10.5}
    result = dataclasses.replace(result, calibration=calibration,
                                 log=dataclasses.replace(result.log, timings_s=timings))
    plots = write_plots(result, tmp_path / "previews")
    path = write_report(result, tmp_path / "report.html", plots=plots, precision=outcome,
                        attrs={"job_id": "job-1", "dataset_id": "ds-1"})
    text = path.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>")
    for section in SECTIONS:
        assert f'<section id="{section}">' in text
    assert "job-1" in text
    # calibration: the decision, the reason, the matrix and its decomposition
    assert "applied" in text
    assert "significant correction" in text
    assert "1.020000" in text
    assert "rotation_deg" in text
    # timings, precision table, config
    assert "10.5" in text
    assert f"{outcome.report.distance_mean_pm:.2f}" in text
    assert "&quot;schedule&quot;" in text
    # the plots are embedded, nothing is loaded from elsewhere
    images = re.findall(r'<img [^>]*src="([^"]+)"', text)
    assert len(images) == 5
    for src in images:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1]).startswith(b"\x89PNG")
    assert not re.search(r'(src|href)="(?!data:)', text)
    assert "<script" not in text


def test_the_report_says_when_calibration_and_precision_were_declined():
    result = dataclasses.replace(make_result(), calibration={
        "applied": False, "reason": "declined, nominal raster kept: sign undetermined"})
    outcome = analyse_precision(dataclasses.replace(result, completed=False))
    text = render_report(result, precision=outcome)
    assert "declined: nominal raster kept" in text
    assert "sign undetermined" in text
    assert "Declined: the run stopped before its end" in text
    assert "not run (disabled" in render_report(make_result())
    hostile = dataclasses.replace(make_result(), calibration={"applied": False,
                                                              "reason": "<script>x</script>"})
    assert "<script>" not in render_report(hostile)
