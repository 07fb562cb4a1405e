"""EMPAD: an acquisition ``.xml`` and the ``.raw`` it names (little-endian float32 frames of
130 × 128, the last 2 rows metadata). Both files are written byte for byte here."""

import os

import numpy as np
import pytest

from icgd_core.config import DataConfig, ExperimentConfig
from icgd_core.io import (
    DatasetError,
    FileRole,
    assign_roles,
    check_fileset,
    detect_format,
    load_dataset,
    probe_file,
    read_metadata,
)
from icgd_core.io.fileset import read_files

EXPERIMENT = ExperimentConfig(
    energy_eV=300e3, semiangle_mrad=20.0, detector_pixel_mrad=1.0, scan_step_A=0.5
)


def xml_bytes(raw_name: str, *, scan=(3, 4), old=False, series=None, extra: str = "") -> bytes:
    """An EMPAD .xml as the software writes it (newer: ``scan_parameters``; ``old``:
    ``pix_x``/``pix_y`` and ``get_full_scan_field_of_view``)."""
    ny, nx = scan
    if series is not None:
        scan_xml = f"<scan_parameters><series_count>{series}</series_count></scan_parameters>"
    elif old:
        scan_xml = f"<pix_x>{nx}</pix_x><pix_y>{ny}</pix_y>"
    else:
        scan_xml = (
            '<scan_parameters mode="search"><scan_resolution_y>8</scan_resolution_y>'
            "<scan_resolution_x>8</scan_resolution_x></scan_parameters>"
            '<scan_parameters mode="acquire"><scan_size>0.6</scan_size>'
            f"<scan_resolution_y>{ny}</scan_resolution_y>"
            f"<scan_resolution_x>{nx}</scan_resolution_x></scan_parameters>"
        )
    fov = (
        "<get_full_scan_field_of_view>"
        f"({nx * 1e-10!r}, {ny * 1e-10!r})</get_full_scan_field_of_view>"
        if old
        else "<full_scan_field_of_view><scale_factor>0.72</scale_factor>"
        f"<x>{nx * 0.5e-10!r}</x><y>{ny * 0.5e-10!r}</y></full_scan_field_of_view>"
    )
    return (
        '<root name="acq"><timestamp isoformat="2026-03-25T16:47:52"/>'
        "<software_version>1.2.2  (2021-08-20)</software_version>"
        f'<raw_file filename="{raw_name}"/><exposure_time>1</exposure_time>{scan_xml}'
        "<iom_measurements><scan_rotation>0.0</scan_rotation>"
        f"{fov}<nominal_camera_length>0.369</nominal_camera_length>"
        f"<high_voltage>300000.0</high_voltage></iom_measurements>{extra}</root>"
    ).encode()


def raw_bytes(frames: np.ndarray) -> bytes:
    """Frames (n, 128, 128) with 2 metadata rows appended to each, little-endian float32."""
    n = len(frames)
    full = np.empty((n, 130, 128), dtype="<f4")
    full[:, :128] = frames
    full[:, 128:] = np.arange(n, dtype="<f4")[:, None, None] + 1e6  # the metadata rows
    return full.tobytes()


def write_pair(folder, frames, *, name="acq", raw_name="scan_x4_y3.raw", **kw):
    folder.mkdir(parents=True, exist_ok=True)
    xml = folder / f"{name}.xml"
    xml.write_bytes(xml_bytes(raw_name, **kw))
    (folder / raw_name).write_bytes(raw_bytes(frames))
    return xml


def _frames(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.uniform(0.5, 2.0, size=(n, 128, 128)).astype(np.float32)


def test_pair_loads_with_the_scan_shape_of_the_xml(tmp_path):
    frames = _frames(12)
    xml = write_pair(tmp_path, frames)
    assert detect_format(xml) == "empad"
    info = probe_file(xml, DataConfig())
    assert info.format == "empad"
    assert info.shape == (12, 128, 128)
    assert info.scan_shape == (3, 4)
    assert info.detector_shape == (128, 128)
    ds = load_dataset(xml, DataConfig(), EXPERIMENT)
    np.testing.assert_array_equal(ds.patterns, np.fft.ifftshift(frames, axes=(-2, -1)))
    assert ds.scan_shape == (3, 4)


def test_metadata_of_the_xml(tmp_path):
    xml = write_pair(tmp_path, _frames(12))
    report = read_metadata(xml)
    meta = report["metadata"]
    assert meta["energy_eV"] == pytest.approx(300e3)
    assert meta["camera_length_mm"] == pytest.approx(369.0)
    assert meta["scan_step_A"] == pytest.approx(0.5)
    assert report["scan_shape"] == [3, 4]
    assert report["scan_shape_source"] == "EMPAD .xml"
    assert report["header"]["empad"]["raw_file"] == "scan_x4_y3.raw"
    assert report["suggested_config"]["data"]["format"] == "auto"
    assert report["suggested_config"]["experiment"]["energy_eV"] == pytest.approx(300e3)
    DataConfig.model_validate(report["suggested_config"]["data"])


def test_older_xml_with_pix_x_and_pix_y(tmp_path):
    xml = write_pair(tmp_path, _frames(12), old=True)
    report = read_metadata(xml)
    assert report["scan_shape"] == [3, 4]
    assert report["metadata"]["scan_step_A"] == pytest.approx(1.0)  # 4 Å over 4 columns


def test_a_series_is_a_frame_stack(tmp_path):
    xml = write_pair(tmp_path, _frames(5), series=5)
    info = probe_file(xml, DataConfig())
    assert info.scan_shape is None
    assert info.n_frames == 5


def test_a_truncated_raw_names_the_offset(tmp_path):
    xml = write_pair(tmp_path, _frames(12))
    raw = tmp_path / "scan_x4_y3.raw"
    raw.write_bytes(raw.read_bytes()[:-100])
    with pytest.raises(DatasetError, match="byte offset 732160"):
        probe_file(xml, DataConfig())


def test_a_raw_of_another_scan_is_refused(tmp_path):
    xml = write_pair(tmp_path, _frames(10))
    with pytest.raises(DatasetError, match="declares 12 frames"):
        probe_file(xml, DataConfig())


@pytest.mark.parametrize("name", ["../secret.raw", "/etc/passwd", "sub/x.raw", ".."])
def test_a_raw_name_with_a_path_is_refused(tmp_path, name):
    xml = tmp_path / "acq.xml"
    xml.write_bytes(xml_bytes(name))
    with pytest.raises(DatasetError, match="not a plain file name"):
        probe_file(xml, DataConfig())


def test_a_symlinked_raw_is_refused(tmp_path):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "victim.raw").write_bytes(raw_bytes(_frames(12)))
    folder = tmp_path / "upload"
    folder.mkdir()
    (folder / "acq.xml").write_bytes(xml_bytes("scan.raw"))
    os.symlink(outside / "victim.raw", folder / "scan.raw")
    with pytest.raises(DatasetError, match="symbolic link"):
        probe_file(folder / "acq.xml", DataConfig())


def test_entities_are_refused(tmp_path):
    xml = tmp_path / "acq.xml"
    xml.write_bytes(b'<?xml version="1.0"?><!DOCTYPE root [<!ENTITY a "aaaa">]><root>&a;</root>')
    with pytest.raises(DatasetError, match="DOCTYPE"):
        probe_file(xml, DataConfig())


def test_a_raw_alone_points_at_its_xml(tmp_path):
    write_pair(tmp_path, _frames(12))
    with pytest.raises(DatasetError, match=r"open the acquisition \.xml"):
        probe_file(tmp_path / "scan_x4_y3.raw", DataConfig())


def test_roles_and_fileset_of_a_pair(tmp_path):
    xml = write_pair(tmp_path, _frames(12))
    names = [xml.name, "scan_x4_y3.raw"]
    roles = assign_roles(names)
    assert roles == [FileRole.DATA, FileRole.COMPANION]
    assert assign_roles(list(reversed(names))) == [FileRole.COMPANION, FileRole.DATA]
    files = [
        {"name": n, "path": str(tmp_path / n), "role": str(r)}
        for n, r in zip(names, roles, strict=True)
    ]
    check_fileset(files, DataConfig())
    assert [e["name"] for e in read_files(files)] == names
    with pytest.raises(DatasetError, match="not one of this dataset's files"):
        check_fileset(files[:1], DataConfig())
