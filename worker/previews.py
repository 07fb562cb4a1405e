"""The previews of a reconstruction: the plots of `worker.plots` under the service's names.

``<folder>/<name>.png`` for each of `PREVIEW_NAMES` (``phase, amplitude, probe, positions,
error``, as `service.layout.PREVIEW_NAMES`), plus ``<name>.svg`` and ``<name>.thumb.png``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from worker.plots import PLOT_NAMES, write_plots

__all__ = ["PREVIEW_NAMES", "write_previews"]

PREVIEW_NAMES = PLOT_NAMES


def write_previews(result: Any, folder: str | os.PathLike) -> dict[str, Path]:
    """Write the previews of a `ReconstructionResult` into `folder`; the PNG paths by name."""
    return write_plots(result, folder)
