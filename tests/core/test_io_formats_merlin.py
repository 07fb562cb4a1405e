"""Merlin .mib with its .hdr acquisition header: pairing, scan shape, counter depth, quad layout.

Both files are written byte for byte here, in the layout the Merlin software writes (frame
headers ``MQ1,...``; the .hdr a line ``HDR,`` then ``Key:<TAB>value`` lines and ``End``).
"""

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
    parse_hdr,
    probe_file,
    read_metadata,
)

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
    first=1,
    counter=12,
    payloads=None,
) -> bytes:
    """A Merlin .mib built by hand: per frame an ASCII header padded to its size (default 384
    bytes, 768 for several chips), then big-endian pixels. An unknown ``depth`` writes bytes;
    ``width``/``height`` (default the frames') are what the headers declare; ``first`` the
    first frame's number, ``counter`` the counter depth in the last field; ``payloads`` the
    pixel bytes of each frame (raw mode), instead of the frames'."""
    dtype = {"U08": ">u1", "U16": ">u2", "U32": ">u4", "U64": ">u8", "R64": ">u8"}.get(depth, ">u1")
    if header_bytes is None:
        header_bytes = 384 if chips == 1 else 768
    _, h, w = frames.shape
    out = bytearray()
    for i, frame in enumerate(frames):
        head = (
            f"MQ1,{first + i:06d},{header_bytes:05d},{chips:02d},"
            f"{width or w:04d},{height or h:04d},"
            f"{depth},{layout:>6},{2**chips - 1:02X},2024-03-01 10:00:00.000000,0.001000,0,0,0,"
            "1.200000E+1,5.110000E+2,0.000000E+0,0.000000E+0,0.000000E+0,0.000000E+0,"
            f"0.000000E+0,0.000000E+0,3RX,MQ1A,2024-03-01T10:00:00.000000000Z,1000000ns,{counter},"
        ).encode("ascii")
        pixels = frame.astype(dtype).tobytes() if payloads is None else payloads[i]
        out += head.ljust(header_bytes, pad) + pixels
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


# ---- raw mode (R64) ---------------------------------------------------------------------------
def _encode_stream(stream, bits):
    """Raw payload bytes of a pixel stream: 64-bit big-endian words, pixels reversed in each."""
    if bits == 1:
        words = stream.reshape(-1, 64).astype(np.uint64)
        values = (words << np.arange(64, dtype=np.uint64)).sum(axis=1, dtype=np.uint64)
        return b"".join(int(v).to_bytes(8, "big") for v in values)
    if bits == 6:
        return stream.reshape(-1, 8)[:, ::-1].astype(np.uint8).tobytes()
    if bits == 12:
        return stream.reshape(-1, 4)[:, ::-1].astype(">u2").tobytes()
    high, low = stream >> 12, stream & 0xFFF  # 24 bits: two 12-bit frames, high bits first
    return _encode_stream(high, 12) + _encode_stream(low, 12)


def raw_payload(frame, bits, layout):
    """The raw bytes of one assembled frame: a chip's rows, or the quad's four chips' rows side
    by side: bottom right and bottom left (each turned 180°), top right, top left."""
    if layout == "1x1":
        return _encode_stream(frame.ravel(), bits)
    rows, cols = frame.shape[0] // 2, frame.shape[1] // 2
    segments = [
        frame[rows:, cols:][::-1, ::-1],
        frame[rows:, :cols][::-1, ::-1],
        frame[:rows, cols:],
        frame[:rows, :cols],
    ]
    stream = np.stack(segments, axis=1)  # (rows, 4, cols): the order within each raw row
    return _encode_stream(stream.ravel(), bits)


@pytest.mark.parametrize("bits", [1, 6, 12, 24])
@pytest.mark.parametrize("layout", ["1x1", "2x2"])
def test_raw_frames_are_unscrambled(tmp_path, bits, layout):
    k = 64 if layout == "1x1" else 128
    rng = np.random.default_rng(bits)
    frames = rng.integers(1 if bits > 1 else 0, 2**bits, size=(4, k, k)).astype(np.uint32)
    chips = 1 if layout == "1x1" else 4
    payloads = [raw_payload(f, bits, layout) for f in frames]
    path = tmp_path / "raw.mib"
    path.write_bytes(
        mib_bytes(frames, depth="R64", chips=chips, layout=layout, counter=bits, payloads=payloads)
    )
    write_hdr(tmp_path / "raw.hdr", frames=4, per_trigger=2, depth=bits, assembly=layout)
    info = probe_file(path, DataConfig())
    assert (info.scan_shape, info.detector_shape) == ((2, 2), (k, k))
    ds = load_dataset(path, DataConfig(), EXPERIMENT)
    np.testing.assert_array_equal(np.fft.fftshift(ds.patterns, axes=(1, 2)), frames)


def test_raw_counter_depth_must_match_the_hdr(tmp_path):
    frames = _frames(2, k=64).astype(np.uint32) % 64
    payloads = [raw_payload(f, 6, "1x1") for f in frames]
    write_mib(tmp_path / "r.mib", frames, depth="R64", counter=6, payloads=payloads)
    write_hdr(tmp_path / "r.hdr", frames=2, per_trigger=2, depth=12)
    with pytest.raises(DatasetError, match=r"Counter Depth 12 but the raw frames declare 6"):
        probe_file(tmp_path / "r.mib", DataConfig())


def test_raw_layouts_that_cannot_be_unscrambled_are_named(tmp_path):
    frames = _frames(2, k=64)
    payloads = [raw_payload(f.astype(np.uint32) % 64, 6, "1x1") for f in frames]
    write_mib(tmp_path / "n.mib", frames, depth="R64", counter=6, layout="4x1", chips=4,
              payloads=payloads)  # fmt: skip
    with pytest.raises(DatasetError, match=r"layout '4x1' are recognised but not supported"):
        probe_file(tmp_path / "n.mib", DataConfig())
    write_mib(tmp_path / "d.mib", frames, depth="R64", counter=7, payloads=payloads)
    with pytest.raises(DatasetError, match=r"counter depth 7 bits"):
        probe_file(tmp_path / "d.mib", DataConfig())


def test_truncated_raw_file_names_the_offset(tmp_path):
    frames = _frames(3, k=64).astype(np.uint32) % 64
    raw = mib_bytes(frames, depth="R64", counter=6,
                    payloads=[raw_payload(f, 6, "1x1") for f in frames])  # fmt: skip
    path = tmp_path / "t.mib"
    path.write_bytes(raw[:-100])
    with pytest.raises(
        DatasetError, match=r"plus \d+ bytes of frame 2, which starts at byte offset"
    ):
        probe_file(path, DataConfig())


# ---- multi-file acquisitions ------------------------------------------------------------------
def _write_set(folder, frames, names, firsts):
    """``frames`` split into files ``names`` whose first frames are numbered ``firsts``."""
    bounds = [f - 1 for f in firsts] + [len(frames)]
    for name, lo, hi in zip(names, bounds, bounds[1:], strict=False):
        write_mib(folder / name, frames[lo:hi], first=lo + 1)
    return write_hdr(folder / "acq.hdr", frames=len(frames), per_trigger=4)


def test_multi_file_set_is_read_in_frame_order(tmp_path):
    frames = _frames(12, seed=9)
    # names sort in another order than the frame numbers
    hdr = _write_set(tmp_path, frames, ["acq_c.mib", "acq_a.mib", "acq_b.mib"], [1, 5, 9])
    info = probe_file(hdr, DataConfig())
    assert (info.n_frames, info.scan_shape) == (12, (3, 4))
    ds = load_dataset(hdr, DataConfig(), EXPERIMENT)
    np.testing.assert_array_equal(np.fft.fftshift(ds.patterns, axes=(1, 2)), frames)
    files = read_metadata(hdr)["header"]["files"]
    assert [f["file"] for f in files] == ["acq_c.mib", "acq_a.mib", "acq_b.mib"]


def test_multi_file_set_with_a_missing_file_is_refused(tmp_path):
    frames = _frames(12, seed=10)
    hdr = _write_set(tmp_path, frames, ["acq_1.mib", "acq_2.mib", "acq_3.mib"], [1, 5, 9])
    (tmp_path / "acq_2.mib").unlink()
    with pytest.raises(DatasetError, match=r"frames 5–8 are missing"):
        probe_file(hdr, DataConfig())


def test_multi_file_set_with_a_duplicated_file_is_refused(tmp_path):
    frames = _frames(12, seed=11)
    hdr = _write_set(tmp_path, frames, ["acq_1.mib", "acq_2.mib", "acq_3.mib"], [1, 5, 9])
    (tmp_path / "acq_2copy.mib").write_bytes((tmp_path / "acq_2.mib").read_bytes())
    with pytest.raises(DatasetError, match=r"frames 5–8 are duplicated"):
        probe_file(hdr, DataConfig())


def test_frames_missing_inside_one_file_of_a_set_are_refused(tmp_path):
    frames = _frames(8, seed=12)
    write_mib(tmp_path / "acq_1.mib", frames[:4], first=1)
    write_mib(tmp_path / "acq_2.mib", np.concatenate([frames[4:6], frames[4:6]]), first=5)
    raw = bytearray((tmp_path / "acq_2.mib").read_bytes())
    record = len(raw) // 4
    raw[3 * record + 4 : 3 * record + 10] = b"000009"  # the last frame skips a number
    (tmp_path / "acq_2.mib").write_bytes(bytes(raw))
    hdr = write_hdr(tmp_path / "acq.hdr", frames=8, per_trigger=4)
    with pytest.raises(DatasetError, match=r"numbered 5 to 9 .* not consecutively"):
        probe_file(hdr, DataConfig())


def test_multi_file_set_roles_and_declared_files(tmp_path):
    names = ["acq.hdr", "acq_1.mib", "acq_2.mib"]
    roles = assign_roles(names)
    assert roles == [FileRole.DATA, FileRole.COMPANION, FileRole.COMPANION]
    frames = _frames(8, seed=13)
    hdr = _write_set(tmp_path, frames, names[1:], [1, 5])
    files = [
        {"name": n, "path": str(tmp_path / n), "role": r} for n, r in zip(names, roles, strict=True)
    ]
    check_fileset(files, DataConfig())
    write_mib(tmp_path / "acq_3.mib", _frames(4, seed=14), first=9)  # not declared
    with pytest.raises(DatasetError, match=r"'acq_3.mib', which is not one of this dataset"):
        check_fileset(files, DataConfig())
    assert probe_file(hdr, DataConfig(scan_shape=(3, 4))).n_frames == 12  # the reader would


def test_raw_header_declaring_a_huge_frame_is_refused(tmp_path):
    frames = _frames(2, k=64).astype(np.uint32) % 64
    payloads = [raw_payload(f, 6, "1x1") for f in frames]
    path = write_mib(tmp_path / "h.mib", frames, depth="R64", counter=6, payloads=payloads,
                     width=4096, height=4096)  # fmt: skip
    with pytest.raises(DatasetError, match=r"truncated or mixed Merlin file: \d+ bytes is 0 "):
        probe_file(path, DataConfig())
