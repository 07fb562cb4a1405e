"""DECTRIS Arina/Quadro NeXus series: a ``<series>_master.h5`` whose ``/entry/data/data_00000N``
are external links to ``<series>_data_00000N.h5`` (``/entry/data/data``, bitshuffle-LZ4).

The files are written here in the layout the DECTRIS software writes (NeXus groups with their
``NX_class``, instrument settings as scalar datasets with ``units``, frames in chunks of one
frame compressed with bitshuffle-LZ4 through hdf5plugin when it is installed, gzip otherwise).
"""

import os

import h5py
import numpy as np
import pytest

from icgd_core.config import DataConfig, ExperimentConfig
from icgd_core.io import (
    DatasetError,
    FileRole,
    assign_roles,
    check_fileset,
    load_dataset,
    probe_file,
    read_metadata,
)
from icgd_core.io.dectris import energy_from_wavelength_eV, master_links
from icgd_core.physics import wavelength_A

try:
    import hdf5plugin
except ImportError:  # pragma: no cover - hdf5plugin is a core dependency
    hdf5plugin = None

EXPERIMENT = ExperimentConfig(
    energy_eV=200e3, semiangle_mrad=20.0, detector_pixel_mrad=1.0, scan_step_A=0.5
)
K = 32  # detector pixels per side
SERIES = "scan"


def _compression() -> dict:
    if hdf5plugin is not None:
        return dict(hdf5plugin.Bitshuffle(cname="lz4"))
    return {"compression": "gzip"}


def _nx(group, nx_class: str):
    group.attrs["NX_class"] = np.bytes_(nx_class)
    return group


def _value(group, name: str, value, units: str | None = None):
    dset = group.create_dataset(name, data=value)
    if units is not None:
        dset.attrs["units"] = np.bytes_(units)
    return dset


def write_data_file(path, frames: np.ndarray, first: int) -> None:
    """One ``<series>_data_00000N.h5``: ``/entry/data/data`` with the frame numbers."""
    with h5py.File(path, "w") as f:
        entry = _nx(f.create_group("entry"), "NXentry")
        data = _nx(entry.create_group("data"), "NXdata")
        dset = data.create_dataset(
            "data", data=frames, chunks=(1, *frames.shape[1:]), **_compression()
        )
        dset.attrs["image_nr_low"] = np.uint64(first)
        dset.attrs["image_nr_high"] = np.uint64(first + len(frames) - 1)


def write_series(
    folder,
    frames: np.ndarray,
    *,
    per_file: int,
    energy_eV: float = 200e3,
    links: dict | None = None,
    ntrigger: int | None = None,
):
    """The master and its data files in ``folder``; ``links`` overrides link targets
    (``{"data_000002": ("../other.h5", "/entry/data/data")}``). Returns the master's path."""
    folder.mkdir(parents=True, exist_ok=True)
    master = folder / f"{SERIES}_master.h5"
    n = len(frames)
    chunks = [frames[i : i + per_file] for i in range(0, n, per_file)]
    with h5py.File(master, "w") as f:
        entry = _nx(f.create_group("entry"), "NXentry")
        data = _nx(entry.create_group("data"), "NXdata")
        for k, block in enumerate(chunks, start=1):
            name = f"{SERIES}_data_{k:06d}.h5"
            write_data_file(folder / name, block, 1 + (k - 1) * per_file)
            target = (links or {}).get(f"data_{k:06d}", (name, "/entry/data/data"))
            data[f"data_{k:06d}"] = h5py.ExternalLink(*target)
        instrument = _nx(entry.create_group("instrument"), "NXinstrument")
        beam = _nx(instrument.create_group("beam"), "NXbeam")
        _value(beam, "incident_wavelength", np.float32(wavelength_A(energy_eV)), "angstrom")
        det = _nx(instrument.create_group("detector"), "NXdetector")
        _value(det, "description", np.bytes_("Dectris ARINA Si"))
        _value(det, "x_pixel_size", np.float32(100e-6), "m")
        _value(det, "y_pixel_size", np.float32(100e-6), "m")
        _value(det, "detector_distance", np.float32(0.1), "m")
        _value(det, "count_time", np.float64(9.0e-5), "s")
        _value(det, "frame_time", np.float64(1.0e-4), "s")
        _value(det, "beam_center_x", np.float32(K / 2), "pixel")
        _value(det, "beam_center_y", np.float32(K / 2), "pixel")
        _value(det, "bit_depth_image", np.uint32(16))
        _value(det, "sensor_material", np.bytes_("Si"))
        specific = det.create_group("detectorSpecific")
        _value(specific, "x_pixels_in_detector", np.uint32(K))
        _value(specific, "y_pixels_in_detector", np.uint32(K))
        _value(specific, "nimages", np.uint64(n if ntrigger is None else n // ntrigger))
        _value(specific, "ntrigger", np.uint64(1 if ntrigger is None else ntrigger))
        _value(specific, "software_version", np.bytes_("1.6.0"))
    return master


def _frames(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    frames = rng.poisson(3.0, size=(n, K, K)).astype(np.uint16)
    frames[:, K // 2, K // 2] += 100  # every frame holds signal
    return frames


def _entries(folder, names, roles=None):
    roles = roles or assign_roles(names)
    return [
        {"name": name, "path": str(folder / name), "role": str(role)}
        for name, role in zip(names, roles, strict=True)
    ]


def test_master_and_two_data_files_load_in_order(tmp_path):
    frames = _frames(36)
    master = write_series(tmp_path, frames, per_file=20)  # data files of 20 and 16 frames
    assert [link.file_name for link in master_links(master)] == [
        f"{SERIES}_data_000001.h5",
        f"{SERIES}_data_000002.h5",
    ]
    data = DataConfig(scan_shape=(6, 6))
    info = probe_file(master, data)
    assert info.format == "hdf5"
    assert info.dataset_path == "/entry/data"
    assert info.shape == (36, K, K)
    assert info.n_frames == 36
    assert info.scan_shape == (6, 6)
    assert info.dtype == "uint16"
    ds = load_dataset(master, data, EXPERIMENT)
    expected = np.fft.ifftshift(frames.astype(np.float32), axes=(-2, -1))
    np.testing.assert_array_equal(ds.patterns, expected)
    assert ds.scan_shape == (6, 6)


def test_frames_across_a_file_boundary_and_an_explicit_dataset_path(tmp_path):
    frames = _frames(12, seed=1)
    master = write_series(tmp_path, frames, per_file=5)  # 5 + 5 + 2
    data = DataConfig(dataset_path="/entry/data", scan_shape=(3, 4))
    ds = load_dataset(master, data, EXPERIMENT)
    np.testing.assert_array_equal(
        ds.patterns, np.fft.ifftshift(frames.astype(np.float32), axes=(-2, -1))
    )


@pytest.mark.skipif(hdf5plugin is None, reason="hdf5plugin not installed")
def test_data_files_are_bitshuffle_lz4(tmp_path):
    master = write_series(tmp_path, _frames(4), per_file=2)
    with h5py.File(tmp_path / f"{SERIES}_data_000001.h5", "r") as f:
        plist = f["/entry/data/data"].id.get_create_plist()
        assert plist.get_filter(0)[0] == 32008  # bitshuffle (with LZ4)
    assert probe_file(master, DataConfig(scan_shape=(2, 2))).n_frames == 4


def test_metadata_from_the_master(tmp_path):
    master = write_series(tmp_path, _frames(16), per_file=10, energy_eV=300e3)
    report = read_metadata(master)
    meta = report["metadata"]
    assert report["format"] == "hdf5"
    assert report["dataset_path"] == "/entry/data"
    assert report["shape"] == [16, K, K]
    assert meta["energy_eV"] == pytest.approx(300e3, rel=1e-5)
    assert meta["wavelength_A"] == pytest.approx(wavelength_A(300e3), rel=1e-6)
    assert meta["camera_length_mm"] == pytest.approx(100.0)
    assert meta["detector_x_pixel_size_um"] == pytest.approx(100.0)
    assert meta["detector_pixel_mrad"] == pytest.approx(1.0)
    assert meta["count_time_s"] == pytest.approx(9e-5)
    assert meta["x_pixels_in_detector"] == K
    assert meta["detector"] == "Dectris ARINA Si"
    header = report["header"]["dectris"]
    assert header["nimages"] == 16
    assert [d["frames"] for d in header["data_files"]] == [10, 6]
    assert report["suggested_config"]["experiment"]["energy_eV"] == pytest.approx(300e3, 1e-5)
    assert report["suggested_config"]["data"]["dataset_path"] == "/entry/data"
    assert report["scan_shape"] is None  # a frame stack: the master holds no scan shape
    assert any("data.scan_shape" in p for p in report["problems"])


def test_scan_shape_from_triggers(tmp_path):
    master = write_series(tmp_path, _frames(12), per_file=12, ntrigger=3)
    report = read_metadata(master)
    assert report["scan_shape"] == [3, 4]
    assert report["scan_shape_source"] == "DECTRIS master (ntrigger × nimages)"
    assert probe_file(master, DataConfig()).scan_shape == (3, 4)


def test_energy_from_wavelength_inverts_the_wavelength():
    for energy in (60e3, 200e3, 300e3):
        assert energy_from_wavelength_eV(wavelength_A(energy)) == pytest.approx(energy, 1e-9)


@pytest.mark.parametrize(
    "target",
    ["../secret.h5", "/etc/passwd", "sub/scan_data_000002.h5", "..", "a\\b.h5"],
)
def test_a_link_that_names_a_path_is_refused(tmp_path, target):
    (tmp_path / "sub").mkdir()
    folder = tmp_path / "upload"
    master = write_series(
        folder, _frames(8), per_file=4, links={"data_000002": (target, "/entry/data/data")}
    )
    for call in (
        lambda: probe_file(master, DataConfig(scan_shape=(2, 4))),
        lambda: read_metadata(master),
    ):
        with pytest.raises(DatasetError, match="external link") as exc:
            call()
        assert "data outside the uploaded file are never read" in str(exc.value)


def test_a_symlinked_data_file_is_refused(tmp_path):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    write_data_file(outside / "victim.h5", _frames(4, seed=3), 5)
    folder = tmp_path / "upload"
    master = write_series(folder, _frames(8), per_file=4)
    target = folder / f"{SERIES}_data_000002.h5"
    target.unlink()
    os.symlink(outside / "victim.h5", target)
    with pytest.raises(DatasetError, match=r"external link.*symbolic link"):
        probe_file(master, DataConfig(scan_shape=(2, 4)))


def test_an_external_link_inside_a_data_file_is_refused(tmp_path):
    folder = tmp_path / "upload"
    master = write_series(folder, _frames(8), per_file=4)
    with h5py.File(folder / f"{SERIES}_data_000002.h5", "r+") as f:
        del f["/entry/data/data"]
        f["/entry/data/data"] = h5py.ExternalLink(str(tmp_path / "secret.h5"), "/x")
    with pytest.raises(DatasetError, match="external link"):
        probe_file(master, DataConfig(scan_shape=(2, 4)))


def test_a_missing_data_file_names_it(tmp_path):
    master = write_series(tmp_path, _frames(8), per_file=4)
    (tmp_path / f"{SERIES}_data_000002.h5").unlink()
    with pytest.raises(DatasetError, match=r"'scan_data_000002\.h5', which is not beside"):
        probe_file(master, DataConfig(scan_shape=(2, 4)))


def test_frame_numbers_that_do_not_follow_are_refused(tmp_path):
    master = write_series(tmp_path, _frames(8), per_file=4)
    with h5py.File(tmp_path / f"{SERIES}_data_000002.h5", "r+") as f:
        f["/entry/data/data"].attrs["image_nr_low"] = np.uint64(9)
        f["/entry/data/data"].attrs["image_nr_high"] = np.uint64(12)
    with pytest.raises(DatasetError, match="expected to start at 5"):
        probe_file(master, DataConfig(scan_shape=(2, 4)))


def test_a_missing_filter_is_named_with_its_id(tmp_path):
    """A data file compressed with a filter this HDF5 does not have (written here by writing
    its chunks directly) is refused at the probe, naming the filter and its id."""
    master = write_series(tmp_path, _frames(4), per_file=2)
    path = tmp_path / f"{SERIES}_data_000002.h5"
    path.unlink()
    with h5py.File(path, "w") as f:
        dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
        dcpl.set_chunk((1, K, K))
        dcpl.set_filter(40999, h5py.h5z.FLAG_OPTIONAL, ())
        group = f.create_group("entry/data")
        space = h5py.h5s.create_simple((2, K, K))
        dset = h5py.Dataset(
            h5py.h5d.create(group.id, b"data", h5py.h5t.NATIVE_UINT16, space, dcpl=dcpl)
        )
        for i in range(2):
            chunk = np.full((K, K), i + 1, np.uint16).tobytes()
            dset.id.write_direct_chunk((i, 0, 0), chunk, filter_mask=0)
    with pytest.raises(DatasetError, match=r"HDF5 filter id 40999.*install hdf5plugin"):
        probe_file(master, DataConfig(scan_shape=(2, 2)))


def test_a_missing_filter_in_a_plain_hdf5_file_is_named(tmp_path):
    path = tmp_path / "cube.h5"
    with h5py.File(path, "w") as f:
        dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
        dcpl.set_chunk((1, 1, K, K))
        dcpl.set_filter(40998, h5py.h5z.FLAG_OPTIONAL, ())
        space = h5py.h5s.create_simple((2, 2, K, K))
        dset = h5py.Dataset(
            h5py.h5d.create(f.id, b"datacube", h5py.h5t.NATIVE_FLOAT, space, dcpl=dcpl)
        )
        for i in range(4):
            chunk = np.ones((K, K), np.float32).tobytes()
            dset.id.write_direct_chunk((i // 2, i % 2, 0, 0), chunk, filter_mask=0)
    with pytest.raises(DatasetError, match=r"'unregistered filter' \(HDF5 filter id 40998\)"):
        probe_file(path, DataConfig())
    from icgd_core.io.hdf5 import missing_filters

    with h5py.File(path, "r") as f:
        assert missing_filters(f["datacube"]) == [(40998, "unregistered filter")]


# ---- the dataset's files ----------------------------------------------------------------------
def test_roles_of_a_series_are_inferred():
    names = [f"{SERIES}_master.h5", f"{SERIES}_data_000001.h5", f"{SERIES}_data_000002.h5"]
    assert assign_roles(names) == [FileRole.DATA, FileRole.COMPANION, FileRole.COMPANION]
    assert assign_roles(list(reversed(names))) == [
        FileRole.COMPANION,
        FileRole.COMPANION,
        FileRole.DATA,
    ]


def test_a_declared_series_passes_and_loads(tmp_path):
    frames = _frames(8)
    master = write_series(tmp_path, frames, per_file=4)
    names = [master.name, f"{SERIES}_data_000001.h5", f"{SERIES}_data_000002.h5"]
    files = _entries(tmp_path, names)
    check_fileset(files, DataConfig())
    from icgd_core.io.fileset import read_files

    assert [e["name"] for e in read_files(files)] == names
    ds = load_dataset(master, DataConfig(scan_shape=(2, 4)), EXPERIMENT)
    assert ds.patterns.shape == (8, K, K)


def test_a_master_linking_an_undeclared_file_is_refused(tmp_path):
    master = write_series(tmp_path, _frames(8), per_file=4)
    files = _entries(
        tmp_path,
        [master.name, f"{SERIES}_data_000001.h5"],
        [FileRole.DATA, FileRole.COMPANION],
    )
    with pytest.raises(DatasetError, match=r"scan_data_000002\.h5.*not one of this dataset"):
        check_fileset(files, DataConfig())


def test_a_master_linking_a_file_outside_the_dataset_is_refused(tmp_path):
    (tmp_path / "other").mkdir()
    write_data_file(tmp_path / "other" / "x.h5", _frames(4), 5)
    folder = tmp_path / "upload"
    master = write_series(
        folder, _frames(8), per_file=4, links={"data_000002": ("../other/x.h5", "/entry/data/data")}
    )
    files = _entries(
        folder,
        [master.name, f"{SERIES}_data_000001.h5"],
        [FileRole.DATA, FileRole.COMPANION],
    )
    with pytest.raises(DatasetError, match="external link"):
        check_fileset(files, DataConfig())
