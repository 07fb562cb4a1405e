"""Gatan DM3/DM4 4D stacks, written byte for byte here in the tag-tree layout (big-endian
structure, 4-byte sizes in DM3 and 8-byte in DM4, little-endian values), read back through
the loader; hostile headers give a clear error naming the byte offset."""

import struct

import numpy as np
import pytest

from icgd_core.config import AxisOrder, DataConfig, ExperimentConfig
from icgd_core.io import DatasetError, detect_format, load_dataset, probe_file, read_metadata

EXPERIMENT = ExperimentConfig(
    energy_eV=200e3, semiangle_mrad=20.0, detector_pixel_mrad=1.0, scan_step_A=0.5
)
_ELEM = {np.dtype("<u2"): (4, 10), np.dtype("<f4"): (6, 2), np.dtype("<u4"): (5, 11)}
"""dtype → (tag element type, ImageData/DataType)."""


class _Writer:
    def __init__(self, version):
        self.version = version
        self.word = ">I" if version == 3 else ">Q"

    def w(self, *values):
        return b"".join(struct.pack(self.word, v) for v in values)

    def _tag(self, kind, name, body):
        head = struct.pack(">BH", kind, len(name)) + name.encode("latin-1")
        size = struct.pack(">Q", len(body)) if self.version == 4 else b""
        return head + size + body

    def group(self, name, entries, *, count=None):
        body = b"\x00\x01" + self.w(len(entries) if count is None else count) + b"".join(entries)
        return self._tag(20, name, body)

    def data(self, name, info, payload):
        return self._tag(21, name, b"%%%%" + self.w(len(info)) + self.w(*info) + payload)

    def number(self, name, value, code="<f4"):
        kind, fmt = {"<f4": (6, "<f"), "<f8": (7, "<d"), "<u4": (5, "<I"), "<i4": (3, "<i")}[code]
        return self.data(name, [kind], struct.pack(fmt, value))

    def text(self, name, value):
        chars = np.array([ord(c) for c in value], dtype="<u2")
        return self.data(name, [20, 4, len(chars)], chars.tobytes())

    def array(self, name, array, *, count=None):
        elem, _ = _ELEM[array.dtype]
        n = array.size if count is None else count
        return self.data(name, [20, elem, n], array.tobytes())

    def file(self, root_entries):
        root = b"\x00\x01" + self.w(len(root_entries)) + b"".join(root_entries)
        size = self.w(len(root) + 8)
        return struct.pack(">I", self.version) + size + struct.pack(">I", 1) + root


def dm_bytes(stored, dims, units, *, version=4, scales=None, voltage=300e3, count=None):
    """A DM file holding an RGB thumbnail and the image ``stored`` (C order) with Gatan's
    ``Dimensions`` ``dims`` (fastest first) and per-dimension ``units``."""
    wr = _Writer(version)
    scales = scales or [1.0] * len(dims)
    thumb = wr.group(
        "[0]",
        [
            wr.group(
                "ImageData",
                [
                    wr.array("Data", np.zeros(64, dtype="<u4")),
                    wr.number("DataType", 23, "<u4"),
                    wr.group("Dimensions", [wr.number("", 8, "<u4"), wr.number("", 8, "<u4")]),
                ],
            )
        ],
    )
    stored = np.ascontiguousarray(stored)
    dimension = [
        wr.group(
            "",
            [wr.number("Origin", 0.0), wr.number("Scale", s), wr.text("Units", u)],
        )
        for s, u in zip(scales, units, strict=True)
    ]
    image = wr.group(
        "[1]",
        [
            wr.group(
                "ImageData",
                [
                    wr.group("Calibrations", [wr.group("Dimension", dimension)]),
                    wr.array("Data", stored.ravel(), count=count),
                    wr.number("DataType", _ELEM[stored.dtype][1], "<u4"),
                    wr.group("Dimensions", [wr.number("", d, "<u4") for d in dims]),
                ],
            ),
            wr.group(
                "ImageTags",
                [
                    wr.group(
                        "Microscope Info",
                        [
                            wr.number("Voltage", voltage, "<f8"),
                            wr.number("STEM Camera Length", 91.0),
                        ],
                    )
                ],
            ),
        ],
    )
    return wr.file([wr.group("ImageList", [thumb, image])])


def _cube(ny=3, nx=4, k=16, seed=6, dtype="<u2"):
    rng = np.random.default_rng(seed)
    return rng.integers(1, 3000, size=(ny, nx, k, k)).astype(dtype)


def _gatan(cube, version=4):
    ny, nx, ky, kx = cube.shape
    return dm_bytes(
        cube,
        [kx, ky, nx, ny],
        ["mrad", "mrad", "nm", "nm"],
        version=version,
        scales=[0.8, 0.8, 0.05, 0.05],
    )


@pytest.mark.parametrize("version", [3, 4])
def test_gatan_4d_stack_loads_with_its_scan_shape_and_calibrations(tmp_path, version):
    cube = _cube()
    path = tmp_path / f"scan.dm{version}"
    path.write_bytes(_gatan(cube, version))
    assert detect_format(path) == "dm"
    info = probe_file(path, DataConfig())
    assert (info.format, info.scan_shape, info.detector_shape) == ("dm", (3, 4), (16, 16))
    assert info.axis_order == AxisOrder.SCAN_SCAN_DET_DET.value
    ds = load_dataset(path, DataConfig(), EXPERIMENT)
    got = np.fft.fftshift(ds.patterns, axes=(-2, -1))
    np.testing.assert_array_equal(got, cube.reshape(12, 16, 16).astype(np.float32))
    report = read_metadata(path)
    meta = report["metadata"]
    assert meta["energy_eV"] == 300e3
    assert meta["detector_pixel_mrad"] == pytest.approx(0.8)
    assert meta["scan_step_A"] == pytest.approx(0.5)
    assert meta["camera_length_mm"] == pytest.approx(91.0)
    assert report["suggested_config"]["experiment"]["energy_eV"] == 300e3


def test_calibrations_with_lengths_first_read_detector_first(tmp_path):
    cube = _cube(dtype="<f4", seed=7)
    stored = cube.transpose(2, 3, 0, 1)  # (det_y, det_x, scan_y, scan_x)
    ny, nx, ky, kx = cube.shape
    path = tmp_path / "det_first.dm4"
    path.write_bytes(dm_bytes(stored, [nx, ny, kx, ky], ["nm", "nm", "1/nm", "1/nm"]))
    info = probe_file(path, DataConfig())
    assert info.axis_order == AxisOrder.DET_DET_SCAN_SCAN.value
    ds = load_dataset(path, DataConfig(), EXPERIMENT)
    got = np.fft.fftshift(ds.patterns, axes=(-2, -1))
    np.testing.assert_array_equal(got, cube.reshape(12, 16, 16))


def test_3d_stack_needs_the_scan_shape(tmp_path):
    cube = _cube(seed=8)
    stack = cube.reshape(12, 16, 16)
    path = tmp_path / "stack.dm3"
    path.write_bytes(dm_bytes(stack, [16, 16, 12], ["1/nm", "1/nm", ""], version=3))
    assert probe_file(path, DataConfig()).scan_shape is None
    ds = load_dataset(path, DataConfig(scan_shape=(3, 4)), EXPERIMENT)
    got = np.fft.fftshift(ds.patterns, axes=(-2, -1))
    np.testing.assert_array_equal(got, stack.astype(np.float32))


@pytest.mark.parametrize("version", [3, 4])
def test_truncated_dm_names_the_offset(tmp_path, version):
    raw = _gatan(_cube(), version)
    path = tmp_path / f"cut.dm{version}"
    path.write_bytes(raw[: len(raw) - 300])
    with pytest.raises(DatasetError, match=r"byte offset \d+.*(past the end|file ends)"):
        probe_file(path, DataConfig())


def test_dimensions_larger_than_the_data_are_refused(tmp_path):
    cube = _cube()
    path = tmp_path / "lie.dm4"
    path.write_bytes(dm_bytes(cube, [16, 16, 400, 300], ["mrad", "mrad", "nm", "nm"]))
    with pytest.raises(DatasetError, match=r"declares dimensions .* at byte offset \d+"):
        probe_file(path, DataConfig())


def test_huge_declared_array_is_refused_before_mapping(tmp_path):
    cube = _cube()
    path = tmp_path / "huge.dm4"
    path.write_bytes(dm_bytes(cube, [16, 16, 4, 3], ["mrad", "mrad", "nm", "nm"], count=2**40))
    with pytest.raises(DatasetError, match="runs past the end of the file"):
        probe_file(path, DataConfig())


def test_huge_tag_count_and_deep_nesting_are_refused(tmp_path):
    wr = _Writer(4)
    path = tmp_path / "tags.dm4"
    path.write_bytes(wr.file([wr.group("ImageList", [], count=2**40)]))
    with pytest.raises(DatasetError, match="more than the 200000"):
        probe_file(path, DataConfig())
    node = wr.number("x", 1.0)
    for _ in range(40):
        node = wr.group("g", [node])
    path.write_bytes(wr.file([node]))
    with pytest.raises(DatasetError, match="nested deeper than 32"):
        probe_file(path, DataConfig())


def test_dm_without_a_stack_is_refused(tmp_path):
    path = tmp_path / "image.dm4"
    image = _cube()[0, 0]
    path.write_bytes(dm_bytes(image, [16, 16], ["nm", "nm"]))
    with pytest.raises(DatasetError, match="no 3D or 4D image"):
        probe_file(path, DataConfig())
