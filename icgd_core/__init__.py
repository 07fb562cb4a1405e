"""icgd_core: scan-position correction for electron ptychography (iCGD), NumPy/SciPy only.

The public face, loaded on first use (PEP 562), so that ``import icgd_core`` stays cheap:

- :class:`Config` — the reconstruction config (`icgd_core.config.ReconstructionConfig`);
- :func:`load_dataset` — read a dataset file as ``config.data`` says (`icgd_core.io`);
- :func:`simulate` — a simulated dataset with known scan errors: the subpackage
  `icgd_core.simulate`, which is callable as its function ``simulate(case, params, rng)``
  (the two share the name; the package stays importable as ever);
- :func:`calibrate` — the geometric calibration of the scan (`icgd_core.calibration`);
- :func:`reconstruct` — the workflow of ``config.mode`` on a dataset (`icgd_core.workflow`).

Each name is the object of its home module, not a wrapper.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["Config", "calibrate", "load_dataset", "reconstruct", "simulate"]

_HOMES = {
    "Config": ("icgd_core.config", "ReconstructionConfig"),
    "calibrate": ("icgd_core.calibration", "calibrate"),
    "load_dataset": ("icgd_core.io", "load_dataset"),
    "reconstruct": ("icgd_core.workflow", "reconstruct"),
    "simulate": ("icgd_core.simulate", None),
}
"""Public name → (home module, name there; none: the module itself)."""


def __getattr__(name: str) -> Any:
    """Import the home of a public name on first use and keep the object here."""
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module = importlib.import_module(home[0])
    value = module if home[1] is None else getattr(module, home[1])
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The module's names with the public face, loaded or not."""
    return sorted({*globals(), *__all__})
