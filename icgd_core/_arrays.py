"""Array helpers shared across the core."""

from typing import TypeVar

import numpy as np
import numpy.typing as npt

__all__ = ["readonly"]

_ScalarT = TypeVar("_ScalarT", bound=np.generic)


def readonly(a: npt.NDArray[_ScalarT], *, copy: bool = False) -> npt.NDArray[_ScalarT]:
    """``a`` (or, with ``copy``, a copy of it) marked read-only, for arrays a result hands out."""
    if copy:
        a = np.array(a)
    a.flags.writeable = False
    return a
