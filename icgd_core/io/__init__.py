"""Dataset I/O: probe and load HDF5/EMD, .npy, zarr and Merlin .mib files; write simulations.

Every reader raises :class:`DatasetError` with a message that names the file, the dataset or
byte offset, and the fix. Uploads are hostile until proven otherwise: no reader opens a file
outside the dataset (HDF5 external links, external storage and virtual datasets are refused,
zarr keys are confined to the store), and declared sizes the file does not hold are refused
before any frame is read.
"""

from icgd_core.io.errors import DatasetError
from icgd_core.io.hdf5 import write_simulation_h5
from icgd_core.io.load import Dataset, check_values, dataset_from_simulation, load_dataset
from icgd_core.io.positions import raster_positions, rotation_matrix, scan_indices
from icgd_core.io.probe_file import DatasetInfo, detect_format, probe_file

__all__ = [
    "Dataset",
    "DatasetError",
    "DatasetInfo",
    "check_values",
    "dataset_from_simulation",
    "detect_format",
    "load_dataset",
    "probe_file",
    "raster_positions",
    "rotation_matrix",
    "scan_indices",
    "write_simulation_h5",
]
