"""A job's results are bit-identical to the recorded reference on a fixed seed.

Eight tiny runs of :func:`icgd_core.workflow.reconstruct` (MIXTURE errors, 8×8 scan, 32-px
detector, seed 3; schedule A 2 / B 6 / C 9 / final 2, so every stage runs; calibration on): iCGD
noise-free and at 1e5 e/Å² (the jitter shrinkage at C), each also stopped inside stage 3 and
resumed from a checkpoint saved to disk; iCGD with the probe held after stage 2's first two
iterations, stage-2 low
frequencies and the stage-2 remainder discarded; modes ``gd`` and ``none``; iCGD without HPF
(stage 3 skipped). Every result array is hashed (sha256 of its bytes, first 16 hex digits; the
error and update curves as float64).

The restructured workflow (engine state, run log and stage-B snapshot) reproduced bit for bit
the digests of commit 1533f89, before it; the engine of dd3ccd2, whose faster kernels round
differently, changed them, and so did the fused window loops (Numba) that replaced its NumPy
calls, which sum in another order; the one FFT module (``scipy.fft`` for the Bragg search, where
``numpy.fft`` was) changed only ``k_cut``, by one unit in its last place; the jitter prior fitted
by vectorised Newton steps instead of scalar searches (the same ``s²`` and ``κ`` to 1e-9
relative) changed the two runs at 1e5 e/Å² in their last digits; the held run, which held the
probe from A, refines it for stage 2's first two iterations since ``affine.probe_free_iterations``
came in (its digests were replaced then). A deliberate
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
        "affine": {"probe": "hold", "probe_free_iterations": 2},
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
        "error": "216c71b2c1c75343",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "823d07d75dcd9d91",
        "history/stage3": "95e685327ece8de0",
        "history/stage4": "95e685327ece8de0",
        "k_cut": "355b3a28c91b8739",
        "object": "87ab2e7edfc4455d",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "95e685327ece8de0",
        "probe": "d8aec696fa7c6c5e",
        "shifts/affine": "57dda1fc31589431",
        "shifts/hpf": "2fb14be0ba80d59c",
        "shifts/line": "11a9f838c0db51ed",
        "shifts/lpf": "674fd8b018d6aba4",
        "shifts/unconstrained": "501d76b1708b17fd",
        "update_rms": "8bd3befb8644fc38",
    },
    "icgd_resumed_stage3": {
        "error": "216c71b2c1c75343",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "823d07d75dcd9d91",
        "history/stage3": "95e685327ece8de0",
        "history/stage4": "95e685327ece8de0",
        "k_cut": "355b3a28c91b8739",
        "object": "87ab2e7edfc4455d",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "95e685327ece8de0",
        "probe": "d8aec696fa7c6c5e",
        "shifts/affine": "57dda1fc31589431",
        "shifts/hpf": "2fb14be0ba80d59c",
        "shifts/line": "11a9f838c0db51ed",
        "shifts/lpf": "674fd8b018d6aba4",
        "shifts/unconstrained": "501d76b1708b17fd",
        "update_rms": "8bd3befb8644fc38",
    },
    "icgd_dose": {
        "error": "148e32a4239ff08c",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "cd7903228b2fa2e1",
        "history/stage3": "5fb2fbf6603a923d",
        "history/stage4": "b4bc33eaf4c48883",
        "k_cut": "12c0b7f5e8f37777",
        "object": "79966f4af4a89026",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "b4bc33eaf4c48883",
        "probe": "0110448e573bc1e4",
        "shifts/affine": "cc38d20304696a8e",
        "shifts/hpf": "13d1b3c8850226ad",
        "shifts/line": "045b6efde45ffb1c",
        "shifts/lpf": "f3f91777dee8f262",
        "shifts/unconstrained": "e0917a58270fe665",
        "update_rms": "3e6f0b32d786b927",
    },
    "icgd_dose_resumed_stage3": {
        "error": "148e32a4239ff08c",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "cd7903228b2fa2e1",
        "history/stage3": "5fb2fbf6603a923d",
        "history/stage4": "b4bc33eaf4c48883",
        "k_cut": "12c0b7f5e8f37777",
        "object": "79966f4af4a89026",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "b4bc33eaf4c48883",
        "probe": "0110448e573bc1e4",
        "shifts/affine": "cc38d20304696a8e",
        "shifts/hpf": "13d1b3c8850226ad",
        "shifts/line": "045b6efde45ffb1c",
        "shifts/lpf": "f3f91777dee8f262",
        "shifts/unconstrained": "e0917a58270fe665",
        "update_rms": "3e6f0b32d786b927",
    },
    "icgd_hold_stage2low": {
        "error": "e9eb79312fec34e5",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "257624737be39257",
        "history/stage3": "4f17d2415c9ce445",
        "history/stage4": "858404227b9dbaf6",
        "k_cut": "355b3a28c91b8739",
        "object": "82a4f6c24ab5241f",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "858404227b9dbaf6",
        "probe": "9025908228861951",
        "shifts/affine": "b32250da612b492a",
        "shifts/hpf": "fb22451e3528d66d",
        "shifts/line": "fd144754c30b8003",
        "shifts/lpf": "6417258001c1c64e",
        "shifts/unconstrained": "5f70bf18a0860070",
        "update_rms": "c1bcf91b6e1bf745",
    },
    "gd": {
        "error": "04b97cb6411f9dab",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "68c90aed1d0f561b",
        "history/stage3": "8f627069f21b3e88",
        "history/stage4": "8f627069f21b3e88",
        "k_cut": "74999fd28ab18ccc",
        "object": "b023c0e3b67231e4",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "8f627069f21b3e88",
        "probe": "f8c16cc4a87e61f0",
        "shifts/affine": "5f70bf18a0860070",
        "shifts/hpf": "5f70bf18a0860070",
        "shifts/line": "5f70bf18a0860070",
        "shifts/lpf": "5f70bf18a0860070",
        "shifts/unconstrained": "0eb009eb3252fb97",
        "update_rms": "77b4d72efd139233",
    },
    "none": {
        "error": "6d45cd63cf9ec6c5",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "ed6d51484808e742",
        "history/stage3": "ed6d51484808e742",
        "history/stage4": "ed6d51484808e742",
        "k_cut": "74999fd28ab18ccc",
        "object": "c752f345b5f7ef39",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "ed6d51484808e742",
        "probe": "168db3512b2e0e2d",
        "shifts/affine": "5f70bf18a0860070",
        "shifts/hpf": "5f70bf18a0860070",
        "shifts/line": "5f70bf18a0860070",
        "shifts/lpf": "5f70bf18a0860070",
        "shifts/unconstrained": "5f70bf18a0860070",
        "update_rms": "10eef285deef7a4b",
    },
    "icgd_no_hpf": {
        "error": "08bae7eef83846cb",
        "history/stage1": "ed6d51484808e742",
        "history/stage2": "823d07d75dcd9d91",
        "history/stage4": "823d07d75dcd9d91",
        "k_cut": "355b3a28c91b8739",
        "object": "22d4431cdceec043",
        "object_origin": "cff8f3a2d6d0b04a",
        "positions/calibrated": "ed6d51484808e742",
        "positions/final": "823d07d75dcd9d91",
        "probe": "c9f7554de7868e26",
        "shifts/affine": "57dda1fc31589431",
        "shifts/hpf": "5f70bf18a0860070",
        "shifts/line": "11a9f838c0db51ed",
        "shifts/lpf": "52c332a7eb2a3ed0",
        "shifts/unconstrained": "501d76b1708b17fd",
        "update_rms": "1ef556a5b389525e",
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
