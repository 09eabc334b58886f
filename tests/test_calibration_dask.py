"""Calibration tile tasks on Dask and the fixed-order reduction (docs/scale.md *Calibration*).

Known answers: the local calibration (the Dask run must equal it to 1e-9 relative), the
whole-file reader (the slim reader must give the same arrays), a reference Delaunay of points
near the origin (the shifted TIN must keep every point), and a symbolic sum (the streaming tree
must add in the same tree as the level-by-level one).
"""
from __future__ import annotations

import numpy as np
import pytest


def test_streaming_tree_is_the_level_tree():
    from lidarcal.calibration.reduce import TreeSum, tree_sum

    def add(a, b):
        return f"({a}+{b})"

    for n in range(1, 70):
        items = [str(i) for i in range(n)]
        t = TreeSum(add)
        for x in items:
            t.push(x)
        assert t.result() == tree_sum(items, add), n
    # floating point: the same tree gives the same bytes, None is neutral
    r = np.random.default_rng(3)
    vals = [r.normal(size=(4, 4)) * 10.0 ** r.integers(-8, 8) for _ in range(37)]
    vals[5] = None
    t = TreeSum()
    for v in vals:
        t.push(v)
    assert np.array_equal(t.result(), tree_sum(vals, lambda a, b: b if a is None else a if b is None else a + b))
    assert TreeSum().result() is None


def test_partial_sums_on_touched_unknowns_equal_the_full_sums():
    """The tree of compact partial sums (each on the unknowns its tiles touch) gives the bytes
    of the tree of (P, P) matrices: the same additions, the zeros left out."""
    from lidarcal.adjustment import NormalEquations
    from lidarcal.calibration.observations import TileSums
    from lidarcal.calibration.reduce import TreeSum

    r = np.random.default_rng(11)
    P = 8 + 6 * 12
    full, part = TreeSum(), TreeSum()
    for k in range(45):
        nodes = np.sort(r.choice(12, size=r.integers(1, 4), replace=False))
        cols = np.concatenate([np.arange(8), (8 + 6 * nodes[:, None] + np.arange(6)).ravel()])
        n = int(r.integers(5, 40))
        g = r.normal(size=(n, cols.size)) * 10.0 ** r.integers(-3, 3)
        ne = NormalEquations.from_pairs(g, r.normal(size=n), r.uniform(0.5, 2, n), r.integers(0, 3, n) + k // 4,
                                        "p", a2=r.uniform(size=(n, 8)), resid=r.normal(size=n),
                                        a_full=g[:, :8].copy())
        ts = TileSums(cols, ne, np.zeros(0), {}, np.zeros(0))
        full.push(None if k == 7 else ts.full(P))      # a task without a result: neutral
        part.push(None if k == 7 else ts.partial())
    a, b = full.result(), part.result().full(P)
    assert np.array_equal(a.N, b.N) and np.array_equal(a.b, b.b) and np.array_equal(a.Nx, b.Nx)
    assert a.scores.keys() == b.scores.keys()
    assert all(np.array_equal(a.scores[key], b.scores[key]) for key in a.scores)
    assert a.lpl == b.lpl and a.q == b.q and np.array_equal(a.R, b.R)


def test_shifted_tin_keeps_every_point_and_finds_scipys_triangles():
    """qhull at map coordinates (5e6 m) silently leaves points out of the TIN ("coplanar" after
    the lift); the shifted TIN is the Delaunay of the same points near the origin (the same
    triangles as qhull's there; on a grid, where four points share a circle, another valid
    Delaunay: tests/test_delaunay.py), and its walk finds a triangle that holds the point,
    inside the hull exactly where scipy's find_simplex finds one."""
    from scipy.spatial import Delaunay

    from lidarcal.correspondence import ShiftedTIN, _barycentric

    r = np.random.default_rng(0)
    for grid in (False, True):      # random points, and a grid (cocircular ties, collinear hull)
        xy = r.random((3000, 2)) * 50.0 + np.array([501220.0, 5455250.0])
        if grid:
            xy = np.unique(np.round(xy * 2.0) / 2.0, axis=0)
        tin = ShiftedTIN(xy)
        assert np.unique(tin.simplices).size == xy.shape[0]
        ref = Delaunay(xy - tin.shift)
        same = {tuple(s) for s in np.sort(tin.simplices, 1)} == {tuple(s) for s in np.sort(ref.simplices, 1)}
        assert same or grid
        q = np.vstack([xy[:800] + r.normal(0, 0.3, (800, 2)), xy.min(axis=0) - 5.0 + r.random((100, 2)) * 60.0])
        s = tin.find_simplex(q)
        s_ref = ref.find_simplex(q - tin.shift)
        assert np.array_equal(s >= 0, s_ref >= 0)
        k = np.flatnonzero(s >= 0)
        assert np.all(np.array(_barycentric(tin.points, tin.simplices[s[k]], q[k] - tin.shift)) >= -1e-9)
        if same:
            t_ref = np.sort(ref.simplices[s_ref[k]], 1)
            t_got = np.sort(tin.simplices[s[k]], 1)
            assert np.mean(np.all(t_ref == t_got, axis=1)) > 0.97      # the rest: ties on an edge


def test_slim_reader_matches_whole_file_reader(small_mission):
    from lidarcal.io.las import read_strips
    from lidarcal.io.slim import SLIM_DIMS, read_strips_slim

    paths = small_mission.strip_paths[:2]
    for a, b in zip(read_strips_slim(paths), read_strips(paths)):
        assert a.name == b.name and a.time_system == b.time_system and a.crs == b.crs
        assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.gps_time, b.gps_time)
        assert a.las is None and set(a.dims) == set(SLIM_DIMS)
        for k in SLIM_DIMS:
            assert np.array_equal(a.dims[k], np.asarray(b.dims[k]))


def test_dask_local_cluster_equals_local_calibration(small_mission):
    pytest.importorskip("distributed")
    from distributed import Client, LocalCluster

    from lidarcal.calibration import calibrate
    from lidarcal.io.slim import read_strips_slim

    strips = read_strips_slim(small_mission.strip_paths)
    traj = small_mission.trajectory()
    opts = dict(iterations=3, max_tiles_per_pair=8, switch_to_plain=False)
    local = calibrate(strips, traj, **opts)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        remote = calibrate(strips, traj, dask=client, **opts)
        from lidarcal.distributed import _TILE_CACHES

        left = client.run(lambda: len(_TILE_CACHES))     # the caches were dropped at the end
    assert remote.q == local.q > 0 and remote.iterations == local.iterations
    scale = np.maximum(np.abs(local.delta), 1e-12)
    assert np.all(np.abs(remote.delta - local.delta) <= 1e-9 * scale)
    ok = local.sigmas > 0
    assert ok.any()
    np.testing.assert_allclose(remote.sigmas[ok], local.sigmas[ok], rtol=1e-9, atol=0)
    assert all(v == 0 for v in left.values())
