"""Where and how the patterns are read from the input files (``data``)."""

from enum import StrEnum
from typing import Annotated

from pydantic import Field

from icgd_core.config._base import _Strict

__all__ = ["AxisOrder", "DataConfig", "DataFormat", "DetectorTransform"]


class DataFormat(StrEnum):
    """Input file format; ``auto`` decides from the file's signature and suffix."""

    AUTO = "auto"
    HDF5 = "hdf5"
    NPY = "npy"
    ZARR = "zarr"
    MIB = "mib"


class AxisOrder(StrEnum):
    """How the axes of the stored array map to scan points and detector pixels (``data``)."""

    AUTO = "auto"
    """From the file's own metadata (Velox EMD, EMD 1.0 ``dimN`` names, HDF5 dimension
    labels); without metadata, the project's layout unless the shape says otherwise, in which
    case the file is refused (never loaded as wrong patterns)."""
    FRAMES_FIRST = "frames_first"
    """3D ``(frames, det_y, det_x)``: Merlin, .npy stacks, most HDF5 writers."""
    FRAMES_LAST = "frames_last"
    """3D ``(det_y, det_x, frames)``: Velox EMD ``/Data/Image/<id>/Data``."""
    SCAN_SCAN_DET_DET = "scan_scan_det_det"
    """4D ``(scan_y, scan_x, det_y, det_x)``: the project's own layout (DESIGN.md §3)."""
    DET_DET_SCAN_SCAN = "det_det_scan_scan"
    """4D ``(det_y, det_x, scan_y, scan_x)``."""


class DetectorTransform(StrEnum):
    """One of the 8 symmetries of a square detector (the dihedral group D4), applied to each
    recorded frame ``f`` (rows = det_y, columns = det_x) on load, before crop and bin."""

    IDENTITY = "identity"
    """``f``."""
    FLIP_ROWS = "flip_rows"
    """Reverse the order of the rows (upside down): ``f[::-1, :]``, ``np.flipud``."""
    FLIP_COLUMNS = "flip_columns"
    """Reverse the order of the columns (left-right): ``f[:, ::-1]``, ``np.fliplr``."""
    ROTATE_180 = "rotate_180"
    """Both flips: ``f[::-1, ::-1]``, ``np.rot90(f, 2)``."""
    TRANSPOSE = "transpose"
    """Swap det_y and det_x: ``f.T``."""
    ANTITRANSPOSE = "antitranspose"
    """Transpose about the other diagonal: ``f[::-1, ::-1].T``."""
    ROTATE_90 = "rotate_90"
    """A quarter turn counter-clockwise as displayed (row 0 on top): ``np.rot90(f, 1)`` =
    ``f[:, ::-1].T`` (flip_columns, then transpose)."""
    ROTATE_270 = "rotate_270"
    """A quarter turn clockwise as displayed: ``np.rot90(f, -1)`` = ``f[::-1, :].T``
    (flip_rows, then transpose)."""


class DataConfig(_Strict):
    """Where the patterns are in the input file and how to read them."""

    format: DataFormat = DataFormat.AUTO
    """File format; ``auto`` detects HDF5/EMD, .npy, zarr and Merlin .mib."""
    dataset_path: str = Field("datacube", min_length=1, max_length=512)
    """Path of the 4D (or 3D frame-stack) dataset inside an HDF5 file or zarr store."""
    positions_path: str | None = Field(None, min_length=1, max_length=512)
    """Dataset of nominal positions ``(N, 2)`` (y, x) Å inside the file; none = the raster."""
    scan_shape: tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]] | None = None
    """``(Ny, Nx)`` scan shape; needed for 3D frame stacks and .mib files."""
    frame_offset: Annotated[int, Field(ge=0)] = 0
    """Frames to skip at the start of a frame stack (detector trigger offset)."""
    flyback_columns: Annotated[int, Field(ge=0)] = 0
    """Columns at the end of each scan row recorded during fly-back, dropped on load."""
    detector_crop_px: Annotated[int, Field(ge=8)] | None = None
    """Keep a centred ``K × K`` detector window (before binning); none = the whole detector."""
    detector_bin: Annotated[int, Field(ge=1, le=16)] = 1
    """Sum ``b × b`` detector pixels; the detector pixel size in ``experiment`` is unbinned."""
    axis_order: AxisOrder = AxisOrder.AUTO
    """Axis order of the stored array: ``auto`` (from the file's metadata; ambiguous shapes are
    refused), ``frames_first`` / ``frames_last`` (3D), ``scan_scan_det_det`` /
    ``det_det_scan_scan`` (4D)."""
    detector_transform: DetectorTransform = DetectorTransform.IDENTITY
    """Reorient every frame on load, before crop and bin: ``identity``, ``flip_rows``,
    ``flip_columns``, ``rotate_180``, ``transpose``, ``antitranspose``, ``rotate_90``,
    ``rotate_270`` (the 8 elements of D4; see :class:`DetectorTransform`)."""
