"""The figures of a reconstruction, built with matplotlib's object API on the Agg canvas.

Every builder returns a `matplotlib.figure.Figure` (no pyplot, no global state) of a fixed
size (`FIGURE_SIZES_IN` at `DPI`), so a saved PNG has a known pixel size. Lengths are Å,
positions ``(y, x)`` with y down as in the object image (icgd_core.conventions).

- `object_figure`: one real image of the object (phase in rad, amplitude) with a scale bar
  in Å and a colour bar;
- `probe_figure`: the probe's amplitude and phase;
- `positions_figure`: positions (nominal, calibrated, final), the total correction and the
  shift field of each class (affine, line, LPF, HPF) as quiver maps, each with a scale arrow
  in Å and a legend;
- `error_figure`: the error metric and the position-update RMS per iteration, with the
  stage boundaries (`stage_boundaries`) marked as vertical lines.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")  # the worker has no display; set before anything draws

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

__all__ = [
    "BOUNDARY_GID",
    "DPI",
    "FIGURE_SIZES_IN",
    "SHIFT_CLASSES",
    "downsample",
    "error_figure",
    "expected_size_px",
    "nice_length",
    "object_figure",
    "positions_figure",
    "probe_figure",
    "quiver_subsample",
    "stage_boundaries",
    "stage_boundaries_from_json",
]

DPI = 120
FIGURE_SIZES_IN: dict[str, tuple[float, float]] = {
    "phase": (7.0, 6.0),
    "amplitude": (7.0, 6.0),
    "probe": (11.0, 5.0),
    "positions": (15.0, 9.0),
    "error": (9.0, 6.5),
}
SHIFT_CLASSES = ("affine", "line", "lpf", "hpf")
BOUNDARY_GID = "stage-boundary"
_MAX_IMAGE_PX = 1024
_MAX_ARROWS_PER_SIDE = 32
_MAX_POINTS = 4000
_CLASS_TITLES = {"affine": "affine", "line": "line", "lpf": "LPF", "hpf": "HPF"}


def expected_size_px(name: str) -> tuple[int, int]:
    """(width, height) px of the saved PNG of figure `name`."""
    width, height = FIGURE_SIZES_IN[name]
    return round(width * DPI), round(height * DPI)


def _figure(name: str) -> Figure:
    figure = Figure(figsize=FIGURE_SIZES_IN[name], dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


# -- helpers (pure) --------------------------------------------------------------------------


def nice_length(span: float) -> float:
    """A round length (1, 2 or 5 × 10^k) of about a fifth of `span`, for scale bars/arrows."""
    if not (math.isfinite(span) and span > 0):
        return 1.0
    target = span / 5.0
    power = 10.0 ** math.floor(math.log10(target))
    for step in (5.0, 2.0, 1.0):
        if step * power <= target:
            return step * power
    return power


def downsample(image: np.ndarray, max_px: int = _MAX_IMAGE_PX) -> tuple[np.ndarray, int]:
    """Block-average `image` so that its longer side is at most `max_px`; (image, factor)."""
    data = np.asarray(image)
    factor = max(1, math.ceil(max(data.shape) / max_px))
    if factor == 1:
        return data, 1
    ny, nx = (data.shape[0] // factor) * factor, (data.shape[1] // factor) * factor
    blocks = data[:ny, :nx].reshape(ny // factor, factor, nx // factor, factor)
    return blocks.mean(axis=(1, 3)), factor


def quiver_subsample(points_A: np.ndarray, per_side: int = _MAX_ARROWS_PER_SIDE) -> np.ndarray:
    """Indices of at most `per_side`² points, one per cell of a regular grid over the points."""
    points = np.asarray(points_A, dtype=np.float64)
    if len(points) <= per_side * per_side:
        return np.arange(len(points))
    low = points.min(axis=0)
    span = np.maximum(np.ptp(points, axis=0), 1e-12)
    cells = np.minimum((points - low) / span * per_side, per_side - 1).astype(np.int64)
    _, first = np.unique(cells[:, 0] * per_side + cells[:, 1], return_index=True)
    return np.sort(first)


def _median_spacing(points: np.ndarray) -> float:
    if len(points) < 2:
        return 0.0
    sample = points[:: max(1, len(points) // 256)]
    d = np.hypot(*(sample[:, None, :] - points[None, :, :]).transpose(2, 0, 1))
    d[d == 0] = np.inf
    nearest = d.min(axis=1)
    nearest = nearest[np.isfinite(nearest)]
    return float(np.median(nearest)) if nearest.size else 0.0


def stage_boundaries(config: Any) -> tuple[tuple[int, str], ...]:
    """Where the stages end, as (iterations done, label), in order: ``A`` (end of stage 1),
    ``B`` (stage 2), ``C`` (stage 3) and ``final`` (stage 4: ``C + final``) of the config's
    schedule. As the workflow runs it (`icgd_core.workflow.stage_plan`), a skipped stage 3
    (iCGD without HPF) ends at ``B`` and stage 4 follows it; labels of ends that coincide are
    joined (``B=C``)."""
    from icgd_core.config import Mode

    s = config.schedule
    c = s.B if (config.mode is Mode.ICGD and not config.hpf.enabled) else s.C
    ends: dict[int, list[str]] = {}
    for label, end in (("A", s.A), ("B", s.B), ("C", c), ("final", c + s.final)):
        ends.setdefault(int(end), []).append(label)
    return tuple((end, "=".join(labels)) for end, labels in sorted(ends.items()))


def stage_boundaries_from_json(config_json: str) -> tuple[tuple[int, str], ...]:
    """`stage_boundaries` of a result's config JSON; none when it is not a valid config."""
    from icgd_core.config import ReconstructionConfig

    try:
        config = ReconstructionConfig.model_validate(json.loads(config_json or "{}"))
    except (ValueError, TypeError):
        return ()
    return stage_boundaries(config)


# -- figures ---------------------------------------------------------------------------------


def _extent(shape: Sequence[int], pixel_A: float, origin_A: Sequence[float]) -> list[float]:
    """imshow extent (left, right, bottom, top) Å of pixel centres at origin + index·pixel."""
    oy, ox = float(origin_A[0]), float(origin_A[1])
    ny, nx = shape
    return [ox - pixel_A / 2, ox + (nx - 0.5) * pixel_A, oy + (ny - 0.5) * pixel_A,
            oy - pixel_A / 2]


def _scale_bar(ax: Any, width_A: float, color: str = "white") -> None:
    length = nice_length(width_A)
    bar = AnchoredSizeBar(ax.transData, length, f"{length:g} Å", "lower right", pad=0.5,
                          color=color, frameon=False, size_vertical=width_A / 150,
                          label_top=True)
    bar.set_gid("scale-bar")
    ax.add_artist(bar)


def _limits(values: np.ndarray, clip_percent: float = 0.5) -> tuple[float, float]:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return 0.0, 1.0
    low, high = np.percentile(finite, [clip_percent, 100.0 - clip_percent])
    if not high > low:
        low, high = float(low) - 0.5, float(high) + 0.5
    return float(low), float(high)


def _image_panel(figure: Figure, ax: Any, image: np.ndarray, pixel_A: float,
                 origin_A: Sequence[float], *, title: str, cbar_label: str, cmap: str,
                 limits: tuple[float, float] | None = None) -> None:
    shown, factor = downsample(np.asarray(image, dtype=np.float64))
    low, high = limits if limits is not None else _limits(shown)
    extent = _extent(np.asarray(image).shape, pixel_A, origin_A)
    art = ax.imshow(shown, cmap=cmap, vmin=low, vmax=high, extent=extent,
                    interpolation="nearest" if factor == 1 else "antialiased")
    ax.set_title(title)
    ax.set_xlabel("x (Å)")
    ax.set_ylabel("y (Å)")
    _scale_bar(ax, abs(extent[1] - extent[0]))
    bar = figure.colorbar(art, ax=ax, shrink=0.9)
    bar.set_label(cbar_label)


def object_figure(image: np.ndarray, pixel_size_A: float, origin_A: Sequence[float], *,
                  name: str, title: str, cbar_label: str, cmap: str = "gray") -> Figure:
    """One real image of the object (e.g. the phase in rad) in Å, with scale and colour bars."""
    figure = _figure(name)
    ax = figure.add_subplot()
    _image_panel(figure, ax, image, pixel_size_A, origin_A, title=title,
                 cbar_label=cbar_label, cmap=cmap)
    return figure


def probe_figure(probe: np.ndarray, pixel_size_A: float) -> Figure:
    """The probe's amplitude and phase (rad; masked where the amplitude is below 2 % of its
    peak), centred on 0 Å."""
    probe = np.asarray(probe)
    figure = _figure("probe")
    left, right = figure.subplots(1, 2)
    origin = tuple(-(n // 2) * pixel_size_A for n in probe.shape)
    amplitude = np.abs(probe)
    peak = float(amplitude.max()) if amplitude.size else 0.0
    _image_panel(figure, left, amplitude, pixel_size_A, origin, title="probe amplitude",
                 cbar_label="amplitude (a.u.)", cmap="magma",
                 limits=(0.0, peak if peak > 0 else 1.0))
    phase = np.where(amplitude >= 0.02 * peak, np.angle(probe), np.nan) if peak > 0 else \
        np.angle(probe)
    _image_panel(figure, right, phase, pixel_size_A, origin, title="probe phase",
                 cbar_label="phase (rad)", cmap="twilight", limits=(-np.pi, np.pi))
    right.set_facecolor("black")
    return figure


def _quiver_panel(ax: Any, tails_A: np.ndarray, shifts_A: np.ndarray | None, *, title: str,
                  color: str) -> None:
    """Quiver of `shifts_A` at `tails_A` (magnified, a scale arrow in true Å, a legend)."""
    ax.set_title(title, loc="left")
    ax.set_xlabel("x (Å)")
    ax.set_ylabel("y (Å)")
    ax.set_aspect("equal")
    keep = quiver_subsample(tails_A)
    tails = tails_A[keep]
    ax.scatter(tails[:, 1], tails[:, 0], s=4, color="0.6", label="scan position", zorder=1,
               rasterized=len(tails) > 500)
    if shifts_A is None or np.asarray(shifts_A).shape != tails_A.shape:
        ax.text(0.5, 0.5, "not computed by this run", transform=ax.transAxes, ha="center")
    else:
        shifts = np.asarray(shifts_A, dtype=np.float64)[keep]
        lengths = np.hypot(shifts[:, 0], shifts[:, 1])
        typical = float(np.percentile(lengths, 95)) if lengths.size else 0.0
        spacing = _median_spacing(tails)
        if typical > 0 and spacing > 0:
            magnification = 0.8 * spacing / typical
            quiver = ax.quiver(tails[:, 1], tails[:, 0], shifts[:, 1], shifts[:, 0],
                               angles="xy", scale_units="xy", scale=1.0 / magnification,
                               color=color, width=0.004, zorder=2,
                               label=f"shift (×{magnification:.3g})")
            key = nice_length(5.0 * typical)
            ax.quiverkey(quiver, 0.82, 1.035, key, f"{key:.3g} Å", labelpos="E",
                         coordinates="axes")
        else:
            ax.text(0.5, 0.5, "no shift (all zero)", transform=ax.transAxes, ha="center")
    ax.legend(loc="lower left", fontsize="small", framealpha=0.8)
    if not ax.yaxis_inverted():
        ax.invert_yaxis()  # y down, as in the object image


def positions_figure(nominal_A: np.ndarray, calibrated_A: np.ndarray, final_A: np.ndarray,
                     shifts: Mapping[str, np.ndarray]) -> Figure:
    """Positions (nominal, calibrated, final), the total correction (final − nominal) and the
    accumulated shift of each class (affine, line, LPF, HPF) at the calibrated positions."""
    nominal = np.asarray(nominal_A, dtype=np.float64)
    calibrated = np.asarray(calibrated_A, dtype=np.float64)
    final = np.asarray(final_A, dtype=np.float64)
    figure = _figure("positions")
    axes = figure.subplots(2, 3).ravel()
    ax = axes[0]
    shown = np.arange(len(nominal))[:: max(1, math.ceil(len(nominal) / _MAX_POINTS))]
    for points, label, color, marker in ((nominal, "nominal", "0.6", "o"),
                                         (calibrated, "calibrated", "tab:blue", "+"),
                                         (final, "final", "tab:red", "x")):
        ax.scatter(points[shown, 1], points[shown, 0], s=10, marker=marker, color=color,
                   label=label, rasterized=len(shown) > 500)
    ax.set_title("positions")
    ax.set_xlabel("x (Å)")
    ax.set_ylabel("y (Å)")
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize="small", framealpha=0.8)
    ax.invert_yaxis()
    _quiver_panel(axes[1], nominal, final - nominal, title="correction: final − nominal",
                  color="tab:red")
    colors = ("tab:purple", "tab:green", "tab:blue", "tab:orange")
    for ax, name, color in zip(axes[2:], SHIFT_CLASSES, colors, strict=True):
        _quiver_panel(ax, calibrated, shifts.get(name), title=f"{_CLASS_TITLES[name]} shifts",
                      color=color)
    return figure


def error_figure(error: Sequence[float], update_rms_A: Sequence[float],
                 boundaries: Sequence[tuple[int, str]] = ()) -> Figure:
    """Error metric (log scale) and position-update RMS (Å) against the iterations done; a
    vertical line (gid `BOUNDARY_GID`) at each stage boundary, labelled on the top axes."""
    figure = _figure("error")
    top, bottom = figure.subplots(2, 1, sharex=True)
    for ax, values, label, color, log in (
        (top, error, "error metric Σ(|Ψ|−√I)²/ΣI", "tab:blue", True),
        (bottom, update_rms_A, "position update RMS (Å)", "tab:red", False),
    ):
        data = np.asarray(values, dtype=np.float64)
        iterations = np.arange(1, len(data) + 1)
        good = np.isfinite(data) & ((data > 0) if log else True)
        if good.any():
            ax.plot(iterations[good], data[good], color=color, lw=1.2, label=label)
            if log:
                ax.set_yscale("log")
        else:
            ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    for end, name in boundaries:
        for ax in (top, bottom):
            ax.axvline(end, color="0.3", ls="--", lw=0.9, gid=BOUNDARY_GID)
        top.annotate(name, (end, 1.0), xycoords=("data", "axes fraction"),
                     xytext=(2, 2), textcoords="offset points", fontsize="small")
    last = max([len(error), *(end for end, _ in boundaries), 1])
    bottom.set_xlim(0, last)
    bottom.set_xlabel("iterations done")
    top.set_title("convergence (dashed: stage boundaries)", pad=14)
    return figure
