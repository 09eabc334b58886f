"""The streamed intensity's cells, halo and locality bitmap (lidarcal.radiometry.locality): the
fast paths select what the point-by-point ones select."""
import math
from types import SimpleNamespace

import numpy as np
import pytest

from lidarcal.radiometry import locality as L


def _line(cell=0.5, lo=(1000.0, 2000.0), span=(800.0, 600.0), g=None, cells_limit=None):
    lo = np.array(lo)
    line = SimpleNamespace(cell=cell, lo=lo, marks=[])
    line.b0 = np.array([1, 1], np.int64)
    w = int(span[0] / cell) + 3
    h = int(span[1] / cell) + 3
    line.g = g if g is not None else max(1, int(math.ceil(math.sqrt(w * h / (cells_limit or 16_000_000)))))
    line.seen = np.zeros((h // line.g + 3, w // line.g + 3), bool)
    return line


def _points(n, seed, lo=(1000.0, 2000.0), size=(300.0, 40.0)):
    rng = np.random.default_rng(seed)
    return np.asarray(lo) + rng.random((n, 2)) * np.asarray(size)


def test_cells_are_the_floor_of_the_grid():
    line = _line()
    xy = _points(10_000, 1)
    xy[0] = line.lo                                   # on a cell corner
    xy[1] = line.lo + 3 * line.cell
    ij = L.cells(xy, line)
    assert ij.dtype == np.int64
    np.testing.assert_array_equal(ij, np.floor((xy - line.lo) / line.cell).astype(np.int64) + 1)
    assert tuple(ij[0]) == (1, 1) and tuple(ij[1]) == (4, 4)


def test_chunk_cells_boxes_bound_their_blocks():
    line = _line()
    cc = L.chunk_cells(_points(3 * L.HALO_BLOCK + 17, 2), line)
    assert cc.bmin.shape == (4, 2)
    for b in range(4):
        part = cc.ij[b * L.HALO_BLOCK:(b + 1) * L.HALO_BLOCK]
        np.testing.assert_array_equal(cc.bmin[b], part.min(axis=0))
        np.testing.assert_array_equal(cc.bmax[b], part.max(axis=0))
    np.testing.assert_array_equal(cc.lo, cc.ij.min(axis=0))
    np.testing.assert_array_equal(cc.hi, cc.ij.max(axis=0))
    assert L.chunk_cells(np.zeros((0, 2)), line).lo is None


@pytest.mark.parametrize("order", ["time", "shuffled"])
def test_near_selects_the_points_in_the_box_in_order(order):
    line = _line()
    # a swath swept along x: points in time order are local, shuffled ones are not
    xy = _points(50_000, 3)
    xy = xy[np.argsort(xy[:, 0], kind="stable")] if order == "time" else xy
    cc = L.chunk_cells(xy, line)
    for lo, hi in (((10, 5), (60, 90)), ((0, 0), (10 ** 6, 10 ** 6)), ((-50, -50), (-1, -1)), ((300, 5), (302, 9))):
        lo, hi = np.array(lo), np.array(hi)
        want = np.flatnonzero(np.all((cc.ij >= lo) & (cc.ij <= hi), axis=1))
        got = L.near(cc, lo, hi)
        np.testing.assert_array_equal(got, want)
    assert L.near(L.NO_CELLS, np.array([0, 0]), np.array([5, 5])).size == 0


@pytest.mark.parametrize("g", [1, 3, 8])
def test_mark_equals_the_point_by_point_marks(g):
    line = _line(g=g)
    xy = np.concatenate([_points(20_000, 4), _points(500, 5, lo=(900.0, 1900.0), size=(2000.0, 1000.0))])
    for part in (xy[:20_000], xy[20_000:], xy):       # inside the bounds; partly outside (clipped)
        cc = L.chunk_cells(part, line)
        rows, cols, m, d = L.mark(line, cc)
        rows2, cols2, m2, d2 = L._mark_points(line, cc.ij)
        assert (rows, cols) == (rows2, cols2)
        np.testing.assert_array_equal(m, m2)
        np.testing.assert_array_equal(d, d2)
        assert line.seen[rows, cols].shape == m.shape


def test_check_locality_finds_a_chunk_returning_two_chunks_later():
    line = _line()
    a, b, c = (L.chunk_cells(_points(5000, s, lo=(1000.0 + 100 * s, 2000.0), size=(40.0, 40.0)), line)
               for s in range(3))
    for cc in (a, b, c):                                # a swath moving on: local
        L.check_locality(line, cc)
    back = L.chunk_cells(_points(5000, 9, lo=(1010.0, 2010.0), size=(5.0, 5.0)), line)
    with pytest.raises(L.NotLocal):                     # back over chunk a, three chunks on
        L.check_locality(line, back)
    L.check_locality(line, L.NO_CELLS)                  # a chunk without points of this line
    assert line.marks[-1] is None


def test_halo_cuts_every_neighbour_when_one_needs_it():
    """A chunk at an angle to the grid whose earlier neighbour has few points in its box and the
    later one many: both are cut to the cells near the chunk's (the compact grid holds only
    those), and its normals are the whole-cloud normals, bit for bit. Before the cut was decided
    on all neighbours, the earlier one's uncut points fell outside the compact grid's rows
    (a negative cell: ValueError, or another row's cell)."""
    from lidarcal.radiometry import halo as H
    from lidarcal.radiometry.normals import grid_normals, normal_frame

    rng = np.random.default_rng(3)

    def band(n, s0, s1):          # a swath flown at 45 degrees: s along the track, u across it
        s = np.sort(rng.uniform(s0, s1, n))
        u = rng.uniform(-400, 400, n)
        x, y = 1000 + (s - u) / np.sqrt(2), 2000 + (s + u) / np.sqrt(2)
        return np.column_stack([x, y, 100 + 0.01 * x + rng.normal(0, 0.01, n)])

    a, own, b = band(400, 50, 100), band(20000, 100, 150), band(20000, 150, 200)
    cloud = np.vstack([a, own, b])
    cell, lo, c0 = normal_frame(cloud)
    line = SimpleNamespace(cell=cell, lo=lo, c0=c0)
    chunks = [SimpleNamespace(i=i) for i in range(3)]
    parts, cells = {}, {}
    for c, p in zip(chunks, (a, own, b)):
        p = np.asfortranarray(p)
        parts[id(c)] = {0: (slice(None), p)}
        cells[(id(c), 0)] = L.chunk_cells(p[:, :2], line)
    near_a = L.near(cells[(id(chunks[0]), 0)], cells[(id(chunks[1]), 0)].lo - 1, cells[(id(chunks[1]), 0)].hi + 1)
    assert 0 < near_a.size <= H._NEED * own.shape[0]          # the earlier neighbour alone would not cut
    h = H.chunk_halo(chunks, chunks[1], 0, cells, parts)
    assert h.width > 0                                         # the compact grid
    assert h.parts[0][0].shape[0] < near_a.size                # the earlier neighbour cut too
    got = H.window_normals(h, line)
    want = grid_normals(cloud)[0][a.shape[0]:a.shape[0] + own.shape[0]]
    assert np.isfinite(got).mean() > 0.9
    assert np.array_equal(np.nan_to_num(got, nan=9.0), np.nan_to_num(want, nan=9.0))


@pytest.mark.parametrize("angle", [0.0, 30.0, 45.0, 80.0])
def test_in_cells_finds_what_near_and_the_neighbourhood_find(angle):
    """in_cells (fine blocks, a coarse summed-area table) gives the points, in order, and cells
    that near() on the box followed by the neighbourhood's cut gives; box_count bounds near()."""
    rng = np.random.default_rng(int(angle))
    line = _line(cell=1.0, lo=(0.0, 0.0), span=(2000.0, 2000.0))
    a = np.radians(angle)

    def swath(n, s0, s1):
        s, u = np.sort(rng.uniform(s0, s1, n)), rng.uniform(-300, 300, n)
        return np.column_stack([1000 + s * np.sin(a) + u * np.cos(a), 1000 + s * np.cos(a) - u * np.sin(a)])

    own = L.chunk_cells(swath(30_000, 0, 60), line)
    lo, hi = own.lo - 1, own.hi + 1
    wl, hl = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
    need = L.neighbourhood(own)
    cs = L.CellSet(need.reshape(hl, wl), lo)
    for s0, s1, n in ((-60, 0, 30_000), (60, 120, 30_003), (500, 560, 1000), (-3, 3, 10)):
        cx = L.chunk_cells(swath(n, s0, s1), line)
        keep = L.near(cx, lo, hi)
        assert keep.size <= L.box_count(cx, lo, hi) <= n
        ij = cx.ij[keep]
        want = keep[need[(ij[:, 1] - lo[1]) * wl + (ij[:, 0] - lo[0])]]
        got, got_ij = L.in_cells(cx, cs)
        assert want.size > 0 or s0 == 500             # the adjacent chunks reach the cells near it
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got_ij, cx.ij[want])
    assert L.box_count(L.NO_CELLS, lo, hi) == 0
