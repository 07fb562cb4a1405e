"""Zarr stores (v3, and v2 as zarr-python reads it): an array, or a group and a path in it."""

from typing import Any

import numpy as np

from icgd_core.config import DataConfig, DataFormat
from icgd_core.io._source import FrameSource
from icgd_core.io.errors import DatasetError

__all__ = ["open_zarr"]

_MAX_LISTED = 20


def _list_arrays(group) -> list[str]:
    import zarr

    found = []
    for name, node in group.members(max_depth=None):
        if isinstance(node, zarr.Array):
            found.append(f"{name} {tuple(node.shape)} {node.dtype}")
        if len(found) >= _MAX_LISTED:
            break
    return found


def _get(group, name: str) -> Any:
    try:
        return group[name.strip("/")]
    except KeyError:
        return None


def open_zarr(path: str, data: DataConfig) -> FrameSource:
    """The array of a zarr store, or the one at ``data.dataset_path`` in a zarr group."""
    import zarr

    path = str(path)
    try:
        node = zarr.open(store=path, mode="r")
    except Exception as exc:  # zarr raises several types for a missing or broken store
        raise DatasetError(
            f"'{path}' cannot be opened as a zarr store ({type(exc).__name__}: {exc}); it needs "
            "a zarr.json (v3) at its root: check the path or set data.format",
            path=path,
        ) from exc
    if isinstance(node, zarr.Group):
        name = data.dataset_path
        array = _get(node, name)
        if not isinstance(array, zarr.Array):
            listing = "; ".join(_list_arrays(node)) or "no arrays"
            what = "is a group, not an array" if array is not None else "does not exist"
            raise DatasetError(
                f"'{path}': array '{name}' {what}; the store has: {listing}. Set "
                "data.dataset_path to the 4D datacube (or 3D frame stack)",
                path=path,
                dataset=name,
            )
        location = f"zarr store '{path}' array '{name}'"

        def read_positions(pname: str) -> np.ndarray | None:
            found = _get(node, pname)
            if found is None:
                return None
            if not isinstance(found, zarr.Array):
                raise DatasetError(
                    f"'{path}': '{pname}' is a group, not a positions array",
                    path=path,
                    dataset=pname,
                )
            return found[...]

        dataset_path: str | None = name
    else:
        array = node
        location = f"zarr array '{path}'"
        read_positions = None
        dataset_path = None
    return FrameSource(
        format=DataFormat.ZARR,
        path=path,
        location=location,
        array=array,
        dataset_path=dataset_path,
        read_positions=read_positions,
    )
