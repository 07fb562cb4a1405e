"""Plots of a reconstruction (matplotlib, Agg): full-size PNG, SVG and a small PNG thumbnail.

For each name of `PLOT_NAMES` (the service's preview names) `write_plots` writes
``<name>.png`` (full size, served as the preview), ``<name>.svg`` and ``<name>.thumb.png``
(at most `THUMB_PX` on its longer side, for pages) into one folder, each atomically.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Any

from worker.plots.figures import (
    DPI,
    error_figure,
    expected_size_px,
    object_figure,
    positions_figure,
    probe_figure,
    stage_boundaries,
    stage_boundaries_from_json,
)
from worker.store.layout import PREVIEW_NAMES

__all__ = [
    "PLOT_NAMES",
    "THUMB_PX",
    "expected_size_px",
    "figures_of",
    "stage_boundaries",
    "stage_boundaries_from_json",
    "write_plots",
]

PLOT_NAMES = PREVIEW_NAMES
THUMB_PX = 320


def figures_of(result: Any) -> dict[str, Any]:
    """The five figures of a `ReconstructionResult`, by name."""
    import numpy as np

    from icgd_core.analysis import weak_phase_rad

    pixel, origin = float(result.pixel_size_A), result.object_origin_A
    return {
        "phase": object_figure(weak_phase_rad(result.object), pixel, origin, name="phase",
                               title="object phase", cbar_label="phase (rad)"),
        "amplitude": object_figure(np.abs(result.object), pixel, origin, name="amplitude",
                                   title="object amplitude", cbar_label="amplitude"),
        "probe": probe_figure(result.probe, pixel),
        "positions": positions_figure(result.positions_nominal_A, result.positions_calibrated_A,
                                      result.positions_final_A, result.shifts),
        "error": error_figure(result.error, result.position_update_rms_A,
                              stage_boundaries_from_json(result.config_json)),
    }


def _atomic(path: Path, save: Any) -> None:
    temporary = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    try:
        save(temporary)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def _thumbnail(png: Path, target: Path) -> None:
    from PIL import Image

    with Image.open(png) as image:
        small = image.convert("RGB")
        small.thumbnail((THUMB_PX, THUMB_PX), Image.Resampling.LANCZOS)
        _atomic(target, lambda p: small.save(p, format="PNG", optimize=True))


def write_plots(result: Any, folder: str | os.PathLike) -> dict[str, Path]:
    """Write every plot of `result` into `folder` (PNG, SVG, thumbnail); the PNG paths."""
    target = Path(folder)
    target.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    for name, figure in figures_of(result).items():
        png, svg = target / f"{name}.png", target / f"{name}.svg"
        _atomic(png, lambda p, f=figure: f.savefig(p, format="png", dpi=DPI))
        _atomic(svg, lambda p, f=figure: f.savefig(p, format="svg", metadata={"Date": None}))
        _thumbnail(png, target / f"{name}.thumb.png")
        paths[name] = png
    return paths
