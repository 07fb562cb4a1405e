"""DECTRIS NeXus series (Arina, Quadro, EIGER): a ``<series>_master.h5`` and its data files.

The detector writes, per acquisition, one master file and data files of some thousand frames
each::

    <series>_master.h5
        /entry/data/data_000001 -> <series>_data_000001.h5 : /entry/data/data
        /entry/data/data_000002 -> <series>_data_000002.h5 : /entry/data/data
        /entry/instrument/beam/incident_wavelength (Å)
        /entry/instrument/detector/{x,y}_pixel_size (m), detector_distance (m), count_time,
            frame_time (s), beam_center_{x,y} (px), description, sensor_material, ...
        /entry/instrument/detector/detectorSpecific/{x,y}_pixels_in_detector, nimages,
            ntrigger, software_version, ...
    <series>_data_00000N.h5
        /entry/data/data (frames, det_y, det_x), bitshuffle-LZ4 (HDF5 filter 32008, from
            hdf5plugin); attributes image_nr_low, image_nr_high (1-based frame numbers)

``/entry/data/data_00000N`` are HDF5 external links. HDF5 never follows them itself (the master
is opened through a Python file object): the reader looks at each link, accepts it only when
its target is a plain file name (no folder, no ``..``) of a regular, non-symlinked file in the
master's own folder, and opens that file itself with the same vetting as any upload (no
external link, external storage or virtual dataset in it; declared sizes it holds; filters
that are installed). :func:`icgd_core.io.fileset.check_fileset` further checks that every
target is one of the dataset's declared files. Frames are concatenated across the data files in
the order of their numbers. A master holds no scan shape unless ``ntrigger`` > 1 triggers of
``nimages`` > 1 frames each (one trigger per scan row) say so; ``data.scan_shape`` wins.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, TypeAlias

import numpy as np
import numpy.typing as npt

from icgd_core.config import AxisOrder, DataConfig, DataFormat
from icgd_core.io._dectris_meta import (
    declared_scan_shape,
    describe_master,
    energy_from_wavelength_eV,
)
from icgd_core.io._hdf5_meta import as_number, small_attr
from icgd_core.io._hdf5_vet import check_filters, h5py_module, outside_error, vetted_object
from icgd_core.io._source import FrameSource
from icgd_core.io.errors import DatasetError
from icgd_core.io.hdf5 import HDF5_SIGNATURE, filter_error, open_file, reads_dectris_master
from icgd_core.io.layout import resolve_axis_order

if TYPE_CHECKING:  # h5py ships no type information: these name what is passed, for readers
    import h5py

    _H5Dataset: TypeAlias = h5py.Dataset  # for functions whose own `h5py` is the module at run time

__all__ = [
    "DATA_LINK",
    "MASTER_DATA_GROUP",
    "MasterLink",
    "energy_from_wavelength_eV",
    "is_master_name",
    "master_links",
    "open_dectris",
    "reader_links",
    "series_data_name",
]

MASTER_DATA_GROUP = "/entry/data"
DATA_LINK = re.compile(r"^data_(\d{6})$")
"""Names of the links in ``/entry/data`` that point at the data files."""
_MASTER_NAME = re.compile(r"^(?P<series>.+)_master\.h5$", re.IGNORECASE)
_DATA_NAME = re.compile(r"^(?P<series>.+)_data_(?P<n>\d{6})\.h5$", re.IGNORECASE)
_MAX_DATA_FILES = 100_000


def is_master_name(name: str) -> bool:
    """Whether ``name`` is a DECTRIS master file's name (``<series>_master.h5``)."""
    return _MASTER_NAME.match(name) is not None


def series_data_name(master_name: str, name: str) -> bool:
    """Whether ``name`` is a data file of the series whose master is ``master_name``
    (``<series>_data_00000N.h5`` beside ``<series>_master.h5``)."""
    m, d = _MASTER_NAME.match(master_name), _DATA_NAME.match(name)
    return m is not None and d is not None and d.group("series") == m.group("series")


@dataclass(frozen=True)
class MasterLink:
    """One ``/entry/data/data_00000N`` of a master."""

    name: str
    """The link's path in the master (``/entry/data/data_000001``)."""
    file_name: str | None
    """The data file it names (a plain name in the master's folder); none for a dataset that
    lies in the master itself."""
    object_path: str
    """The dataset in that file (``/entry/data/data``), or the link's path in the master."""


def _h5py() -> ModuleType:
    return h5py_module()


def is_master(f: h5py.File) -> bool:
    """Whether the open HDF5 file ``f`` is a DECTRIS master: ``/entry/data`` is a group (by hard
    links) holding at least one ``data_00000N`` link."""
    h5py = _h5py()
    for part in ("/entry", MASTER_DATA_GROUP):
        link = f.get(part, getlink=True)
        if not isinstance(link, h5py.HardLink):
            return False
        if h5py.h5o.get_info(f.id, part.encode()).type != h5py.h5o.TYPE_GROUP:
            return False
    group = f[MASTER_DATA_GROUP]
    if len(group) > _MAX_DATA_FILES:
        return False
    return any(DATA_LINK.match(name) for name in group)


def _refuse_link(path: str, link: str, target: str, why: str) -> DatasetError:
    return outside_error(
        path,
        link,
        f"'{link}' is an external link to '{target}', which {why}; a DECTRIS master is read "
        "only with the data files of its own series beside it",
    )


def _links(f: h5py.File, path: str) -> list[MasterLink]:
    h5py = _h5py()
    group = f[MASTER_DATA_GROUP]
    if len(group) > _MAX_DATA_FILES:
        raise DatasetError(
            f"'{path}': '{MASTER_DATA_GROUP}' holds {len(group)} links, more than the "
            f"{_MAX_DATA_FILES} data files of any acquisition; the master is corrupt",
            path=path,
            dataset=MASTER_DATA_GROUP,
        )
    names = sorted((n for n in group if DATA_LINK.match(n)), key=lambda n: int(n[5:]))
    out: list[MasterLink] = []
    for name in names:
        full = f"{MASTER_DATA_GROUP}/{name}"
        link = group.get(name, getlink=True)
        if isinstance(link, h5py.ExternalLink):
            target = link.filename
            if isinstance(target, bytes):
                target = target.decode("utf-8", "replace")
            _check_plain_name(path, full, target)
            out.append(MasterLink(full, target, link.path))
        else:
            out.append(MasterLink(full, None, full))
    return out


def _check_plain_name(path: str, link: str, target: str) -> None:
    if (
        not target
        or target in (".", "..")
        or any(c in target for c in ("/", "\\", "\0", ":"))
        or target != target.strip()
    ):
        raise _refuse_link(
            path, link, target, "is not a plain file name in the master's folder (it names a path)"
        )


def data_file_path(master: str | Path, link: MasterLink) -> Path:
    """The data file ``link`` names, beside ``master``, after refusing anything that is not a
    regular, non-symlinked file in the master's own folder."""
    assert link.file_name is not None
    master = Path(master)
    candidate = master.parent / link.file_name
    if candidate.is_symlink():
        raise _refuse_link(str(master), link.name, link.file_name, "is a symbolic link")
    if not candidate.exists():
        raise DatasetError(
            f"'{master}': '{link.name}' links to the data file '{link.file_name}', which is not "
            "beside the master: upload every data file of the series (…_data_00000N.h5) in the "
            "same dataset as the master",
            path=str(master),
            dataset=link.name,
        )
    if not candidate.is_file() or candidate.resolve().parent != master.resolve().parent:
        raise _refuse_link(str(master), link.name, link.file_name, "is not a regular file")
    return candidate


def master_links(path: str | Path) -> list[MasterLink] | None:
    """The data links of the DECTRIS master at ``path`` in order (each target name checked to
    be a plain name), or none when ``path`` is no DECTRIS master. Never opens a data file."""
    path = str(path)
    with open(path, "rb") as fh:
        if fh.read(8) != HDF5_SIGNATURE:
            return None
    f, fh = open_file(path)
    try:
        return _links(f, path) if is_master(f) else None
    finally:
        f.close()
        fh.close()


def reader_links(path: str | Path, data: DataConfig) -> list[MasterLink] | None:
    """The data links the HDF5 reader follows when it reads ``path`` with ``data`` (none when
    it does not read it as a DECTRIS master). Never opens a data file."""
    path = str(path)
    with open(path, "rb") as fh:
        if fh.read(8) != HDF5_SIGNATURE:
            return None
    f, fh = open_file(path)
    try:
        return _links(f, path) if reads_dectris_master(f, data) else None
    finally:
        f.close()
        fh.close()


@dataclass(frozen=True)
class _Part:
    link: MasterLink
    file: Path | None
    n_frames: int
    frame_shape: tuple[int, int]
    dtype: np.dtype[np.generic]


def _where(part_file: Path | None, master: str) -> str:
    return master if part_file is None else str(part_file)


_Opened = tuple["h5py.Group | h5py.Dataset | None", Callable[[], None], Path | None]
"""``(object, closer, data file)`` of one link; no file when it lies in the master."""


def _open_part(f: h5py.File, master: str, link: MasterLink) -> _Opened:
    """``(dataset, closer)`` of one link: the dataset in its data file (opened here, vetted like
    an upload) or in the master itself."""
    h5py = _h5py()
    if link.file_name is None:
        obj = vetted_object(f, link.name, master)
        return obj, (lambda: None), None
    file = data_file_path(master, link)
    path = str(file)
    pf, fh = open_file(path)

    def close() -> None:
        pf.close()
        fh.close()

    try:
        obj = vetted_object(pf, link.object_path, path)
        if obj is not None and isinstance(obj, h5py.Dataset):
            check_filters(obj, link.object_path, path)
        return obj, close, file
    except BaseException:
        close()
        raise


def _describe_part(
    f: h5py.File, master: str, link: MasterLink
) -> tuple[_Part, tuple[int, int] | None]:
    h5py = _h5py()
    obj, close, file = _open_part(f, master, link)
    try:
        where = _where(file, master)
        if not isinstance(obj, h5py.Dataset):
            what = "does not exist" if obj is None else "is a group"
            raise DatasetError(
                f"'{where}': '{link.object_path}' (linked from '{link.name}' of '{master}') "
                f"{what}; the data file is not of this series: re-copy the series",
                path=where,
                dataset=link.object_path,
            )
        if obj.ndim != 3:
            raise DatasetError(
                f"'{where}': '{link.object_path}' has shape {tuple(obj.shape)}; a DECTRIS data "
                "file holds a stack of frames (frames, det_y, det_x): re-copy the series",
                path=where,
                dataset=link.object_path,
            )
        n, ky, kx = (int(s) for s in obj.shape)
        return _Part(link, file, n, (ky, kx), np.dtype(obj.dtype)), _image_numbers(obj)
    finally:
        close()


def _image_numbers(obj: h5py.Dataset) -> tuple[int, int] | None:
    low = as_number(small_attr(obj, "image_nr_low"))
    high = as_number(small_attr(obj, "image_nr_high"))
    if low is None or high is None:
        return None
    return int(low), int(high)


def _parts(f: h5py.File, master: str) -> list[_Part]:
    links = _links(f, master)
    if not links:
        raise DatasetError(
            f"'{master}': '{MASTER_DATA_GROUP}' holds no data_00000N links; the master lists no "
            "frames",
            path=master,
            dataset=MASTER_DATA_GROUP,
        )
    parts: list[_Part] = []
    expected_low = None
    for link in links:
        part, numbers = _describe_part(f, master, link)
        if parts and (part.frame_shape, part.dtype) != (parts[0].frame_shape, parts[0].dtype):
            first = parts[0]
            raise DatasetError(
                f"'{master}': '{link.name}' holds {part.frame_shape[0]}×{part.frame_shape[1]} "
                f"{part.dtype} frames but '{first.link.name}' holds {first.frame_shape[0]}×"
                f"{first.frame_shape[1]} {first.dtype}: the data files come from different "
                "acquisitions; re-copy the series",
                path=master,
                dataset=link.name,
            )
        if numbers is not None:
            low, high = numbers
            if high - low + 1 != part.n_frames or (
                expected_low is not None and low != expected_low
            ):
                want = "" if expected_low is None else f" (expected to start at {expected_low})"
                raise DatasetError(
                    f"'{_where(part.file, master)}': frames {low}–{high} (image_nr_low/high)"
                    f"{want} but it holds {part.n_frames}: a data file of the series is "
                    "missing, truncated or from another acquisition; re-copy the series",
                    path=master,
                    dataset=link.name,
                )
            expected_low = high + 1
        parts.append(part)
    return parts


def open_dectris(
    path: str, data: DataConfig, f: h5py.File, close_master: Callable[[], None]
) -> FrameSource:
    """The frames of the DECTRIS master ``path`` (already open as ``f``), concatenated over its
    data files; ``close_master`` releases ``f``."""
    h5py = _h5py()
    if data.positions_path is not None:
        raise DatasetError(
            f"'{path}': a DECTRIS master holds no positions, so data.positions_path "
            f"('{data.positions_path}') cannot be read from it; set it to null (the raster)",
            path=path,
        )
    parts = _parts(f, path)
    starts = np.cumsum([0] + [p.n_frames for p in parts])
    n_frames = int(starts[-1])
    ky, kx = parts[0].frame_shape
    location = f"DECTRIS master '{path}' ('{MASTER_DATA_GROUP}', {len(parts)} data files)"
    order = resolve_axis_order(
        (n_frames, ky, kx),
        data.axis_order,
        None,
        location=location,
        path=path,
        dataset=MASTER_DATA_GROUP,
        fixed=AxisOrder.FRAMES_FIRST,
    )
    cache: dict[int, _Opened] = {}

    def drop_cache() -> None:
        for _, close, _ in cache.values():
            close()
        cache.clear()

    def part_dataset(k: int) -> tuple[_H5Dataset, Path | None]:
        if k not in cache:
            drop_cache()  # one data file open at a time, vetted again at each opening
            obj, close, file = _open_part(f, path, parts[k].link)
            if not isinstance(obj, h5py.Dataset) or tuple(obj.shape) != (
                parts[k].n_frames,
                ky,
                kx,
            ):
                close()
                raise DatasetError(
                    f"'{_where(file, path)}': the data file changed while it was read; re-copy "
                    "the series",
                    path=path,
                    dataset=parts[k].link.name,
                )
            cache[k] = (obj, close, file)
        return cache[k][0], cache[k][2]

    def read_frames(start: int, stop: int) -> npt.NDArray[np.generic]:
        out = np.empty((max(0, stop - start), ky, kx), dtype=parts[0].dtype)
        k = int(np.searchsorted(starts, start, side="right")) - 1
        pos = start
        while pos < stop:
            obj, file = part_dataset(k)
            lo, hi = pos - int(starts[k]), min(stop, int(starts[k + 1])) - int(starts[k])
            where = _where(file, path)
            try:
                out[pos - start : pos - start + hi - lo] = obj[lo:hi]
            except OSError as exc:
                error = filter_error(obj, parts[k].link.object_path, where)
                if error is not None:
                    raise error from exc
                raise DatasetError(
                    f"'{where}' ('{parts[k].link.object_path}', linked from "
                    f"'{parts[k].link.name}' of '{path}'): cannot read frames {lo}–{hi - 1}: "
                    f"{exc}; the data file may be truncated or corrupt: re-copy the series",
                    path=where,
                    dataset=parts[k].link.object_path,
                ) from exc
            pos += hi - lo
            k += 1
        return out

    def close() -> None:
        drop_cache()
        close_master()

    size = os.path.getsize(path) + sum(
        os.path.getsize(file) for file in {p.file for p in parts if p.file is not None}
    )
    return FrameSource(
        format=DataFormat.HDF5,
        path=path,
        location=location,
        array=None,
        shape=(n_frames, ky, kx),
        dtype=parts[0].dtype,
        dataset_path=MASTER_DATA_GROUP,
        read_frames=read_frames,
        read_positions=lambda name: None,
        close=close,
        size_bytes=size,
        axis_order=order,
        detector_transform=data.detector_transform,
        declared_scan_shape=declared_scan_shape(f, path, n_frames),
        declared_scan_source="DECTRIS master (ntrigger × nimages)",
        describe=lambda: describe_master(f, path, parts),
    )
