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
            old = final.parent / f".{final.name}.old-{uuid.uuid4().hex}"
            if final.exists():
                os.replace(final, old)
            os.replace(temporary, final)
            shutil.rmtree(old, ignore_errors=True)
        finally:
            shutil.rmtree(temporary, ignore_errors=True)
        return final

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Checkpoint":
        """Read a checkpoint directory written by :meth:`save`."""
        root = Path(path)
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
