"""TIFF stacks: multi-page files and ImageJ hyperstacks, written by tifffile (an independent
writer) and read back through the loader; hostile headers give a clear error."""

import numpy as np
import pytest
import tifffile

from icgd_core.config import DataConfig, ExperimentConfig
from icgd_core.io import DatasetError, detect_format, load_dataset, probe_file, read_metadata

EXPERIMENT = ExperimentConfig(
    energy_eV=200e3, semiangle_mrad=20.0, detector_pixel_mrad=1.0, scan_step_A=0.5
)


def _cube(ny=3, nx=4, k=16, seed=2):
    return np.random.default_rng(seed).integers(1, 3000, size=(ny, nx, k, k)).astype(np.uint16)


def _loaded(path, data, cube):
    """The loaded patterns back in the detector layout, and the expected ones."""
    ds = load_dataset(path, data, EXPERIMENT)
    got = np.fft.fftshift(ds.patterns, axes=(-2, -1))
    return ds, got, cube.reshape(-1, *cube.shape[-2:]).astype(np.float32)


def test_imagej_hyperstack_gives_its_scan_shape(tmp_path):
    cube = _cube()
    path = tmp_path / "scan.tif"
    tifffile.imwrite(path, cube, imagej=True)
    assert detect_format(path) == "tiff"
    info = probe_file(path, DataConfig())
    assert (info.format, info.scan_shape, info.detector_shape) == ("tiff", (3, 4), (16, 16))
    ds, got, want = _loaded(path, DataConfig(), cube)
    assert ds.scan_shape == (3, 4)
    np.testing.assert_array_equal(got, want)
    report = read_metadata(path)
    assert report["scan_shape_source"] == "TIFF imagej metadata"
    assert report["header"]["tiff"]["axes"].endswith("YX")


def test_multipage_stack_needs_the_scan_shape(tmp_path):
    cube = _cube(seed=3)
    path = tmp_path / "stack.tiff"
    tifffile.imwrite(path, cube.reshape(12, 16, 16), metadata=None)
    assert probe_file(path, DataConfig()).scan_shape is None
    with pytest.raises(DatasetError, match=r"data\.scan_shape"):
        load_dataset(path, DataConfig(), EXPERIMENT)
    _, got, want = _loaded(path, DataConfig(scan_shape=(3, 4)), cube)
    np.testing.assert_array_equal(got, want)


def test_pages_scattered_through_the_file_are_read_page_by_page(tmp_path):
    cube = _cube(seed=4)
    path = tmp_path / "pages.tif"
    with tifffile.TiffWriter(path) as writer:
        for frame in cube.reshape(12, 16, 16):
            writer.write(frame, contiguous=False, metadata=None)
    _, got, want = _loaded(path, DataConfig(scan_shape=(3, 4)), cube)
    np.testing.assert_array_equal(got, want)


def test_big_endian_float_frames(tmp_path):
    cube = _cube(seed=5).astype(">f4")
    path = tmp_path / "be.tif"
    tifffile.imwrite(path, cube.reshape(12, 16, 16), byteorder=">", metadata=None)
    _, got, want = _loaded(path, DataConfig(scan_shape=(3, 4)), cube)
    np.testing.assert_array_equal(got, want)


def test_compressed_tiff_is_recognised_but_refused(tmp_path):
    path = tmp_path / "z.tif"
    tifffile.imwrite(path, _cube().reshape(12, 16, 16), compression="zlib", metadata=None)
    with pytest.raises(DatasetError, match=r"compressed with deflate.*recognised but not"):
        probe_file(path, DataConfig())


def test_tiled_tiff_is_refused(tmp_path):
    path = tmp_path / "tiled.tif"
    tifffile.imwrite(path, _cube(k=32).reshape(12, 32, 32), tile=(16, 16), metadata=None)
    with pytest.raises(DatasetError, match="tiled: recognised but not supported"):
        probe_file(path, DataConfig())


@pytest.mark.parametrize("contiguous", [True, False])
def test_truncated_tiff_names_the_offset(tmp_path, contiguous):
    path = tmp_path / "cut.tif"
    with tifffile.TiffWriter(path) as writer:
        if contiguous:
            writer.write(_cube().reshape(12, 16, 16), metadata=None)
        else:
            for frame in _cube().reshape(12, 16, 16):
                writer.write(frame, contiguous=False, metadata=None)
    with tifffile.TiffFile(path) as tif:
        last = tif.pages[-1]
        pixels_end = max(o + c for o, c in zip(last.dataoffsets, last.databytecounts, strict=True))
        ifds_end = max(p.offset for p in tif.pages) + 200
    raw = path.read_bytes()
    if ifds_end < pixels_end:  # the IFDs come before the last pixels: cut into the pixels
        path.write_bytes(raw[: pixels_end - 100])
        phrase = r"byte offset \d+.*truncated"
    else:  # the IFDs are last: cut into them
        path.write_bytes(raw[: len(raw) - 100])
        phrase = r"cannot be parsed as TIFF.*truncated or corrupt"
    with pytest.raises(DatasetError, match=phrase):
        probe_file(path, DataConfig())


def test_imagej_header_declaring_huge_stack_is_refused(tmp_path):
    path = tmp_path / "lie.tif"
    lie = "ImageJ=1.11a\nimages=4800000\nchannels=4000\nslices=1200\nhyperstack=true\n"
    tifffile.imwrite(path, _cube().reshape(12, 16, 16), description=lie, metadata=None)
    with pytest.raises(DatasetError, match=r"ImageJ description declares .*4800000.*header lies"):
        probe_file(path, DataConfig())


def test_a_page_tifffile_could_not_read_is_refused_by_index():
    """tifffile's series may hold None for a page whose IFD it could not read (its types say
    so): the reader names the page instead of failing on an attribute of None."""
    from icgd_core.io.tiff import _check_page

    with pytest.raises(DatasetError, match=r"TIFF page 3 cannot be read: its image header"):
        _check_page("stack.tif", None, 3)


def test_garbage_after_the_signature_is_refused(tmp_path):
    path = tmp_path / "junk.tif"
    path.write_bytes(b"II*\x00" + b"\xff" * 60)
    with pytest.raises(DatasetError, match=r"no readable image.*byte offset 4"):
        probe_file(path, DataConfig())


def test_an_ome_tiff_naming_a_file_outside_it_reads_only_itself(tmp_path):
    """OME-XML may name other files (``UUID FileName``), ``../`` included; tifffile would open
    them. The reader must read the uploaded file alone."""
    import re
    import sys

    secret = tmp_path / "secret.ome.tif"
    tifffile.imwrite(secret, np.full((1, 8, 8), 7, np.uint16), ome=True)
    upload = tmp_path / "upload"
    upload.mkdir()
    path = upload / "scan.ome.tif"
    tifffile.imwrite(
        path, np.full((2, 8, 8), 3, np.uint16), ome=True, photometric="minisblack",
        metadata={"axes": "TYX"},
    )
    xml = tifffile.tiffcomment(path)
    xml = re.sub(r'SizeT="2"', 'SizeT="3"', xml).replace(
        "</Pixels>",
        '<TiffData IFD="0" FirstT="2" PlaneCount="1">'
        '<UUID FileName="../secret.ome.tif">urn:uuid:x</UUID></TiffData></Pixels>',
    )
    tifffile.tiffcomment(path, xml.encode())
    with tifffile.TiffFile(path) as unguarded:  # the hostile file works as meant
        assert unguarded.series[0].shape[0] == 3
    opened: list[str] = []

    def audit(event, args):
        if event == "open" and isinstance(args[0], str | bytes) and "secret" in str(args[0]):
            opened.append(str(args[0]))

    sys.addaudithook(audit)  # stays for the process: it records, it never raises
    dataset = load_dataset(path, DataConfig(scan_shape=(1, 2)), EXPERIMENT)
    assert opened == []
    np.testing.assert_array_equal(dataset.patterns, np.full((2, 8, 8), 3.0))  # its own pages
