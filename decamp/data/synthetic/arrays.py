"""Array type aliases shared by the synthetic generator's modules, and 0-d constants."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
StrArray = npt.NDArray[np.str_]


def scalar(value: float | complex) -> npt.NDArray[Any]:
    """``value`` as a 0-d array (float64, int64 or complex128), for the operands of hot loops.

    An elementwise op on a small array costs about twice as much with a Python number as its
    other operand (numpy converts it on every call) as with a 0-d array of the same value; the
    results are the same.
    """
    return np.asarray(value)
