"""HDF5 / EMD files: the frames at a dataset path, positions beside them, and the writer of
simulated datasets in the layout of the shared multislice data."""

import contextlib
import dataclasses
import datetime
import json
import math
import os
import re
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from icgd_core.config import AxisOrder, DataConfig, DataFormat
from icgd_core.io._attrs import ATTR_ALIASES, TEXT_ATTRS
from icgd_core.io._source import (
    BOMB_MIN_BYTES,
    MAX_COMPRESSION_RATIO,
    FrameSource,
    check_positions_node,
    human_bytes,
)
from icgd_core.io.errors import DatasetError
from icgd_core.io.layout import (
    LayoutHint,
    classify_axis,
    hint_from_axis_names,
    resolve_axis_order,
)
from icgd_core.io.positions import scan_indices
from icgd_core.physics import wavelength_A

if TYPE_CHECKING:
    from icgd_core.simulate import Simulation

__all__ = ["HDF5_SIGNATURE", "filter_error", "missing_filters", "open_hdf5", "write_simulation_h5"]

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_MAX_LISTED = 20
_MAX_SOFT_LINKS = 16  # HDF5's own default limit on link traversals (H5L_NUM_LINKS)


def _h5py():
    import h5py

    # compression filters (bitshuffle, LZ4, Blosc, ...): hdf5plugin is a core dependency, but a
    # missing one is named by the filter checks rather than failing here
    with contextlib.suppress(ImportError):
        import hdf5plugin  # noqa: F401
    return h5py


def _list_datasets(f) -> list[str]:
    h5py = _h5py()
    found: list[str] = []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            found.append(f"/{name} {tuple(obj.shape)} {obj.dtype}")
        return True if len(found) >= _MAX_LISTED else None  # True stops the walk

    f.visititems(visit)
    return found


def _outside(path: str, name: str, what: str) -> DatasetError:
    return DatasetError(
        f"'{path}': {what}; data outside the uploaded file are never read: copy the data into "
        f"the file (h5repack) and upload it again",
        path=path,
        dataset=name,
    )


def _is_group(f, hard_path: str) -> bool:
    """Whether the object at a path of hard links is a group (without opening it)."""
    h5py = _h5py()
    return h5py.h5o.get_info(f.id, hard_path.encode()).type == h5py.h5o.TYPE_GROUP


def _resolve(f, name: str, path: str) -> str | None:
    """The hard-link path of ``name`` after following its soft links; none when absent.

    Every component of the path, and of every soft link's target, is looked at as a link:
    an external link anywhere on the way is refused, so nothing outside the file is opened.
    """
    h5py = _h5py()
    if "\0" in name:
        raise DatasetError(
            f"'{path}': {name!r} holds a NUL character, which no HDF5 path has; check "
            "data.dataset_path / data.positions_path",
            path=path,
            dataset=name,
        )
    pending = [p for p in name.split("/") if p and p != "."]
    done: list[str] = []
    hops = 0
    while pending:
        part = pending.pop(0)
        if done and not _is_group(f, "/" + "/".join(done)):
            return None  # a path through a dataset names nothing
        sub = "/" + "/".join([*done, part])
        link = f.get(sub, getlink=True)
        if link is None:
            return None
        if isinstance(link, h5py.ExternalLink):
            raise _outside(path, name, f"'{sub}' (on the way to '{name}') is an external link")
        if isinstance(link, h5py.SoftLink):
            hops += 1
            if hops > _MAX_SOFT_LINKS:
                raise DatasetError(
                    f"'{path}': '{name}' goes through more than {_MAX_SOFT_LINKS} soft links (a "
                    "loop?); point data.dataset_path / data.positions_path at the dataset itself",
                    path=path,
                    dataset=name,
                )
            target = [p for p in link.path.split("/") if p and p != "."]
            if link.path.startswith("/"):
                done = []
            pending = target + pending
            continue
        done.append(part)
    return "/" + "/".join(done)


def _check_storage(dset, name: str, path: str) -> None:
    """Refuse declared data the file does not hold: unwritten chunks, or a compression bomb."""
    h5py = _h5py()
    logical = math.prod(dset.shape or ()) * dset.dtype.itemsize
    if logical == 0:
        return
    stored = dset.id.get_storage_size()
    where = f"'{path}': dataset '{name}'"
    declared = f"the file declares {human_bytes(logical)} but stores {stored} bytes"
    if dset.chunks is not None:
        need = math.prod(-(-s // c) for s, c in zip(dset.shape, dset.chunks, strict=True))
        have = dset.id.get_num_chunks()
        if have < need:
            raise DatasetError(
                f"{where}: {need - have} of {need} chunks were never written; {declared}. The "
                "acquisition did not finish or the copy is incomplete: write every frame (or "
                "re-copy the file) and upload it again",
                path=path,
                dataset=name,
            )
    elif stored == 0 and dset.id.get_create_plist().get_layout() != h5py.h5d.COMPACT:
        raise DatasetError(
            f"{where} was never written; {declared}: write the data (or re-copy the file) and "
            "upload it again",
            path=path,
            dataset=name,
        )
    if logical >= BOMB_MIN_BYTES and logical > MAX_COMPRESSION_RATIO * stored:
        raise DatasetError(
            f"{where}: {declared}, a compression ratio of {logical / max(stored, 1):.0f}:1 (more "
            f"than {MAX_COMPRESSION_RATIO}:1 is not detector data); check data.dataset_path, or "
            "store the frames with ordinary compression",
            path=path,
            dataset=name,
        )


def _guarded_dapl(path: str):
    """Dataset access that points HDF5's external-file and virtual-source prefixes at a
    directory that cannot exist (below the file itself), so a relative external name that a
    check missed resolves to nothing. Absolute names ignore the prefix: the checks refuse them.
    """
    h5py = _h5py()
    nowhere = os.path.join(os.fsencode(path), b"no-external-files")
    dapl = h5py.h5p.create(h5py.h5p.DATASET_ACCESS)
    dapl.set_efile_prefix(nowhere)
    dapl.set_virtual_prefix(nowhere)
    return dapl


def _vetted_object(f, name: str, path: str, *, check_storage: bool = True):
    """The object at ``name`` in the open file ``f`` (none when absent), after refusing
    anything that would make HDF5 read outside the file: an external link on the path, a
    dataset with external raw storage or a virtual dataset; and (``check_storage``, which the
    datacube defers until its layout is checked) datasets whose declared size the file does not
    hold. Every object the loader opens goes through here. A dataset comes back opened with
    :func:`_guarded_dapl`.
    """
    h5py = _h5py()
    resolved = _resolve(f, name, path)
    if resolved is None:
        return None
    if h5py.h5o.get_info(f.id, resolved.encode()).type != h5py.h5o.TYPE_DATASET:
        return f.get(resolved)
    # open it guarded first: HDF5 refuses other prefixes while the dataset is open
    dset_id = h5py.h5d.open(f.id, resolved.encode(), dapl=_guarded_dapl(path))
    obj = h5py.Dataset(dset_id, readonly=True)
    if obj.external:
        raise _outside(
            path, name, f"dataset '{name}' keeps its bytes in another file (HDF5 external storage)"
        )
    if obj.is_virtual:
        raise _outside(path, name, f"dataset '{name}' is a virtual dataset mapping other files")
    if check_storage:
        _check_storage(obj, name, path)
    return obj


# Registered HDF5 filters (https://github.com/HDFGroup/hdf5_plugins/blob/master/docs/
# RegisteredFilterPlugins.md) that detector data use; a file's own name for a filter is shown too.
_FILTER_NAMES = {
    1: "deflate (gzip)", 2: "shuffle", 3: "fletcher32", 4: "szip", 5: "nbit",
    6: "scaleoffset", 307: "bzip2", 32000: "LZF", 32001: "Blosc", 32004: "LZ4",
    32008: "bitshuffle", 32013: "zfp", 32015: "Zstandard", 32017: "SZ", 32026: "Blosc2",
}  # fmt: skip


def missing_filters(dset) -> list[tuple[int, str]]:
    """``(id, name)`` of each filter in ``dset``'s pipeline that this HDF5 cannot apply."""
    h5py = _h5py()
    plist = dset.id.get_create_plist()
    missing = []
    for i in range(plist.get_nfilters()):
        code, _, _, raw_name = plist.get_filter(i)
        if h5py.h5z.filter_avail(code):
            continue
        known = _FILTER_NAMES.get(int(code))
        own = raw_name.decode("utf-8", "replace").split(";")[0].strip() if raw_name else ""
        name = known or own or "unregistered filter"
        if own and known and own.lower() not in known.lower():
            name = f"{known}, '{own}' in the file"
        missing.append((int(code), name))
    return missing


def _filter_message(path: str, name: str, missing: list[tuple[int, str]]) -> str:
    which = ", ".join(f"'{n}' (HDF5 filter id {code})" for code, n in missing)
    return (
        f"'{path}': dataset '{name}' is compressed with {which}, which this installation "
        "cannot decompress: install hdf5plugin (pip install hdf5plugin; part of icgd[core]) "
        "on the server and worker, or store the frames with gzip or no compression"
    )


def filter_error(dset, name: str, path: str) -> DatasetError | None:
    """The :class:`DatasetError` naming the filters of ``dset`` that are not installed, or none
    when every filter is (the error was something else)."""
    try:
        missing = missing_filters(dset)
    except Exception:  # the property list cannot be read: nothing to say
        return None
    if not missing:
        return None
    return DatasetError(_filter_message(path, name, missing), path=path, dataset=name)


def _check_filters(dset, name: str, path: str) -> None:
    """Refuse, before reading a frame, a dataset compressed with a filter not installed here."""
    error = filter_error(dset, name, path)
    if error is not None:
        raise error


def _open_error(path: str, exc: OSError) -> DatasetError:
    text = str(exc)
    size = os.path.getsize(path)
    m = re.search(r"eof = (\d+).*stored_eof = (\d+)", text)
    if m:
        eof, stored = int(m.group(1)), int(m.group(2))
        return DatasetError(
            f"'{path}': truncated HDF5 file: it ends at byte offset {eof} but its superblock "
            f"says {stored} bytes ({stored - eof} bytes missing); re-copy or re-upload it",
            path=path,
        )
    return DatasetError(
        f"'{path}' ({size} bytes) cannot be opened as HDF5: {text}; the file may be corrupt or "
        "truncated (re-copy it), or set data.format if it is not HDF5",
        path=path,
    )


def _positions_reader(f, path: str):
    h5py = _h5py()

    def read(name: str) -> np.ndarray | None:
        obj = _vetted_object(f, name, path)
        if obj is None:
            return None
        check_positions_node(obj, isinstance(obj, h5py.Dataset), name, path, "dataset")
        return obj[()]

    return read


def _open_file(path: str):
    """``(h5py.File, file object)``: HDF5 reads the file through the Python file object, so an
    external link or a virtual dataset's source (when a check missed one) opens this same file,
    never another.
    """
    h5py = _h5py()
    fh = open(path, "rb")  # noqa: SIM115  (closed with the h5py file)
    try:
        return h5py.File(fh, "r"), fh
    except OSError as exc:
        fh.close()
        raise _open_error(path, exc) from exc
    except BaseException:
        fh.close()
        raise


_DEFAULT_DATASET_PATH = DataConfig.model_fields["dataset_path"].default
_MASTER_PATHS = ("/entry/data", "entry/data", "/entry/data/")


def _reads_dectris_master(f, data: DataConfig) -> bool:
    """Whether ``f`` is read as a DECTRIS master: it is one, and ``data.dataset_path`` names
    its ``/entry/data`` or is the default while the file has no such dataset."""
    from icgd_core.io.dectris import is_master

    if data.dataset_path in _MASTER_PATHS:
        return is_master(f)
    if data.dataset_path != _DEFAULT_DATASET_PATH:
        return False
    return f.get(_DEFAULT_DATASET_PATH, getlink=True) is None and is_master(f)


def open_hdf5(path: str, data: DataConfig) -> FrameSource:
    """The frames at ``data.dataset_path`` of an HDF5/EMD file, or those of a DECTRIS master's
    series (:mod:`icgd_core.io.dectris`)."""
    h5py = _h5py()
    path = str(path)
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head != HDF5_SIGNATURE and not h5py.is_hdf5(path):
        raise DatasetError(
            f"'{path}' is not an HDF5 file (no HDF5 signature at byte offset 0; it starts with "
            f"{head!r}); set data.format to the file's real format",
            path=path,
        )
    f, fh = _open_file(path)

    def close() -> None:
        f.close()
        fh.close()

    try:
        if _reads_dectris_master(f, data):
            from icgd_core.io.dectris import open_dectris

            return open_dectris(path, data, f, close)
        name = data.dataset_path
        obj = _vetted_object(f, name, path, check_storage=False)
        if obj is None or not isinstance(obj, h5py.Dataset):
            listing = "; ".join(_list_datasets(f)) or "no datasets"
            what = "is a group, not a dataset" if obj is not None else "does not exist"
            raise DatasetError(
                f"'{path}': dataset '{name}' {what}; the file has: {listing}. "
                "Set data.dataset_path to the 4D datacube (or 3D frame stack)",
                path=path,
                dataset=name,
            )
        location = f"'{path}' dataset '{obj.name}'"
        shape = tuple(int(n) for n in obj.shape)
        hint = _layout_hint(f, obj, path)
        order = resolve_axis_order(
            shape, data.axis_order, hint, location=location, path=path, dataset=obj.name
        )
        source = FrameSource(
            format=DataFormat.HDF5,
            path=path,
            location=location,
            array=obj,
            dataset_path=obj.name,
            read_positions=_positions_reader(f, path),
            close=close,
            size_bytes=os.path.getsize(path),
            axis_order=order,
            detector_transform=data.detector_transform,
            describe=lambda: _describe(f, obj, path, hint),
            explain_read_error=lambda exc: filter_error(obj, obj.name, path),
        )
        _check_storage(obj, name, path)
        _check_filters(obj, obj.name, path)
        return source
    except BaseException:
        close()
        raise


# ---- metadata: the axis order and the acquisition, never the frames ---------------------------
_MAX_ATTR_VALUES = 64  # attributes with more values are arrays, not settings
_MAX_METADATA_BYTES = 1 << 20  # a Velox metadata JSON is some 10–100 kB
_MAX_DIM_VALUES = 1 << 16
_VELOX_DATA = re.compile(r"^/Data/Image/[^/]+/Data$")
_LENGTH_A = {"a": 1.0, "å": 1.0, "angstrom": 1.0, "nm": 10.0, "pm": 0.01, "um": 1e4, "µm": 1e4,
             "m": 1e10}  # fmt: skip
_INV_LENGTH_INVA = {"1/a": 1.0, "1/å": 1.0, "a^-1": 1.0, "1/nm": 0.1, "nm^-1": 0.1,
                    "1/m": 1e-10, "1/pm": 100.0}  # fmt: skip


def _small_attr(obj, name: str):
    """Attribute ``name`` of ``obj`` when present and small (a setting, not an array), as a
    Python value (text decoded); none otherwise."""
    try:
        if name not in obj.attrs:
            return None
        if math.prod(obj.attrs.get_id(name).shape or ()) > _MAX_ATTR_VALUES:
            return None
        value = obj.attrs[name]
    except Exception:  # an unreadable attribute (odd type, corrupt heap) says nothing
        return None
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "SO":
            value = np.array([v.decode("utf-8", "replace") if isinstance(v, bytes) else v
                              for v in value.ravel()])  # fmt: skip
        return value.item() if value.size == 1 else value.tolist()
    return value.item() if isinstance(value, np.generic) else value


def _text(value) -> str | None:
    if isinstance(value, list) and len(value) == 1:
        value = value[0]
    return value if isinstance(value, str) else None


def _velox_metadata(f, obj, path: str) -> dict | None:
    """The JSON of a Velox ``/Data/Image/<id>/Metadata`` (first frame's column), or none."""
    if not _VELOX_DATA.match(obj.name or ""):
        return None
    h5py = _h5py()
    meta = _vetted_object(f, obj.name.rsplit("/", 1)[0] + "/Metadata", path)
    if not isinstance(meta, h5py.Dataset) or meta.ndim != 2 or meta.dtype.kind not in "ui":
        return None
    if meta.dtype.itemsize != 1 or meta.shape[0] > _MAX_METADATA_BYTES or meta.shape[1] < 1:
        return None
    raw = np.asarray(meta[:, 0], dtype=np.uint8).tobytes().rstrip(b"\0")
    try:
        parsed = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return None
    return parsed if isinstance(parsed, dict) else None


def _emd_dims(f, obj, path: str) -> list | None:
    """``[(name, units, coordinates | None)]`` of an EMD 1.0 group's ``dim1..dimN`` (the group
    holding the dataset has ``emd_group_type = 1``), or none when it is no EMD group."""
    h5py = _h5py()
    parent_name = obj.name.rsplit("/", 1)[0] or "/"
    parent = _vetted_object(f, parent_name, path)
    if parent is None or _small_attr(parent, "emd_group_type") != 1:
        return None
    dims = []
    for k in range(1, obj.ndim + 1):
        dim = _vetted_object(f, f"{parent_name.rstrip('/')}/dim{k}", path)
        if not isinstance(dim, h5py.Dataset):
            dims.append((None, None, None))
            continue
        coords = None
        if dim.ndim == 1 and dim.dtype.kind in "uif" and dim.size <= _MAX_DIM_VALUES:
            coords = np.asarray(dim[()], dtype=np.float64)
        dims.append((_text(_small_attr(dim, "name")), _text(_small_attr(dim, "units")), coords))
    return dims


def _layout_hint(f, obj, path: str) -> LayoutHint | None:
    """What the file's metadata says about the axis order of ``obj``: Velox EMD (frames last),
    EMD 1.0 ``dimN`` names and units, or HDF5 dimension labels; none when nothing."""
    shape = tuple(int(n) for n in obj.shape)
    if len(shape) not in (3, 4):
        return None
    velox = _velox_metadata(f, obj, path)
    if velox is not None and len(shape) == 3:
        size = (velox.get("BinaryResult") or {}).get("ImageSize") or {}
        try:
            width, height = int(size["width"]), int(size["height"])
        except (KeyError, TypeError, ValueError):
            return LayoutHint(AxisOrder.FRAMES_LAST, "Velox EMD layout")
        if (height, width) != shape[:2]:
            return LayoutHint(
                None,
                "Velox metadata",
                f"Velox metadata give frames of {height}×{width} pixels, which fits no reading "
                f"of shape {shape}",
            )
        return LayoutHint(AxisOrder.FRAMES_LAST, "Velox metadata (BinaryResult.ImageSize)")
    dims = _emd_dims(f, obj, path)
    if dims is not None:
        for k, (_, _, coords) in enumerate(dims):
            if coords is not None and coords.size not in (1, shape[k]):
                return LayoutHint(
                    None,
                    "EMD 1.0 dims",
                    f"EMD dim{k + 1} has {coords.size} values but axis {k} has {shape[k]}",
                )
        classes = [classify_axis(name, units) for name, units, _ in dims]
        hint = hint_from_axis_names(shape, classes, f"EMD 1.0 dim1..dim{len(shape)}")
        if hint is not None:
            return hint
    try:
        labels = [obj.dims[k].label for k in range(len(shape))]
    except Exception:  # no or unreadable dimension labels
        labels = []
    if any(labels):
        return hint_from_axis_names(
            shape, [classify_axis(label) for label in labels], "HDF5 dimension labels"
        )
    return None


def _number(value) -> float | None:
    if isinstance(value, list) and len(value) == 1:
        value = value[0]
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _unit_factor(units: str | None, table: dict[str, float]) -> float | None:
    u = re.sub(r"[\s\[\]_]", "", (units or "").lower())
    return table.get(u)


def _describe(f, obj, path: str, hint: LayoutHint | None) -> dict:
    """The acquisition metadata an HDF5/EMD file carries (attributes of the root, the
    dataset's group and the dataset; Velox JSON; EMD dims), read without touching the frames."""
    h5py = _h5py()
    found: dict = {}
    header: dict = {}
    parent = _vetted_object(f, obj.name.rsplit("/", 1)[0] or "/", path)
    for holder in (f, parent, obj):
        if not isinstance(holder, h5py.Group | h5py.Dataset):
            continue
        for name, (key, factor) in ATTR_ALIASES.items():
            value = _number(_small_attr(holder, name))
            if value is not None:
                found[key] = value * factor
        for name, key in TEXT_ATTRS.items():
            value = _text(_small_attr(holder, name))
            if value:
                found[key] = value
    velox = _velox_metadata(f, obj, path)
    if velox is not None:
        optics = velox.get("Optics") or {}
        binary = velox.get("BinaryResult") or {}
        for key, source, factor in (
            ("energy_eV", optics.get("AccelerationVoltage"), 1.0),
            ("camera_length_mm", optics.get("CameraLength"), 1e3),
            ("semiangle_mrad", optics.get("BeamConvergence"), 1e3),
        ):
            value = _number(source)
            if value is not None:
                found[key] = value * factor
        pixel = _number((binary.get("PixelSize") or {}).get("width"))
        unit = binary.get("PixelUnitX")
        inv = _unit_factor(unit, _INV_LENGTH_INVA)
        if pixel is not None and inv is not None:
            found["detector_pixel_invA"] = pixel * inv
        if isinstance(binary.get("Detector"), str):
            found["detector"] = binary["Detector"]
        header["velox"] = {"Optics": optics, "BinaryResult": binary}
    dims = _emd_dims(f, obj, path)
    if dims is not None:
        header["emd_dims"] = [{"name": n, "units": u} for n, u, _ in dims]
        classes = [classify_axis(n, u) for n, u, _ in dims]
        for (_, units, coords), cls in zip(dims, classes, strict=True):
            if coords is None or coords.size < 2:
                continue
            step = float(np.mean(np.diff(coords)))
            length = _unit_factor(units, _LENGTH_A)
            inv = _unit_factor(units, _INV_LENGTH_INVA)
            u = re.sub(r"[\s\[\]_]", "", (units or "").lower())
            if cls == "scan" and length is not None:
                found.setdefault("scan_step_A", abs(step) * length)
            elif cls == "det" and u == "mrad":
                found.setdefault("detector_pixel_mrad", abs(step))
            elif cls == "det" and inv is not None:
                found.setdefault("detector_pixel_invA", abs(step) * inv)
    layout = None
    if hint is not None:
        layout = {"order": None if hint.order is None else hint.order.value, "source": hint.source}
    return {"metadata": found, "header": header, "layout": layout}


def _software_version() -> str:
    try:
        return version("icgd")
    except PackageNotFoundError:
        return "unknown"


def write_simulation_h5(sim: "Simulation", path: str | os.PathLike) -> Path:
    """Write ``sim`` in the layout of /work/shared/data (atomically: temporary file + rename).

    Datasets: ``datacube`` float32 ``(Ny, Nx, K, K)`` (detector layout), ``positions_nominal``
    and ``positions_true`` float64 ``(N, 2)`` (y, x) Å, ``scan_index`` int32 ``(N, 2)``,
    ``object_true`` complex64 (attributes ``origin_A``, ``pixel_size_A``), ``probe_true``
    complex64 ``(K, K)``, ``errors/{matrix, line_A, smooth_A, jitter_A}`` (the error field by
    class). Attributes: the experiment, dose, and the error description.
    """
    h5py = _h5py()
    path = Path(path)
    p = sim.params
    ny, nx = p.scan_shape
    k = p.detector_px
    diff = sim.positions_true_A - sim.positions_nominal_A
    diff_centred = diff - diff.mean(axis=0)
    electrons = p.electrons_per_position
    attrs = {
        "energy_eV": p.energy_eV,
        "wavelength_A": wavelength_A(p.energy_eV),
        "semiangle_mrad": p.semiangle_mrad,
        "defocus_A": p.defocus_A,
        "C10_A": -p.defocus_A,
        "defocus_convention": "C10 = -defocus_A (the icgd config's convention)",
        "detector_pixel_size_mrad": p.detector_pixel_mrad,
        "detector_pixel_size_invA": p.pixel_invA,
        "detector_shape": np.array([k, k]),
        "detector_center_px": np.array([k // 2, k // 2]),
        "detector_orientation": "detector axes parallel to the scan axes; fftshifted layout",
        "realspace_pixel_size_A": sim.pixel_size_A,
        "probe_window_A": k * sim.pixel_size_A,
        "scan_shape": np.array([ny, nx]),
        "scan_step_A": p.scan_step_A,
        "scan_centre_A": np.asarray(sim.scan_centre_A),
        "scan_order": "row-major: flat index = iy * Nx + ix; axis 1 (ix) is the fast scan axis",
        "positions_units": "Angstrom",
        "positions_columns": "col 0 = y (datacube axis 0, slow), col 1 = x (axis 1, fast)",
        "positions_frame": "nominal raster centred on the scan centre, the origin (0, 0) A",
        "dose_e_per_A2": 0.0 if p.dose_e_per_A2 is None else p.dose_e_per_A2,
        "electrons_per_position": 0.0 if electrons is None else electrons,
        "noise": "none" if electrons is None else "Poisson electron counts",
        "intensity_units": (
            "fraction of the incident probe intensity per pixel (noise-free)"
            if electrons is None
            else "electron counts"
        ),
        "error_case": sim.case.value,
        "description": sim.errors.description(),
        "error_params_json": sim.errors.params_json(),
        "crystal_json": json.dumps(dataclasses.asdict(p.crystal)),
        "rms_nominal_error_A": float(np.sqrt(np.mean(np.sum(diff_centred**2, axis=1)))),
        "rms_nominal_error_note": "RMS |true - nominal| after removing the mean translation",
        "max_nominal_error_A": float(np.max(np.linalg.norm(diff_centred, axis=1))),
        "oversample": p.oversample,
        "simulation": (
            "icgd_core.simulate: analytic Gaussian-column phase object (1H-MoS2-like) sampled at "
            "each true position, single slice, orthonormal FFT of a probe window `oversample` "
            "times finer, the central detector pixels kept"
        ),
        "software_version": _software_version(),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("datacube", data=np.asarray(sim.patterns, dtype=np.float32))
            f.create_dataset("positions_nominal", data=sim.positions_nominal_A)
            f.create_dataset("positions_true", data=sim.positions_true_A)
            f.create_dataset("scan_index", data=scan_indices(p.scan_shape))
            obj = f.create_dataset("object_true", data=sim.object_true)
            obj.attrs["origin_A"] = np.asarray(sim.object_origin_A)
            obj.attrs["pixel_size_A"] = sim.pixel_size_A
            f.create_dataset("probe_true", data=sim.probe_true)
            errs = f.create_group("errors")
            errs.create_dataset("matrix", data=sim.errors.matrix)
            errs.create_dataset("line_A", data=sim.errors.line_A)
            errs.create_dataset("smooth_A", data=sim.errors.smooth_A)
            errs.create_dataset("jitter_A", data=sim.errors.jitter_A)
            for key, value in attrs.items():
                f.attrs[key] = value
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
