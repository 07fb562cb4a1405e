"""The previews of a reconstruction: the plots of `worker.plots` under the service's names.

``<folder>/<name><suffix>`` for each of `worker.store.layout.PREVIEW_NAMES` (``phase,
amplitude, probe, positions, error``) and `PREVIEW_SUFFIXES` (``.png``, ``.svg``,
``.thumb.png``): the files `Layout.preview_file` names when ``folder`` is the job's
`Layout.previews_dir`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from worker.plots import write_plots
from worker.store.layout import PREVIEW_NAMES

__all__ = ["PREVIEW_NAMES", "write_previews"]


def write_previews(result: Any, folder: str | os.PathLike) -> dict[str, Path]:
    """Write the previews of a `ReconstructionResult` into `folder`; the PNG paths by name."""
    return write_plots(result, folder)
