"""The whole workflow state, saved and restored so that a resumed run equals an uninterrupted one.

A checkpoint is the engine state, the run's :class:`~icgd_core.workflow_types.RunLog`, the
stage-B snapshot (:class:`StageBSnapshot`, once reached) and what stage 0 fixed. On disk it is a
directory holding ``state.json`` (scalars, the RNG state, the config, the stage boundaries reached
and the convergence blocks' rates) and ``arrays.npz`` (object, probe, positions, the stage-B
state, accumulated shifts, position history, the convergence mark). It is written into a
temporary sibling and renamed into place, so a crash never leaves half of one.
"""

import dataclasses
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icgd_core.engine import EngineState
from icgd_core.workflow_types import RunLog

__all__ = ["Checkpoint", "StageBSnapshot"]

_GROUPS = ("saved_b", "shifts", "positions_history")
"""The ``arrays.npz`` key prefixes (``group/name``) of the stage-B snapshot and the log's maps."""


def _previous(path: Path) -> Path:
    """Where :meth:`Checkpoint.save` keeps the previous checkpoint while replacing it."""
    return path.parent / f".{path.name}.old"


@dataclass(frozen=True)
class StageBSnapshot:
    """Object, probe, positions (Å) and object origin (Å) at iteration B: iCGD's stage-4
    restart point."""

    object: np.ndarray
    probe: np.ndarray
    positions_A: np.ndarray
    object_origin_A: np.ndarray

    @classmethod
    def of(cls, state: EngineState) -> "StageBSnapshot":
        """A copy of ``state``'s arrays (the engine may reuse its own)."""
        return cls(
            object=state.object.copy(),
            probe=state.probe.copy(),
            positions_A=state.positions_A.copy(),
            object_origin_A=np.array(state.object_origin_A),
        )

    def _arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class Checkpoint:
    """A snapshot of the workflow between two iterations.

    ``next_iteration`` is the global index of the iteration to run next; ``state`` the engine
    state before it; ``log`` what the run recorded so far; ``stage_b`` iCGD's restart point once
    B is reached. ``positions_nominal_A``, ``positions_calibrated_A`` (Å), ``calibration`` and
    ``patterns_transposed`` are what stage 0 fixed; ``k_cut_invA`` the LPF cut-off (1/Å) once
    chosen. ``rng_state`` is the ``bit_generator.state`` of the run's generator.
    """

    config_json: str
    next_iteration: int
    state: EngineState
    positions_nominal_A: np.ndarray
    positions_calibrated_A: np.ndarray
    patterns_transposed: bool
    rng_state: dict[str, Any]
    calibration: dict[str, Any] | None = None
    k_cut_invA: float | None = None
    log: RunLog = field(default_factory=RunLog)
    stage_b: StageBSnapshot | None = None

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the checkpoint directory at ``path`` atomically (replacing an older one)."""
        final = Path(path)
        final.parent.mkdir(parents=True, exist_ok=True)
        for stale in final.parent.glob(f".{final.name}.tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)  # left by a save that was killed
        temporary = final.parent / f".{final.name}.tmp-{uuid.uuid4().hex}"
        temporary.mkdir()
        try:
            with open(temporary / "arrays.npz", "wb") as f:
                np.savez(f, allow_pickle=False, **self._arrays())
                f.flush()
                os.fsync(f.fileno())
            with open(temporary / "state.json", "w") as f:
                json.dump(self._scalars(), f)
                f.flush()
                os.fsync(f.fileno())
            # Between these two renames only the previous checkpoint exists, as ``old``;
            # :meth:`load` falls back to it, so a kill at any instant leaves one to resume.
            old = _previous(final)
            if final.exists():
                shutil.rmtree(old, ignore_errors=True)
                os.replace(final, old)
            os.replace(temporary, final)
            shutil.rmtree(old, ignore_errors=True)
        finally:
            shutil.rmtree(temporary, ignore_errors=True)
        return final

    def _arrays(self) -> dict[str, np.ndarray]:
        """The ``arrays.npz`` entries: flat names, and ``group/name`` for the maps."""
        s = self.state
        arrays = {
            "object": s.object,
            "probe": s.probe,
            "positions_A": s.positions_A,
            "object_origin_A": np.asarray(s.object_origin_A, dtype=np.float64),
            "positions_nominal_A": self.positions_nominal_A,
            "positions_calibrated_A": self.positions_calibrated_A,
        }
        for name in ("mark_A", "step_A"):  # the convergence blocks (``stopping = converged``)
            if getattr(self.log, name) is not None:
                arrays[name] = getattr(self.log, name)
        groups = {
            "saved_b": {} if self.stage_b is None else self.stage_b._arrays(),
            "shifts": self.log.shifts,
            "positions_history": self.log.positions_history,
        }
        for group, members in groups.items():
            arrays.update({f"{group}/{name}": value for name, value in members.items()})
        return arrays

    def _scalars(self) -> dict[str, Any]:
        """The ``state.json`` entries."""
        return {
            "config_json": self.config_json,
            "next_iteration": self.next_iteration,
            "pixel_size_A": float(self.state.pixel_size_A),
            "patterns_transposed": self.patterns_transposed,
            "rng_state": self.rng_state,
            "error": list(self.log.error),
            "position_update_rms_A": list(self.log.position_update_rms_A),
            "k_cut_invA": self.k_cut_invA,
            "calibration": self.calibration,
            "timings_s": dict(self.log.timings_s),
            "has_saved_b": self.stage_b is not None,
            "stage_ends": dict(self.log.stage_ends),
            "stopped_early": dict(self.log.stopped_early),
            "mark_iteration": self.log.mark_iteration,
            "block_rates_A": list(self.log.block_rates_A),
        }

    @staticmethod
    def exists(path: str | os.PathLike[str]) -> bool:
        """Whether :meth:`load` finds a checkpoint at ``path``."""
        root = Path(path)
        return (root / "state.json").exists() or (_previous(root) / "state.json").exists()

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> "Checkpoint":
        """Read a checkpoint directory written by :meth:`save` (or the one it was replacing,
        if a save was interrupted between its two renames)."""
        root = Path(path)
        if not root.exists() and _previous(root).exists():
            root = _previous(root)
        with open(root / "state.json") as f:
            scalars = json.load(f)
        groups: dict[str, dict[str, np.ndarray]] = {group: {} for group in _GROUPS}
        arrays: dict[str, np.ndarray] = {}
        with np.load(root / "arrays.npz") as npz:
            for key in npz.files:
                group, _, name = key.partition("/")
                if name:
                    groups[group][name] = npz[key]
                else:
                    arrays[key] = npz[key]
        state = EngineState(
            object=arrays["object"],
            probe=arrays["probe"],
            positions_A=arrays["positions_A"],
            object_origin_A=arrays["object_origin_A"],
            pixel_size_A=scalars["pixel_size_A"],
        )
        log = RunLog(
            error=tuple(scalars["error"]),
            position_update_rms_A=tuple(scalars["position_update_rms_A"]),
            shifts=groups["shifts"],
            positions_history=groups["positions_history"],
            timings_s=scalars["timings_s"],
            # absent from checkpoints written before stopping by convergence: a fixed schedule
            stage_ends=scalars.get("stage_ends", {}),
            stopped_early=scalars.get("stopped_early", {}),
            mark_iteration=scalars.get("mark_iteration", -1),
            mark_A=arrays.get("mark_A"),
            step_A=arrays.get("step_A"),
            block_rates_A=tuple(scalars.get("block_rates_A", ())),
        )
        return cls(
            config_json=scalars["config_json"],
            next_iteration=scalars["next_iteration"],
            state=state,
            positions_nominal_A=arrays["positions_nominal_A"],
            positions_calibrated_A=arrays["positions_calibrated_A"],
            patterns_transposed=scalars["patterns_transposed"],
            rng_state=scalars["rng_state"],
            calibration=scalars["calibration"],
            k_cut_invA=scalars["k_cut_invA"],
            log=log,
            stage_b=StageBSnapshot(**groups["saved_b"]) if scalars["has_saved_b"] else None,
        )
