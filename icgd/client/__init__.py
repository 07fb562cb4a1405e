"""The Python client of an icgd server: upload datasets, submit and watch jobs, read results.

    from icgd.client import Client
    with Client("http://127.0.0.1:8000") as client:
        dataset = client.upload("scan.h5")
        job = client.submit(dataset, "config.json")
        job.wait()
        phase = job.results()["object"][:]

Light by design: it needs only httpx and tqdm (``job.results()`` also zarr and fsspec, from
the ``results`` extra).
"""

from icgd.client import errors
from icgd.client._client import Client, ClientOptions, load_config
from icgd.client._http import RetryPolicy
from icgd.client._jobs import STAGE_ORDER, Dataset, Job
from icgd.client._upload import UploadOptions
from icgd.client.errors import (
    ApiError,
    Conflict,
    DatasetInvalid,
    IcgdError,
    JobFailed,
    NotFound,
    ServerUnreachable,
    Unauthorized,
    UploadFailed,
    ValidationFailed,
)

__all__ = [
    "STAGE_ORDER",
    "ApiError",
    "Client",
    "ClientOptions",
    "Conflict",
    "Dataset",
    "DatasetInvalid",
    "IcgdError",
    "Job",
    "JobFailed",
    "NotFound",
    "RetryPolicy",
    "ServerUnreachable",
    "Unauthorized",
    "UploadFailed",
    "UploadOptions",
    "ValidationFailed",
    "errors",
    "load_config",
]
