"""The 180° sign of the calibrated affine, at any defocus, or none (DESIGN.md §4.5).

The CoM fixes ``A`` only up to a real factor: ``A`` and ``−A`` fit it equally. Why, and what
breaks the tie, follows from one symmetry of the data. Pattern ``n`` is
``|F[P(x) t(x + r_n)]|²``; since ``|F[f*(−x)]| = |F[f]|``, the same patterns come from the
positions ``−r_n`` with the probe ``P'(x) = P*(−x)`` and the object ``t'(z) = t*(−z)``. For an
aberration phase ``χ`` that is even in ``k`` (defocus, C12, C30), ``P*(−x)`` is the probe with
``χ → −χ``: the opposite defocus. So:

- **The CoM cannot tell the signs apart at any focus.** It is the gradient of ``|P|² ⋆ φ``
  (:mod:`.com`), and ``|P'|² = |P|²`` (reflected). The iCoM, ``±|P|² ⋆ φ``, tells them apart
  only through the prior that atoms shift the phase up (``φ ≥ 0``), and only where ``|P|²``
  is a compact positive peak, i.e. in focus; defocused, ``|P|²`` is a broad ring whose
  transfer changes sign across the Bragg frequencies and the iCoM's skewness says nothing
  (measured on simulated MoS2 at 150 Å defocus: skewness 0.002–0.04 for either sign, which
  turned the scan by 178°; in focus ≈ 1).
- **A ptychographic fit with the known probe tells them apart unless the probe is its own
  conjugate reflection.** With ``P`` fixed to the configured probe, ``+A`` is consistent
  with the data (object ``t``) and ``−A`` only with the opposite defocus, which the fit is
  not given. :func:`epie_sign_trial` runs a few ePIE iterations (object only, probe fixed) on
  a central block of the scan for each sign; the sign with the lower error wins. On
  noise-free simulated MoS2 the error ratio (wrong / right) was 2 at 5 Å defocus, 5 at 10 Å,
  14–70 from 20 Å to 150 Å, and 1.00 in focus.
- **In focus** (``P*(−x) = P(x)``) both fits are equally good: the reconstructions are
  ``t`` and ``t*(−z)``, whose phases have opposite skewness; the positive one (atoms up)
  wins. That is the phase-positivity prior again, but applied to the reconstructed phase,
  not to the probe-smoothed iCoM.

:func:`resolve_sign` combines them: the fit if it separates the signs (then the winner's
phase must also be positive, else the configured defocus probably has the wrong sign);
otherwise phase positivity if the two reconstructions' skewnesses have opposite signs and are
both clear; otherwise (noise-limited data, defocus between the regimes) the sign is
undetermined and the calibration declines. Without a probe (the caller gives no experiment,
or only CoM maps) the iCoM rule is the only one, valid in focus only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from icgd_core.config import EngineConfig, ExperimentConfig
from icgd_core.engine import EngineState, EpiePlan, epie_iteration, initial_object, object_grid
from icgd_core.physics import make_probe, real_space_pixel_A

__all__ = ["SignEvidence", "SignTrial", "epie_sign_trial", "resolve_sign"]

SIGN_TRIAL_ITERATIONS = 4
"""ePIE passes per sign: the wrong sign's error stalls after one or two (measured)."""
SIGN_TRIAL_SIDE = 16
"""Side of the central block of scan points the trial uses (16 × 16 at 0.3 Å is 4.8 Å, more
than a unit cell of MoS2; ~0.2 s per sign at 64² pixels)."""
MIN_FIT_RATIO = 1.25
"""Error ratio (worse / better) above which the fit decides: in focus it is 1.00, at 5 Å
defocus 2, from 20 Å on ≥ 14 (noise-free MoS2); shot noise adds the same floor to both and
pulls it towards 1, and then phase positivity, or nothing, decides."""
MIN_PHASE_SKEWNESS = 0.3
"""Skewness of a reconstructed phase that counts as clearly atom-like (MoS2: ≈ 1.5 for the
right sign, −1.5 in focus for the wrong one, 0.2–0.5 for the wrong one at 150 Å defocus)."""
MIN_ICOM_SKEWNESS = 0.3
"""Skewness of the iCoM that counts as clear (in-focus MoS2 ≈ 1; the old rule took any sign)."""
_MARGIN_PX = 2


@dataclass(frozen=True)
class SignTrial:
    """The short ePIE fits of both signs: final error metric and reconstructed phase skewness.

    Index 0 is the candidate ``+A``, index 1 is ``−A``.
    """

    errors: tuple[float, float]
    phase_skewness: tuple[float, float]
    iterations: int
    n_positions: int


@dataclass(frozen=True)
class SignEvidence:
    """Which sign was kept and why.

    ``sign``: +1 keeps the candidate, −1 flips it, 0 undetermined; ``rule``: ``epie_fit``,
    ``phase_positivity``, ``icom_skewness`` or ``undetermined``; ``reason``: why it is
    undetermined (empty otherwise); ``icom_skewness`` of the candidate; ``trial`` if run.
    """

    sign: int
    rule: str
    reason: str
    icom_skewness: float
    trial: SignTrial | None

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        out: dict[str, Any] = {
            "sign": self.sign,
            "rule": self.rule,
            "reason": self.reason,
            "icom_skewness": float(self.icom_skewness),
        }
        if self.trial is not None:
            out["trial"] = {
                "errors": [float(e) for e in self.trial.errors],
                "phase_skewness": [float(s) for s in self.trial.phase_skewness],
                "iterations": self.trial.iterations,
                "n_positions": self.trial.n_positions,
            }
        return out


def skewness(values: np.ndarray) -> float:
    """Sample skewness (0 for a constant)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v - v.mean()
    sd = math.sqrt(float(np.mean(v**2)))
    return float(np.mean(v**3)) / sd**3 if sd > 0 else 0.0


def _central_block(ny: int, nx: int, side: int) -> np.ndarray:
    """Flat indices of the central ``side × side`` block (or the whole scan if smaller)."""
    sy, sx = min(side, ny), min(side, nx)
    y0, x0 = (ny - sy) // 2, (nx - sx) // 2
    return (np.arange(y0, y0 + sy)[:, None] * nx + np.arange(x0, x0 + sx)[None, :]).ravel()


def epie_sign_trial(
    patterns: np.ndarray,
    scan_shape: tuple[int, int],
    positions_nominal_A: np.ndarray,
    matrix: np.ndarray,
    pixel_invA: float,
    experiment: ExperimentConfig,
    rng: np.random.Generator,
    *,
    iterations: int = SIGN_TRIAL_ITERATIONS,
    side: int = SIGN_TRIAL_SIDE,
) -> SignTrial:
    """ePIE with the configured probe fixed, at ``centre + offsets @ (±matrix)``.

    ``patterns``: ``(N, K, K)`` or ``(Ny, Nx, K, K)`` intensities, zero frequency at ``(0, 0)``,
    in the detector frame of ``matrix``; ``pixel_invA``: detector pixel, 1/Å. Both signs see
    the same batch order (one seed drawn from ``rng``). The phase skewness is taken over the
    object pixels inside the scanned block.
    """
    ny, nx = scan_shape
    k = int(np.shape(patterns)[-1])
    index = _central_block(ny, nx, side)
    block = np.asarray(patterns).reshape(ny * nx, k, k)[index]
    nominal = np.asarray(positions_nominal_A, dtype=np.float64)
    centre = nominal.mean(axis=0)
    pixel_A = real_space_pixel_A(k, pixel_invA)
    plan = EpiePlan(block, EngineConfig())
    mean_sum = float(np.mean(np.sum(np.maximum(block, 0), axis=(1, 2), dtype=np.float64)))
    probe = make_probe(
        k,
        experiment.energy_eV,
        experiment.semiangle_mrad,
        pixel_invA,
        experiment.aberrations_full(),
        total_intensity=mean_sum,
    )
    seed = int(rng.integers(2**63))
    errors, skews = [], []
    for sign in (1.0, -1.0):
        positions = centre + (nominal[index] - centre) @ (sign * np.asarray(matrix))
        grid = object_grid(positions, pixel_A, k, _MARGIN_PX)
        state = EngineState(
            object=initial_object(grid.shape),
            probe=probe,
            positions_A=positions,
            object_origin_A=grid.origin_A,
            pixel_size_A=pixel_A,
        )
        order = np.random.default_rng(seed)
        error = math.nan
        for _ in range(iterations):
            step = epie_iteration(
                plan,
                state,
                rng=order,
                update_object=True,
                update_probe=False,
                position_step=None,
            )
            state, error = step.state, step.error
        c = (positions - grid.origin_A) / pixel_A
        lo = np.ceil(c.min(axis=0)).astype(int)
        hi = np.floor(c.max(axis=0)).astype(int) + 1
        errors.append(float(error))
        skews.append(skewness(np.angle(state.object[lo[0] : hi[0], lo[1] : hi[1]])))
    return SignTrial((errors[0], errors[1]), (skews[0], skews[1]), iterations, len(index))


def _undetermined(why: str, icom_skewness: float, trial: SignTrial | None) -> SignEvidence:
    return SignEvidence(
        0, "undetermined", f"the 180° sign is undetermined: {why}", icom_skewness, trial
    )


def resolve_sign(icom_skewness: float, trial: SignTrial | None) -> SignEvidence:
    """The sign by the rules of the module docstring."""
    if trial is None:
        if abs(icom_skewness) >= MIN_ICOM_SKEWNESS:
            sign = 1 if icom_skewness > 0 else -1
            return SignEvidence(sign, "icom_skewness", "", icom_skewness, None)
        return _undetermined(
            f"iCoM skewness {icom_skewness:.2f} is below {MIN_ICOM_SKEWNESS} (defocused or "
            "low-contrast data; give the experiment so that the ePIE trial can decide)",
            icom_skewness,
            None,
        )
    e_plus, e_minus = trial.errors
    s_plus, s_minus = trial.phase_skewness
    if not (math.isfinite(e_plus) and math.isfinite(e_minus)):
        return _undetermined("the ePIE trial did not converge", icom_skewness, trial)
    ratio = max(e_plus, e_minus) / max(min(e_plus, e_minus), 1e-300)
    if ratio >= MIN_FIT_RATIO:
        sign, skew = (1, s_plus) if e_plus < e_minus else (-1, s_minus)
        if skew >= MIN_PHASE_SKEWNESS:
            return SignEvidence(sign, "epie_fit", "", icom_skewness, trial)
        return _undetermined(
            f"the ePIE fit prefers sign {sign:+d} (error ratio {ratio:.2f}) but its phase "
            f"skewness {skew:.2f} is not positive; check the sign of experiment.defocus_A",
            icom_skewness,
            trial,
        )
    if s_plus * s_minus < 0 and min(abs(s_plus), abs(s_minus)) >= MIN_PHASE_SKEWNESS:
        return SignEvidence(1 if s_plus > 0 else -1, "phase_positivity", "", icom_skewness, trial)
    return _undetermined(
        f"the ePIE fits of both signs are alike (error ratio {ratio:.2f} < {MIN_FIT_RATIO}) and "
        f"their phase skewnesses ({s_plus:.2f}, {s_minus:.2f}) are not clearly opposite",
        icom_skewness,
        trial,
    )
