"""Dataset I/O: probe and load HDF5/EMD (DECTRIS NeXus, Velox), .npy, zarr, Merlin .mib, EMPAD,
TIFF stacks and Gatan DM3/DM4 files. (Simulations are written by
:mod:`icgd_core.simulate.writer`, so that this package never imports the simulator.)

Every reader raises :class:`DatasetError` with a message that names the file, the dataset or
byte offset, and the fix. Uploads are hostile until proven otherwise: no reader opens a file
outside the dataset (HDF5 external links, external storage and virtual datasets are refused,
zarr keys are confined to the store), and declared sizes the file does not hold are refused
before any frame is read.

The stored axis order (``data.axis_order``: frames first or last, scan or detector first) is
taken from the file's own metadata where it has some, and an ambiguous shape without metadata
is refused; ``data.detector_transform`` reorients every frame on load, before crop and bin.
:func:`read_metadata` tells what a file says about its acquisition without reading a frame.
"""

from icgd_core.config import AxisOrder, DetectorTransform
from icgd_core.io.errors import DatasetError
from icgd_core.io.fileset import FileRole, FileSetError, assign_roles, check_fileset, data_file
from icgd_core.io.layout import apply_detector_transform
from icgd_core.io.load import Dataset, check_values, load_dataset
from icgd_core.io.metadata import read_metadata
from icgd_core.io.mib import parse_hdr
from icgd_core.io.positions import raster_positions, rotation_matrix, scan_indices
from icgd_core.io.probe_file import DatasetInfo, detect_format, probe_file

__all__ = [
    "AxisOrder",
    "Dataset",
    "DatasetError",
    "DatasetInfo",
    "DetectorTransform",
    "FileRole",
    "FileSetError",
    "apply_detector_transform",
    "assign_roles",
    "check_fileset",
    "check_values",
    "data_file",
    "detect_format",
    "load_dataset",
    "parse_hdr",
    "probe_file",
    "raster_positions",
    "read_metadata",
    "rotation_matrix",
    "scan_indices",
]
