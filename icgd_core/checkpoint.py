"""The whole workflow state, saved and restored so that a resumed run equals an uninterrupted one.

A checkpoint is a directory holding ``state.json`` (scalars, the RNG state, the config) and
``arrays.npz`` (object, probe, positions, the stage-B state, accumulated shifts, metrics). It is
written into a temporary sibling and renamed into place, so a crash never leaves half of one.
"""

import json
import os
import shutil
import uuid
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Checkpoint"]

_ARRAY_FIELDS = (
    "object",
    "probe",
    "positions_A",
    "object_origin_A",
    "positions_nominal_A",
    "positions_calibrated_A",
)


def _previous(path: Path) -> Path:
    """Where :meth:`Checkpoint.save` keeps the previous checkpoint while replacing it."""
    return path.parent / f".{path.name}.old"


@dataclass(frozen=True)
class Checkpoint:
    """A snapshot of the workflow between two iterations.

    ``next_iteration`` is the global index of the iteration to run next. ``saved_b`` holds the
    object, probe and positions at iteration B (iCGD's stage-4 restart point) once reached.
    ``rng_state`` is the ``bit_generator.state`` of the run's generator.
    """

    config_json: str
    next_iteration: int
    object: np.ndarray
    probe: np.ndarray
    positions_A: np.ndarray
    object_origin_A: np.ndarray
    pixel_size_A: float
    positions_nominal_A: np.ndarray
    positions_calibrated_A: np.ndarray
    patterns_transposed: bool
    rng_state: dict[str, Any]
    error: tuple[float, ...] = ()
    position_update_rms_A: tuple[float, ...] = ()
    k_cut_invA: float | None = None
    calibration: dict[str, Any] | None = None
    saved_b: dict[str, np.ndarray] | None = None
    shifts: dict[str, np.ndarray] = field(default_factory=dict)
    positions_history: dict[str, np.ndarray] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the checkpoint directory at ``path`` atomically (replacing an older one)."""
        final = Path(path)
        final.parent.mkdir(parents=True, exist_ok=True)
        for stale in final.parent.glob(f".{final.name}.tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)  # left by a save that was killed
        temporary = final.parent / f".{final.name}.tmp-{uuid.uuid4().hex}"
        temporary.mkdir()
        try:
            arrays = {name: getattr(self, name) for name in _ARRAY_FIELDS}
            for group in ("saved_b", "shifts", "positions_history"):
                for key, value in (getattr(self, group) or {}).items():
                    arrays[f"{group}/{key}"] = value
            with open(temporary / "arrays.npz", "wb") as f:
                np.savez(f, **arrays)
                f.flush()
                os.fsync(f.fileno())
            scalars = {
                f.name: getattr(self, f.name)
                for f in fields(self)
                if f.name not in _ARRAY_FIELDS
                and f.name not in ("saved_b", "shifts", "positions_history")
            }
            scalars["error"] = list(self.error)
            scalars["position_update_rms_A"] = list(self.position_update_rms_A)
            scalars["has_saved_b"] = self.saved_b is not None
            with open(temporary / "state.json", "w") as f:
                json.dump(scalars, f)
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

    @staticmethod
    def exists(path: str | os.PathLike) -> bool:
        """Whether :meth:`load` finds a checkpoint at ``path``."""
        root = Path(path)
        return (root / "state.json").exists() or (_previous(root) / "state.json").exists()

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Checkpoint":
        """Read a checkpoint directory written by :meth:`save` (or the one it was replacing,
        if a save was interrupted between its two renames)."""
        root = Path(path)
        if not root.exists() and _previous(root).exists():
            root = _previous(root)
        with open(root / "state.json") as f:
            scalars = json.load(f)
        groups: dict[str, dict[str, np.ndarray]] = {
            "saved_b": {}, "shifts": {}, "positions_history": {}
        }
        arrays: dict[str, np.ndarray] = {}
        with np.load(root / "arrays.npz") as npz:
            for key in npz.files:
                group, _, name = key.partition("/")
                if name:
                    groups[group][name] = npz[key]
                else:
                    arrays[key] = npz[key]
        has_saved_b = scalars.pop("has_saved_b")
        return cls(
            **arrays,
            **{k: v for k, v in scalars.items() if k not in ("error", "position_update_rms_A")},
            error=tuple(scalars["error"]),
            position_update_rms_A=tuple(scalars["position_update_rms_A"]),
            saved_b=groups["saved_b"] if has_saved_b else None,
            shifts=groups["shifts"],
            positions_history=groups["positions_history"],
        )
