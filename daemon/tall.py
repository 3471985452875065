"""Reductions of tall, narrow arrays: (T, k) with T in the hundreds or thousands and k a few joints or bases.

numpy reduces such an array over either axis in T short inner loops of k elements (~35 ns each: 23 µs for the
column maxima of 600 × 7, 26 µs for the row sums of 1000 × 9, numpy 2.4 on the development machine); on the
transposed copy the same reduction runs k long loops instead (5–12 µs, the copy included). The values are the
same — max, min, any and all exactly, sums up to rounding.
"""

from __future__ import annotations

import numpy as np


def columns(reduce, A: np.ndarray) -> np.ndarray:
    """``reduce(A, axis=0)`` (one value per column) for a tall A, e.g. ``columns(np.max, S)``."""
    return reduce(np.ascontiguousarray(A.T), axis=1)


def rows(reduce, A: np.ndarray) -> np.ndarray:
    """``reduce(A, axis=1)`` (one value per row) for a tall A, e.g. ``rows(np.any, mask)``."""
    return reduce(np.ascontiguousarray(A.T), axis=0)
