"""Service settings, read from the environment (prefix ``ICGD_``) and injected as a dependency.

Sizes are in bytes, durations in seconds. ``database_url`` defaults to one SQLite file in the
storage directory (the embedded default); ``allowed_source_roots`` lists the server folders
from which datasets may be registered without copying (JSON list or ``os.pathsep``-separated).
"""

import ipaddress
import json
import os
from pathlib import Path
from typing import Annotated

from fastapi import Request
from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

__all__ = ["Settings", "get_settings", "is_loopback"]


class Settings(BaseSettings):
    """Everything a deployment sets; the app reads it once at creation."""

    model_config = SettingsConfigDict(env_prefix="ICGD_", frozen=True, extra="forbid")

    storage_dir: Path = Path("icgd-data")
    """Folder holding uploads, datasets and job results (created at start-up)."""
    database_url: str | None = None
    """Job store URL; none = ``sqlite:///<storage_dir>/icgd.db``."""
    host: str = "127.0.0.1"
    """Address the server binds; open mode (no tokens) needs a loopback address."""
    port: Annotated[int, Field(ge=0, le=65535)] = 8000
    """TCP port the server binds."""
    allowed_source_roots: Annotated[list[Path], NoDecode] = []
    """Server folders whose files may be registered as datasets without copying."""
    max_upload_bytes: Annotated[int, Field(ge=1)] = 200 * 2**30
    """Largest single file accepted for upload (``Tus-Max-Size``)."""
    max_user_bytes: Annotated[int, Field(ge=1)] = 2 * 2**40
    """Most bytes one user's datasets may declare in all (uploaded and registered files)."""
    max_storage_bytes: Annotated[int, Field(ge=1)] = 20 * 2**40
    """Most bytes all datasets of this server may declare in all."""
    max_source_entries: Annotated[int, Field(ge=1)] = 100_000
    """Most files and folders a registered server-side folder (a zarr store) may hold."""
    upload_expiry_s: Annotated[float, Field(gt=0)] = 7 * 24 * 3600.0
    """An unfinished upload is deleted this long after it was created."""
    expiry_sweep_s: Annotated[float, Field(gt=0)] = 300.0
    """How often stale uploads are looked for."""
    open_mode: bool = True
    """Allow requests without a token while no token exists and the bind is loopback."""
    open_user: str = Field("local", min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.@-]+$")
    """Owner of everything created in open mode."""
    ui_session_s: Annotated[float, Field(gt=0, le=30 * 24 * 3600)] = 12 * 3600.0
    """Lifetime of a browser sign-in to the job pages (``/ui/login``); never beyond the
    expiry of the API token it was made from."""
    ui_session_key_file: Path | None = None
    """Secret (mode 0600) that signs browser sessions; none = ``<storage_dir>/ui-session.key``,
    generated at first use. Replacing it ends every browser session."""
    events_poll_s: Annotated[float, Field(gt=0, le=60)] = 0.5
    """How often the event stream of a job looks at the job store."""
    events_keepalive_s: Annotated[float, Field(gt=0, le=300)] = 15.0
    """A comment line is sent on an idle event stream this often (keeps proxies open)."""
    write_buffer_bytes: Annotated[int, Field(ge=4096, le=2**30)] = 8 * 2**20
    """Bytes of an upload body gathered in memory before each write to disk."""
    probe_cpu_s: Annotated[float, Field(gt=0, le=86400)] | None = None
    """CPU seconds the format probe of one dataset (a child process of the service) may use,
    and the value scan of the workers ``icgd serve`` starts; none = 30 s + 20 s per GiB of the
    stored file, at most 3600 s."""
    probe_memory_bytes: Annotated[int, Field(ge=2**29)] = 2 * 2**30
    """Address space the probe child of one dataset may use."""
    probe_wall_s: Annotated[float, Field(gt=0, le=172800)] | None = None
    """Wall-clock seconds before a probe child is killed; none = twice its CPU time + 60 s."""
    max_concurrent_probes: Annotated[int, Field(ge=1, le=64)] = 2
    """Format-probe children that may run at once; more wait their turn, so
    that many uploads finishing together cannot take more than this many × probe memory."""
    max_job_memory_bytes: Annotated[int, Field(ge=2**26)] | None = None
    """Largest estimated peak memory of a job accepted at submission; none = 75 % of this
    machine's physical memory (or of its cgroup's limit)."""

    @field_validator("allowed_source_roots", mode="before")
    @classmethod
    def _split_roots(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [part for part in text.split(os.pathsep) if part]
        return value

    @field_validator("allowed_source_roots")
    @classmethod
    def _absolute_roots(cls, roots: list[Path]) -> list[Path]:
        for root in roots:
            if not root.is_absolute():
                raise ValueError(f"allowed_source_roots: {str(root)!r} must be an absolute path")
        return [root.resolve() for root in roots]

    @property
    def store_url(self) -> str:
        """The job store URL actually used."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.storage_dir.resolve() / 'icgd.db').as_posix().lstrip('/')}"


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback IP addresses (127.0.0.0/8, ::1)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


async def get_settings(request: Request) -> Settings:
    """The app's settings (a dependency; override it in ``app.dependency_overrides``)."""
    return request.app.state.settings
