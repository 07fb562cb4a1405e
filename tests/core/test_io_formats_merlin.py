"""Merlin .mib with its .hdr acquisition header: pairing, scan shape, counter depth, quad layout.

Both files are written byte for byte here, in the layout the Merlin software writes (frame
headers ``MQ1,...``; the .hdr a line ``HDR,`` then ``Key:<TAB>value`` lines and ``End``).
"""

import numpy as np
import pytest

from icgd_core.config import DataConfig, ExperimentConfig
from icgd_core.io import DatasetError, detect_format, load_dataset, parse_hdr, probe_file

EXPERIMENT = ExperimentConfig(
    energy_eV=200e3, semiangle_mrad=20.0, detector_pixel_mrad=1.0, scan_step_A=0.5
)


def mib_bytes(
    frames,
    *,
    depth="U16",
    chips=1,
    layout="1x1",
    header_bytes=None,
    pad=b"\x00",
    width=None,
    height=None,
) -> bytes:
    """A Merlin .mib built by hand: per frame an ASCII header padded to its size (default 384
    bytes, 768 for several chips), then big-endian pixels. An unknown ``depth`` writes bytes;
    ``width``/``height`` (default the frames') are what the headers declare."""
    dtype = {"U08": ">u1", "U16": ">u2", "U32": ">u4", "U64": ">u8", "R64": ">u8"}.get(depth, ">u1")
    if header_bytes is None:
        header_bytes = 384 if chips == 1 else 768
    _, h, w = frames.shape
    out = bytearray()
    for i, frame in enumerate(frames):
        head = (
            f"MQ1,{i + 1:06d},{header_bytes:05d},{chips:02d},{width or w:04d},{height or h:04d},"
            f"{depth},{layout:>6},{2**chips - 1:02X},2024-03-01 10:00:00.000000,0.001000,0,0,0,"
            "1.200000E+1,5.110000E+2,0.000000E+0,0.000000E+0,0.000000E+0,0.000000E+0,"
            "0.000000E+0,0.000000E+0,3RX,MQ1A,2024-03-01T10:00:00.000000000Z,1000000ns,12,"
        ).encode("ascii")
        out += head.ljust(header_bytes, pad) + frame.astype(dtype).tobytes()
    return bytes(out)


def write_mib(path, frames, **options):
    """:func:`mib_bytes` written to ``path``; the path."""
    path.write_bytes(mib_bytes(frames, **options))
    return path


def write_hdr(path, *, frames, per_trigger, depth=12, assembly="1x1", extra=()):
    lines = [
        "HDR,\t",
        "Time and Date Stamp (day, mnth, yr, hr, min, s):\t01/03/2024 10:00:00",
        "Chip ID:\tW529_F5,-,-,-",
        "Chip Type (Medipix 3.0, Medipix 3.1, Medipix 3RX):\tMedipix 3RX",
        f"Assembly Size (NX1, 2X2):\t   {assembly}",
        "Chip Mode  (SPM, CSM, CM, CSCM):\tSPM",
        f"Counter Depth (number):\t{depth}",
        "Gain:\tSLGM",
        "Active Counters:\tAlternating",
        "Acquisition Type (Normal, Th_scan, Config):\tNormal",
        f"Frames in Acquisition (Number):\t{frames}",
        f"Frames per Trigger (Number):\t{per_trigger}",
        "Trigger Start (Positive, Negative, Internal):\tRising Edge",
        *extra,
        "Readout System:\tMerlin Quad",
        "Software Version:\t0.77.0.16",
        "End\t",
    ]
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode("ascii"))
    return path


def _frames(n, k=16, seed=1):
    return np.random.default_rng(seed).integers(1, 4000, size=(n, k, k)).astype(np.uint16)


def test_parse_hdr_reads_the_acquisition_fields(tmp_path):
    hdr = parse_hdr(write_hdr(tmp_path / "a.hdr", frames=12, per_trigger=4).read_bytes())
    assert (hdr.frames_in_acquisition, hdr.frames_per_trigger) == (12, 4)
    assert hdr.counter_depth == 12
    assert hdr.depth == "U16"
    assert hdr.assembly_size == "1x1"
    assert hdr.scan_shape == (3, 4)
    assert hdr.fields["Readout System"] == "Merlin Quad"


@pytest.mark.parametrize("given", ["mib", "hdr"])
def test_hdr_gives_the_scan_shape_whichever_file_is_named(tmp_path, given):
    frames = _frames(12)
    mib = write_mib(tmp_path / "scan.mib", frames)
    hdr = write_hdr(tmp_path / "scan.hdr", frames=12, per_trigger=4)
    path = mib if given == "mib" else hdr
    assert detect_format(path).value == "mib"
    info = probe_file(path, DataConfig())
    assert info.scan_shape == (3, 4)
    assert info.path == str(path)
    ds = load_dataset(path, DataConfig(), EXPERIMENT)
    assert ds.scan_shape == (3, 4)
    np.testing.assert_array_equal(np.fft.fftshift(ds.patterns, axes=(1, 2)), frames)


def test_scan_shape_from_scanx_scany_and_config_wins(tmp_path):
    write_mib(tmp_path / "s.mib", _frames(12))
    write_hdr(tmp_path / "s.hdr", frames=12, per_trigger=12, extra=("ScanX:\t6", "ScanY:\t2"))
    assert probe_file(tmp_path / "s.mib", DataConfig()).scan_shape == (2, 6)
    assert probe_file(tmp_path / "s.mib", DataConfig(scan_shape=(3, 4))).scan_shape == (3, 4)


def test_one_trigger_for_the_whole_scan_leaves_the_scan_shape_to_the_config(tmp_path):
    write_mib(tmp_path / "s.mib", _frames(12))
    write_hdr(tmp_path / "s.hdr", frames=12, per_trigger=12)
    assert probe_file(tmp_path / "s.mib", DataConfig()).scan_shape is None
    with pytest.raises(DatasetError, match=r"data.scan_shape"):
        load_dataset(tmp_path / "s.mib", DataConfig(), EXPERIMENT)


def test_leading_trigger_frames_are_skipped_with_frame_offset(tmp_path):
    frames = _frames(14)
    write_mib(tmp_path / "s.mib", frames)
    write_hdr(tmp_path / "s.hdr", frames=12, per_trigger=4)
    with pytest.raises(DatasetError, match=r"data.frame_offset = 2"):
        probe_file(tmp_path / "s.mib", DataConfig())
    ds = load_dataset(tmp_path / "s.mib", DataConfig(frame_offset=2), EXPERIMENT)
    np.testing.assert_array_equal(np.fft.fftshift(ds.patterns, axes=(1, 2)), frames[2:])


def test_hdr_alone_names_the_mib_it_expects(tmp_path):
    hdr = write_hdr(tmp_path / "lonely.hdr", frames=12, per_trigger=4)
    with pytest.raises(DatasetError) as exc:
        probe_file(hdr, DataConfig())
    assert "'lonely.mib'" in str(exc.value)
    assert "same folder" in str(exc.value)


def test_a_symlinked_mib_is_not_paired(tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    write_mib(elsewhere / "x.mib", _frames(12))
    dataset = tmp_path / "dataset"
    dataset.mkdir()
    (dataset / "x.mib").symlink_to(elsewhere / "x.mib")
    hdr = write_hdr(dataset / "x.hdr", frames=12, per_trigger=4)
    with pytest.raises(DatasetError, match=r"x.mib"):
        probe_file(hdr, DataConfig())


def test_counter_depth_that_does_not_match_the_frames_is_refused(tmp_path):
    write_mib(tmp_path / "d.mib", _frames(12), depth="U16")
    write_hdr(tmp_path / "d.hdr", frames=12, per_trigger=4, depth=24)
    with pytest.raises(DatasetError, match=r"Counter Depth 24 means U32"):
        probe_file(tmp_path / "d.mib", DataConfig())


def test_quad_layout_from_the_hdr_is_checked_against_the_frames(tmp_path):
    frames = _frames(4, k=32)
    write_mib(tmp_path / "q.mib", frames, chips=4, layout="2x2")
    write_hdr(tmp_path / "q.hdr", frames=4, per_trigger=2, assembly="2x2")
    info = probe_file(tmp_path / "q.mib", DataConfig())
    assert info.scan_shape == (2, 2)
    assert info.detector_shape == (32, 32)
    write_hdr(tmp_path / "q.hdr", frames=4, per_trigger=2, assembly="1x1")
    with pytest.raises(DatasetError, match=r"Assembly Size 1x1"):
        probe_file(tmp_path / "q.mib", DataConfig())


def test_a_truncated_mib_is_named_from_the_hdr(tmp_path):
    write_mib(tmp_path / "t.mib", _frames(8))
    write_hdr(tmp_path / "t.hdr", frames=12, per_trigger=4)
    with pytest.raises(DatasetError, match=r"holds 8: the .mib is truncated"):
        probe_file(tmp_path / "t.mib", DataConfig())


def test_hdr_with_a_garbled_number_is_refused(tmp_path):
    write_mib(tmp_path / "g.mib", _frames(12))
    write_hdr(tmp_path / "g.hdr", frames="twelve", per_trigger=4)
    with pytest.raises(DatasetError, match=r"not a number"):
        probe_file(tmp_path / "g.mib", DataConfig())


def test_mib_cannot_be_frames_last(tmp_path):
    path = write_mib(tmp_path / "a.mib", _frames(4))
    with pytest.raises(DatasetError, match=r"data.axis_order"):
        probe_file(path, DataConfig(scan_shape=(2, 2), axis_order="frames_last"))
