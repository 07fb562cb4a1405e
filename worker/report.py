"""The job's outputs beyond the results store: the precision analysis and the HTML report.

`analyse_precision(result)` runs `icgd_core.analysis.precision_analysis` on the object's phase
where it applies (a completed run, an atom-resolved pixel, a scanned region of a useful size);
otherwise, or when the analysis itself refuses the image (too few columns, no bonds, ...), it
declines with the reason. Its `PrecisionOutcome` gives the JSON summary (the results' root
attribute ``precision``) and the arrays (``analysis/…`` in the results store).

`write_report(...)` writes one self-contained HTML page (images embedded as base64 PNG, no
script, no external resource): the config, the calibration record, the timings, the plots and
the precision table.
"""

from __future__ import annotations

import base64
import html
import json
import logging
import math
import os
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icgd_core.config import AnalysisConfig, ReconstructionConfig

__all__ = [
    "MAX_PIXEL_A",
    "MIN_ANALYSIS_SIDE_A",
    "PrecisionOutcome",
    "analyse_precision",
    "analysis_region",
    "render_report",
    "write_report",
]

MAX_PIXEL_A = 0.5
"""Coarsest object pixel at which columns 1.8 Å apart are resolved well enough to fit (the fit
window of radius 1 Å then holds ≥ 12 pixels)."""
MIN_ANALYSIS_SIDE_A = 6.0
"""The scanned region must be at least this wide on both axes (a few unit cells)."""
_MARGIN_A = 2.0  # phase kept around the region, so edge columns have their neighbours


@dataclass(frozen=True)
class PrecisionOutcome:
    """The precision analysis of one result: measured (``report``) or declined (``reason``)."""

    status: str
    """``measured`` or ``declined``."""
    reason: str | None = None
    report: Any = None
    """The `icgd_core.analysis.PrecisionReport` when measured."""
    region_lo_A: tuple[float, float] | None = None
    region_hi_A: tuple[float, float] | None = None

    def summary(self) -> dict[str, Any]:
        """JSON-ready: status, reason, region and the report's numbers (no arrays)."""
        out: dict[str, Any] = {"status": self.status, "reason": self.reason}
        if self.region_lo_A is not None:
            out["region_lo_A"] = list(self.region_lo_A)
            out["region_hi_A"] = list(self.region_hi_A or ())
        if self.report is not None:
            numbers = self.report.as_dict()
            out.update({k: _json_safe(v) for k, v in numbers.items()})
        return out

    def arrays(self) -> dict[str, tuple[np.ndarray, dict[str, Any]]]:
        """The arrays for ``analysis/…`` in the results store, with their attributes."""
        report = self.report
        if report is None:
            return {}
        pair = [str(s) for s in report.pair]
        species = np.array([pair.index(str(s)) if str(s) in pair else -1 for s in report.labels],
                           dtype=np.int8)
        unit = {"unit": "Å", "order": "(y, x)"}
        return {
            "positions_A": (np.asarray(report.positions_A, dtype=np.float64),
                            {**unit, "description": "fitted atom-column positions"}),
            "species": (species, {"labels": pair,
                                  "description": "index into labels of each column"}),
            "amplitudes_rad": (np.asarray(report.amplitudes_rad, dtype=np.float64),
                               {"unit": "rad"}),
            "displacements_A": (np.asarray(report.displacements_A, dtype=np.float64),
                                {**unit, "description": "displacement from the fitted ideal "
                                                        "lattice"}),
            "distances_A": (np.asarray(report.distances_A, dtype=np.float64),
                            {"unit": "Å", "description": f"{pair[0]}–{pair[1]} distances"}),
            "angles_deg": (np.asarray(report.angles_deg, dtype=np.float64),
                           {"unit": "deg", "description": "bond angles"}),
        }


def _json_safe(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    return value


def _declined(reason: str, **region: Any) -> PrecisionOutcome:
    return PrecisionOutcome(status="declined", reason=reason, **region)


def analysis_config(result: Any) -> AnalysisConfig:
    """The ``analysis`` section of the config `result` was run with (the defaults for a result
    that carries none)."""
    text = getattr(result, "config_json", None)
    if not isinstance(text, (str, bytes, bytearray)):  # no config (a test's result)
        return AnalysisConfig()
    try:
        return ReconstructionConfig.model_validate_json(text).analysis
    except (TypeError, ValueError):  # not one of ours
        return AnalysisConfig()


def analysis_region(
    result: Any, max_side_A: float = AnalysisConfig().max_region_A
) -> tuple[np.ndarray, np.ndarray]:
    """The box ``(lo, hi)`` Å analysed: the final positions' bounding box, its centre kept and
    each side capped at ``max_side_A`` (``analysis.max_region_A``: the fit time grows with the
    number of columns)."""
    scan = np.asarray(result.positions_final_A, dtype=np.float64)
    lo, hi = scan.min(axis=0), scan.max(axis=0)
    centre = (lo + hi) / 2
    half = np.minimum((hi - lo) / 2, max_side_A / 2)
    return centre - half, centre + half


def analyse_precision(result: Any, config: AnalysisConfig | None = None) -> PrecisionOutcome:
    """The precision analysis of `result`'s phase as ``config`` (default: the result's own
    ``analysis`` section) says, or why it does not apply (never raises for the data: the
    analysis's own refusals become the reason)."""
    from icgd_core.analysis import (
        ColumnFitOptions,
        PrecisionOptions,
        precision_analysis,
        weak_phase_rad,
    )

    config = analysis_config(result) if config is None else config
    if not config.enabled:
        return _declined("analysis.enabled is false")
    if not result.completed:
        return _declined("the run stopped before its end (partial results are not analysed)")
    pixel = float(result.pixel_size_A)
    if not (math.isfinite(pixel) and 0 < pixel <= MAX_PIXEL_A):
        return _declined(f"the phase is not atom-resolved: pixel {pixel:.3g} Å > "
                         f"{MAX_PIXEL_A} Å")
    if len(result.positions_final_A) < 2:
        return _declined("a single scan position: no region to analyse")
    lo, hi = analysis_region(result, config.max_region_A)
    region_lo_A = (float(lo[0]), float(lo[1]))  # positions are (y, x)
    region_hi_A = (float(hi[0]), float(hi[1]))
    region = {"region_lo_A": region_lo_A, "region_hi_A": region_hi_A}
    if np.any(hi - lo < MIN_ANALYSIS_SIDE_A):
        return _declined(f"the scanned region ({(hi - lo)[0]:.3g} × {(hi - lo)[1]:.3g} Å) is "
                         f"smaller than {MIN_ANALYSIS_SIDE_A} Å on a side", **region)
    origin = np.asarray(result.object_origin_A, dtype=np.float64)
    obj = np.asarray(result.object)
    first = np.maximum(np.floor((lo - _MARGIN_A - origin) / pixel).astype(int), 0)
    end = np.minimum(np.ceil((hi + _MARGIN_A - origin) / pixel).astype(int) + 1, obj.shape)
    if np.any(end - first < 3):
        return _declined("the scanned region lies outside the reconstructed object", **region)
    crop = obj[first[0]:end[0], first[1]:end[1]]
    try:
        options = PrecisionOptions(
            fit=ColumnFitOptions(window_radius_A=config.fit_window_A),
            min_separation_A=config.min_separation_A,
            pair=config.species,
            max_bond_A=config.max_bond_A,
            region_lo_A=region_lo_A,
            region_hi_A=region_hi_A,
        )
        report = precision_analysis(weak_phase_rad(crop), pixel, origin + first * pixel,
                                    options=options)
    except (ValueError, ArithmeticError, RuntimeError) as exc:  # the analysis's refusals
        return _declined(f"the precision analysis declined: {exc}", **region)
    except Exception:  # a defect of the analysis must not cost the job its results
        logging.getLogger("icgd.worker").exception("the precision analysis failed")
        return _declined("the precision analysis failed (the worker's log has the details)",
                         **region)
    return PrecisionOutcome(status="measured", report=report, region_lo_A=region_lo_A,
                            region_hi_A=region_hi_A)


# -- the HTML report -------------------------------------------------------------------------

_STYLE = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1100px;color:#222;padding:0 1em}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;
margin-top:1.6em}table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;
padding:.25em .6em;text-align:left;vertical-align:top}th{background:#f3f3f3}
pre{background:#f6f6f6;padding:.8em;overflow:auto;font-size:.85em}
figure{margin:1em 0}img{max-width:100%;height:auto;border:1px solid #ddd}
.applied{color:#060}.declined{color:#a40}
"""
_PLOT_CAPTIONS = {
    "phase": "Object phase (rad).",
    "amplitude": "Object amplitude.",
    "probe": "Probe amplitude and phase.",
    "positions": "Scan positions and the shift fields per class (arrows magnified; the "
                 "scale arrow gives true Å).",
    "error": "Error metric and position-update RMS per iteration; dashed lines: stage "
             "boundaries (A, B, C, final).",
}


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _number(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return _e(value)


def _table(rows: list[tuple[str, Any]], header: tuple[str, str] | None = None) -> str:
    head = f"<tr><th>{_e(header[0])}</th><th>{_e(header[1])}</th></tr>" if header else ""
    body = "".join(f"<tr><th>{_e(k)}</th><td>{v}</td></tr>" for k, v in rows)
    return f"<table>{head}{body}</table>"


def _matrix(matrix: Any) -> str:
    try:
        rows = [[float(v) for v in row] for row in matrix]
    except (TypeError, ValueError):
        return _e(matrix)
    cells = "".join("<tr>" + "".join(f"<td>{v:.6f}</td>" for v in row) + "</tr>"
                    for row in rows)
    return f"<table>{cells}</table>"


def _calibration_section(calibration: Mapping[str, Any] | None) -> str:
    if not calibration:
        return "<p>Calibration was not run (disabled in the config).</p>"
    applied = bool(calibration.get("applied"))
    verdict = ('<span class="applied">applied</span>' if applied
               else '<span class="declined">declined: nominal raster kept</span>')
    rows: list[tuple[str, Any]] = [("decision", verdict),
                                   ("reason", _e(calibration.get("reason") or "—"))]
    if calibration.get("matrix") is not None:
        rows.append(("matrix", _matrix(calibration["matrix"])))
    if calibration.get("convention"):
        rows.append(("convention", _e(calibration["convention"])))
    decomposition = calibration.get("decomposition")
    if isinstance(decomposition, Mapping):
        rows.append(("decomposition", _table([(k, _number(v))
                                              for k, v in decomposition.items()])))
    if "transpose_detected" in calibration:
        rows.append(("transpose detected", _e(calibration["transpose_detected"])))
    for key in ("uncertainty", "sign", "diagnostics"):
        if calibration.get(key):
            rows.append((key, f"<pre>{_e(json.dumps(calibration[key], indent=2))}</pre>"))
    return _table(rows)


def _precision_section(precision: PrecisionOutcome | None) -> str:
    if precision is None:
        return "<p>The precision analysis was not run.</p>"
    if precision.report is None:
        return f'<p class="declined">Declined: {_e(precision.reason)}</p>'
    r = precision.report
    a, b = (str(s) for s in r.pair)
    rows = [
        ("columns fitted", _number(r.n_columns)),
        ("columns flagged", _number(r.n_flagged)),
        ("species", _e(", ".join(f"{k}: {v}" for k, v in r.species_counts))),
        (f"{a}–{b} bonds", _number(r.n_bonds)),
        (f"{a}–{b} distance (pm)", f"{r.distance_mean_pm:.2f} ± {r.distance_std_pm:.2f}"),
        ("bond angles", _number(r.n_angles)),
        ("bond angle (deg)", f"{r.angle_mean_deg:.2f} ± {r.angle_std_deg:.2f}"),
        ("RMS displacement from the ideal lattice (pm)", f"{r.displacement_rms_pm:.2f}"),
        ("lattice basis (Å)", _matrix(r.lattice_basis_A)),
    ]
    if precision.region_lo_A is not None:
        lo, hi = precision.region_lo_A, precision.region_hi_A or (math.nan, math.nan)
        rows.append(("region (y, x) Å", _e(f"({lo[0]:.2f}, {lo[1]:.2f}) – "
                                           f"({hi[0]:.2f}, {hi[1]:.2f})")))
    return _table(rows, header=("quantity", "value (mean ± std)"))


def _plots_section(plots: Mapping[str, Path]) -> str:
    parts = []
    for name, path in plots.items():
        try:
            data = Path(path).read_bytes()
        except OSError:
            continue
        encoded = base64.b64encode(data).decode("ascii")
        parts.append(f'<figure id="plot-{_e(name)}"><img alt="{_e(name)}" '
                     f'src="data:image/png;base64,{encoded}"><figcaption>'
                     f"{_e(_PLOT_CAPTIONS.get(name, name))}</figcaption></figure>")
    return "".join(parts) or "<p>No plots were written.</p>"


def render_report(result: Any, *, attrs: Mapping[str, Any] | None = None,
                  plots: Mapping[str, Path] | None = None,
                  precision: PrecisionOutcome | None = None) -> str:
    """The report as one self-contained HTML document."""
    from icgd_core.results import software_version

    attrs = dict(attrs or {})
    try:
        config = json.loads(result.config_json or "{}")
    except ValueError:
        config = {"unreadable config": result.config_json}
    job = attrs.get("job_id", "")
    summary = [
        ("job", _e(job or "—")),
        ("dataset", _e(attrs.get("dataset_id", "—"))),
        ("dataset sha256", _e(attrs.get("dataset_sha256") or "—")),
        ("attempt", _e(attrs.get("attempt", "—"))),
        ("software version", _e(software_version())),
        ("completed", _e("yes" if result.completed else f"no (stopped in {result.stage})")),
        ("iterations done", _e(result.iteration)),
        ("object", _e(f"{result.object.shape[0]} × {result.object.shape[1]} px of "
                      f"{result.pixel_size_A:.4g} Å")),
        ("scan positions", _e(len(result.positions_final_A))),
    ]
    if result.error:
        summary.append(("final error metric", _number(float(result.error[-1]))))
    if result.k_cut_invA is not None:
        summary.append(("LPF cut-off (1/Å)", _number(float(result.k_cut_invA))))
    timings = [(k, _number(float(v))) for k, v in dict(result.timings_s).items()]
    sections = [
        ("summary", "Summary", _table(summary)),
        ("calibration", "Calibration", _calibration_section(result.calibration)),
        ("timings", "Timings (s)",
         _table(timings) if timings else "<p>No timings were recorded.</p>"),
        ("plots", "Plots", _plots_section(plots or {})),
        ("precision", "Precision analysis", _precision_section(precision)),
        ("config", "Config", f"<pre>{_e(json.dumps(config, indent=2, sort_keys=True))}</pre>"),
    ]
    title = f"icgd report — job {job}" if job else "icgd report"
    body = "".join(f'<section id="{sid}"><h2>{_e(heading)}</h2>{content}</section>'
                   for sid, heading, content in sections)
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{_e(title)}</title><style>{_STYLE}</style></head>"
        f"<body><h1>{_e(title)}</h1>{body}</body></html>\n"
    )


def write_report(result: Any, path: str | os.PathLike, *,
                 attrs: Mapping[str, Any] | None = None,
                 plots: Mapping[str, Path] | None = None,
                 precision: PrecisionOutcome | None = None) -> Path:
    """Write `render_report(...)` to `path` atomically; the path."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    temporary = target.with_name(f".{target.name}.tmp-{uuid.uuid4().hex}")
    try:
        temporary.write_text(render_report(result, attrs=attrs, plots=plots,
                                           precision=precision), encoding="utf-8")
        os.replace(temporary, target)
    finally:
        temporary.unlink(missing_ok=True)
    return target
