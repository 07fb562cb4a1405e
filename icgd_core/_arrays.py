"""Array helpers shared across the core."""

import numpy as np

__all__ = ["readonly"]


def readonly(a: np.ndarray, *, copy: bool = False) -> np.ndarray:
    """``a`` (or, with ``copy``, a copy of it) marked read-only, for arrays a result hands out."""
    if copy:
        a = np.array(a)
    a.flags.writeable = False
    return a
