"""Small array helpers of the engine's hot paths.

numpy reduces an (n, k) array over axis 0 row by row, which is about ten times slower than
reducing each column on its own (measured: 7.4 ms against 0.5 ms for 500 000 x 2 integers).
Minimum and maximum are exact whatever the order, so the column-wise ones return the same values.

Element-wise arithmetic over long arrays runs faster in blocks that stay in the processor's
cache (:func:`blocks`): each pass then reads what the previous one wrote from the cache, not
from memory (measured 0.55 to 0.6 x the time of whole arrays on 500,000 points). The results
are the same numbers, element by element.
"""
from __future__ import annotations

import numpy as np


def col_min(a, ncols: int = 0) -> np.ndarray:
    """``a[:, :ncols].min(axis=0)`` (all columns when ``ncols`` is 0), column by column."""
    return np.array([a[:, j].min() for j in range(ncols or a.shape[1])])


def col_max(a, ncols: int = 0) -> np.ndarray:
    """``a[:, :ncols].max(axis=0)`` (all columns when ``ncols`` is 0), column by column."""
    return np.array([a[:, j].max() for j in range(ncols or a.shape[1])])


def blocks(n: int, size: int):
    """``(start, stop)`` of the consecutive blocks of at most ``size`` of ``range(n)``."""
    return ((a, min(a + size, n)) for a in range(0, n, size))


def take_rows(a, idx) -> np.ndarray:
    """``np.take(a, idx, axis=0)`` of a 2-D array; a column-major ``a`` (each column contiguous)
    column by column into a column-major result (numpy's take copies such an array whole
    first: 3.4 ms against 0.26 for 60,000 of 500,000 x 3). The same values; ``idx`` must be
    valid indices (a negative one counts from the end, as in ``np.take``; none is clipped)."""
    if a.shape[0] < 2 or a.strides[0] != a.itemsize:       # not column-major (or one row)
        return np.take(a, idx, axis=0)
    out = np.empty((a.shape[1], len(idx)), a.dtype).T
    for j in range(a.shape[1]):
        np.take(a[:, j], idx, out=out[:, j], mode="wrap")    # unbuffered (numpy buffers "raise")
    return out


def floor_cells(xy, origin, cell, out) -> np.ndarray:
    """``floor((xy - origin) / cell)`` of the first two columns of ``xy`` into the integer (n, 2)
    array ``out`` (either layout), column by column: the numbers of the broadcast expression, at
    a third of its cost (an (n, 2) - (2,) broadcast runs n two-element loops)."""
    f = np.empty(xy.shape[0])
    for j in range(2):
        np.subtract(xy[:, j], origin[j], out=f)
        f /= cell
        np.floor(f, out=f)
        out[:, j] = f
    return out
