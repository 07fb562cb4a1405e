"""``engine.upsample = auto``: choose the object grid's fineness from the data.

A grid of the detector's pitch (``upsample = 1``) holds exit waves whose spectrum ends at the
detector edge. Sharp atomic potentials scatter beyond it; the coarse model cannot produce that
scattering and biases the object and the positions to make up for it. ``upsample = 2`` gives the
model room for it (those frequencies are unmeasured and left free), which pays only when the
scattering there is signal: at low dose the free frequencies fit noise instead.

The rule (:func:`choose_upsample`): the mean pattern's outer band (the outermost ``K/4`` rings
inside the detector, outside the bright-field disc) is fitted per ring with an exponential
fall-off ``I(r) = I_e exp(b (r − K/2))`` (``b ≤ 0``; a flat band stays flat), extrapolated over
the pixels that a ``2K × 2K`` window adds, and summed: ``S`` counts per pattern beyond the edge.
On counted data their Poisson noise is ``√S``, so their signal-to-noise ratio is ``S / √S``;
:data:`~icgd_core.config.UPSAMPLE_AUTO_THRESHOLD` (5) is the Rose criterion, the SNR at which a
signal is reliably detected against counting noise: below it the beyond-edge scattering of a
pattern cannot be told from noise and 1 is chosen. The test is per pattern because the free
frequencies are those of each pattern's own exit wave. Uncounted intensities carry no noise scale
and are taken as noise-free: there 2 is chosen when the fraction ``S / ΣI`` of the pattern
beyond the edge reaches :data:`NOISE_FREE_MIN_FRACTION`, below which the coarse grid is as
accurate (simulated smooth columns, fraction 6·10⁻⁵: 0.0078 vs 0.0077 Å, at 2.7× the time).

A probe defocused beyond its depth of field ``λ / α²``
(:func:`~icgd_core.physics.depth_of_field_A`) spans several columns, and the patterns carry the
specimen as a shadow image inside the bright-field disc: the positions are fixed there, well
inside the detector, and the coarse grid's bias is small (noise-free simulation at 200 Å:
0.0145 Å at 1, 0.0076 Å at 2), while on counted data the free frequencies of the finer grid
still fit the noise. So on counted data beyond the depth of field ``auto`` keeps the detector's
grid whatever ``S`` is. Measured with the default config (RMS error at 1 → at 2): a Poisson
sample of the shared 150 Å multislice file at 1e6 e/Å², A 10 / B 80 / C 110 / final 10:
0.073 → 0.103 Å (0.016 → 0.050 Å with ``affine.probe = refine``); simulated sharp columns,
16 × 16, 1e6 e/Å², A 10 / B 60 / C 80 / final 10, two seeds each: 200 Å 0.041 / 0.040 →
0.128 / 0.122 Å, 100 Å 0.043 / 0.041 → 0.043 Å (refined: 0.040 / 0.040 → 0.183 / 0.196 Å and
0.044 / 0.041 → 0.068 / 0.053 Å). In focus 2 stays right (simulated, 1e6 e/Å²: 0.113 → 0.097 Å).
"""

from dataclasses import dataclass
from typing import Any

import numpy as np

from icgd_core.config import UPSAMPLE_AUTO_MAX, UPSAMPLE_AUTO_THRESHOLD, Upsample
from icgd_core.fft import fftfreq

__all__ = ["NOISE_FREE_MIN_FRACTION", "UpsampleDecision", "beyond_edge_counts", "choose_upsample"]

NOISE_FREE_MIN_FRACTION = 1e-4
"""On uncounted (noise-free) data, the fraction of each pattern's intensity beyond the detector
edge from which ``auto`` upsamples: above what smooth potentials leave there (6·10⁻⁵ measured,
where both grids are equally accurate), below what sharp columns do (4·10⁻⁴ to 2·10⁻³, where
the coarse grid is biased). Measured on simulations, not derived."""


@dataclass(frozen=True)
class UpsampleDecision:
    """The factor the engine runs with and why.

    ``beyond_counts``: ``S``, the intensity per pattern extrapolated beyond the detector edge
    (counts on counted data, the data's units otherwise); ``ratio``: ``S / √S`` on counted data
    (``threshold``: the Rose criterion), the fraction ``S / ΣI`` otherwise (``threshold``:
    :data:`NOISE_FREE_MIN_FRACTION`); none when ``upsample`` was fixed. ``defocus_over_depth``:
    the experiment's ``|defocus| / (λ / α²)``; above 1 on counted data the factor is 1 whatever
    the ratio (module docstring).
    """

    factor: int
    chosen: bool
    beyond_counts: float | None = None
    ratio: float | None = None
    threshold: float = UPSAMPLE_AUTO_THRESHOLD
    counted: bool | None = None
    defocus_over_depth: float = 0.0

    @property
    def defocused(self) -> bool:
        """Whether the detector's grid was kept because counted data were recorded beyond the
        probe's depth of field."""
        return self.chosen and _kept_for_defocus(bool(self.counted), self.defocus_over_depth)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready record for the results' ``upsample`` attribute."""
        return {
            "factor": self.factor,
            "rule": "auto" if self.chosen else "fixed",
            "beyond_edge_per_pattern": _finite(self.beyond_counts),
            "ratio": _finite(self.ratio),
            "threshold": self.threshold if self.chosen else None,
            "counted": self.counted,
            "defocus_over_depth_of_field": _finite(self.defocus_over_depth),
            "kept_for_defocus": self.defocused,
        }

    def message(self) -> str:
        """One line for the progress message and the log."""
        if not self.chosen:
            return f"engine.upsample = {self.factor} (fixed by the config)"
        compare = "≥" if self.factor > 1 else "<"
        if self.defocused:
            return (
                f"engine.upsample auto: 1 (counted data with the probe defocused "
                f"{self.defocus_over_depth:.3g} × beyond its depth of field λ/α²: the positions "
                "lie in the bright-field shadow image and a finer grid's free frequencies fit "
                f"the noise; S/√S = {self.ratio:.3g})"
            )
        if self.counted:
            return (
                f"engine.upsample auto: {self.factor} (S = {self.beyond_counts:.3g} counts per "
                f"pattern beyond the detector edge, S/√S = {self.ratio:.3g} {compare} "
                f"{self.threshold:g})"
            )
        return (
            f"engine.upsample auto: {self.factor} (noise-free data: {self.ratio:.3g} of each "
            f"pattern's intensity beyond the detector edge, {compare} {self.threshold:g})"
        )


def _kept_for_defocus(counted: bool, defocus_over_depth: float) -> bool:
    """The defocus rule (module docstring): counted data beyond the depth of field keep 1."""
    return counted and defocus_over_depth > 1.0


def _finite(value: float | None) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)


def beyond_edge_counts(mean_pattern: np.ndarray, bright_field_radius_px: float,
                       factor: int = UPSAMPLE_AUTO_MAX) -> float:
    """``S``: intensity per pattern that a ``factor × K`` window would hold beyond the detector,
    extrapolated from the outer band of ``mean_pattern`` ``(K, K)`` (zero frequency at
    ``[0, 0]``) with a per-ring exponential fall-off (module docstring)."""
    mean = np.asarray(mean_pattern, dtype=np.float64)
    k = mean.shape[-1]
    if mean.shape != (k, k):
        raise ValueError(f"mean_pattern: need a square (K, K) pattern, got {mean.shape}")
    edge = k / 2
    width = max(2, k // 4)
    inner = max(edge - width, min(edge - 2, float(bright_field_radius_px) + 1.0))
    freq = fftfreq(k) * k
    radius = np.hypot(freq[:, None], freq[None, :])
    rings = np.floor(radius).astype(np.int64)
    first, last = int(np.ceil(inner)), int(np.floor(edge)) - 1
    radii, level = [], []  # per ring: its pixels' radii (px), ln of its mean
    for ring in range(first, last + 1):
        inside = rings == ring
        values = mean[inside]
        if values.size and values.mean() > 0:
            radii.append(radius[inside] - edge)
            level.append(np.log(values.mean()))
    if not radii:
        return 0.0
    slope, intercept = _fit_fall_off(radii, np.asarray(level))
    wide = factor * k
    wide_freq = fftfreq(wide) * wide
    outside = (wide_freq < -(k // 2)) | (wide_freq > k - k // 2 - 1)  # not a detector frequency
    added = outside[:, None] | outside[None, :]  # the pixels the wide window adds
    wide_r = np.hypot(wide_freq[:, None], wide_freq[None, :])[added]
    return float(np.sum(np.exp(intercept + slope * (wide_r - edge))))


def _fit_fall_off(radii: list[np.ndarray], level: np.ndarray) -> tuple[float, float]:
    """``(b, ln I_e)`` of ``I = I_e exp(b r)`` from ring means (``level`` = ln of each ring's
    mean over its pixels at ``radii``), ``b ≤ 0``. A ring's mean of a falling exponential is
    above its value at the mean radius; that bias is divided out once the slope is known
    (two corrections make it negligible)."""
    centre = np.array([r.mean() for r in radii])
    weight = np.sqrt([r.size for r in radii])
    slope, intercept = 0.0, float(np.average(level, weights=weight))
    if centre.size < 2:
        return slope, intercept
    correction = np.zeros_like(level)
    for _ in range(3):
        fitted, intercept = np.polyfit(centre, level - correction, 1, w=weight)
        slope = min(float(fitted), 0.0)
        if slope == 0.0:
            return 0.0, float(np.average(level, weights=weight))
        correction = np.log([np.mean(np.exp(slope * (r - c))) for r, c in zip(radii, centre,
                                                                            strict=True)])
    return slope, float(intercept)


def choose_upsample(
    patterns: np.ndarray,
    setting: Upsample | int,
    *,
    bright_field_radius_px: float,
    defocus_over_depth: float = 0.0,
) -> UpsampleDecision:
    """The factor for ``engine.upsample = setting`` on ``patterns`` ``(N, K, K)`` (zero
    frequency at ``[0, 0]``); whole-number intensities are taken as electron counts (Poisson),
    as ``engine.noise_model = auto`` takes them. ``defocus_over_depth``: ``|defocus| / (λ /
    α²)`` of the experiment (0: in focus)."""
    if isinstance(setting, Upsample):
        if setting is not Upsample.AUTO:
            raise ValueError(f"engine.upsample: unknown choice {setting!r}")
    else:
        return UpsampleDecision(factor=int(setting), chosen=False)
    stack = np.asarray(patterns)
    mean = np.zeros(stack.shape[-2:], np.float64)
    counted = True
    for first in range(0, stack.shape[0], 256):  # in chunks: no float64 copy of the stack
        chunk = stack[first : first + 256]
        counted = counted and bool(np.all(np.mod(chunk, 1) == 0))
        mean += np.maximum(chunk, 0).sum(axis=0, dtype=np.float64)
    mean /= max(1, stack.shape[0])
    beyond = beyond_edge_counts(mean, bright_field_radius_px, UPSAMPLE_AUTO_MAX)
    if counted:
        ratio = beyond / np.sqrt(beyond) if beyond > 0 else 0.0
        threshold = UPSAMPLE_AUTO_THRESHOLD
    else:
        ratio = beyond / max(float(mean.sum()), np.finfo(np.float64).tiny)
        threshold = NOISE_FREE_MIN_FRACTION
    kept = _kept_for_defocus(counted, defocus_over_depth)
    factor = UPSAMPLE_AUTO_MAX if ratio >= threshold and not kept else 1
    return UpsampleDecision(factor=factor, chosen=True, beyond_counts=beyond, ratio=float(ratio),
                            threshold=threshold, counted=counted,
                            defocus_over_depth=float(defocus_over_depth))
