"""A job's results are bit-identical to the recorded reference on a fixed seed.

Eight tiny runs of :func:`icgd_core.workflow.reconstruct` (MIXTURE errors, 8×8 scan, 32-px
detector, seed 3; schedule A 2 / B 6 / C 9 / final 2, so every stage runs; calibration on): iCGD
noise-free and at 1e5 e/Å² (the jitter shrinkage at C), each also stopped inside stage 3 and
resumed from a checkpoint saved to disk; iCGD with the probe held in stage 2, stage-2 low
frequencies and the stage-2 remainder discarded; modes ``gd`` and ``none``; iCGD without HPF
(stage 3 skipped). Every result array is hashed (sha256 of its bytes, first 16 hex digits; the
error and update curves as float64).

The restructured workflow (engine state, run log and stage-B snapshot) reproduced bit for bit
the digests of commit 1533f89, before it; the engine of dd3ccd2, whose faster kernels round
differently, changed them; the one FFT module (``scipy.fft`` for the Bragg search, where
``numpy.fft`` was) changed only ``k_cut``, by one unit in its last place. A deliberate
numerical change (engine, constraints, workflow) alters them: rerun ``python
tests/core/test_workflow_identity.py`` (it prints the table), replace ``_EXPECTED`` in the same
commit, and say in its message why they changed.
"""

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from icgd_core.checkpoint import Checkpoint
from icgd_core.config import ReconstructionConfig
from icgd_core.io import Dataset
from icgd_core.simulate import ErrorCase, SimulationParams, simulate
from icgd_core.simulate.writer import dataset_from_simulation
from icgd_core.workflow import ReconstructionResult, reconstruct

SCHEDULE = {"A": 2, "B": 6, "C": 9, "final": 2}
RESUME_AT = 7
"""The iteration a resumed run restarts from: inside stage 3, ``[B, C) = [6, 9)``."""

_RUNS: dict[str, tuple[float | None, dict[str, Any], bool]] = {
    "icgd": (None, {}, False),
    "icgd_resumed_stage3": (None, {}, True),
    "icgd_dose": (1e5, {}, False),
    "icgd_dose_resumed_stage3": (1e5, {}, True),
    "icgd_hold_stage2low": (None, {
        "affine": {"probe": "hold"},
        "hpf": {"low_frequencies": "stage2"},
        "positions": {"stage2_remainder": "discard"},
    }, False),
    "gd": (None, {"mode": "gd"}, False),
    "none": (None, {"mode": "none"}, False),
    "icgd_no_hpf": (None, {"hpf": {"enabled": False}}, False),
}
"""Per run: dose (e/Å², none = noise-free), config sections changed, resumed at RESUME_AT."""

_EXPECTED = {
    "icgd": {
        "error": "805450f8f4c311c5",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "d36fa1ca5a6ee55f",
        "history/stage3": "1df92deef693b33c",
        "history/stage4": "6a34b08bcd841f59",
        "k_cut": "3cfac1008fb6fe73",
        "object": "f8f47779b3ee8ef7",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "6a34b08bcd841f59",
        "probe": "2ba1d7afa8c39f63",
        "shifts/affine": "dac20c3ff740b41e",
        "shifts/hpf": "c0f0b5e72055aed4",
        "shifts/line": "c060fcd1cb089557",
        "shifts/lpf": "d1545a6c4582830b",
        "shifts/unconstrained": "e2d16f8a6ee88ee5",
        "update_rms": "a7ac633ffb1c787e",
    },
    "icgd_resumed_stage3": {
        "error": "805450f8f4c311c5",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "d36fa1ca5a6ee55f",
        "history/stage3": "1df92deef693b33c",
        "history/stage4": "6a34b08bcd841f59",
        "k_cut": "3cfac1008fb6fe73",
        "object": "f8f47779b3ee8ef7",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "6a34b08bcd841f59",
        "probe": "2ba1d7afa8c39f63",
        "shifts/affine": "dac20c3ff740b41e",
        "shifts/hpf": "c0f0b5e72055aed4",
        "shifts/line": "c060fcd1cb089557",
        "shifts/lpf": "d1545a6c4582830b",
        "shifts/unconstrained": "e2d16f8a6ee88ee5",
        "update_rms": "a7ac633ffb1c787e",
    },
    "icgd_dose": {
        "error": "a45d45e169ec09a0",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "e26b1c032c47d4c9",
        "history/stage3": "6eb78de87dfbf068",
        "history/stage4": "4b2741123caeb878",
        "k_cut": "d01b83ac1931e8ef",
        "object": "66916ba9c27a0300",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "4b2741123caeb878",
        "probe": "d54ccdc7c6a87617",
        "shifts/affine": "fa5b669d31b7c35d",
        "shifts/hpf": "1ec627e9468df3bd",
        "shifts/line": "996b4aae7c789f23",
        "shifts/lpf": "0e972bf05ac68c09",
        "shifts/unconstrained": "c1106df73d4af008",
        "update_rms": "d281bfc3b30acb05",
    },
    "icgd_dose_resumed_stage3": {
        "error": "a45d45e169ec09a0",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "e26b1c032c47d4c9",
        "history/stage3": "6eb78de87dfbf068",
        "history/stage4": "4b2741123caeb878",
        "k_cut": "d01b83ac1931e8ef",
        "object": "66916ba9c27a0300",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "4b2741123caeb878",
        "probe": "d54ccdc7c6a87617",
        "shifts/affine": "fa5b669d31b7c35d",
        "shifts/hpf": "1ec627e9468df3bd",
        "shifts/line": "996b4aae7c789f23",
        "shifts/lpf": "0e972bf05ac68c09",
        "shifts/unconstrained": "c1106df73d4af008",
        "update_rms": "d281bfc3b30acb05",
    },
    "icgd_hold_stage2low": {
        "error": "cfc2dbeff697223c",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "662c72fce50d2081",
        "history/stage3": "5865ad3ebfaf53cd",
        "history/stage4": "97deb12f935b0ee5",
        "k_cut": "6b4a17f12a7280a0",
        "object": "2aa7032bc1533ef1",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "97deb12f935b0ee5",
        "probe": "05d182aa7eaa9925",
        "shifts/affine": "bfbad5da9267b989",
        "shifts/hpf": "7718caf8d7756bb6",
        "shifts/line": "9f6c2fe3e335ee60",
        "shifts/lpf": "eab86d2b9321a1a3",
        "shifts/unconstrained": "5f70bf18a0860070",
        "update_rms": "6e76a0ed42354a5d",
    },
    "gd": {
        "error": "160fe6fdd952cab0",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "bddd8734b5b005f4",
        "history/stage3": "e082cb8d774c99a7",
        "history/stage4": "e082cb8d774c99a7",
        "k_cut": "74999fd28ab18ccc",
        "object": "ed90e5b0fc861dd0",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "e082cb8d774c99a7",
        "probe": "e28225ad9390d6d3",
        "shifts/affine": "5f70bf18a0860070",
        "shifts/hpf": "5f70bf18a0860070",
        "shifts/line": "5f70bf18a0860070",
        "shifts/lpf": "5f70bf18a0860070",
        "shifts/unconstrained": "0ef81098755874ce",
        "update_rms": "b64eb54bc850cf3b",
    },
    "none": {
        "error": "a68429128873ce0d",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "ed6d51484808e742",
        "history/stage3": "ed6d51484808e742",
        "history/stage4": "ed6d51484808e742",
        "k_cut": "74999fd28ab18ccc",
        "object": "d3cadc513fe23cbc",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "ed6d51484808e742",
        "probe": "239089f734bc46f9",
        "shifts/affine": "5f70bf18a0860070",
        "shifts/hpf": "5f70bf18a0860070",
        "shifts/line": "5f70bf18a0860070",
        "shifts/lpf": "5f70bf18a0860070",
        "shifts/unconstrained": "5f70bf18a0860070",
        "update_rms": "10eef285deef7a4b",
    },
    "icgd_no_hpf": {
        "error": "4694d2c354faea54",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "d36fa1ca5a6ee55f",
        "history/stage4": "d36fa1ca5a6ee55f",
        "k_cut": "3cfac1008fb6fe73",
        "object": "86597120a383afcd",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "d36fa1ca5a6ee55f",
        "probe": "8cffae4ef283d352",
        "shifts/affine": "dac20c3ff740b41e",
        "shifts/hpf": "5f70bf18a0860070",
        "shifts/line": "c060fcd1cb089557",
        "shifts/lpf": "368875fc7af2c147",
        "shifts/unconstrained": "e2d16f8a6ee88ee5",
        "update_rms": "88d727b31175f6a8",
    },
}


def _dataset(dose: float | None) -> tuple[ReconstructionConfig, Dataset]:
    params = SimulationParams(
        scan_shape=(8, 8), detector_px=32, detector_pixel_mrad=1.8975 * 64 / 32,
        dose_e_per_A2=dose,
    )
    sim = simulate(ErrorCase.MIXTURE, params, np.random.default_rng(3))
    return sim.to_config(), dataset_from_simulation(sim)


def _config(base: ReconstructionConfig, sections: dict[str, Any]) -> ReconstructionConfig:
    data = json.loads(base.model_dump_json())
    data["schedule"] = SCHEDULE
    data["engine"]["workers"] = 1
    data["line"]["pieces_every"] = 2
    data["calibration"]["enabled"] = True
    for key, value in sections.items():
        data[key] = {**data[key], **value} if isinstance(value, dict) else value
    return ReconstructionConfig.model_validate(data)


def _digest(a: Any) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


def _digests(result: ReconstructionResult) -> dict[str, str]:
    k_cut = np.nan if result.k_cut_invA is None else result.k_cut_invA
    out = {
        "error": _digest(np.asarray(result.error, dtype=np.float64)),
        "k_cut": _digest(np.asarray([k_cut], dtype=np.float64)),
        "object": _digest(result.object),
        "object_origin": _digest(np.asarray(result.object_origin_A, dtype=np.float64)),
        "positions/calibrated": _digest(result.positions_calibrated_A),
        "positions/final": _digest(result.positions_final_A),
        "probe": _digest(result.probe),
        "update_rms": _digest(np.asarray(result.position_update_rms_A, dtype=np.float64)),
    }
    out.update({f"history/{k}": _digest(v) for k, v in result.positions_history.items()})
    out.update({f"shifts/{k}": _digest(v) for k, v in result.shifts.items()})
    return dict(sorted(out.items()))


def _run(name: str, datasets: dict[float | None, tuple[ReconstructionConfig, Dataset]],
         folder: Path) -> ReconstructionResult:
    dose, sections, resumed = _RUNS[name]
    base, dataset = datasets[dose]
    config = _config(base, sections)
    if not resumed:
        return reconstruct(dataset, config)
    captured: list[Checkpoint] = []

    def keep(checkpoint: Checkpoint) -> None:
        if checkpoint.next_iteration == RESUME_AT:
            captured.append(checkpoint)

    reconstruct(dataset, config, checkpoint_every=1, on_checkpoint=keep)
    (checkpoint,) = captured
    assert checkpoint.stage_b is not None  # stage 3 took the restart point on entry
    loaded = Checkpoint.load(checkpoint.save(folder / "checkpoint"))
    return reconstruct(dataset, config, resume_from=loaded)


@pytest.fixture(scope="module")
def datasets() -> dict[float | None, tuple[ReconstructionConfig, Dataset]]:
    return {dose: _dataset(dose) for dose in {run[0] for run in _RUNS.values()}}


@pytest.mark.parametrize("name", list(_RUNS))
def test_results_are_bit_identical_to_the_reference(
    name: str, datasets: dict[float | None, tuple[ReconstructionConfig, Dataset]],
    tmp_path: Path,
) -> None:
    got = _digests(_run(name, datasets, tmp_path))
    expected = _EXPECTED[name]
    changed = sorted(k for k in expected.keys() | got.keys() if got.get(k) != expected.get(k))
    assert not changed, f"{name}: {changed} differ from the reference (see the docstring)"


def _print_table(folder: Path) -> None:
    """Print ``_EXPECTED`` as the current code computes it."""
    datasets = {dose: _dataset(dose) for dose in {run[0] for run in _RUNS.values()}}
    lines = ["_EXPECTED = {"]
    for name in _RUNS:
        lines.append(f'    "{name}": {{')
        digests = _digests(_run(name, datasets, folder / name))
        lines.extend(f'        "{k}": "{v}",' for k, v in digests.items())
        lines.append("    },")
    sys.stdout.write("\n".join([*lines, "}"]) + "\n")


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as scratch:
        _print_table(Path(scratch))
