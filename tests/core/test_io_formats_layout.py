"""Axis order (frames first / last, scan / detector first) and detector transforms on load.

Files are written here with h5py / numpy / zarr in the layouts the vendors use: Velox EMD
``/Data/Image/<id>/Data`` ``(rows, cols, frames)`` with its ``Metadata`` JSON column, EMD 1.0
groups (``emd_group_type = 1``, ``dim1..dimN`` with ``name``/``units``), HDF5 dimension labels.
"""

import json

import h5py
import numpy as np
import pytest
import zarr

from icgd_core.config import AxisOrder, DataConfig, DetectorTransform, ExperimentConfig
from icgd_core.io import DatasetError, apply_detector_transform, load_dataset, probe_file

EXPERIMENT = ExperimentConfig(
    energy_eV=80e3, semiangle_mrad=30.0, detector_pixel_mrad=1.8975, scan_step_A=0.3
)
VELOX = "/Data/Image/6fdbde41eecc4375b45cd86bd2be17c0/Data"


def _frames(n=16, k=64, seed=0):
    """``n`` distinct, asymmetric frames ``(n, k, k)`` with positive counts."""
    rng = np.random.default_rng(seed)
    return rng.integers(1, 1000, size=(n, k, k)).astype(np.uint16)


def _loaded(ds):
    """The loaded patterns in detector layout (undo the loader's ifftshift)."""
    return np.fft.fftshift(ds.patterns, axes=(1, 2))


def _velox(path, frames, *, metadata=True, image_size=None):
    """A Velox-style EMD: frames last, a uint8 Metadata column of JSON per frame."""
    n, k, _ = frames.shape
    with h5py.File(path, "w") as f:
        f["Version"] = np.frombuffer(json.dumps({"version": 11}).encode(), np.uint8)[None]
        f[VELOX] = np.moveaxis(frames, 0, -1)  # (rows, cols, frames)
        if metadata:
            h, w = image_size or (k, k)
            doc = {
                "Optics": {"AccelerationVoltage": "300000", "CameraLength": "0.115",
                           "BeamConvergence": "0.0215"},
                "BinaryResult": {"ImageSize": {"width": str(w), "height": str(h)},
                                 "PixelSize": {"width": "2.5e8", "height": "2.5e8"},
                                 "PixelUnitX": "1/m", "Detector": "Ceta"},
            }  # fmt: skip
            raw = np.frombuffer(json.dumps(doc).encode().ljust(4096, b"\0"), np.uint8)
            f[VELOX.rsplit("/", 1)[0] + "/Metadata"] = np.repeat(raw[:, None], n, axis=1)
    return path


# ---- frames last ------------------------------------------------------------------------------
def test_velox_frames_last_cube_is_read_from_its_metadata(tmp_path):
    frames = _frames()  # 16 frames of 64×64, stored (64, 64, 16)
    path = _velox(tmp_path / "velox.emd", frames)
    data = DataConfig(dataset_path=VELOX, scan_shape=(4, 4))
    info = probe_file(path, data)
    assert info.axis_order == "frames_last"
    assert info.n_frames == 16
    assert info.detector_shape == (64, 64)
    ds = load_dataset(path, data, EXPERIMENT)
    np.testing.assert_array_equal(_loaded(ds), frames)


def test_velox_metadata_that_contradict_the_shape_are_refused(tmp_path):
    path = _velox(tmp_path / "velox.emd", _frames(), image_size=(16, 64))
    with pytest.raises(DatasetError, match=r"data.axis_order"):
        probe_file(path, DataConfig(dataset_path=VELOX, scan_shape=(4, 4)))


def test_frames_last_cube_without_metadata_is_refused_never_loaded_wrong(tmp_path):
    stored = np.moveaxis(_frames(), 0, -1)  # (64, 64, 16)
    with h5py.File(tmp_path / "cube.h5", "w") as f:
        f["datacube"] = stored
    np.save(tmp_path / "cube.npy", stored)
    for path in (tmp_path / "cube.h5", tmp_path / "cube.npy"):
        for call in (probe_file, lambda p, d: load_dataset(p, d, EXPERIMENT)):
            with pytest.raises(DatasetError) as exc:
                call(path, DataConfig(scan_shape=(8, 8)))  # 64 "frames" would fit 8×8
            message = str(exc.value)
            assert "ambiguous" in message
            assert "data.axis_order = frames_last" in message


def test_velox_path_without_metadata_is_refused_when_ambiguous(tmp_path):
    path = _velox(tmp_path / "bare.emd", _frames(), metadata=False)
    with pytest.raises(DatasetError, match=r"data.axis_order"):
        probe_file(path, DataConfig(dataset_path=VELOX, scan_shape=(4, 4)))


@pytest.mark.parametrize("fmt", ["h5", "npy", "zarr"])
def test_frames_last_is_read_correctly_with_data_axis_order(tmp_path, fmt):
    frames = _frames()
    stored = np.moveaxis(frames, 0, -1)
    path = tmp_path / f"cube.{fmt}"
    if fmt == "h5":
        with h5py.File(path, "w") as f:
            f["datacube"] = stored
    elif fmt == "npy":
        np.save(path, stored)
    else:
        zarr.create_array(store=str(path), data=stored, chunks=(64, 64, 4))
    data = DataConfig(scan_shape=(4, 4), axis_order=AxisOrder.FRAMES_LAST)
    assert probe_file(path, data).n_frames == 16
    np.testing.assert_array_equal(_loaded(load_dataset(path, data, EXPERIMENT)), frames)


def test_axis_order_of_the_wrong_rank_names_the_field(tmp_path):
    path = tmp_path / "stack.npy"
    np.save(path, _frames(k=32))
    with pytest.raises(DatasetError, match=r"data.axis_order = det_det_scan_scan is for 4D"):
        probe_file(path, DataConfig(scan_shape=(4, 4), axis_order="det_det_scan_scan"))


def test_cube_of_equal_sides_is_ambiguous_without_metadata(tmp_path):
    path = tmp_path / "cube.npy"
    np.save(path, _frames(n=16, k=16))
    with pytest.raises(DatasetError, match=r"ambiguous"):
        probe_file(path, DataConfig(scan_shape=(4, 4)))
    data = DataConfig(scan_shape=(4, 4), axis_order="frames_first")
    np.testing.assert_array_equal(
        _loaded(load_dataset(path, data, EXPERIMENT)), _frames(n=16, k=16)
    )


def test_emd_1_dims_name_the_axes(tmp_path):
    frames = _frames()
    path = tmp_path / "berkeley.emd"
    with h5py.File(path, "w") as f:
        g = f.create_group("data/stack")
        g.attrs["emd_group_type"] = 1
        g["data"] = np.moveaxis(frames, 0, -1)
        for k, (name, units, n) in enumerate(
            [("Q_y", "[1/n_m]", 64), ("Q_x", "[1/n_m]", 64), ("frame", "[index]", 16)], 1
        ):
            g[f"dim{k}"] = np.arange(n) * 0.05
            g[f"dim{k}"].attrs["name"], g[f"dim{k}"].attrs["units"] = name, units
    data = DataConfig(dataset_path="data/stack/data", scan_shape=(4, 4))
    assert probe_file(path, data).axis_order == "frames_last"
    np.testing.assert_array_equal(_loaded(load_dataset(path, data, EXPERIMENT)), frames)


def test_4d_detector_first_from_dimension_labels(tmp_path):
    frames = _frames(n=12, k=32)
    cube = frames.reshape(3, 4, 32, 32)
    path = tmp_path / "labels.h5"
    with h5py.File(path, "w") as f:
        d = f.create_dataset("datacube", data=cube.transpose(2, 3, 0, 1))  # (ky, kx, ny, nx)
        for k, label in enumerate(["qy", "qx", "scan_y", "scan_x"]):
            d.dims[k].label = label
    info = probe_file(path, DataConfig())
    assert info.axis_order == "det_det_scan_scan"
    assert info.scan_shape == (3, 4)
    np.testing.assert_array_equal(_loaded(load_dataset(path, DataConfig(), EXPERIMENT)), frames)


def test_4d_that_looks_detector_first_is_refused_without_metadata(tmp_path):
    path = tmp_path / "swapped.npy"
    np.save(path, np.ones((32, 32, 3, 4), np.float32))
    with pytest.raises(DatasetError, match=r"data.axis_order = det_det_scan_scan"):
        probe_file(path, DataConfig())


# ---- detector transforms ------------------------------------------------------------------------
NUMPY = {
    "identity": lambda f: f,
    "flip_rows": np.flipud,
    "flip_columns": np.fliplr,
    "rotate_180": lambda f: np.rot90(f, 2),
    "transpose": lambda f: f.T,
    "antitranspose": lambda f: np.rot90(f, 2).T,
    "rotate_90": lambda f: np.rot90(f, 1),
    "rotate_270": lambda f: np.rot90(f, -1),
}


def test_the_eight_transforms_are_d4_and_match_numpy():
    assert {t.value for t in DetectorTransform} == set(NUMPY)
    pattern = np.arange(6 * 4).reshape(1, 6, 4)  # asymmetric, not square
    results = {}
    for name, ref in NUMPY.items():
        got = apply_detector_transform(pattern, DetectorTransform(name))
        np.testing.assert_array_equal(got[0], ref(pattern[0]))
        results[name] = got[0].tobytes() + bytes(got[0].shape)
    assert len(set(results.values())) == 8  # all distinct
    # closed under composition: every composition of two is one of the eight
    square = np.arange(25).reshape(1, 5, 5)
    images = {apply_detector_transform(square, t)[0].tobytes() for t in DetectorTransform}
    for a in DetectorTransform:
        for b in DetectorTransform:
            twice = apply_detector_transform(apply_detector_transform(square, a), b)
            assert twice[0].tobytes() in images


@pytest.mark.parametrize("name", list(NUMPY))
def test_detector_transform_is_applied_on_load_before_crop_and_bin(tmp_path, name):
    frames = _frames(n=4, k=32)
    path = tmp_path / "stack.npy"
    np.save(path, frames)
    data = DataConfig(scan_shape=(2, 2), detector_transform=name, detector_crop_px=16,
                      detector_bin=2)  # fmt: skip
    ds = load_dataset(path, data, EXPERIMENT)
    turned = np.stack([NUMPY[name](f) for f in frames]).astype(np.float32)
    crop = turned[:, 8:24, 8:24]  # centred 16×16 window of the transformed frame
    binned = crop.reshape(4, 8, 2, 8, 2).sum(axis=(2, 4))
    np.testing.assert_array_equal(_loaded(ds), binned)


def test_transpose_swaps_a_rectangular_detector(tmp_path):
    path = tmp_path / "rect.npy"
    np.save(path, np.ones((4, 16, 32), np.uint16))
    info = probe_file(path, DataConfig(scan_shape=(2, 2), detector_transform="transpose"))
    assert info.detector_shape == (32, 16)
    assert info.detector_transform == "transpose"


# ---- the metadata objects obey the same rules as the frames ------------------------------------
def test_metadata_objects_linked_out_of_the_file_are_refused(tmp_path):
    secret = tmp_path / "secret.h5"
    with h5py.File(secret, "w") as f:
        f["meta"] = np.zeros((16, 16), np.uint8)
    velox = _velox(tmp_path / "velox.emd", _frames(), metadata=False)
    with h5py.File(velox, "a") as f:
        f[VELOX.rsplit("/", 1)[0] + "/Metadata"] = h5py.ExternalLink(str(secret), "/meta")
    emd = tmp_path / "berkeley.emd"
    with h5py.File(emd, "w") as f:
        g = f.create_group("stack")
        g.attrs["emd_group_type"] = 1
        g["data"] = np.moveaxis(_frames(), 0, -1)
        g["dim1"] = h5py.ExternalLink(str(secret), "/meta")
    for path, name in ((velox, VELOX), (emd, "stack/data")):
        with pytest.raises(DatasetError, match=r"external link"):
            probe_file(path, DataConfig(dataset_path=name, scan_shape=(4, 4)))
