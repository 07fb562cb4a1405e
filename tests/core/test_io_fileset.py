"""Datasets of several files (issue #14 item 2): the role of each file from the names and the
uploader's roles, and the checks on the bytes that keep every reader inside the dataset's
own files. The Merlin files are written byte for byte by ``test_io_formats_merlin``'s writers."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from icgd_core.config import DataConfig, ExperimentConfig
from icgd_core.io import (
    DatasetError,
    FileRole,
    FileSetError,
    assign_roles,
    check_fileset,
    data_file,
    load_dataset,
)

_spec = importlib.util.spec_from_file_location(
    "_merlin_writers", Path(__file__).with_name("test_io_formats_merlin.py")
)
_merlin = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_merlin)
write_mib, write_hdr = _merlin.write_mib, _merlin.write_hdr

D, H, C = FileRole.DATA, FileRole.HEADER, FileRole.COMPANION
EXPERIMENT = ExperimentConfig(
    energy_eV=200e3, semiangle_mrad=20.0, detector_pixel_mrad=1.0, scan_step_A=0.5
)


@pytest.mark.parametrize(
    ("names", "roles"),
    [
        (["scan.mib", "scan.hdr"], [D, H]),
        (["scan.hdr", "scan.mib"], [H, D]),
        (["scan.MIB", "scan.HDR"], [D, H]),
        (["scan.hdr", "scan.MIB"], [H, D]),
        (["scan.h5"], [D]),
        (["frames.bin"], [D]),  # a lone file is the data file; its content says the format
        (["frames.bin", "frames.hdr"], [D, H]),  # the content decides whether it is a .mib
    ],
)
def test_roles_are_inferred_from_the_names(names, roles):
    assert assign_roles(names) == roles


def _refused(names, roles=None, **kw) -> FileSetError:
    with pytest.raises(FileSetError) as exc:
        assign_roles(names, roles, **kw)
    return exc.value


def test_an_unrelated_file_is_refused_naming_it():
    err = _refused(["scan.mib", "scan.hdr", "notes.txt"])
    assert err.index == 2
    assert "'notes.txt' plays no role" in str(err)
    assert "companion" in str(err)


def test_an_hdr_of_another_stem_plays_no_role():
    err = _refused(["scan.mib", "other.hdr"])
    assert err.index == 1
    assert "'other.mib'" in str(err)


def test_an_hdr_beside_an_hdf5_file_plays_no_role():
    err = _refused(["scan.h5", "scan.hdr"])
    assert err.index == 1
    assert "not a Merlin .mib" in str(err)
    # data.format says the data file is HDF5 whatever its name
    assert _refused(["scan.mib", "scan.hdr"], data_format="hdf5").index == 1


def test_two_data_files_are_refused_unless_roles_say_which():
    err = _refused(["a.h5", "b.mib"])
    assert err.index == 1
    assert "'a.h5' and 'b.mib'" in str(err)
    assert assign_roles(["a.h5", "b.mib"], [C, D]) == [C, D]
    assert assign_roles(["a.mib", "a.hdr", "b.mib"], [None, None, C]) == [D, H, C]
    # one said data, the other unsaid: it still plays no role
    assert _refused(["a.h5", "b.h5"], [D, None]).index == 1
    err = _refused(["a.h5", "b.h5"], [D, D])
    assert err.index == 1
    assert "exactly one data file" in str(err)


def test_a_header_must_be_the_one_the_reader_pairs():
    assert assign_roles(["x.mib", "x.hdr"], [D, H]) == [D, H]
    err = _refused(["x.mib", "y.hdr"], [D, H])
    assert err.index == 1
    assert "'x.hdr'" in str(err)
    err = _refused(["x.mib", "x.hdr"], [D, C])  # the reader would read it all the same
    assert err.index == 1
    assert "role 'header'" in str(err)
    err = _refused(["x.mib", "x.Hdr"])  # the reader looks for x.hdr or x.HDR only
    assert err.index == 1


def test_an_hdr_cannot_be_the_data_file():
    err = _refused(["lonely.hdr"])
    assert err.index == 0
    assert "'lonely.mib'" in str(err)
    err = _refused(["s.hdr", "s.mib"], [D, C])
    assert err.index == 0
    assert "not a data file" in str(err)
    err = _refused(["notes.txt", "s.hdr"])
    assert "'s.mib'" in str(err)


def test_names_that_differ_only_in_case_are_refused():
    err = _refused(["s.mib", "s.hdr", "s.HDR"])
    assert err.index == 2
    assert err.field == "name"


def test_no_data_file_by_name_needs_a_role():
    err = _refused(["a.bin", "b.bin"])
    assert "role 'data'" in str(err)
    assert assign_roles(["a.bin", "b.bin"], [C, D]) == [C, D]


def test_data_file_by_role_wherever_it_is():
    files = [{"name": "s.hdr", "role": "header"}, {"name": "s.mib", "role": "data"}]
    assert data_file(files)["name"] == "s.mib"
    assert data_file([{"name": "old.h5"}, {"name": "x"}])["name"] == "old.h5"  # before roles
    with pytest.raises(DatasetError):
        data_file([{"name": "n.txt", "role": "companion"}])


def _pair(folder: Path, n=12, per_trigger=4):
    folder.mkdir(parents=True, exist_ok=True)
    frames = np.random.default_rng(1).integers(1, 4000, size=(n, 16, 16)).astype(np.uint16)
    mib = write_mib(folder / "scan.mib", frames)
    hdr = write_hdr(folder / "scan.hdr", frames=n, per_trigger=per_trigger)
    return mib, hdr, frames


def _entries(*pairs):
    return [{"name": Path(p).name, "path": str(p), "role": r} for p, r in pairs]


def test_a_declared_pair_passes_and_loads_with_the_hdr_scan_shape(tmp_path):
    mib, hdr, frames = _pair(tmp_path / "ds")
    note = tmp_path / "ds" / "note.txt"
    note.write_text("kept, never read")
    files = _entries((hdr, "header"), (note, "companion"), (mib, "data"))
    check_fileset(files, DataConfig())
    ds = load_dataset(data_file(files)["path"], DataConfig(), EXPERIMENT)
    assert ds.scan_shape == (3, 4)
    np.testing.assert_array_equal(np.fft.fftshift(ds.patterns, axes=(1, 2)), frames)


def test_a_header_that_is_not_a_merlin_header_is_refused(tmp_path):
    mib, hdr, _ = _pair(tmp_path / "ds")
    hdr.write_bytes(b"garbage that is not a header")
    with pytest.raises(DatasetError, match=r"'scan.hdr' does not start with 'HDR'"):
        check_fileset(_entries((mib, "data"), (hdr, "header")), DataConfig())


def test_an_undeclared_hdr_beside_the_data_file_is_never_read(tmp_path):
    mib, _hdr, _ = _pair(tmp_path / "ds")
    with pytest.raises(DatasetError, match=r"would read 'scan.hdr'.*not a header of this dataset"):
        check_fileset(_entries((mib, "data")), DataConfig())


def test_a_header_whose_data_file_is_not_a_mib_is_refused(tmp_path):
    folder = tmp_path / "ds"
    folder.mkdir()
    data = folder / "scan.npy"
    np.save(data, np.ones((4, 16, 16), dtype=np.float32))
    hdr = write_hdr(folder / "scan.hdr", frames=4, per_trigger=2)
    with pytest.raises(DatasetError, match=r"'scan.hdr' is declared the header.*not a Merlin"):
        check_fileset(_entries((data, "data"), (hdr, "header")), DataConfig())


def test_a_record_without_roles_is_left_as_before(tmp_path):
    mib, _, _ = _pair(tmp_path / "ds")
    check_fileset([{"name": "scan.mib", "path": str(mib)}], DataConfig())
