"""``icgd analyze``: the stored precision analysis of a results store, read from its metadata
(folder, zip), the absent analysis of older results, and ``--recompute``. No server here (the
job's URL is covered in test_cli.py)."""

import json
import math
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
import zarr

from icgd.cli import EXIT_FAILED, EXIT_OK, EXIT_USAGE, main

SUMMARY = {
    "status": "measured",
    "reason": None,
    "region_lo_A": [-4.0, -4.0],
    "region_hi_A": [4.0, 4.0],
    "pair": ["Mo", "S2"],
    "n_columns": 42,
    "n_flagged": 3,
    "species_counts": {"Mo": 20, "S2": 22},
    "n_bonds": 51,
    "distance_mean_pm": 182.4412,
    "distance_std_pm": 1.2345,
    "n_angles": 48,
    "angle_mean_deg": 119.987,
    "angle_std_deg": 0.654,
    "displacement_rms_pm": 2.718,
    "lattice_basis_A": [[3.16, 0.0], [1.58, 2.7366]],
}


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _consolidate(path: Path) -> None:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Consolidated metadata", category=UserWarning)
        zarr.consolidate_metadata(str(path))


def _zip_of(folder: Path, target: Path, prefix: str = "results.zarr/") -> Path:
    with zipfile.ZipFile(target, "w") as archive:
        for file in sorted(folder.rglob("*")):
            if file.is_file():
                archive.write(file, prefix + file.relative_to(folder).as_posix())
    return target


@pytest.fixture
def measured_store(tmp_path) -> Path:
    """A results store as the worker writes it: ``precision`` summary and ``analysis/…``."""
    path = tmp_path / "measured.zarr"
    group = zarr.open_group(str(path), mode="w", zarr_format=3)
    group.attrs.update({"completed": True, "precision": SUMMARY})
    arrays = {
        "positions_A": np.zeros((42, 2)),
        "species": np.zeros(42, dtype=np.int8),
        "distances_A": np.full(51, 1.824),
        "angles_deg": np.full(48, 120.0),
        "displacements_A": np.zeros((42, 2)),
        "amplitudes_rad": np.full(42, 0.4),
    }
    analysis = group.require_group("analysis")
    for name, data in arrays.items():
        array = analysis.create_array(name, shape=data.shape, dtype=data.dtype)
        array[...] = data
    analysis["species"].attrs["labels"] = ["Mo", "S2"]
    _consolidate(path)
    return path


@pytest.fixture(scope="module")
def old_store(tmp_path_factory) -> Path:
    """Results written before the analysis existed: an atom-resolved MoS2 phase object and a
    scan over its centre, no ``precision`` attribute, no consolidated metadata."""
    from icgd_core.simulate.lattice import CrystalParams, phase_rad

    pixel, side = 0.2, 14.0
    n = round(side / pixel)
    origin = np.full(2, -side / 2)
    iy, ix = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    points = origin + np.stack([iy, ix], axis=-1) * pixel
    obj = np.exp(1j * (phase_rad(points, CrystalParams()) + 2.0)).astype(np.complex64)
    scan = np.arange(-4.0, 4.01, 1.0)
    sy, sx = np.meshgrid(scan, scan, indexing="ij")
    path = tmp_path_factory.mktemp("old") / "old.zarr"
    group = zarr.open_group(str(path), mode="w", zarr_format=3)
    group.attrs.update({"completed": True, "pixel_size_A": pixel,
                        "object_origin_A": origin.tolist(), "config": {}})
    group.create_array("object", shape=obj.shape, dtype=obj.dtype)[...] = obj
    final = np.stack([sy.ravel(), sx.ravel()], axis=1)
    group.require_group("positions").create_array(
        "final", shape=final.shape, dtype=final.dtype
    )[...] = final
    return path


def test_a_measured_analysis_prints_bonds_angles_columns_and_rms(measured_store, capsys):
    code, out, err = _run(capsys, "analyze", str(measured_store))
    assert code == EXIT_OK, err
    assert out.splitlines()[0] == f"precision analysis of {measured_store}: measured"
    assert "Mo–S2 distance" in out
    assert "182.44 ± 1.23 pm  (51 bonds)" in out
    assert "S2–Mo–S2 angle" in out
    assert "119.99 ± 0.65 deg  (48 angles)" in out
    assert "columns              42 fitted, 3 flagged" in out
    assert "Mo: 20, S2: 22" in out
    assert "displacement RMS     2.72 pm" in out
    assert "analysis/positions_A 42×2" in out
    assert "reason" not in out


def test_json_gives_the_statistics_by_pair_and_the_arrays(measured_store, capsys):
    code, out, _ = _run(capsys, "analyze", str(measured_store), "--json")
    assert code == EXIT_OK
    document = json.loads(out)
    assert document["status"] == "measured"
    assert document["source"] == str(measured_store)
    assert document["n_columns"] == 42
    assert document["displacement_rms_pm"] == pytest.approx(2.718)
    (pair,) = document["pairs"]
    assert pair["pair"] == ["Mo", "S2"]
    assert pair["distance_mean_pm"] == pytest.approx(182.4412)
    assert pair["angle_std_deg"] == pytest.approx(0.654)
    assert document["arrays"]["analysis/species"] == [42]
    assert set(document["arrays"]) == {
        f"analysis/{n}" for n in ("positions_A", "species", "distances_A", "angles_deg",
                                  "displacements_A", "amplitudes_rad")
    }


def test_a_results_zip_reads_like_the_folder(measured_store, tmp_path, capsys):
    archive = _zip_of(measured_store, tmp_path / "results.zip")
    code, out, _ = _run(capsys, "analyze", str(archive), "--json")
    assert code == EXIT_OK
    document = json.loads(out)
    assert document["pairs"][0]["n_bonds"] == 51
    assert document["arrays"]["analysis/positions_A"] == [42, 2]


def test_a_declined_analysis_prints_the_reason(tmp_path, capsys):
    path = tmp_path / "declined.zarr"
    group = zarr.open_group(str(path), mode="w", zarr_format=3)
    reason = "the scanned region (3.6 × 3.6 Å) is smaller than 6.0 Å on a side"
    group.attrs["precision"] = {"status": "declined", "reason": reason,
                                "region_lo_A": [0.0, 0.0], "region_hi_A": [3.6, 3.6]}
    code, out, _ = _run(capsys, "analyze", str(path))
    assert code == EXIT_OK  # the analysis is there: it declined
    assert ": declined" in out.splitlines()[0]
    assert f"reason               {reason}" in out
    assert "distance" not in out
    code, out, _ = _run(capsys, "analyze", str(path), "--json")
    assert json.loads(out)["reason"] == reason


def test_results_without_an_analysis_exit_1_and_say_so(old_store, capsys):
    code, out, err = _run(capsys, "analyze", str(old_store))
    assert code == EXIT_FAILED
    assert out == ""
    assert "holds no precision analysis" in err
    assert "--recompute" in err
    code, out, _ = _run(capsys, "analyze", str(old_store), "--json")
    assert code == EXIT_FAILED
    assert json.loads(out)["status"] == "absent"


def test_recompute_runs_the_analysis_on_the_stored_object(old_store, capsys):
    code, out, err = _run(capsys, "analyze", str(old_store), "--recompute", "--json")
    assert code == EXIT_OK, err
    document = json.loads(out)
    assert document["status"] == "measured", document
    assert document["recomputed"] is True
    (pair,) = document["pairs"]
    bond_pm = 100 * 3.16 / math.sqrt(3.0)
    assert pair["distance_mean_pm"] == pytest.approx(bond_pm, rel=0.01)
    assert pair["angle_mean_deg"] == pytest.approx(120.0, abs=1.0)
    assert document["n_columns"] >= 6
    assert not (old_store / "analysis").exists()  # nothing written back


def test_not_a_results_store_exits_2(tmp_path, capsys):
    code, _, err = _run(capsys, "analyze", str(tmp_path / "missing.zarr"))
    assert code == EXIT_USAGE
    assert "not found" in err
    (tmp_path / "empty").mkdir()
    code, _, err = _run(capsys, "analyze", str(tmp_path / "empty"))
    assert code == EXIT_USAGE
    assert "no zarr.json" in err
    other = tmp_path / "other.zip"
    with zipfile.ZipFile(other, "w") as archive:
        archive.writestr("readme.txt", "hello")
    code, _, err = _run(capsys, "analyze", str(other))
    assert code == EXIT_USAGE
    assert "no results store" in err


def test_reading_a_stored_analysis_loads_neither_zarr_nor_numpy(measured_store):
    code = (
        "import sys; from icgd.cli import main; code = main(['analyze', sys.argv[1]]);"
        "heavy = {'numpy', 'zarr', 'icgd_core', 'fastapi'};"
        "print(code, sorted(heavy & {m.split('.')[0] for m in sys.modules}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(measured_store)], capture_output=True, text=True,
        check=True,
    )
    assert out.stdout.strip().splitlines()[-1] == "0 []", out.stdout + out.stderr
