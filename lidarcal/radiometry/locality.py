"""The cells of a streamed chunk, its halo, and the check that the points are local in file order
(:mod:`lidarcal.radiometry.streamed`; docs/scale.md, "Intensity, streamed").

Each chunk's points of one flight line get their cells on the line's normal grid once, when the
chunk is admitted (:func:`chunk_cells`), with the bounding box of those cells and of every block
of :data:`HALO_BLOCK` points. The boxes serve twice:

- the halo (:func:`near`): the points of a neighbouring chunk within the box of a chunk's cells
  plus one cell are found among the blocks whose boxes meet it, not among all of its points
  (in time order only the end of the chunk before and the start of the chunk after do). For a
  line at an angle to the grid the box holds most of the neighbours' points, and
  :func:`in_cells` finds those in the cells near the chunk's among blocks of
  :data:`FINE_BLOCK` points whose boxes meet a coarse grid of those cells;
- the locality bitmap (:func:`mark`): the chunk's cells are marked on a dense grid over their
  box, one store a point, and that grid is reduced to the bitmap's super-cells (``g`` x ``g``
  cells) by ``np.logical_or.reduceat`` over its rows and columns; the per-point super-cell
  arithmetic, an integer division a coordinate, is only needed when the box is too large.

Both give what the point-by-point computations give (the same points in the same order; the
same bitmap), so the corrected files do not change (``tests/test_scale.py``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..arrays import col_max, col_min, floor_cells

HALO_BLOCK = 4096          # points a block of the chunks' cell boxes
_MARK_BOX = 4_000_000      # cells: a chunk's occupancy grid up to this many (or one a point), else per point


class NotLocal(Exception):
    """The points are not local enough in file order for the chunk halo."""


@dataclass
class ChunkCells:
    """The cells ``ij`` (n, 2) of one chunk's points of one flight line, their box ``lo``..``hi``
    (inclusive; None without points) and the boxes ``bmin``, ``bmax`` (nb, 2) of the blocks of
    :data:`HALO_BLOCK` points."""

    ij: np.ndarray
    lo: Optional[np.ndarray] = None
    hi: Optional[np.ndarray] = None
    bmin: Optional[np.ndarray] = None
    bmax: Optional[np.ndarray] = None
    occupied: Optional[np.ndarray] = None    # (set by mark) the cells' bool grid over lo - 1 .. hi + 1
    fine: Optional[tuple] = None             # (by in_cells) the boxes of its blocks of FINE_BLOCK points


NO_CELLS = ChunkCells(np.zeros((0, 2), np.int64))


def cells(xy, line) -> np.ndarray:
    """``floor((xy - line.lo) / line.cell) + 1`` as int64 (n, 2), column-major: the cells of the
    line's normal grid, one cell of border (:func:`lidarcal.radiometry.normals.grid_normals`'s
    grid, shifted)."""
    ij = floor_cells(xy, line.lo, line.cell, np.empty((2, xy.shape[0]), np.int64).T)   # column-major
    ij += 1
    return ij


def chunk_cells(xy, line) -> ChunkCells:
    """:class:`ChunkCells` of the points ``xy`` on ``line``'s grid."""
    ij = cells(xy, line)
    n = ij.shape[0]
    if n == 0:
        return ChunkCells(ij)
    bmin, bmax = _block_boxes(ij, HALO_BLOCK)
    return ChunkCells(ij, col_min(bmin), col_max(bmax), bmin, bmax)


def _block_boxes(ij, size):
    """``(bmin, bmax)`` (nb, 2): the cell boxes of the consecutive blocks of ``size`` points."""
    starts = np.arange(0, ij.shape[0], size)
    bmin = np.stack([np.minimum.reduceat(ij[:, j], starts) for j in range(2)], axis=1)
    bmax = np.stack([np.maximum.reduceat(ij[:, j], starts) for j in range(2)], axis=1)
    return bmin, bmax


def in_box(ij, lo, hi):
    """``np.all((ij >= lo) & (ij <= hi), axis=1)``, column by column."""
    inside = np.greater_equal(ij[:, 0], lo[0])
    inside &= ij[:, 0] <= hi[0]
    inside &= ij[:, 1] >= lo[1]
    inside &= ij[:, 1] <= hi[1]
    return inside


def near(cc: ChunkCells, lo, hi) -> np.ndarray:
    """Indices (in order) of the points of ``cc`` whose cells lie in the box ``lo``..``hi``:
    :func:`in_box` on the blocks whose boxes meet it only."""
    ij = cc.ij
    n = ij.shape[0]
    if n == 0:
        return np.zeros(0, np.intp)
    hit = _hits(cc, lo, hi)
    if hit.size == 0:
        return np.zeros(0, np.intp)
    cut = np.flatnonzero(np.diff(hit) != 1)              # runs of consecutive blocks
    starts = hit[np.concatenate(([0], cut + 1))] * HALO_BLOCK
    stops = np.minimum((hit[np.concatenate((cut, [hit.size - 1]))] + 1) * HALO_BLOCK, n)
    keep = [np.flatnonzero(in_box(ij[a:b], lo, hi)) + a for a, b in zip(starts, stops)]
    return keep[0] if len(keep) == 1 else np.concatenate(keep)


def box_count(cc: ChunkCells, lo, hi) -> int:
    """How many points of ``cc`` the blocks whose boxes meet the box ``lo``..``hi`` hold (an upper
    bound of :func:`near`'s count, from the boxes alone)."""
    n = cc.ij.shape[0]
    if n == 0:
        return 0
    hit = _hits(cc, lo, hi)
    return int(np.sum(np.minimum((hit + 1) * HALO_BLOCK, n) - hit * HALO_BLOCK))


def _hits(cc: ChunkCells, lo, hi) -> np.ndarray:
    """The blocks of ``cc`` whose boxes meet the box ``lo``..``hi``."""
    bmin, bmax = cc.bmin, cc.bmax
    return np.flatnonzero((bmin[:, 0] <= hi[0]) & (bmax[:, 0] >= lo[0]) & (bmin[:, 1] <= hi[1]) & (bmax[:, 1] >= lo[1]))


FINE_BLOCK = 64            # points a block of in_cells' boxes (about 25 m of a scan line)
COARSE = 8                 # cells a side of in_cells' coarse grid


class CellSet:
    """A chunk's neighbourhood (:func:`neighbourhood`, the bool grid ``need`` (hl, wl) over the
    box from ``lo``) with a summed-area table of its ``COARSE`` x ``COARSE`` super-cells, to find
    the points of a neighbouring chunk in it (:func:`in_cells`)."""

    def __init__(self, need, lo):
        self.need, self.lo = need, lo
        hl, wl = need.shape
        g = COARSE
        ph, pw = -(-hl // g) * g, -(-wl // g) * g
        pad = np.zeros((ph, pw), bool)
        pad[:hl, :wl] = need
        coarse = pad.reshape(ph // g, g, pw // g, g).any(axis=(1, 3))
        self.sat = np.zeros((coarse.shape[0] + 1, coarse.shape[1] + 1), np.int32)
        np.cumsum(np.cumsum(coarse, axis=0, dtype=np.int32), axis=1, out=self.sat[1:, 1:])


def in_cells(cc: ChunkCells, cs: CellSet):
    """``(indices, cells)`` of the points of ``cc`` (in order) whose cells are in the cell set
    ``cs``: those of :func:`near` on its box whose cells are in its grid, found among the blocks
    of :data:`FINE_BLOCK` points whose boxes meet one of its coarse super-cells (a flight line at
    an angle to the grid: a chunk's box holds most of its neighbours' points, its cells few)."""
    n = cc.ij.shape[0]
    if cc.fine is None:
        cc.fine = _block_boxes(cc.ij, FINE_BLOCK)
    (i0, j0), (i1, j1) = (b.T for b in cc.fine)
    hl, wl = cs.need.shape
    g, sat = COARSE, cs.sat
    ch, cw = sat.shape[0] - 1, sat.shape[1] - 1
    c0, c1 = np.clip((i0 - cs.lo[0]) // g, 0, cw), np.clip((i1 - cs.lo[0]) // g + 1, 0, cw)
    r0, r1 = np.clip((j0 - cs.lo[1]) // g, 0, ch), np.clip((j1 - cs.lo[1]) // g + 1, 0, ch)
    hit = np.flatnonzero((sat[r1, c1] - sat[r0, c1] - sat[r1, c0] + sat[r0, c0]) > 0)
    if hit.size == 0:
        return np.zeros(0, np.intp), np.zeros((0, 2), np.int64)
    idx = (hit[:, None] * FINE_BLOCK + np.arange(FINE_BLOCK)).ravel()
    if idx[-1] >= n:
        idx = idx[idx < n]
    i = np.take(cc.ij[:, 0], idx) - cs.lo[0]
    j = np.take(cc.ij[:, 1], idx) - cs.lo[1]
    ok = (i >= 0) & (i < wl) & (j >= 0) & (j < hl)
    flat = j * wl
    flat += i
    flat[~ok] = 0
    ok &= np.take(cs.need.ravel(), flat)
    sel = np.flatnonzero(ok)
    idx = np.take(idx, sel)
    ij = np.empty((2, sel.size), np.int64).T
    np.add(np.take(i, sel), cs.lo[0], out=ij[:, 0])
    np.add(np.take(j, sel), cs.lo[1], out=ij[:, 1])
    return idx, ij


def neighbourhood(cc: ChunkCells):
    """The cells within one cell of the chunk's cells ``cc``, as a flat bool grid over their box
    plus one cell (``cc.lo - 1`` .. ``cc.hi + 1``, rows of ``cc.hi[0] - cc.lo[0] + 3`` cells): the
    only cells whose moments enter the chunk's 3 x 3 blocks. A flight line at an angle to the
    grid fills its box far less than one along an axis (a third at 37 degrees), and the points of
    the neighbouring chunks in the rest of the box enter no block."""
    occ = cc.occupied if cc.occupied is not None else _occupied(cc)
    return _dilate(occ).ravel()


def _occupied(cc: ChunkCells):
    """The chunk's cells as a bool grid (rows, columns) over their box plus one cell."""
    lo = cc.lo - 1
    wl, hl = int(cc.hi[0] - lo[0]) + 2, int(cc.hi[1] - lo[1]) + 2
    flat = cc.ij[:, 1] - lo[1]
    flat *= wl
    flat += cc.ij[:, 0]
    flat -= lo[0]
    occ = np.zeros(wl * hl, bool)
    occ[flat] = True
    return occ.reshape(hl, wl)


def _supercells(lo, hi, b0, g, size):
    """The bitmap coordinate of each cell ``lo..hi`` of one axis, ``(c - b0) // g + 1`` clipped to
    ``1..size - 2`` (cells outside the header's bounds go on the bitmap's edge), and the first
    cell of each run of equal coordinates (they are consecutive integers)."""
    b = (np.arange(lo, hi + 1, dtype=np.int64) - b0) // g + 1
    np.clip(b, 1, size - 2, out=b)
    starts = np.flatnonzero(np.concatenate(([True], b[1:] != b[:-1])))
    return b, starts


def mark(line, cc: ChunkCells):
    """The super-cells of a chunk (its cells ``cc``) on the window of the locality bitmap
    ``line.seen`` they touch, and that window dilated by one: ``(rows, cols, marked, dilated)``.
    Cells outside the header's bounds are put on the bitmap's edge: that can only find a chunk
    not local that is (a whole-file run instead), never miss one."""
    h, w = line.seen.shape
    ij, lo, hi = cc.ij, cc.lo, cc.hi
    wb, hb = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
    if wb * hb > max(_MARK_BOX, ij.shape[0]):
        return _mark_points(line, ij)
    cc.occupied = _occupied(cc)          # kept for the chunk's neighbourhood (its halo)
    occ = cc.occupied[1:-1, 1:-1]
    bx, sx = _supercells(lo[0], hi[0], line.b0[0], line.g, w)
    by, sy = _supercells(lo[1], hi[1], line.b0[1], line.g, h)
    if sx.size < bx.size:
        occ = np.logical_or.reduceat(occ, sx, axis=1)
    if sy.size < by.size:
        occ = np.logical_or.reduceat(occ, sy, axis=0)
    m = np.zeros((occ.shape[0] + 2, occ.shape[1] + 2), bool)     # one super-cell of margin
    m[1:-1, 1:-1] = occ
    return (slice(int(by[0]) - 1, int(by[-1]) + 2), slice(int(bx[0]) - 1, int(bx[-1]) + 2), m, _dilate(m))


def _mark_points(line, ij):
    """:func:`mark` point by point (a chunk whose cells' box is too large for a dense grid)."""
    h, w = line.seen.shape
    b = (ij - line.b0) // line.g + 1
    np.clip(b[:, 0], 1, w - 2, out=b[:, 0])
    np.clip(b[:, 1], 1, h - 2, out=b[:, 1])
    lo, hi = col_min(b) - 1, col_max(b) + 2          # one super-cell of margin for the dilation
    m = np.zeros((int(hi[1] - lo[1]), int(hi[0] - lo[0])), bool)
    m[b[:, 1] - lo[1], b[:, 0] - lo[0]] = True
    return slice(int(lo[1]), int(hi[1])), slice(int(lo[0]), int(hi[0])), m, _dilate(m)


def _dilate(m):
    d = m.copy()
    d[1:, :] |= m[:-1, :]
    d[:-1, :] |= m[1:, :]
    e = d.copy()
    e[:, 1:] |= d[:, :-1]
    e[:, :-1] |= d[:, 1:]
    return e


def check_locality(line, cc: ChunkCells):
    """Mark the next chunk of the file (``cc``: the cells of its points of this line, maybe none);
    :class:`NotLocal` when they come near a chunk two or more chunks before."""
    if len(line.marks) == 2:
        old = line.marks.pop(0)
        if old is not None:
            rows, cols, dilated = old
            line.seen[rows, cols] |= dilated
    if cc.ij.shape[0] == 0:
        line.marks.append(None)
        return
    rows, cols, m, dilated = mark(line, cc)
    if np.any(m & line.seen[rows, cols]):
        raise NotLocal()
    line.marks.append((rows, cols, dilated))
