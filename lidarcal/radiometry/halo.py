"""The halo of a streamed chunk and its normals' 3 x 3 block sums (:mod:`lidarcal.radiometry.streamed`;
docs/scale.md, "Intensity: normals with a halo").

The normals of chunk k are fitted on the points of chunks k-1, k and k+1 of its flight line
(:func:`chunk_halo`): all of its own, and those of the neighbours in the cells within one cell of its
cells (the only cells whose moments enter its blocks). The moments of each cell are summed over
the same points in the same order as the whole-file ``np.bincount`` of
:func:`lidarcal.radiometry.normals.grid_normals`, and the blocks with its additions in its order,
on one of three grids (:func:`window_normals`): the box of the chunk's cells (a line along a grid
axis), a compact grid of each row's span (a line at an angle to the grid), or the sorted cells (a
chunk spread over a large area). So the normals, and the file, are those of the whole-file path,
byte for byte (``tests/test_scale.py``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..arrays import col_min, take_rows
from .locality import CellSet, ChunkCells, box_count, in_cells, near, neighbourhood
from .normals import block_sums, block_sums_sparse, cell_columns, cell_moments, centred, normals_from_moments


def window_normals(halo, line, min_points=5, max_rms=0.15, max_offset=0.25):
    """Normals of the chunk's own points in ``halo`` (:func:`chunk_halo`: the chunk's points and its
    neighbours', in file order, with their cells) from the cell moments of all of them, as
    :func:`lidarcal.radiometry.normals.grid_normals` computes them (same sums, same order)."""
    if halo.width:
        S, inverse, p = _compact_block_sums(halo, line)
    elif halo.dense:
        lo, hi = halo.own.lo - 1, halo.own.hi + 1
        S, inverse, p = _dense_block_sums(halo, line, lo, int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1)
    else:
        S, inverse, p = _sparse_block_sums(halo, line)
    return normals_from_moments(S, p, inverse, min_points, max_rms, max_offset)


# the compact grid of a chunk's cells up to this many cells (or one a point; 240 bytes a cell),
# else the sorted sparse cells
_DENSE_CELLS = 250_000
_BOX_CELLS = 16_000_000     # a chunk's box up to this many cells gets the bool grid of its neighbourhood


def _dense_block_sums(halo, line, lo, wl, hl):
    """Block sums (10, K) of the K occupied cells of the chunk's bounding box (plus one cell),
    on a dense local grid: the moments per cell by ``np.bincount`` over the halo's points (file
    order), the 3 x 3 block as ``grid_normals`` adds them
    (:func:`lidarcal.radiometry.normals.block_sums`; the points by :func:`_stack`). Returns
    ``(S, the own points' columns of S, the own points' centred coordinates)``."""
    local, p = _stack(halo, line, lo, wl)
    size = wl * hl
    M = cell_moments(local, p, size)
    B = block_sums(M, wl)
    own = slice(halo.first, halo.first + halo.count)
    cells = np.flatnonzero(M[0] > 0)
    if cells.size >= _FILLED * size:       # planes on every cell of the grid (an empty one gets NaN)
        return B, local[own], tuple(c[own] for c in p)
    return B.take(cells, axis=1), cell_columns(cells, size, local[own]), tuple(c[own] for c in p)


# a grid at least this full has its planes fitted on every cell, not gathered to the occupied
# ones (a swath along a grid axis fills 99 % of a chunk's box; the same plane a cell either way)
_FILLED = 0.7


def _stack(halo, line, lo, width, first_col=None):
    """The halo's points' cells on a grid of rows of ``width`` cells from the box's corner ``lo``
    (row ``r`` starting at the box's column ``first_col[r]``, 0 without it) and their coordinates
    about the line's moment centre, written part by part into one array each (no stack of the
    parts): ``(flat cells, (x, y, z))``."""
    n = sum(xyz.shape[0] for xyz, _ in halo.parts)
    flat = np.empty(n, np.int64)
    p = tuple(np.empty(n) for _ in range(3))
    a = 0
    for xyz, ij in halo.parts:
        b = a + xyz.shape[0]
        seg = flat[a:b]
        np.subtract(ij[:, 1], lo[1], out=seg)
        row_first = None if first_col is None else np.take(first_col, seg)
        seg *= width
        seg += ij[:, 0]
        seg -= lo[0]
        if row_first is not None:
            seg -= row_first
        for j in range(3):
            np.subtract(xyz[:, j], line.c0[j], out=p[j][a:b])
        a = b
    return flat, p


def _compact_block_sums(halo, line):
    """Block sums (10, K) of the K cells of the chunk's own points, on a compact grid: each row
    of the chunk's box keeps the span of the cells within one cell of the chunk's (``halo.first_col``
    on, ``halo.width`` cells a row), so a flight line at an angle to the grid costs what one along
    an axis does. The moments per cell by ``np.bincount`` over the halo's points (file order); a
    row's three ``H = (M[-1] + M[0]) + M[+1]`` as shifts within the rows; the column of three rows
    ``(H[up] + H[0]) + H[down]`` gathered at the chunk's cells: the additions and the order of
    :func:`lidarcal.radiometry.normals.block_sums` on the whole grid. Returns ``(S, the own
    points' columns of S, the own points' centred coordinates)``."""
    W, L = halo.width, halo.first_col
    flat, p = _stack(halo, line, halo.own.lo - 1, W, L)
    size = W * L.size
    M = cell_moments(flat, p, size)
    own = slice(halo.first, halo.first + halo.count)
    occ = np.zeros(size, bool)
    occ[flat[own]] = True
    cells = np.flatnonzero(occ)
    rows = cells // W
    col = cells - rows * W + np.take(L, rows)    # the column in the box
    up = (rows - 1) * W + col - np.take(L, rows - 1)
    down = (rows + 1) * W + col - np.take(L, rows + 1)
    up -= 1                                      # the columns of h of the cells above, at, below
    down -= 1
    at = cells - 1
    S = np.empty((M.shape[0], cells.size))
    h = np.empty(size - 2)                       # h[k]: the row sum of cell k + 1, one moment at a time
    g = np.empty(cells.size)
    for m, out in zip(M, S):                     # (np.take mode "wrap": unbuffered; the indices are valid)
        np.add(m[:size - 2], m[1:size - 1], out=h)
        h += m[2:]
        np.take(h, up, out=out, mode="wrap")
        out += np.take(h, at, out=g, mode="wrap")
        out += np.take(h, down, out=g, mode="wrap")
    return S, cell_columns(cells, size, flat[own]), tuple(c[own] for c in p)


@dataclass
class Halo:
    """The points of one flight line that enter the normals of one chunk: ``parts`` (xyz, cells)
    in file order, the chunk's own points from point ``first`` of their stack, ``count`` of
    them; ``own`` their :class:`~.locality.ChunkCells`. The block sums are taken on the box's
    grid (``dense``), on the compact grid of ``width`` cells a row from ``first_col`` (the first
    cell of each row of the box, in its columns), or on the sorted cells (neither)."""

    parts: list
    first: int
    count: int
    own: ChunkCells
    dense: bool = False
    width: int = 0
    first_col: Optional[np.ndarray] = None


def chunk_halo(window, c, k, cells, parts) -> Halo:
    """The points of flight line ``k`` of the chunks ``window`` (in file order) that can enter
    the normals of chunk ``c``: all of ``c`` and those of its neighbours in the cells within one
    cell of its cells (:func:`.locality.neighbourhood`; within the bounding box of its cells plus
    one cell when that box is too large for a grid: the sparse path cuts them itself), with their
    cells; the neighbours' are found among their blocks whose boxes meet it
    (:func:`.locality.near`)."""
    own = cells[(id(c), k)]
    n = own.ij.shape[0]
    lo, hi = own.lo - 1, own.hi + 1
    wl, hl = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
    fits = _DENSE_CELLS > 0 and wl * hl <= max(_BOX_CELLS, 8 * n)
    # a line at an angle to the grid (the neighbours' blocks in the box hold more than _NEED of the
    # chunk's points): every neighbour's points taken in the cells near the chunk's only
    angled = fits and any(box_count(cells[(id(x), k)], lo, hi) > _NEED * n
                          for x in window if x is not c and k in parts[id(x)])
    need = neighbourhood(own) if angled else None
    cs = CellSet(need.reshape(hl, wl), lo) if angled else None
    out, first = [], 0
    for x in window:
        if k not in parts[id(x)]:
            continue
        xyz = parts[id(x)][k][1]
        if x is c:
            first = sum(a.shape[0] for a, _ in out)
            out.append((xyz, own.ij))
            continue
        cx = cells[(id(x), k)]
        if cs is not None:
            keep, ij = in_cells(cx, cs)
        else:
            keep = near(cx, lo, hi)
            ij = take_rows(cx.ij, keep)
        if keep.size:
            out.append((take_rows(xyz, keep), ij))
    width, first_col = _compact_grid(need, wl, hl) if need is not None else (0, None)
    if width and not width * hl <= min(_COMPACT * wl * hl, max(_DENSE_CELLS, n)):
        width, first_col = 0, None
    dense = not width and _DENSE_CELLS > 0 and wl * hl <= max(_DENSE_CELLS, n)
    return Halo(out, first, n, own, dense, width, first_col)


_NEED = 0.05      # neighbours' points in the box above this share of the chunk's: cut to its cells' neighbourhood
_COMPACT = 0.8    # the compact grid when it is at most this fraction of the box (else the box's)


def _compact_grid(need, wl, hl):
    """``(width, first_col)`` of the compact grid of the cells ``need`` (flat bool, rows of ``wl``)."""
    need = need.reshape(hl, wl)
    any_ = need.any(axis=1)
    first_col = np.where(any_, need.argmax(axis=1), 0)
    last = np.where(any_, wl - 1 - need[:, ::-1].argmax(axis=1), 0)
    return int((last - first_col).max()) + 1, first_col


def _sparse_block_sums(halo, line):
    """:func:`_compact_block_sums` for a chunk spread over a large area: the cells within one
    cell of the chunk's cells, found by sorting (row-major on a local grid one cell wider than
    the halo's cells on each side, so the sort is that of the whole-file grid)."""
    xyz = np.concatenate([x for x, _ in halo.parts]) if len(halo.parts) > 1 else halo.parts[0][0]
    ij = np.concatenate([j for _, j in halo.parts]) if len(halo.parts) > 1 else halo.parts[0][1]
    first, count = halo.first, halo.count
    base = col_min(ij) - 1
    w = int(ij[:, 0].max() - base[0]) + 2
    flat = (ij[:, 1] - base[1]) * w + (ij[:, 0] - base[0])
    own = np.unique(flat[first:first + count])
    near_ = np.unique((own[:, None] + (np.array([-w, 0, w])[:, None] + np.array([-1, 0, 1])).ravel()).ravel())
    pos = np.minimum(np.searchsorted(near_, flat), near_.size - 1)
    keep = near_[pos] == flat
    first = int(np.count_nonzero(keep[:first]))
    sel = np.flatnonzero(keep)
    xyz, flat = take_rows(xyz, sel), np.take(flat, sel)
    uniq, inverse = np.unique(flat, return_inverse=True)
    size = uniq.size
    p = centred(xyz, line.c0)
    # the moments plus a zero column for absent neighbours (adding 0.0 is exact)
    M = np.zeros((10, size + 1))
    M[:, :size] = cell_moments(inverse, p, size)
    own = slice(first, first + count)
    return block_sums_sparse(M, uniq, w), inverse[own], tuple(c[own] for c in p)
