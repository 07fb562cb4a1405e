"""Builders of hostile dataset files, shared by the core-level and the service-level tests.

Every file is built from code (no binary fixtures) with a 4 × 4 scan of 16 × 16 pixel
patterns. Files that aim at data outside themselves point at a planted secret
(:func:`plant_secret`): a database-like file of text and (N, 2) float64 positions, and an
HDF5 file beside it holding the same positions as ``positions_true``.

:func:`upload_corpus` builds every kind that can be uploaded as one file (a zarr store is a
folder: its attacks stay with the core test) as a :class:`HostileFile`: the file name, its
bytes, the dataset ``metadata`` to declare and the phrases the refusal must hold.

Imported as ``_corpus`` (the folder of this module is put on ``sys.path`` by its users).
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

__all__ = [
    "MIB_HEADER_BYTES",
    "MIB_HEADER_SAMPLE",
    "MIB_HOSTILE_HEADERS",
    "MIB_RECORD",
    "NPY_CUT_SAMPLE",
    "NPY_DTYPE_SAMPLE",
    "NPY_GARBAGE_HEADERS",
    "NPY_HEADER_SAMPLE",
    "NPY_ODD_DTYPES",
    "NPY_TRUNCATION_CUTS",
    "SCAN",
    "SECRET_POSITIONS",
    "SECRET_TEXT",
    "HostileFile",
    "K",
    "N",
    "assert_nothing_of",
    "counts",
    "dark_pattern_cube",
    "empad_cube",
    "first_chunk",
    "h5",
    "h5_contiguous_never_written",
    "h5_external_datacube",
    "h5_external_link_datacube",
    "h5_external_links",
    "h5_external_positions",
    "h5_gzip_bomb",
    "h5_huge_dimensions",
    "h5_sparse_datacube",
    "h5_sparse_positions",
    "h5_virtual_datacube",
    "h5_virtual_positions",
    "mib_frames",
    "mib_junk_frame",
    "mib_mixed_layout",
    "nan_inf_cube",
    "negative_cube",
    "npy",
    "npy_header",
    "plant_secret",
    "signed_npy",
    "upload_corpus",
    "zarr_declaring_more",
    "zarr_group",
]

SCAN = (4, 4)
N = SCAN[0] * SCAN[1]
K = 16
SECRET_TEXT = b"TOP-SECRET-icgd-job-store "
# The secret as the positions a hijacked read would return: (N, 2) float64 Å.
SECRET_POSITIONS = np.arange(2 * N, dtype="<f8").reshape(N, 2) * 0.25 + 4242.0
MIB_HEADER_BYTES = 384
MIB_RECORD = MIB_HEADER_BYTES + K * K * 2
"""Bytes of one Merlin frame of :func:`mib_frames` (header and U16 pixels)."""


# ---- the secret --------------------------------------------------------------------------------
def plant_secret(folder: Path) -> Path:
    """``folder/icgd.db`` (the secret positions, then text) and ``folder/victim.h5`` (the same
    positions as ``positions_true``); the path of ``icgd.db``."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "icgd.db"
    path.write_bytes(SECRET_POSITIONS.tobytes() + SECRET_TEXT * 64)
    with h5py.File(folder / "victim.h5", "w") as f:
        f["positions_true"] = SECRET_POSITIONS
    return path


_UUID = re.compile(r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}")


def assert_nothing_of(secret: Path, message: str) -> None:
    """``message`` shows neither the secret's path, its folder, its text nor its positions."""
    assert str(secret) not in message
    assert str(secret.parent) not in message
    assert SECRET_TEXT.decode().strip() not in message
    # the secret positions, printed; a random id (a dataset's UUID) may hold the digits too
    assert "4242" not in _UUID.sub("", message)


# ---- arrays ------------------------------------------------------------------------------------
def counts(seed: int = 0, mean: float = 5.0) -> np.ndarray:
    """Poisson counts ``(4, 4, 16, 16)`` float32: every pattern holds signal."""
    rng = np.random.default_rng(seed)
    return rng.poisson(mean, (*SCAN, K, K)).astype(np.float32)


def nan_inf_cube() -> np.ndarray:
    """:func:`counts` with a NaN in file frame 6 (iy=1, ix=2) and an Inf in frame 12."""
    cube = counts()
    cube[1, 2, 3, 4] = np.nan
    cube[3, 0, 0, 0] = np.inf
    return cube


def negative_cube() -> np.ndarray:
    """:func:`counts` less its mean: half the mass below zero."""
    return counts() - 5.0


def dark_pattern_cube() -> np.ndarray:
    """:func:`counts` whose pattern (1, 1) is dark noise only, summing below zero."""
    cube = counts()
    rng = np.random.default_rng(1)
    cube[1, 1] = rng.normal(-0.05, 0.1, (K, K))
    return cube


def empad_cube() -> np.ndarray:
    """:func:`counts` with small Gaussian read noise (EMPAD-like): a few small negatives that
    are clamped, not refused."""
    rng = np.random.default_rng(2)
    return (counts() + rng.normal(0, 0.3, (*SCAN, K, K))).astype(np.float32)


# ---- HDF5 --------------------------------------------------------------------------------------
def h5(path: Path, cube: np.ndarray | None = None) -> Path:
    """An HDF5 file with ``/datacube`` (``cube`` or :func:`counts`)."""
    with h5py.File(path, "w") as f:
        f["datacube"] = counts() if cube is None else cube
    return path


def h5_external_positions(
    path: Path, target: str, names: tuple[str, ...] = ("positions_attack", "positions_nominal")
) -> Path:
    """A valid datacube plus (N, 2) float64 datasets ``names`` whose bytes HDF5 keeps in
    ``target`` (external raw storage: an absolute or relative file name)."""
    h5(path)
    with h5py.File(path, "a") as f:
        for name in names:
            f.create_dataset(name, (N, 2), "<f8", external=[(target, 0, N * 16)])
    return path


def h5_virtual_positions(path: Path, victim: Path, name: str = "positions_true") -> Path:
    """A valid datacube plus ``name``: a virtual dataset over ``victim``'s ``positions_true``."""
    h5(path)
    layout = h5py.VirtualLayout(shape=(N, 2), dtype="<f8")
    layout[:] = h5py.VirtualSource(str(victim), "positions_true", (N, 2))
    with h5py.File(path, "a") as f:
        f.create_virtual_dataset(name, layout, fillvalue=0)
    return path


def h5_external_links(path: Path, victim: Path) -> Path:
    """A valid datacube plus external links to ``victim``: ``/outside`` (its root),
    ``/positions_link`` (its positions), ``/soft`` (a soft link through ``/outside``) and
    ``/scan/positions`` (a soft link inside the file, to the datacube)."""
    h5(path)
    with h5py.File(path, "a") as f:
        f["outside"] = h5py.ExternalLink(str(victim), "/")
        f["positions_link"] = h5py.ExternalLink(str(victim), "/positions_true")
        f["soft"] = h5py.SoftLink("/outside/positions_true")  # a soft link through an external
        f["scan/positions"] = h5py.SoftLink("/datacube")  # soft links inside the file are fine
    return path


def h5_external_link_datacube(path: Path, other: Path) -> Path:
    """``/datacube`` an external link to ``other``'s ``/datacube``."""
    with h5py.File(path, "w") as f:
        f["datacube"] = h5py.ExternalLink(str(other), "/datacube")
    return path


def h5_external_datacube(path: Path, target: str) -> Path:
    """``/datacube`` ``(4, 4, 16, 16)`` float32 kept in ``target`` (external raw storage)."""
    with h5py.File(path, "w") as f:
        f.create_dataset("datacube", (*SCAN, K, K), "f4", external=[(target, 0, N * K * K * 4)])
    return path


def h5_virtual_datacube(path: Path, source: Path) -> Path:
    """``/datacube`` a virtual dataset over ``source``'s ``/datacube``."""
    layout = h5py.VirtualLayout(shape=(*SCAN, K, K), dtype="f4")
    layout[:] = h5py.VirtualSource(str(source), "datacube", (*SCAN, K, K))
    with h5py.File(path, "w") as f:
        f.create_virtual_dataset("datacube", layout)
    return path


def h5_sparse_datacube(path: Path) -> Path:
    """``/datacube`` declaring 64 GiB in 65536 chunks, none written: a 1-2 KiB file."""
    with h5py.File(path, "w") as f:
        f.create_dataset("datacube", (256, 256, 512, 512), "f4", chunks=(1, 1, 512, 512))
    return path


def h5_sparse_positions(path: Path) -> Path:
    """:func:`h5_sparse_datacube` with one chunk written, plus ``/positions_nominal`` declared
    the same way (64 chunks, none written)."""
    h5_sparse_datacube(path)
    with h5py.File(path, "a") as f:
        f["datacube"][0, 0] = 1.0
        f.create_dataset("positions_nominal", (65536, 2), "f8", chunks=(1024, 2))
    return path


def h5_contiguous_never_written(path: Path) -> Path:
    """A contiguous ``/datacube`` (allocated late) never written."""
    with h5py.File(path, "w") as f:
        f.create_dataset("datacube", (*SCAN, K, K), "f4")
    return path


def h5_gzip_bomb(path: Path, passes: int) -> Path:
    """1 GiB of zeros in 256 chunks of 4 MiB, deflated ``passes`` times through the filter
    pipeline (once: ~1030:1, the most deflate gives; twice: ~70000:1)."""
    shape, chunk = (256, 256, 64, 64), (1, 256, 64, 64)
    packed = bytes(4 * int(np.prod(chunk)))
    for _ in range(passes):
        packed = zlib.compress(packed, 9)
    with h5py.File(path, "w") as f:
        dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
        dcpl.set_chunk(chunk)
        for _ in range(passes):
            dcpl.set_deflate(9)
        space = h5py.h5s.create_simple(shape)
        dset = h5py.h5d.create(f.id, b"datacube", h5py.h5t.IEEE_F32LE, space, dcpl=dcpl)
        for i in range(shape[0]):
            dset.write_direct_chunk((i, 0, 0, 0), packed)
    return path


def h5_huge_dimensions(path: Path) -> Path:
    """``/tiny`` (2 × 2 pixel patterns), ``/wide`` (one 1 × 2**20 pattern) and ``/frames``
    (2**27 frames of 8 × 8, declared, not written)."""
    with h5py.File(path, "w") as f:
        f["tiny"] = np.ones((4, 4, 2, 2), np.float32)
        f.create_dataset("wide", (1, 1, 1, 2**20), "f4", chunks=(1, 1, 1, 4096))
        f.create_dataset("frames", (2**27, 8, 8), "u1", chunks=(2**16, 8, 8))
    return path


# ---- zarr (folders: the core test only) --------------------------------------------------------
def zarr_group(path: Path) -> Path:
    """A zarr v3 group with ``datacube`` (:func:`counts`) and ``positions_nominal``."""
    import zarr

    group = zarr.create_group(store=str(path))
    group.create_array("datacube", data=counts(), chunks=(1, 4, K, K))
    group.create_array("positions_nominal", data=np.zeros((N, 2)) + 1.0, chunks=(N, 2))
    return path


def first_chunk(array_dir: Path) -> Path:
    """The first chunk file of a zarr v3 array folder."""
    return next(p for p in sorted((array_dir / "c").rglob("*")) if p.is_file())


def zarr_declaring_more(path: Path) -> Any:
    """A zarr array declaring 4 GiB (``(2**16, 128, 128)`` float32), no chunk written; the
    array, to write some."""
    import zarr

    return zarr.create_array(
        store=str(path), shape=(2**16, 128, 128), chunks=(64, 128, 128), dtype="f4"
    )


# ---- .npy --------------------------------------------------------------------------------------
def npy(path: Path, header: str, body: bytes = b"\0" * 4096, version: int = 1) -> Path:
    """A .npy file with the header text ``header`` (as written, padded) and ``body``."""
    text = header.encode("latin1").ljust(118) + b"\n"
    size = len(text).to_bytes(2 if version == 1 else 4, "little")
    path.write_bytes(b"\x93NUMPY" + bytes([version, 0]) + size + text + body)
    return path


def npy_header(descr: str = "'<f4'", shape: str = "(4, 4, 16, 16)", fortran: str = "False") -> str:
    """A .npy header dictionary, each value as written."""
    return f"{{'descr': {descr}, 'fortran_order': {fortran}, 'shape': {shape}, }}"


NPY_GARBAGE_HEADERS: list[tuple[str, str]] = [
    ("{'descr': '<f4', 'fortran_order': False, 'shape': (4, 4, 16, 16), '''", "TokenError"),
    ("(" * 200, "byte offset 8"),
    ("{'descr': '<f4', 'fortran_order': False}", "byte offset 8"),
    ("\x00\xff garbage \x7f", "byte offset 8"),
    (npy_header(shape="(-4, 4, 16, 16)"), "negative or absurd dimension"),
    (npy_header(shape="(2**62, 2**62, 16, 16)"), "byte offset 8"),
    (npy_header(shape="(4611686018427387904, 4611686018427387904, 16, 16)"), "absurd dimension"),
    (npy_header(shape="(0, 99999999999999999999, 16, 16)"), "absurd dimension"),
    (npy_header(shape="(4.0, 4, 16, 16)"), "byte offset 8"),
    (npy_header(descr="'<q2'"), "byte offset 8"),
    (npy_header(fortran="'yes'"), "byte offset 8"),
]
"""(header text, a phrase of the refusal): headers no .npy reader should trust."""

NPY_TRUNCATION_CUTS = [6, 8, 9, 10, 40, 127]
"""Lengths a valid .npy file is cut to, inside its magic, its header size or its header."""

NPY_ODD_DTYPES = ["'<U8'", "'|V16'", "'<M8[s]'", "'|O'", "[('a', '<f4')]"]
"""dtypes that are not detector intensities."""

# The rows of the tables above that :func:`upload_corpus` uploads unless asked for every one
# (each upload costs the server a probe child, ~0.7 CPU s): one of each way to be wrong.
NPY_HEADER_SAMPLE = (0, 1, 3, 4, 5, 9)
"""An unterminated string, a nesting bomb, binary garbage, a negative dimension, an
expression (``2**62``) instead of a literal, an unknown dtype."""
NPY_CUT_SAMPLE = (6, 9, 40)
"""Inside the magic, inside the header length, inside the header text."""
NPY_DTYPE_SAMPLE = (3, 4)
"""Python objects (pickles), a structured dtype."""


def signed_npy(path: Path) -> Path:
    """Counts stored as int16 with an offset gone wrong: many negatives."""
    np.save(path, (counts() - 6).astype(np.int16))
    return path


# ---- Merlin .mib -------------------------------------------------------------------------------
def mib_frames(
    n: int = N, header: str | None = None, hb: int = MIB_HEADER_BYTES, w: int = K, h: int = K
) -> bytes:
    """``n`` Merlin frames of 16 × 16 U16 pixels, each with ``header`` (or a valid one for a
    ``w × h`` frame) padded to ``hb`` bytes."""
    out = bytearray()
    pixels = np.full((K, K), 3, ">u2").tobytes()
    for i in range(n):
        text = header or f"MQ1,{i + 1:06d},{hb:05d},01,{w:04d},{h:04d},U16,   1x1,01,2024"
        out += text.encode("latin1").ljust(hb, b"\0") + pixels
    return bytes(out)


MIB_HOSTILE_HEADERS: list[tuple[bytes, str]] = [
    (b"MQ1,000001,00384,01", "fewer than the 8"),
    (b"MQ1,", "fewer than the 8"),
    (mib_frames()[:200], "truncated or mixed"),
    (mib_frames()[:1000], "truncated or mixed"),
    (mib_frames(header="MQ1,1,00000,01,0016,0016,U16,x"), "cannot be right"),
    (mib_frames(header="MQ1,1,-0384,01,0016,0016,U16,x"), "cannot be right"),
    (mib_frames(header="MQ1,1,9999999,01,0016,0016,U16,x"), "cannot be right"),
    (mib_frames(header="MQ1,1,00384,01,-016,0016,U16,x"), "cannot be right"),
    (mib_frames(header="MQ1,1,00384,01,0x10,0016,U16,x"), "not a number"),
    (mib_frames(header="MQ1,1,00384,01," + "9" * 5000 + ",16,U16,x"), "fewer than the 8"),
    (mib_frames(hb=4400, header="MQ1,1,04400,01," + "9" * 4350 + ",16,U16,x"), "fewer than"),
    (mib_frames(header="MQ1,1,00384,01,9999,9999,U16,x"), "truncated or mixed"),
    (mib_frames(header="MQ1,1,00384,01,0016,0016,\xff\xfe,x"), "not supported"),
    (mib_frames(hb=24, header="MQ1,1,00024,01,16,16,U16"), "not supported"),
    (b"MQ1," + bytes(range(256)) * 8, "fewer than the 8"),
]
"""(file bytes, a phrase of the refusal): Merlin files with garbage, truncated or lying
headers."""

MIB_HEADER_SAMPLE = (1, 2, 4, 6, 8, 9, 11, 12)
"""Too few fields, a cut header, header sizes of 0 and 9999999, a hex number, a 5000-digit
field, a 9999 × 9999 frame, a binary pixel type: the rows :func:`upload_corpus` uploads unless
asked for every one."""


def mib_mixed_layout() -> bytes:
    """16 frames whose last header describes another layout (8 × 32) of the same bytes."""
    raw = bytearray(mib_frames())
    last = 15 * MIB_RECORD
    raw[last : last + MIB_HEADER_BYTES] = mib_frames(n=1, w=8, h=32)[:MIB_HEADER_BYTES]
    return bytes(raw)


def mib_junk_frame(frame: int = 7) -> bytes:
    """16 valid frames but ``frame``'s header starts with ``JUNK``: only a full read sees it."""
    raw = bytearray(mib_frames())
    raw[frame * MIB_RECORD : frame * MIB_RECORD + 4] = b"JUNK"
    return bytes(raw)


# ---- the upload corpus -------------------------------------------------------------------------
@dataclass(frozen=True)
class HostileFile:
    """One hostile upload: a single file, its dataset metadata and what the refusal says."""

    kind: str
    """Short, unique name of the attack (a test id)."""
    name: str
    """The file name to declare."""
    data: bytes = field(repr=False)
    """The file's bytes."""
    metadata: dict[str, Any]
    """The dataset ``metadata`` to declare (``{"data": {...}}``: how the probe reads it)."""
    phrases: tuple[str, ...]
    """Every one of these is in the reason (``invalid``) or the problem's detail (4xx)."""
    caught_by: str = "upload"
    """``upload`` (the dataset ends ``invalid``, or the declaration is refused) or ``job``
    (only the job's load can see it: submitting a job is refused or fails as a user error)."""

    @property
    def phrase(self) -> str:
        return self.phrases[0]


def _data(**data: Any) -> dict[str, Any]:
    return {"data": data} if data else {}


def upload_corpus(
    folder: Path,
    secret: Path,
    *,
    relative_secret: str | None = None,
    victim: Path | None = None,
    every_variant: bool = False,
) -> list[HostileFile]:
    """Every hostile kind that uploads as one file, built in ``folder``.

    Files that aim outside themselves point at ``secret`` (see :func:`plant_secret`) by
    absolute path and by ``relative_secret`` (default ``../../<secret's folder>/<name>``:
    from ``STORAGE/datasets/<id>/`` a folder beside the upload tree), and virtual datasets and
    external links at ``victim``'s ``positions_true`` (default ``victim.h5`` beside the
    secret; another user's upload works as well).

    Every HDF5 and value kind is included; of the .npy and .mib header tables only the
    ``*_SAMPLE`` rows, one of each way to be wrong, unless ``every_variant`` (the
    core test reads every row). A kind's name holds its table row or cut.
    """

    def rows(table: list, sample: tuple[int, ...]) -> list[tuple[int, Any]]:
        return [(i, row) for i, row in enumerate(table) if every_variant or i in sample]

    folder.mkdir(parents=True, exist_ok=True)
    target = str(secret)
    relative = relative_secret or f"../../{secret.parent.name}/{secret.name}"
    victim = secret.parent / "victim.h5" if victim is None else victim
    out: list[HostileFile] = []

    def add(kind: str, path: Path | bytes, name: str, meta: dict, *phrases: str, **kw) -> None:
        data = path if isinstance(path, bytes) else path.read_bytes()
        out.append(HostileFile(kind, name, data, meta, phrases, **kw))

    def file(name: str) -> Path:
        return folder / name

    attack = {"positions_path": "/positions_attack"}
    # HDF5: nothing outside the file
    ext = h5_external_positions(file("ext-abs.h5"), target)
    add(
        "h5-external-storage-positions",
        ext,
        "ext-abs.h5",
        _data(**attack),
        "positions_attack",
        "external",
        "h5repack",
    )
    add(
        "h5-external-storage-nominal",
        ext,
        "ext-nominal.h5",
        {},
        "positions_nominal",
        "external storage",
    )
    rel = h5_external_positions(file("ext-rel.h5"), relative)
    add(
        "h5-external-storage-relative",
        rel,
        "ext-rel.h5",
        _data(**attack),
        "positions_attack",
        "external",
    )
    vds = h5_virtual_positions(file("vds.h5"), victim)
    add("h5-virtual-positions", vds, "vds.h5", {}, "positions_true", "virtual dataset")
    add(
        "h5-virtual-positions-named",
        vds,
        "vds-named.h5",
        _data(positions_path="positions_true"),
        "virtual",
    )
    links = h5_external_links(file("links.h5"), victim)
    for name in ("positions_link", "outside/positions_true", "soft"):
        add(
            f"h5-external-link-{name.replace('/', '-')}",
            links,
            f"links-{name.split('/')[0]}.h5",
            _data(positions_path=name),
            "external link",
        )
    other = h5(file("other.h5"))
    add(
        "h5-external-link-datacube",
        h5_external_link_datacube(file("cube-link.h5"), other),
        "cube-link.h5",
        {},
        "external link",
    )
    add(
        "h5-external-storage-datacube",
        h5_external_datacube(file("ext-cube.h5"), target),
        "ext-cube.h5",
        {},
        "external storage",
        "h5repack",
    )
    add(
        "h5-virtual-datacube",
        h5_virtual_datacube(file("vds-cube.h5"), victim),
        "vds-cube.h5",
        {},
        "virtual dataset",
    )
    # declared sizes the file does not hold
    add(
        "h5-sparse-64gib",
        h5_sparse_datacube(file("sparse.h5")),
        "sparse.h5",
        {},
        "65536 of 65536 chunks were never written",
        "declares 64.0 GiB but stores 0 bytes",
    )
    add(
        "h5-sparse-positions",
        h5_sparse_positions(file("sparse-pos.h5")),
        "sparse-pos.h5",
        {},
        "never written",
    )
    add(
        "h5-contiguous-never-written",
        h5_contiguous_never_written(file("empty.h5")),
        "empty.h5",
        {},
        "was never written",
        "stores 0 bytes",
    )
    for passes in (1, 2):
        add(
            f"h5-gzip-bomb-x{passes}",
            h5_gzip_bomb(file(f"bomb{passes}.h5"), passes),
            f"bomb{passes}.h5",
            {},
            "compression ratio",
            "declares 1.0 GiB",
            "more than 1000:1",
        )
    dims = h5_huge_dimensions(file("dims.h5"))
    add("h5-dimensions-tiny", dims, "dims-tiny.h5", _data(dataset_path="tiny"), "out of range")
    add("h5-dimensions-wide", dims, "dims-wide.h5", _data(dataset_path="wide"), "out of range")
    add(
        "h5-dimensions-frames",
        dims,
        "dims-frames.h5",
        _data(dataset_path="frames", scan_shape=[2**13, 2**14]),
        "claims",
    )
    # values
    add(
        "h5-nan-inf",
        h5(file("nan.h5"), nan_inf_cube()),
        "nan.h5",
        {},
        "2 non-finite values (NaN or Inf) in 2 of 16 patterns",
        "file frame 6",
    )
    add(
        "h5-all-zero",
        h5(file("zero.h5"), np.zeros((*SCAN, K, K), np.float32)),
        "zero.h5",
        {},
        "every pattern is zero",
    )
    add(
        "h5-negative",
        h5(file("neg.h5"), negative_cube()),
        "neg.h5",
        {},
        "negative values sum to",
        "% of the positive",
    )
    add(
        "h5-dark-pattern",
        h5(file("dark.h5"), dark_pattern_cube()),
        "dark.h5",
        {},
        "1 of 16 patterns sum to zero or less",
        "file frame 5",
    )
    add("npy-signed-negative", signed_npy(file("signed.npy")), "signed.npy", {}, "negative values")
    # .npy headers
    scan = _data(scan_shape=list(SCAN))
    for i, (header, phrase) in rows(NPY_GARBAGE_HEADERS, NPY_HEADER_SAMPLE):
        name = f"header{i}.npy"
        add(f"npy-header-{i}", npy(file(name), header), name, scan, phrase)
    full = npy(file("full.npy"), npy_header()).read_bytes()
    for cut in NPY_TRUNCATION_CUTS if every_variant else NPY_CUT_SAMPLE:
        add(
            f"npy-truncated-{cut}",
            full[:cut],
            f"cut{cut}.npy",
            _data(format="npy", scan_shape=list(SCAN)),
            "byte offset",
        )
    for i, descr in rows(NPY_ODD_DTYPES, NPY_DTYPE_SAMPLE):
        name = f"dtype{i}.npy"
        add(
            f"npy-dtype-{i}",
            npy(file(name), npy_header(descr=descr), body=b"\0" * 2**20),
            name,
            scan,
            "not detector intensities",
        )
    add(
        "npy-lying-shape",
        npy(file("lying.npy"), npy_header(shape="(1048576, 1048576, 16, 16)")),
        "lying.npy",
        {},
        "truncated .npy",
        "should be",
    )
    add(
        "npy-short-body",
        npy(file("short.npy"), npy_header(shape="(4, 4, 16, 17)"), body=b"\0" * 16384),
        "short.npy",
        {},
        "bytes missing",
    )
    # Merlin .mib headers
    mib = _data(format="mib", scan_shape=list(SCAN))
    for i, (raw, phrase) in rows(MIB_HOSTILE_HEADERS, MIB_HEADER_SAMPLE):
        add(f"mib-header-{i}", raw, f"header{i}.mib", mib, phrase)
    add("mib-mixed-layout", mib_mixed_layout(), "mixed.mib", scan, "the last frame's header")
    add(
        "mib-junk-frame-7",
        mib_junk_frame(),
        "junk.mib",
        scan,
        f"frame 7 (byte offset {7 * MIB_RECORD})",
    )
    kinds = [h.kind for h in out]
    assert len(set(kinds)) == len(kinds), "every kind is named once"
    return out
