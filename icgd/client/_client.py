"""The :class:`Client`: one object per server, the entry point of every script."""

import json
import os
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from icgd.client._http import RetryPolicy, Transport, resolve_token, resolve_url
from icgd.client._jobs import Dataset, Job
from icgd.client._upload import (
    ResumeFile,
    UploadOptions,
    default_resume_file,
    upload_files,
    wait_ready,
)

__all__ = ["Client", "ClientOptions", "load_config"]


@dataclass(frozen=True)
class ClientOptions:
    """Tuning of a :class:`Client`; the defaults suit a facility network."""

    timeout_s: float = 60.0
    """Timeout of one request (connect at most 10 s), seconds."""
    retry: RetryPolicy = field(default_factory=RetryPolicy)
    """Retries on dropped connections and 502/503/504."""
    upload: UploadOptions = field(default_factory=UploadOptions)
    """Chunk size and readiness wait of uploads."""
    resume_file: Path | None = None
    """Where unfinished uploads are remembered; none = :func:`default_resume_file`."""


def load_config(config: dict[str, Any] | str | os.PathLike) -> dict[str, Any]:
    """A reconstruction config as a dict: given as one, or read from a ``.json`` or ``.toml``
    file. The server validates it (422 names the field)."""
    if isinstance(config, dict):
        return dict(config)
    path = Path(config).expanduser()
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read the config file {path}: {exc.strerror or exc}") from exc
    if path.suffix.lower() == ".toml":
        try:
            data: Any = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path} is not valid TOML: {exc}") from exc
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(
                f"{path} is not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno} "
                f"(byte {exc.pos}); `icgd config example` prints a valid config"
            ) from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a config is a JSON object (got {type(data).__name__})")
    return data


class Client:
    """A connection to one icgd server.

    ``url`` defaults to ``ICGD_URL`` (else ``http://127.0.0.1:8000``), ``token`` to
    ``ICGD_TOKEN`` (none: an open loopback server). Use as a context manager, or call
    :meth:`close`.
    """

    def __init__(
        self,
        url: str | None = None,
        token: str | None = None,
        *,
        options: ClientOptions | None = None,
        transport: httpx.BaseTransport | None = None,
    ):
        self.options = options or ClientOptions()
        self._transport = Transport(
            resolve_url(url),
            resolve_token(token),
            retry=self.options.retry,
            timeout_s=self.options.timeout_s,
            transport=transport,
        )
        self._resume = ResumeFile(self.options.resume_file or default_resume_file())

    @property
    def url(self) -> str:
        """The server's base URL."""
        return self._transport.url

    def close(self) -> None:
        """Close the connections."""
        self._transport.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self.url!r})"

    def service_info(self) -> dict[str, Any]:
        """``GET /v1/service-info``: versions, limits, the config schema URL."""
        return self._transport.request("GET", "/v1/service-info").json()

    def upload(
        self,
        paths: str | os.PathLike | Sequence[str | os.PathLike],
        metadata: dict[str, Any] | None = None,
        name: str | None = None,
        progress: bool = True,
    ) -> Dataset:
        """Upload files as one dataset and return it once it is ``ready``: the server has
        checked the sha256 and the format, and a worker has scanned every value.

        Resumable: after an interruption, the same call (in any later process) continues
        where the server's copy ends. Raises :class:`DatasetInvalid` with the server's reason
        when the format probe or the value scan rejects the data.
        """
        if isinstance(paths, str | os.PathLike):
            paths = [paths]
        document = upload_files(
            self._transport,
            list(paths),
            name=name,
            metadata=metadata,
            progress=progress,
            options=self.options.upload,
            resume=self._resume,
        )
        return Dataset.from_document(document)

    def dataset(self, dataset_id: str) -> Dataset:
        """A dataset by id."""
        return Dataset.from_document(
            self._transport.request("GET", f"/v1/datasets/{dataset_id}").json()
        )

    def wait_ready(self, dataset: Dataset | str) -> Dataset:
        """Wait until ``dataset`` is ``ready`` (``probing`` and ``verifying`` are not yet),
        for at most ``options.upload.ready_timeout_s``; :class:`DatasetInvalid` with the
        server's reason when it turns out invalid. A job may be submitted before: it starts
        once the dataset is ready."""
        dataset_id = dataset.id if isinstance(dataset, Dataset) else str(dataset)
        return Dataset.from_document(wait_ready(self._transport, dataset_id, self.options.upload))

    def submit(
        self,
        dataset: Dataset | str,
        config: dict[str, Any] | str | os.PathLike,
        labels: dict[str, str] | None = None,
    ) -> Job:
        """Queue a reconstruction of ``dataset`` with ``config`` (dict or .json/.toml path).

        A config the server rejects raises :class:`ValidationFailed` naming the field; no job
        is created then.
        """
        dataset_id = dataset.id if isinstance(dataset, Dataset) else str(dataset)
        body = {"dataset_id": dataset_id, "config": load_config(config), "labels": labels or {}}
        response = self._transport.request("POST", "/v1/jobs", json=body, retry=False)
        document = response.json()
        job_id = document.get("id")
        if not job_id:
            location = response.headers.get("Location", "")
            job_id = location.rstrip("/").rsplit("/", 1)[-1]
        return Job(self._transport, str(job_id), document)

    def job(self, job_id: str) -> Job:
        """A handle on an existing job (no request is made)."""
        return Job(self._transport, job_id)

    def jobs(
        self, status: str | None = None, *, limit: int = 50, offset: int = 0
    ) -> list[Job]:
        """Your jobs, newest first, optionally only those with ``status``."""
        params: dict[str, Any] = {"limit": limit, "offset": offset}
        if status:
            params["status"] = status
        body = self._transport.request("GET", "/v1/jobs", params=params).json()
        items = body if isinstance(body, list) else body.get("items") or body.get("jobs") or []
        return [Job(self._transport, str(item["id"]), item) for item in items]
