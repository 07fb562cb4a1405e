"""Datasets made of several files: the role of each file, and the checks that keep a reader
inside the dataset's own files.

A dataset is a set of files in one folder, each with a role:

- ``data``: the file the readers open (HDF5/EMD, .npy, zarr, Merlin .mib, a DECTRIS
  ``<series>_master.h5``, an EMPAD ``.xml``, TIFF, DM3/DM4; the ``<stem>.hdr`` of a
  multi-file Merlin acquisition). A dataset has exactly one.
- ``header``: a file the data file's reader finds beside it by name and reads too. Today: the
  Merlin acquisition header, ``<stem>.hdr`` (or ``.HDR``) beside ``<stem>.mib``, exactly the
  name :func:`icgd_core.io.mib.paired_files` looks for in the same folder.
- ``companion``: a file kept with the dataset. No reader opens one, except the data files of a
  DECTRIS master (``<series>_data_00000N.h5`` beside ``<series>_master.h5``), which its reader
  opens through the master's links (:mod:`icgd_core.io.dectris`), the ``.raw`` an EMPAD
  ``.xml`` names (:mod:`icgd_core.io.empad`), and the ``<stem>*.mib`` of a multi-file Merlin
  acquisition opened through its ``.hdr`` (:mod:`icgd_core.io.mib_reader`): those are inferred
  as companions; any other companion is given by the uploader only.

:func:`assign_roles` gives every declared file its role from the uploader's roles and the
names (before a byte is uploaded); a file that would play no role, two data files, a header
that its data file's reader would not pair, or a companion the reader *would* read as a header,
is a :class:`FileSetError` naming the file. :func:`check_fileset` checks the bytes once they
are there (the header is a Merlin header, the data file's reader pairs exactly the declared
header and nothing else, every data file a DECTRIS master links to and the .raw an EMPAD .xml
names are declared companions), so that nothing outside the dataset's declared files is ever
read.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePosixPath
from typing import Any

from icgd_core.config import DataConfig, DataFormat
from icgd_core.io._reader_format import ReaderFormat
from icgd_core.io.dectris import is_master_name, series_data_name
from icgd_core.io.errors import DatasetError

__all__ = [
    "DATA_SUFFIXES",
    "FileRole",
    "FileSetError",
    "assign_roles",
    "check_fileset",
    "data_file",
    "header_name_for",
    "read_files",
]

DATA_SUFFIXES: dict[str, DataFormat | ReaderFormat] = {
    ".h5": DataFormat.HDF5,
    ".hdf5": DataFormat.HDF5,
    ".hdf": DataFormat.HDF5,
    ".emd": DataFormat.HDF5,
    ".nxs": DataFormat.HDF5,
    ".npy": DataFormat.NPY,
    ".zarr": DataFormat.ZARR,
    ".mib": DataFormat.MIB,
    ".tif": ReaderFormat.TIFF,
    ".tiff": ReaderFormat.TIFF,
    ".dm3": ReaderFormat.DM,
    ".dm4": ReaderFormat.DM,
}
"""File name suffixes (lower-case) that name a data file, and the format they suggest."""
_HEADER_SUFFIX = ".hdr"
_EMPAD_XML, _EMPAD_RAW = ".xml", ".raw"
# The suffixes `icgd_core.io.mib._beside` tries, in its order: the pairing is by exact name.
_HEADER_SPELLINGS = (".hdr", ".HDR")
_MIB_SPELLINGS = (".mib", ".MIB")
_HDR_MAGIC = b"HDR"
_MAX_DATA_FILES = 1  # every format is opened through one file (a DECTRIS series: its master)


class FileRole(enum.StrEnum):
    """What one file of a dataset is for."""

    DATA = "data"
    HEADER = "header"
    COMPANION = "companion"


class FileSetError(ValueError):
    """A declared set of files whose roles do not work out; ``index`` is the file's position
    in the declaration, ``field`` the field to change (``name`` or ``role``)."""

    def __init__(self, message: str, *, index: int, field: str = "role") -> None:
        super().__init__(message)
        self.index = index
        self.field = field


def _suffix(name: str) -> str:
    return PurePosixPath(name).suffix


def _stem_with(name: str, suffix: str) -> str:
    return str(PurePosixPath(name).with_suffix(suffix))


def _is_header_name(name: str) -> bool:
    return _suffix(name).lower() == _HEADER_SUFFIX


def _data_format_by_name(name: str) -> DataFormat | ReaderFormat | None:
    return DATA_SUFFIXES.get(_suffix(name).lower())


def _is_data_name(name: str) -> bool:
    """A data file by its name: a format's suffix, or an EMPAD ``.xml``."""
    return _data_format_by_name(name) is not None or _suffix(name).lower() == _EMPAD_XML


def _set_member(hdr_name: str, name: str) -> bool:
    """Whether ``name`` is a ``<stem>*.mib`` of the Merlin ``<stem>.hdr`` ``hdr_name``: a file
    the reader reads when it opens the .hdr (:func:`icgd_core.io.mib.merlin_files`)."""
    if not _is_header_name(hdr_name) or _suffix(name).lower() != ".mib":
        return False
    stem, folder = PurePosixPath(hdr_name).stem, str(PurePosixPath(hdr_name).parent)
    return str(PurePosixPath(name).parent) == folder and PurePosixPath(name).name.startswith(stem)


def _opens_a_set(hdr_name: str, names: Sequence[str]) -> bool:
    """Whether the ``.hdr`` ``hdr_name`` is opened as a multi-file acquisition: ``names`` hold
    a ``<stem>*.mib`` other than its plain ``<stem>.mib`` (whose data file it is the header)."""
    plain = {_stem_with(hdr_name, s) for s in _MIB_SPELLINGS}
    return any(_set_member(hdr_name, n) and n not in plain for n in names)


def _merlin_set_header(names: Sequence[str], candidates: Sequence[int]) -> int | None:
    """The index of the ``.hdr`` among ``names`` whose multi-file acquisition (two or more
    ``<stem>*.mib``) every data-file candidate belongs to; none when there is no such set."""
    if len(candidates) < 2:
        return None
    for i, name in enumerate(names):
        if _is_header_name(name) and all(_set_member(name, names[j]) for j in candidates):
            return i
    return None


def _read_companion(data_name: str, name: str) -> bool:
    """Whether the reader of ``data_name`` reads the companion ``name`` (by the names): a data
    file of a DECTRIS master's series, a ``.raw`` beside an EMPAD ``.xml``, or a ``.mib`` of
    a multi-file Merlin acquisition opened through its ``.hdr``."""
    if series_data_name(data_name, name) or _set_member(data_name, name):
        return True
    return _suffix(data_name).lower() == _EMPAD_XML and _suffix(name).lower() == _EMPAD_RAW


def _may_be_mib(name: str, data_format: DataFormat) -> bool:
    """Whether the reader may open ``name`` as a Merlin .mib (and so pair a .hdr with it)."""
    if data_format is not DataFormat.AUTO:
        return data_format is DataFormat.MIB
    by_name = _data_format_by_name(name)
    return by_name is None or by_name is DataFormat.MIB  # unknown names: the content decides


def header_name_for(data_name: str, names: Sequence[str]) -> str | None:
    """The name among ``names`` that the Merlin reader pairs with ``data_name`` as its .hdr
    (``<stem>.hdr``, else ``<stem>.HDR``: the names it looks for in the same folder)."""
    present = set(names)
    for suffix in _HEADER_SPELLINGS:
        candidate = _stem_with(data_name, suffix)
        if candidate != data_name and candidate in present:
            return candidate
    return None


def _format_of(value: DataFormat | str | None) -> DataFormat:
    return DataFormat(value) if value else DataFormat.AUTO


def assign_roles(
    names: Sequence[str],
    roles: Sequence[FileRole | str | None] | None = None,
    *,
    data_format: DataFormat | str | None = None,
) -> list[FileRole]:
    """The role of each of the files ``names`` (in order), from the ``roles`` the uploader gave
    (``None`` where not given) and the names; ``data_format`` is ``metadata.data.format``.

    Inferred: an HDF5/EMD/npy/zarr/mib name is the data file (a lone file is, whatever its
    name; of a DECTRIS series, the ``<series>_master.h5``); the ``.hdr`` the data file's
    reader pairs with it (same stem, same folder) is its header; the ``<series>_data_00000N.h5``
    beside a master are companions (its reader reads them). Refused (:class:`FileSetError`
    naming the file): no data file, more than one, a header no reader would read, a companion
    the reader would read as the header, a file with no role, names that differ only in case
    (the pairing is by exact name)."""
    n = len(names)
    given = [None if r is None else FileRole(r) for r in (roles or [None] * n)]
    if len(given) != n:
        raise ValueError("give one role (or None) per file")
    fmt = _format_of(data_format)
    folded: dict[str, int] = {}
    for i, name in enumerate(names):
        j = folded.setdefault(name.lower(), i)
        if j != i:
            raise FileSetError(
                f"{name!r} and {names[j]!r} differ only in case; a header is paired with its "
                "data file by exact name, so this is ambiguous: rename one of them",
                index=i,
                field="name",
            )
    data = _pick_data(names, given)
    data_name = names[data]
    if _is_header_name(data_name) and not _opens_a_set(data_name, names):
        mib = _stem_with(data_name, ".mib")
        raise FileSetError(
            f"{data_name!r} is a Merlin acquisition header, not a data file: its frames are in "
            f"{mib!r}; upload that file in the same dataset (it is the data file, the .hdr its "
            "header)",
            index=data,
        )
    partner = header_name_for(data_name, names) if _may_be_mib(data_name, fmt) else None
    out: list[FileRole] = []
    for i, (name, role) in enumerate(zip(names, given, strict=True)):
        if i == data:
            out.append(FileRole.DATA)
        elif name == partner:
            if role is FileRole.COMPANION:
                raise FileSetError(
                    f"{name!r} lies beside the data file {data_name!r} with the same stem, so "
                    "the Merlin reader reads it as its acquisition header: give it role "
                    "'header', or rename it if it belongs to another acquisition",
                    index=i,
                )
            out.append(FileRole.HEADER)
        elif role is FileRole.COMPANION:
            out.append(FileRole.COMPANION)
        elif role is None and _read_companion(data_name, name):
            out.append(FileRole.COMPANION)  # a DECTRIS series' data file, an EMPAD .raw
        elif role is FileRole.HEADER:
            raise FileSetError(
                f"{name!r} is declared the header, but no reader would read it: "
                + _header_hint(data_name, fmt),
                index=i,
            )
        else:
            raise FileSetError(
                f"{name!r} plays no role in this dataset: {_no_role_hint(name, data_name, fmt)}; "
                "remove it, or declare it with role 'companion' to keep it with the dataset "
                "(no reader opens a companion)",
                index=i,
            )
    return out


def _header_hint(data_name: str, fmt: DataFormat) -> str:
    if not _may_be_mib(data_name, fmt):
        return f"only a Merlin .mib has a header, and the data file {data_name!r} is not one"
    return (
        f"the header of {data_name!r} must be named {_stem_with(data_name, '.hdr')!r} (same "
        "stem, in the same dataset)"
    )


def _no_role_hint(name: str, data_name: str, fmt: DataFormat) -> str:
    if _is_header_name(name):
        mibs = " or ".join(repr(_stem_with(name, s)) for s in _MIB_SPELLINGS)
        if not _may_be_mib(data_name, fmt):
            return (
                f"it is a Merlin .hdr, but the data file {data_name!r} is not a Merlin .mib "
                "(a .hdr is read only beside its .mib)"
            )
        return (
            f"it is a Merlin .hdr, but the data file is {data_name!r}; a .hdr is read only "
            f"beside the .mib of the same stem ({mibs})"
        )
    if _data_format_by_name(name) is not None:
        return (
            f"it is a second data file besides {data_name!r}, and a dataset is read from one "
            "data file"
        )
    return f"it is neither the data file ({data_name!r}) nor its header"


def _pick_data(names: Sequence[str], given: Sequence[FileRole | None]) -> int:
    explicit = [i for i, r in enumerate(given) if r is FileRole.DATA]
    if len(explicit) > _MAX_DATA_FILES:
        first, second = (names[i] for i in explicit[:2])
        raise FileSetError(
            f"{second!r} is declared a data file, and so is {first!r}; a dataset is read from "
            "exactly one data file: give the others role 'companion', or upload them as "
            "separate datasets",
            index=explicit[1],
        )
    if explicit:
        return explicit[0]
    open_ = [i for i, r in enumerate(given) if r is None]
    if len(names) == 1 and open_:
        return 0  # a lone file is the data file, whatever its name (data.format may say)
    candidates = [i for i in open_ if _is_data_name(names[i])]
    masters = [i for i in candidates if is_master_name(names[i])]
    merlin_set = _merlin_set_header(names, candidates)
    if merlin_set is not None and given[merlin_set] is None:
        return merlin_set  # a multi-file Merlin acquisition: the .hdr is opened, the .mib read
    if len(candidates) > _MAX_DATA_FILES and len(masters) == 1:
        return masters[0]  # a DECTRIS series: the master is opened, its data files are companions
    if len(candidates) > _MAX_DATA_FILES:
        first, second = (names[i] for i in candidates[:2])
        raise FileSetError(
            f"{first!r} and {second!r} are both data files by their names; a dataset is read "
            "from exactly one: give the one holding the patterns role 'data' and the others "
            "role 'companion', or upload them as separate datasets",
            index=candidates[1],
        )
    if candidates:
        return candidates[0]
    unnamed = [i for i in open_ if not _is_header_name(names[i])]
    if len(unnamed) == 1:
        return unnamed[0]  # the one file that is neither a header nor a companion
    index = open_[0] if open_ else 0
    if open_ and _is_header_name(names[index]):
        name = names[index]
        mib = _stem_with(name, ".mib")
        raise FileSetError(
            f"{name!r} is a Merlin acquisition header; its frames are in {mib!r} (same stem), "
            "which this dataset does not declare: add the .mib to the files",
            index=index,
        )
    raise FileSetError(
        "no file is the data file: none is HDF5/EMD (.h5, .emd, ...), .npy, zarr, Merlin "
        ".mib, TIFF or DM3/DM4 by its name; give the file that holds the patterns role 'data'",
        index=index,
    )


def data_file(files: Sequence[Mapping[str, Any]]) -> Mapping[str, Any]:
    """The entry of the data file among a dataset record's ``files``: the one with role
    ``data``, else (a record written before roles existed) the first."""
    if not files:
        raise DatasetError("the dataset has no files; upload them again")
    for entry in files:
        if entry.get("role") == FileRole.DATA:
            return entry
    if any(entry.get("role") for entry in files):
        raise DatasetError("the dataset has no data file; create it again")
    return files[0]


def read_files(files: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The entries the readers open: the data file, its header, and the companions that are
    the data files of a DECTRIS master's series or the .raw beside an EMPAD .xml (by name); not
    the other companions."""
    roles = [entry.get("role") for entry in files]
    if not any(roles):
        return [data_file(files)]
    data_name = str(data_file(files)["name"])
    return [
        e
        for e in files
        if e.get("role") in (FileRole.DATA, FileRole.HEADER)
        or (e.get("role") == FileRole.COMPANION and _read_companion(data_name, str(e["name"])))
    ]


def _same(a: str | Path, b: str | Path) -> bool:
    return Path(a).resolve() == Path(b).resolve()


def check_fileset(files: Sequence[Mapping[str, Any]], data: DataConfig) -> None:
    """Check the files of a dataset (record entries ``{name, path, role}``) before a reader
    opens them: each header holds a Merlin acquisition header, the data file's reader
    pairs exactly its declared header (none when none is declared) and no other file, and every
    data file a DECTRIS master links to is one of the dataset's companions, so that nothing
    outside the dataset's files is read. A record without roles (written before
    roles existed) is left as it is. Messages name the files as the uploader does; raises
    :class:`DatasetError`."""
    if not any(entry.get("role") for entry in files):
        return
    from icgd_core.io.mib import merlin_files
    from icgd_core.io.probe_file import detect_format

    entry = data_file(files)
    name, path = str(entry["name"]), str(entry["path"])
    headers = [e for e in files if e.get("role") == FileRole.HEADER]
    for header in headers:
        try:
            with open(header["path"], "rb") as fh:
                head = fh.read(len(_HDR_MAGIC))
        except OSError as exc:
            raise DatasetError(
                f"{header['name']!r}: the header cannot be read ({exc.strerror}); upload it again",
                path=header["name"],
            ) from exc
        if head != _HDR_MAGIC:
            raise DatasetError(
                f"{header['name']!r} does not start with 'HDR' (found {head!r}): it is not a "
                f"Merlin acquisition header, so it cannot be the header of {name!r}; remove it, "
                "or declare it with role 'companion'",
                path=header["name"],
            )
    fmt: DataFormat | ReaderFormat = data.format
    if fmt is DataFormat.AUTO:
        try:
            fmt = detect_format(path)
        except DatasetError:
            fmt = DataFormat.AUTO  # the probe names what is wrong with the data file itself
    paired = None
    if fmt is DataFormat.MIB:
        mibs, paired = merlin_files(path)
        if paired is not None and _same(paired, path):  # the .hdr of a multi-file acquisition
            paired = None
            for mib in mibs:
                _declared_companion(
                    files, entry, mib, "the Merlin acquisition header names the frames file"
                )
    if fmt is DataFormat.HDF5:
        _check_master_links(files, entry, data)
    if fmt == "empad":
        _check_empad_raw(files, entry)
    if paired is not None and not any(_same(paired, e["path"]) for e in headers):
        raise DatasetError(
            f"{name!r}: the Merlin reader would read {paired.name!r} beside it as its header, "
            "which is not a header of this dataset; declare it with role 'header'",
            path=name,
        )
    for header in headers:
        if paired is None or not _same(paired, header["path"]):
            what = "is not a Merlin .mib" if fmt is not DataFormat.MIB else "pairs no header"
            raise DatasetError(
                f"{header['name']!r} is declared the header of {name!r}, but {name!r} {what} "
                f"(format {fmt.value} by its content), so the header would never be read; "
                "remove it, or declare it with role 'companion'",
                path=header["name"],
            )


def _declared_companion(
    files: Sequence[Mapping[str, Any]], entry: Mapping[str, Any], target: Path, what: str
) -> None:
    name = str(entry["name"])
    declared = [e for e in files if _same(target, e["path"])]
    if not declared or declared[0] is entry:
        raise DatasetError(
            f"{name!r}: {what} {target.name!r}, which is not one of this dataset's files; "
            "upload it in the same dataset (it is a companion that the reader reads)",
            path=name,
        )
    if declared[0].get("role") != FileRole.COMPANION:
        raise DatasetError(
            f"{declared[0]['name']!r} is read by the reader of {name!r} ({what} it); declare "
            "it with role 'companion'",
            path=str(declared[0]["name"]),
        )


def _check_empad_raw(files: Sequence[Mapping[str, Any]], entry: Mapping[str, Any]) -> None:
    """The ``.raw`` the EMPAD ``.xml`` ``entry`` names is a declared companion beside it."""
    from icgd_core.io.empad import read_empad_xml

    parsed = read_empad_xml(str(entry["path"]))
    target = Path(str(entry["path"])).parent / parsed.raw_filename
    _declared_companion(files, entry, target, "the EMPAD .xml names the frames file")


def _check_master_links(
    files: Sequence[Mapping[str, Any]], entry: Mapping[str, Any], data: DataConfig
) -> None:
    """Every data file the DECTRIS master ``entry`` links to (when the reader reads it as a
    master) is a declared companion in the master's folder."""
    from icgd_core.io.dectris import reader_links

    path = str(entry["path"])
    try:
        links = reader_links(path, data)
    except DatasetError:
        raise
    except OSError:
        return  # not readable as HDF5: the probe names what is wrong with the data file itself
    for link in links or ():
        if link.file_name is not None:
            target = Path(path).parent / link.file_name
            _declared_companion(
                files, entry, target, f"the DECTRIS master links '{link.name}' to the data file"
            )
