"""A corpus of hostile dataset files, each refused with a clear :class:`DatasetError`.

Every file is built in ``tmp_path`` (no binary fixtures; the builders are in ``_corpus``,
shared with the service-level ``test_hostile_uploads``) and read the way a user's upload and
job read it: ``probe_file`` (the upload probe), ``check_values`` (the upload's value scan)
and ``load_dataset`` (the job). Files that aim at data outside themselves point at a planted
secret beside them; the secret's path and bytes must appear nowhere in what comes back.
"""

import os
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from icgd_core.config import DataConfig, DataFormat, ExperimentConfig
from icgd_core.io import DatasetError, check_values, load_dataset, probe_file
from icgd_core.io.hdf5 import _guarded_dapl, _open_file
from icgd_core.io.zarr_store import ConfinedStore

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _corpus import (
    MIB_HEADER_BYTES,
    MIB_HOSTILE_HEADERS,
    MIB_RECORD,
    NPY_GARBAGE_HEADERS,
    NPY_ODD_DTYPES,
    NPY_TRUNCATION_CUTS,
    SCAN,
    K,
    N,
    assert_nothing_of,
    counts,
    dark_pattern_cube,
    empad_cube,
    first_chunk,
    h5,
    h5_contiguous_never_written,
    h5_external_datacube,
    h5_external_link_datacube,
    h5_external_links,
    h5_external_positions,
    h5_gzip_bomb,
    h5_huge_dimensions,
    h5_sparse_datacube,
    h5_sparse_positions,
    h5_virtual_datacube,
    h5_virtual_positions,
    mib_frames,
    mib_junk_frame,
    mib_mixed_layout,
    nan_inf_cube,
    negative_cube,
    npy,
    npy_header,
    plant_secret,
    signed_npy,
    zarr_declaring_more,
    zarr_group,
)

EXPERIMENT = ExperimentConfig(
    energy_eV=80e3, semiangle_mrad=30.0, detector_pixel_mrad=1.8975, scan_step_A=0.3
)


@pytest.fixture
def secret(tmp_path) -> Path:
    """A file outside every dataset: (N, 2) float64 positions, then text; ``victim.h5``
    beside it holds the same positions as ``positions_true``."""
    return plant_secret(tmp_path / "server")


def _refused(path: Path, data: DataConfig, *phrases: str, values: bool = True) -> str:
    """Probe, value scan and load all refuse ``path``; their messages hold ``phrases``."""
    calls = [lambda: probe_file(path, data), lambda: load_dataset(path, data, EXPERIMENT)]
    if values:
        calls.append(lambda: check_values(path, data))
    messages = []
    for call in calls:
        with pytest.raises(DatasetError) as exc:
            call()
        message = str(exc.value)
        for phrase in phrases:
            assert phrase in message, (phrase, message)
        assert "Traceback" not in message
        messages.append(message)
    return messages[0]


# ---- HDF5: nothing outside the file -----------------------------------------------------------
@pytest.mark.parametrize("relative", [False, True])
def test_hdf5_positions_in_external_storage_are_refused(tmp_path, secret, relative):
    """The reproduction of issue #10: positions whose bytes live in the server's database."""
    upload = tmp_path / "datasets" / "key"
    upload.mkdir(parents=True)
    target = "../../server/icgd.db" if relative else str(secret)
    # /positions_attack and /positions_nominal, their bytes in the target
    path = h5_external_positions(upload / "attack.h5", target)
    data = DataConfig(positions_path="/positions_attack")
    message = _refused(path, data, "positions_attack", "external", values=False)
    assert "h5repack" in message
    assert_nothing_of(secret, message)
    # the sibling the loader reads on its own (positions_nominal beside the datacube)
    message = _refused(path, DataConfig(), "positions_nominal", "external storage", values=False)
    assert_nothing_of(secret, message)


def test_hdf5_virtual_positions_are_refused(tmp_path, secret):
    path = h5_virtual_positions(tmp_path / "vds.h5", secret.parent / "victim.h5")
    message = _refused(path, DataConfig(), "positions_true", "virtual dataset", values=False)
    assert_nothing_of(secret, message)
    message = _refused(path, DataConfig(positions_path="positions_true"), "virtual", values=False)
    assert_nothing_of(secret, message)


def test_hdf5_external_links_are_refused_anywhere_on_the_path(tmp_path, secret):
    # /outside (the victim's root), /positions_link and /soft (a soft link through /outside)
    # lead to the victim; /scan/positions is a soft link inside the file (to /datacube)
    path = h5_external_links(tmp_path / "links.h5", secret.parent / "victim.h5")
    for name in ("positions_link", "outside/positions_true", "soft"):
        message = _refused(path, DataConfig(positions_path=name), "external link", values=False)
        assert_nothing_of(secret, message)
    # a soft link inside the file is followed, and its target checked like any dataset
    assert "have shape (4, 4, 16, 16)" in _refused(
        path, DataConfig(positions_path="scan/positions"), values=False
    )
    cube = h5_external_link_datacube(tmp_path / "cube-link.h5", h5(tmp_path / "other.h5"))
    _refused(cube, DataConfig(), "external link")


def test_hdf5_datacube_outside_the_file_is_refused(tmp_path, secret):
    raw = tmp_path / "frames.bin"
    counts().tofile(raw)
    assert raw.stat().st_size == N * K * K * 4
    external = h5_external_datacube(tmp_path / "external.h5", str(raw))
    message = _refused(external, DataConfig(), "external storage", "h5repack")
    assert str(raw) not in message
    virtual = h5_virtual_datacube(tmp_path / "virtual.h5", h5(tmp_path / "source.h5"))
    _refused(virtual, DataConfig(), "virtual dataset")


def test_hdf5_cannot_reach_another_file_even_past_the_checks(tmp_path, secret, monkeypatch):
    """Defence in depth: the loader's file handle and dataset access cannot follow a virtual
    source, an external link or a relative external-storage name to another file."""
    path = h5(tmp_path / "deep.h5")
    layout = h5py.VirtualLayout(shape=(N, 2), dtype="<f8")
    layout[:] = h5py.VirtualSource(str(secret.parent / "victim.h5"), "positions_true", (N, 2))
    with h5py.File(path, "a") as f:
        f.create_virtual_dataset("vds", layout, fillvalue=0)
        f["elink"] = h5py.ExternalLink(str(secret.parent / "victim.h5"), "/positions_true")
        f.create_dataset("efl", (N, 2), "<f8", external=[(secret.name, 0, N * 16)])
    monkeypatch.chdir(secret.parent)  # where HDF5 would look for a relative external file
    f, fh = _open_file(str(path))
    try:
        np.testing.assert_array_equal(f["vds"][()], 0)  # the fill value: the source is not read
        assert f.get("elink") is None  # resolves in this same file, where it does not exist
        dset = h5py.Dataset(h5py.h5d.open(f.id, b"efl", dapl=_guarded_dapl(str(path))))
        with pytest.raises(OSError, match="external raw data file"):
            dset[()]
    finally:
        f.close()
        fh.close()


# ---- declared sizes the file does not hold ----------------------------------------------------
def test_sparse_datacube_declaring_64_gib_is_refused_at_probe(tmp_path):
    # 64 GiB declared, no chunk written: a 1-2 KiB file
    path = h5_sparse_datacube(tmp_path / "sparse.h5")
    assert path.stat().st_size < 16_384
    message = _refused(path, DataConfig(), "65536 of 65536 chunks were never written")
    assert "declares 64.0 GiB but stores 0 bytes" in message
    h5_sparse_positions(path)  # one chunk written, a positions dataset declared the same way
    _refused(path, DataConfig(), "never written")


def test_contiguous_dataset_never_written_is_refused(tmp_path):
    # contiguous, allocated late: never
    path = h5_contiguous_never_written(tmp_path / "empty.h5")
    _refused(path, DataConfig(), "was never written", "stores 0 bytes")


@pytest.mark.parametrize("passes", [1, 2])
def test_gzip_zero_bomb_is_refused_at_probe(tmp_path, passes):
    """1 GiB of zeros in 256 chunks of 4 MiB, deflated once (~1030:1, the most deflate gives)
    or twice through the filter pipeline (~70000:1)."""
    path = h5_gzip_bomb(tmp_path / "bomb.h5", passes)
    assert path.stat().st_size < 2 << 20
    message = _refused(path, DataConfig(), "compression ratio", "declares 1.0 GiB")
    assert "more than 1000:1" in message


# ---- zarr: no symlinks out, no absolute paths -------------------------------------------------
def test_zarr_chunk_symlinked_outside_is_refused(tmp_path, secret):
    store = zarr_group(tmp_path / "store.zarr")
    chunk = first_chunk(store / "datacube")
    chunk.unlink()
    chunk.symlink_to(secret)
    message = _refused(store, DataConfig(), "leads outside the store")
    assert_nothing_of(secret, message)


def test_zarr_positions_chunk_symlinked_outside_is_refused_when_read(tmp_path, secret):
    store = zarr_group(tmp_path / "store.zarr")
    chunk = first_chunk(store / "positions_nominal")
    chunk.unlink()
    chunk.symlink_to(secret)
    message = _refused(store, DataConfig(), "positions_nominal", "outside the store", values=False)
    assert_nothing_of(secret, message)


def test_zarr_symlinked_directories_are_refused(tmp_path, secret):
    store = zarr_group(tmp_path / "store.zarr")
    outside = secret.parent / "chunks"
    (store / "datacube" / "c").rename(outside)  # the real chunks, moved out of the store
    (store / "datacube" / "c").symlink_to(outside, target_is_directory=True)
    assert_nothing_of(secret, _refused(store, DataConfig(), "leads outside the store"))
    # the whole array a link to an array elsewhere
    other = zarr_group(tmp_path / "other.zarr")
    store2 = zarr_group(tmp_path / "store2.zarr")
    shutil.rmtree(store2 / "positions_nominal")
    (store2 / "positions_nominal").symlink_to(other / "positions_nominal")
    _refused(store2, DataConfig(), "outside the store", values=False)


def test_zarr_keys_cannot_name_absolute_or_parent_paths(tmp_path, secret):
    store = zarr_group(tmp_path / "store.zarr")
    for name in ("../../server/icgd.db", "/../server", "datacube/../../x"):
        _refused(store, DataConfig(dataset_path=name), "not a path in a zarr store")
    confined = ConfinedStore(store)
    for key in (str(secret), "../server/icgd.db", "datacube/../../server/icgd.db"):
        with pytest.raises(DatasetError, match="outside the store"):
            confined.get_sync(key)


def test_zarr_declaring_more_than_it_stores_is_refused(tmp_path):
    store = tmp_path / "bomb.zarr"
    arr = zarr_declaring_more(store)  # (2**16, 128, 128) float32, chunks of 64 frames
    data = DataConfig(scan_shape=(256, 256))
    _refused(store, data, "none of its chunks was written", "declares 4.0 GiB")
    arr[0] = 1.0  # one chunk of 1024 written: 4 GiB declared over a few hundred bytes
    _refused(store, data, "more than 1000:1", "in 1 chunk files")


def test_zarr_chunks_linked_to_one_file_count_once(tmp_path):
    # Symlinks that stay inside the store may not multiply what it seems to store: 1023 names
    # linked to the one written chunk still store one chunk's bytes.
    store = tmp_path / "bomb.zarr"
    arr = zarr_declaring_more(store)
    arr[0] = 1.0
    written = store / "c" / "0" / "0" / "0"  # chunk (0, 0, 0) of a (1024, 1, 1) chunk grid
    assert written.is_file()
    for i in range(1, 1024):
        (store / "c" / str(i) / "0").mkdir(parents=True)
        os.symlink("../../0/0/0", store / "c" / str(i) / "0" / "0")
    _refused(store, DataConfig(scan_shape=(256, 256)), "more than 1000:1", "in 1 chunk files")


# ---- .npy headers -----------------------------------------------------------------------------
@pytest.mark.parametrize(("header", "phrase"), NPY_GARBAGE_HEADERS)
@pytest.mark.parametrize("version", [1, 2])
def test_npy_garbage_headers_name_the_offset(tmp_path, header, phrase, version):
    path = npy(tmp_path / "bad.npy", header, version=version)
    message = _refused(path, DataConfig(scan_shape=SCAN), phrase)
    assert "re-copy it" in message or "dimension" in message


@pytest.mark.parametrize("cut", NPY_TRUNCATION_CUTS)
def test_npy_truncated_headers(tmp_path, cut):
    full = npy(tmp_path / "full.npy", npy_header()).read_bytes()
    path = tmp_path / "cut.npy"
    path.write_bytes(full[:cut])
    _refused(path, DataConfig(format=DataFormat.NPY, scan_shape=SCAN), "byte offset")


@pytest.mark.parametrize("descr", NPY_ODD_DTYPES)
def test_npy_non_numeric_dtypes(tmp_path, descr):
    path = npy(tmp_path / "odd.npy", npy_header(descr=descr), body=b"\0" * 2**20)
    _refused(path, DataConfig(scan_shape=SCAN), "not detector intensities")


def test_npy_lying_shapes(tmp_path):
    big = npy(tmp_path / "lying.npy", npy_header(shape="(1048576, 1048576, 16, 16)"))
    _refused(big, DataConfig(), "truncated .npy", "should be")
    off = npy(tmp_path / "short.npy", npy_header(shape="(4, 4, 16, 17)"), body=b"\0" * 16384)
    _refused(off, DataConfig(), "bytes missing")


# ---- Merlin .mib headers ----------------------------------------------------------------------
@pytest.mark.parametrize(("raw", "phrase"), MIB_HOSTILE_HEADERS)
def test_mib_hostile_headers(tmp_path, raw, phrase):
    path = tmp_path / "bad.mib"
    path.write_bytes(raw)
    _refused(path, DataConfig(format=DataFormat.MIB, scan_shape=SCAN), phrase)


def test_mib_lying_frame_counts(tmp_path):
    record = MIB_HEADER_BYTES + K * K * 2
    assert record == MIB_RECORD
    last = 15 * record
    raw = mib_mixed_layout()  # the last header: the same bytes, another layout
    assert raw[last : last + 384] == mib_frames(n=1, w=8, h=32)[:384]
    path = tmp_path / "mixed.mib"
    path.write_bytes(raw)
    _refused(path, DataConfig(scan_shape=SCAN), "the last frame's header")
    raw = mib_junk_frame(7)
    assert raw[7 * record : 7 * record + 4] == b"JUNK"
    path.write_bytes(raw)
    # the probe reads only the first and last headers; the value scan and the load see frame 7
    for call in (
        lambda: check_values(path, DataConfig(scan_shape=SCAN)),
        lambda: load_dataset(path, DataConfig(scan_shape=SCAN), EXPERIMENT),
    ):
        with pytest.raises(DatasetError, match=f"frame 7 \\(byte offset {7 * record}\\)"):
            call()


# ---- values -----------------------------------------------------------------------------------
def _values_refused(path: Path, *phrases: str, data: DataConfig | None = None) -> str:
    """The cheap probe passes; the upload's value scan and the job's load refuse."""
    data = DataConfig() if data is None else data
    probe_file(path, data)
    messages = []
    for call in (lambda: check_values(path, data), lambda: load_dataset(path, data, EXPERIMENT)):
        with pytest.raises(DatasetError) as exc:
            call()
        for phrase in phrases:
            assert phrase in str(exc.value), (phrase, str(exc.value))
        messages.append(str(exc.value))
    return messages[-1]


def test_nan_and_inf_are_refused(tmp_path):
    cube = nan_inf_cube()  # a NaN at [1, 2, 3, 4], an Inf at [3, 0, 0, 0]
    assert np.isnan(cube[1, 2, 3, 4])
    assert np.isinf(cube[3, 0, 0, 0])
    path = h5(tmp_path / "nan.h5", cube)
    message = _values_refused(path, "2 non-finite values (NaN or Inf) in 2 of 16 patterns")
    assert "file frame 6 (scan iy=1, ix=2)" in message


def test_all_zero_dataset_is_refused(tmp_path):
    path = h5(tmp_path / "zero.h5", np.zeros((*SCAN, K, K), np.float32))
    _values_refused(path, "every pattern is zero")


def test_large_negative_intensities_are_refused(tmp_path):
    cube = negative_cube()  # a mean subtracted: half the mass below zero
    path = h5(tmp_path / "neg.h5", cube)
    message = _values_refused(path, "negative values sum to", "% of the positive")
    assert "file frame 0 (scan iy=0, ix=0)" in message
    signed = signed_npy(tmp_path / "signed.npy")  # counts stored signed, an offset gone wrong
    _values_refused(signed, "negative values")


def test_a_pattern_without_signal_but_with_negatives_is_refused(tmp_path):
    cube = dark_pattern_cube()  # pattern (1, 1): dark noise only, summing below zero
    path = h5(tmp_path / "dark.h5", cube)
    message = _values_refused(path, "1 of 16 patterns sum to zero or less")
    assert "file frame 5 (scan iy=1, ix=1)" in message


def test_small_negative_intensities_are_clamped_and_loaded(tmp_path):
    cube = empad_cube()  # counts plus Gaussian read noise of 0.3: EMPAD-like
    assert (cube < 0).any()
    path = h5(tmp_path / "empad.h5", cube)
    probe_file(path, DataConfig())
    check_values(path, DataConfig())
    ds = load_dataset(path, DataConfig(), EXPERIMENT)
    assert ds.patterns.min() >= 0
    expected = np.fft.ifftshift(np.maximum(cube, 0).reshape(N, K, K), axes=(1, 2))
    np.testing.assert_array_equal(ds.patterns, expected)


def test_huge_dimensions_are_refused(tmp_path):
    # /tiny (2 × 2 px patterns), /wide (a 1 × 2**20 pattern), /frames (2**27 frames of 8 × 8)
    path = h5_huge_dimensions(tmp_path / "dims.h5")
    _refused(path, DataConfig(dataset_path="tiny"), "out of range")
    _refused(path, DataConfig(dataset_path="wide"), "out of range")
    _refused(path, DataConfig(dataset_path="frames", scan_shape=(2**13, 2**14)), "claims")
