"""``icgd inspect`` and :func:`icgd_core.io.read_metadata`: metadata without reading frames."""

import json

import h5py
import numpy as np
import pytest
from test_io_formats_merlin import write_hdr, write_mib

import icgd_core.io._source as source_module
from icgd.cli import main
from icgd_core.config import DataConfig, ReconstructionConfig
from icgd_core.io import read_metadata
from icgd_core.simulate.writer import write_simulation_h5


@pytest.fixture(scope="module")
def sim_file(sim_compress_16, tmp_path_factory):
    return write_simulation_h5(sim_compress_16, tmp_path_factory.mktemp("inspect") / "sim.h5")


@pytest.fixture
def no_frame_reads(monkeypatch):
    def refuse(self, start, stop):
        raise AssertionError("read_metadata read frames")

    monkeypatch.setattr(source_module.FrameSource, "_read_stored", refuse)


def _inspect_text(capsys, *args) -> str:
    """What ``icgd inspect ARGS`` prints (it must succeed)."""
    assert main(["inspect", *map(str, args)]) == 0
    return capsys.readouterr().out


def _inspect_json(capsys, *args) -> dict:
    """The one report of ``icgd inspect ARGS --json`` (it must succeed)."""
    [report] = json.loads(_inspect_text(capsys, *args, "--json"))
    return report


def test_read_metadata_of_a_simulation_file(sim_file, sim_compress_16, no_frame_reads):
    report = read_metadata(sim_file)
    p = sim_compress_16.params
    assert report["format"] == "hdf5"
    assert report["dataset_path"] == "/datacube"
    assert report["shape"] == [16, 16, 48, 48]
    assert report["scan_shape"] == [16, 16]
    assert report["detector_shape"] == [48, 48]
    assert report["problems"] == []
    found = report["metadata"]
    assert found["energy_eV"] == p.energy_eV
    assert found["semiangle_mrad"] == p.semiangle_mrad
    assert found["scan_step_A"] == p.scan_step_A
    assert found["defocus_A"] == p.defocus_A
    assert found["detector_pixel_mrad"] == pytest.approx(p.detector_pixel_mrad)
    fragment = report["suggested_config"]
    config = ReconstructionConfig.model_validate(fragment)  # a complete, valid config
    assert config.experiment.energy_eV == p.energy_eV
    assert config.data.dataset_path == "/datacube"


def test_inspect_text_and_json_of_a_simulation_file(sim_file, sim_compress_16, capsys):
    p = sim_compress_16.params
    text = _inspect_text(capsys, sim_file)
    assert "format              hdf5" in text
    assert "16×16×48×48 float32" in text
    assert "energy_eV" in text
    assert "semiangle_mrad" in text
    assert "suggested config:" in text
    report = _inspect_json(capsys, sim_file)
    assert report["metadata"]["scan_step_A"] == pytest.approx(p.scan_step_A)
    experiment = report["suggested_config"]["experiment"]
    assert experiment["detector_pixel_mrad"] == pytest.approx(p.detector_pixel_mrad)


def test_inspect_npy(tmp_path, capsys):
    path = tmp_path / "stack.npy"
    np.save(path, np.ones((20, 32, 32), np.uint16))
    text = _inspect_text(capsys, path)
    assert "format              npy" in text
    assert "scan shape          unknown" in text
    assert "data.scan_shape" in text
    assert "metadata            none found" in text
    report = _inspect_json(capsys, path)
    assert report["n_frames"] == 20
    assert report["scan_shape"] is None
    assert report["suggested_config"] == {"experiment": {}, "data": {"format": "npy"}}


def test_inspect_mib_with_hdr(tmp_path, capsys):
    frames = np.ones((14, 16, 16), np.uint16)
    write_mib(tmp_path / "scan.mib", frames)
    write_hdr(tmp_path / "scan.hdr", frames=12, per_trigger=4)
    for name in ("scan.mib", "scan.hdr"):
        report = _inspect_json(capsys, tmp_path / name)
        assert report["format"] == "mib"
        assert report["scan_shape"] == [3, 4]
        assert report["scan_shape_source"] == "Merlin .hdr"
        assert report["extra_frames"] == 2
        assert report["header"]["hdr"]["Counter Depth (number)"] == "12"
        assert report["metadata"]["counter_depth_bits"] == 12
        assert report["suggested_config"]["data"] == {
            "format": "mib",
            "scan_shape": [3, 4],
            "frame_offset": 2,
        }
        assert "data.frame_offset = 2" in report["problems"][0]
    text = _inspect_text(capsys, tmp_path / "scan.mib")
    assert "3×4 (Merlin .hdr)" in text
    assert "extra frames        2" in text


def test_inspect_velox_frames_last(tmp_path, capsys):
    from test_io_formats_layout import VELOX, _frames, _velox

    path = _velox(tmp_path / "v.emd", _frames())
    report = _inspect_json(capsys, path, "--dataset-path", VELOX)
    assert report["axis_order"] == "frames_last"
    assert report["detector_shape"] == [64, 64]
    assert report["metadata"]["energy_eV"] == 300e3
    assert report["metadata"]["camera_length_mm"] == pytest.approx(115.0)
    assert report["metadata"]["semiangle_mrad"] == pytest.approx(21.5)
    assert report["metadata"]["detector_pixel_invA"] == pytest.approx(0.025)
    assert report["suggested_config"]["data"]["axis_order"] == "frames_last"


def test_inspect_reports_unreadable_files_and_refuses_links_out(tmp_path, capsys):
    secret = tmp_path / "secret.h5"
    with h5py.File(secret, "w") as f:
        f["datacube"] = np.ones((4, 16, 16), np.float32)
        f.attrs["energy_eV"] = 1.0
    path = tmp_path / "link.h5"
    with h5py.File(path, "w") as f:
        f["datacube"] = h5py.ExternalLink(str(secret), "/datacube")
    assert main(["inspect", str(path), str(tmp_path / "missing.npy"), "--json"]) == 2
    out = capsys.readouterr()
    reports = json.loads(out.out)
    assert "external link" in reports[0]["error"]
    assert "no such file" in reports[1]["error"]
    assert "external link" in out.err


def test_read_metadata_attributes_stay_small(tmp_path, no_frame_reads):
    path = tmp_path / "attrs.h5"
    with h5py.File(path, "w") as f:
        f["datacube"] = np.ones((2, 2, 16, 16), np.float32)
        f.attrs["energy_eV"] = np.arange(1000.0)  # an array, not a setting: ignored
        f.attrs["semiangle_mrad"] = np.float32(25.0)
    found = read_metadata(path, DataConfig())["metadata"]
    assert "energy_eV" not in found
    assert found["semiangle_mrad"] == 25.0


def test_inspect_tiff_and_dm(tmp_path, capsys):
    import tifffile
    from test_io_formats_dm import _cube, _gatan

    tifffile.imwrite(tmp_path / "scan.tif", _cube(), imagej=True)
    (tmp_path / "scan.dm4").write_bytes(_gatan(_cube()))
    text = _inspect_text(capsys, tmp_path / "scan.tif")
    assert "format              tiff" in text
    assert "3×4 (TIFF imagej metadata)" in text
    report = _inspect_json(capsys, tmp_path / "scan.dm4")
    assert report["format"] == "dm"
    assert report["metadata"]["energy_eV"] == 300e3
    assert report["metadata"]["detector_pixel_mrad"] == 0.8


def _config_example(capsys, *args):
    assert main(["config", "example", "--from", *map(str, args)]) == 0
    captured = capsys.readouterr()
    return json.loads(captured.out), captured.err


def test_config_example_from_a_file_prefills_and_marks_what_is_missing(tmp_path, capsys):
    from test_io_formats_dm import _cube, _gatan

    (tmp_path / "scan.dm4").write_bytes(_gatan(_cube()))
    config, err = _config_example(capsys, tmp_path / "scan.dm4")
    assert config["experiment"]["energy_eV"] == 300e3
    assert config["experiment"]["detector_pixel_mrad"] == 0.8
    assert config["experiment"]["scan_step_A"] == 0.5
    assert config["_missing"] == ["experiment.semiangle_mrad"]
    assert "experiment.semiangle_mrad" in err
    assert "camera_length_mm=91" in err
    with pytest.raises(ValueError, match="_missing"):
        ReconstructionConfig.model_validate(config)  # refused until edited
    del config["_missing"]
    config["experiment"]["semiangle_mrad"] = 21.0
    assert ReconstructionConfig.model_validate(config).experiment.energy_eV == 300e3


def test_config_example_from_a_complete_file_is_a_valid_config(sim_file, sim_compress_16, capsys):
    config, _ = _config_example(capsys, sim_file)
    assert "_missing" not in config
    parsed = ReconstructionConfig.model_validate(config)
    assert parsed.experiment.energy_eV == sim_compress_16.params.energy_eV
    assert parsed.data.dataset_path == "/datacube"


def test_config_example_from_a_frame_stack_names_the_scan_shape(tmp_path, capsys):
    np.save(tmp_path / "stack.npy", np.ones((12, 16, 16), dtype=np.float32))
    config, err = _config_example(capsys, tmp_path / "stack.npy")
    assert "data.scan_shape" in config["_missing"]
    assert "experiment.energy_eV" in config["_missing"]
    assert "data.scan_shape" in err


def test_config_example_from_an_unreadable_file_exits_2(tmp_path, capsys):
    (tmp_path / "junk.bin").write_bytes(b"junk" * 10)
    assert main(["config", "example", "--from", str(tmp_path / "junk.bin")]) == 2
    assert "cannot tell the format" in capsys.readouterr().err
