"""PNG previews of a reconstruction, drawn with Pillow only (no plotting library).

`phase.png`, `amplitude.png` (the object), `probe.png` (hue = phase, brightness =
amplitude), `positions.png` (quiver of final − nominal positions, magnified) and
`error.png` (error metric per iteration, log scale).  The numerical parts (normalisation,
arrow and curve geometry) are small pure functions; `write_previews` does the file I/O.
"""

from __future__ import annotations

import math
import os
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

__all__ = [
    "PREVIEW_NAMES",
    "amplitude_image",
    "curve_points",
    "error_image",
    "phase_image",
    "positions_image",
    "probe_image",
    "quiver_geometry",
    "to_uint8",
    "write_previews",
]

PREVIEW_NAMES = ("phase", "amplitude", "probe", "positions", "error")
_MAX_SIDE_PX = 1024
_CANVAS_PX = 800
_MARGIN_PX = 48
_MAX_ARROWS = 2500
_BACKGROUND = (255, 255, 255)
_INK = (0, 0, 0)
_POINT = (150, 150, 150)
_ARROW = (200, 30, 30)
_CURVE = (20, 70, 200)


def to_uint8(values: np.ndarray, clip_percent: float = 0.5) -> np.ndarray:
    """Map real values linearly to 0–255, clipping `clip_percent` % at each end (outliers)."""
    data = np.asarray(values, dtype=np.float64)
    finite = data[np.isfinite(data)]
    if finite.size == 0:
        return np.zeros(data.shape, dtype=np.uint8)
    low, high = np.percentile(finite, [clip_percent, 100.0 - clip_percent])
    if not high > low:
        return np.full(data.shape, 128 if finite.size else 0, dtype=np.uint8)
    scaled = (np.nan_to_num(data, nan=low) - low) / (high - low)
    return np.round(np.clip(scaled, 0.0, 1.0) * 255.0).astype(np.uint8)


def _fit(image: Image.Image) -> Image.Image:
    """Shrink (never enlarge) so that the longer side is at most 1024 px."""
    longest = max(image.size)
    if longest <= _MAX_SIDE_PX:
        return image
    factor = _MAX_SIDE_PX / longest
    size = (max(1, round(image.size[0] * factor)), max(1, round(image.size[1] * factor)))
    return image.resize(size, Image.Resampling.BOX)


def phase_image(obj: np.ndarray) -> Image.Image:
    """The object's phase as grey levels (dark = low phase)."""
    return _fit(Image.fromarray(to_uint8(np.angle(obj))))


def amplitude_image(obj: np.ndarray) -> Image.Image:
    """The object's amplitude as grey levels."""
    return _fit(Image.fromarray(to_uint8(np.abs(obj))))


def probe_image(probe: np.ndarray) -> Image.Image:
    """The probe: hue = phase (full circle), brightness = amplitude / max amplitude."""
    amplitude = np.abs(probe)
    peak = float(amplitude.max()) if amplitude.size else 0.0
    value = amplitude / peak if peak > 0 else amplitude
    hue = (np.angle(probe) + np.pi) / (2 * np.pi)
    bands = [
        np.round(np.mod(hue, 1.0) * 255).astype(np.uint8),
        np.full(amplitude.shape, 255, dtype=np.uint8),
        np.round(np.clip(value, 0, 1) * 255).astype(np.uint8),
    ]
    hsv = Image.merge("HSV", [Image.fromarray(band) for band in bands])
    return _fit(hsv.convert("RGB"))


def quiver_geometry(
    nominal_A: np.ndarray, final_A: np.ndarray, size_px: int, margin_px: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """Canvas coordinates (x, y) px of the arrow tails and tips, and the magnification.

    Positions are (y, x) Å; the canvas keeps the aspect ratio, x to the right, y down (as
    in the object image).  Displacements are magnified so that the 95th-percentile arrow is
    0.8 of the median nearest-neighbour spacing of the positions.
    """
    nominal = np.asarray(nominal_A, dtype=np.float64)
    final = np.asarray(final_A, dtype=np.float64)
    if nominal.shape != final.shape or nominal.ndim != 2 or nominal.shape[1] != 2:
        raise ValueError(
            f"positions must both be (N, 2) (y, x) Å, got {nominal.shape} and {final.shape}"
        )
    low = nominal.min(axis=0)
    span = float(max(np.ptp(nominal, axis=0).max(), 1e-12))
    px_per_A = (size_px - 2 * margin_px) / span
    tails = (nominal - low) * px_per_A + margin_px
    displacement = (final - nominal) * px_per_A
    lengths = np.hypot(displacement[:, 0], displacement[:, 1])
    typical = float(np.percentile(lengths, 95)) if lengths.size else 0.0
    spacing = _median_spacing(tails)
    magnification = 0.8 * spacing / typical if typical > 0 and spacing > 0 else 1.0
    tips = tails + magnification * displacement
    return tails[:, ::-1], tips[:, ::-1], magnification


def _median_spacing(points: np.ndarray) -> float:
    """Median distance to the nearest other point (on a subsample, O(n·m))."""
    if len(points) < 2:
        return 0.0
    sample = points[:: max(1, len(points) // 256)]
    d = np.hypot(*(sample[:, None, :] - points[None, :, :]).transpose(2, 0, 1))
    d[d == 0] = np.inf
    nearest = d.min(axis=1)
    nearest = nearest[np.isfinite(nearest)]
    return float(np.median(nearest)) if nearest.size else 0.0


def positions_image(nominal_A: np.ndarray, final_A: np.ndarray) -> Image.Image:
    """Quiver of the position corrections (final − nominal), magnified, on a white canvas."""
    tails, tips, magnification = quiver_geometry(nominal_A, final_A, _CANVAS_PX, _MARGIN_PX)
    image = Image.new("RGB", (_CANVAS_PX, _CANVAS_PX), _BACKGROUND)
    draw = ImageDraw.Draw(image)
    stride = max(1, math.ceil(len(tails) / _MAX_ARROWS))
    for (x0, y0), (x1, y1) in zip(tails[::stride], tips[::stride], strict=True):
        draw.ellipse((x0 - 1.5, y0 - 1.5, x0 + 1.5, y0 + 1.5), fill=_POINT)
        length = math.hypot(x1 - x0, y1 - y0)
        if length < 0.5:
            continue
        draw.line((x0, y0, x1, y1), fill=_ARROW, width=1)
        head = min(6.0, 0.4 * length)
        ux, uy = (x1 - x0) / length, (y1 - y0) / length
        for side in (-1.0, 1.0):
            hx = x1 - head * (ux + side * 0.5 * -uy)
            hy = y1 - head * (uy + side * 0.5 * ux)
            draw.line((x1, y1, hx, hy), fill=_ARROW, width=1)
    shift = np.asarray(final_A, dtype=np.float64) - np.asarray(nominal_A, dtype=np.float64)
    largest = float(np.hypot(shift[:, 0], shift[:, 1]).max()) if len(shift) else 0.0
    draw.text(
        (_MARGIN_PX, 12),
        f"final - nominal positions, arrows x{magnification:.3g}; largest {largest:.3g} A",
        fill=_INK,
    )
    return image


def curve_points(
    values: Sequence[float], width_px: int, height_px: int, margin_px: int
) -> tuple[list[tuple[float, float]], tuple[float, float]]:
    """Canvas points (x, y) of log10(values) against their index, and the plotted y range.

    Non-finite and non-positive values are left out; larger values are higher up.
    """
    data = np.asarray(values, dtype=np.float64)
    index = np.flatnonzero(np.isfinite(data) & (data > 0))
    if index.size == 0:
        return [], (math.nan, math.nan)
    logs = np.log10(data[index])
    low, high = float(logs.min()), float(logs.max())
    if high - low < 1e-12:
        low, high = low - 0.5, high + 0.5
    last = max(1, len(data) - 1)
    xs = margin_px + index / last * (width_px - 2 * margin_px)
    ys = height_px - margin_px - (logs - low) / (high - low) * (height_px - 2 * margin_px)
    return list(zip(xs.tolist(), ys.tolist(), strict=True)), (10.0**low, 10.0**high)


def error_image(error: Sequence[float]) -> Image.Image:
    """The error metric per iteration on a log axis."""
    width, height = _CANVAS_PX, 500
    image = Image.new("RGB", (width, height), _BACKGROUND)
    draw = ImageDraw.Draw(image)
    m = _MARGIN_PX
    draw.rectangle((m, m, width - m, height - m), outline=_INK)
    points, (low, high) = curve_points(error, width, height, m)
    if len(points) >= 2:
        draw.line(points, fill=_CURVE, width=2)
    elif len(points) == 1:
        x, y = points[0]
        draw.ellipse((x - 2, y - 2, x + 2, y + 2), fill=_CURVE)
    else:
        draw.text((width / 2 - 30, height / 2), "no data", fill=_INK)
    if points:
        draw.text((4, m - 6), f"{high:.3g}", fill=_INK)
        draw.text((4, height - m - 6), f"{low:.3g}", fill=_INK)
    draw.text((m, height - m + 8), "0", fill=_INK)
    draw.text((width - m - 40, height - m + 8), f"{max(0, len(error) - 1)}", fill=_INK)
    draw.text((m, 14), "error metric per iteration (log scale)", fill=_INK)
    return image


def _save_atomic(image: Image.Image, path: Path) -> None:
    temporary = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    try:
        image.save(temporary, format="PNG")
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def write_previews(result: Any, folder: str | os.PathLike) -> dict[str, Path]:
    """Write the five previews of a `ReconstructionResult` into `folder`; their paths."""
    target = Path(folder)
    target.mkdir(parents=True, exist_ok=True)
    images = {
        "phase": phase_image(result.object),
        "amplitude": amplitude_image(result.object),
        "probe": probe_image(result.probe),
        "positions": positions_image(result.positions_nominal_A, result.positions_final_A),
        "error": error_image(result.error),
    }
    paths = {}
    for name in PREVIEW_NAMES:
        paths[name] = target / f"{name}.png"
        _save_atomic(images[name], paths[name])
    return paths
