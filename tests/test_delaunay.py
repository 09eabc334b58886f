"""The TIN's triangulation (lidarcal/delaunay.py), on both of its paths: CDT (``pythoncdt``) and
qhull (``scipy.spatial.Delaunay``).

Known answers: scipy's Delaunay triangles (unique for points in general position), the
empty-circumcircle property and the convex hull's area (where four points share a circle and
the triangulation is not unique), scipy's own errors on degenerate input, and the calibration
of a small mission, which must not depend on the path (the same bytes).
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull, Delaunay, QhullError, cKDTree

from lidarcal import delaunay as dl


@pytest.fixture(params=["cdt", "qhull"])
def backend(request, monkeypatch):
    if request.param == "qhull":
        monkeypatch.setattr(dl, "_cdt", None)
    elif dl._cdt is None:
        pytest.skip("pythoncdt is not installed (pip install pythoncdt): only the qhull path runs")
    assert dl.backend() == request.param
    return request.param


def _tri_set(simplices):
    return {tuple(t) for t in np.sort(simplices, 1)}


def _check_triangulation(points, simplices, neighbors, delaunay_tol=1e-9):
    """scipy's layout (neighbour j across the edge opposite vertex j, -1 exactly on the hull),
    the hull covered once (the areas add up to the convex hull's), every circumcircle empty."""
    t = simplices.shape[0]
    assert simplices.dtype == np.intc and neighbors.dtype == np.intc
    for j in range(3):
        a, b = simplices[:, (j + 1) % 3], simplices[:, (j + 2) % 3]
        has = neighbors[:, j] >= 0
        other = simplices[neighbors[has, j]]
        assert np.all((other == a[has, None]).any(1) & (other == b[has, None]).any(1))
        assert not np.any((other == simplices[has, j, None]).any(1))
    edges = np.sort(np.concatenate([simplices[:, [1, 2]], simplices[:, [2, 0]], simplices[:, [0, 1]]]), 1)
    _, inv, cnt = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    assert cnt.max() <= 2
    once = (cnt[inv.ravel()] == 1).reshape(3, t).T
    assert np.array_equal(once, neighbors < 0)
    p0, p1, p2 = (points[simplices[:, c]] for c in range(3))
    area = 0.5 * np.abs((p1[:, 0] - p0[:, 0]) * (p2[:, 1] - p0[:, 1]) - (p2[:, 0] - p0[:, 0]) * (p1[:, 1] - p0[:, 1]))
    used = np.unique(simplices)
    assert area.min() > 0
    assert area.sum() == pytest.approx(ConvexHull(points[used]).volume, rel=1e-9)
    # circumcentres: no point strictly inside any circumcircle
    a, b = p1 - p0, p2 - p0
    d = 2.0 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    ux = (b[:, 1] * (a ** 2).sum(1) - a[:, 1] * (b ** 2).sum(1)) / d
    uy = (a[:, 0] * (b ** 2).sum(1) - b[:, 0] * (a ** 2).sum(1)) / d
    centre = p0 + np.column_stack([ux, uy])
    radius = np.hypot(ux, uy)
    inside = cKDTree(points[used]).query_ball_point(centre, radius * (1 - delaunay_tol), return_length=True)
    assert inside.max() == 0


def test_random_points_give_scipys_triangles(backend):
    """Points in general position (LAS millimetres, a tile 50 m wide, shifted near the origin
    as ShiftedTIN does): the Delaunay triangulation is unique, and both paths give scipy's."""
    r = np.random.default_rng(1)
    xy = np.round(r.uniform(0, 50, (2900, 2)) * 1000) / 1000 - 25.0
    points, simplices, neighbors = dl.delaunay(xy)
    assert np.array_equal(points, xy)
    assert _tri_set(simplices) == _tri_set(Delaunay(xy).simplices)
    _check_triangulation(points, simplices, neighbors)
    again = dl.delaunay(xy)                                     # deterministic, to the triangle order
    assert np.array_equal(again[1], simplices) and np.array_equal(again[2], neighbors)


def test_the_real_samples_get_a_delaunay_triangulation(real_data):
    """The leeward points (LAS 1.2): CDT gives qhull's triangles. The NCALM Titan scan cycle
    (LAS 1.4, cm coordinates on regular scan lines, so many near-cocircular points): CDT's is a
    Delaunay triangulation (no point in any circumcircle) of the whole hull, qhull's, which merges
    nearly cocircular facets, is not, and differs from it on under 1 % of the triangles."""
    import laspy

    if dl._cdt is None:
        pytest.skip("pythoncdt is not installed (pip install pythoncdt)")
    for f in (real_data / "leeward" / "points.las", real_data / "ncalm-titan" / "112-one-scan-cycle.laz"):
        las = laspy.read(str(f))
        xy = np.column_stack([np.asarray(las.x), np.asarray(las.y)])
        xy = xy - np.floor(xy.mean(axis=0))
        points, simplices, neighbors = dl.delaunay(xy)
        _check_triangulation(points, simplices, neighbors)
        ref = Delaunay(xy)
        assert np.unique(simplices).size == np.unique(ref.simplices).size
        got, want = _tri_set(simplices), _tri_set(ref.simplices)
        if f.suffix == ".las":
            assert got == want
        else:
            assert 0 < len(got - want) < 0.01 * len(want)
            with pytest.raises(AssertionError):
                _check_triangulation(ref.points, ref.simplices, ref.neighbors)


def test_duplicates_are_triangulated_once_the_first_kept(backend):
    r = np.random.default_rng(2)
    xy = np.round(r.uniform(0, 30, (800, 2)), 2)
    dup = np.vstack([xy, xy[[5, 17, 400]], xy[[5]]])            # later copies of points 5, 17, 400
    points, simplices, neighbors = dl.delaunay(dup)
    used = np.unique(simplices)
    assert points.shape == dup.shape
    assert not np.isin(np.arange(800, 804), used).any() and np.isin([5, 17, 400], used).all()
    assert _tri_set(simplices) == _tri_set(dl.delaunay(xy)[1]) == _tri_set(Delaunay(xy).simplices)
    _check_triangulation(points, simplices, neighbors)


def test_a_grid_gets_a_valid_delaunay_triangulation(backend):
    """On a grid four points share each circle: the triangulation is not unique, and the paths
    may choose differently; each is a Delaunay triangulation of the whole hull."""
    g = np.arange(0.0, 20.0, 0.5)
    xy = np.array(np.meshgrid(g, g)).reshape(2, -1).T
    points, simplices, neighbors = dl.delaunay(xy)
    assert np.unique(simplices).size == xy.shape[0]
    assert simplices.shape[0] == 2 * (g.size - 1) ** 2
    _check_triangulation(points, simplices, neighbors)


@pytest.mark.parametrize("xy, error", [
    ([[0, 0], [1, 1], [2, 2]], QhullError),               # collinear
    ([[0, 0], [1, 1], [0, 0], [2, 2]], QhullError),       # collinear with a duplicate
    ([[0, 0], [1, 1]], QhullError),                       # too few points
    ([[3, 3]] * 4, QhullError),                           # one point, four times
    (np.zeros((0, 2)), ValueError),
    ([[0, 0], [1, 0], [np.nan, 1]], ValueError),
])
def test_degenerate_input_raises_as_scipy_does(backend, xy, error):
    with pytest.raises(error):
        dl.delaunay(np.asarray(xy, float))


def test_the_calibration_does_not_depend_on_the_path(small_mission, monkeypatch):
    """The same estimates, sigmas and covariance, bit for bit, with CDT and with qhull: the
    simulated points are in general position, so the TINs are the same triangles."""
    if dl._cdt is None:
        pytest.skip("pythoncdt is not installed (pip install pythoncdt)")
    from lidarcal.calibration import calibrate
    from lidarcal.io.slim import read_strips_slim

    strips = read_strips_slim(small_mission.strip_paths)
    traj = small_mission.trajectory()
    opts = dict(iterations=3, max_tiles_per_pair=8, switch_to_plain=False, engine="threads")
    fast = calibrate(strips, traj, **opts)
    monkeypatch.setattr(dl, "_cdt", None)
    slow = calibrate(strips, traj, **opts)
    assert fast.q == slow.q > 0
    for f in ("delta", "sigmas", "covariance"):
        assert np.array_equal(getattr(fast, f), getattr(slow, f)), f
