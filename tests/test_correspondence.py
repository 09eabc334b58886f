"""Point-to-TIN-patch correspondences (Habib Section 2.3.1) against closed-form surfaces."""
import numpy as np
import pytest

from lidarcal.correspondence import make_tiles, overlap_fraction, plane_fit, point_to_patch, tile_groups


def _plane_cloud(n=4000, slope=(0.3, -0.2), noise=0.0, seed=0, extent=50.0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, extent, (n, 2))
    z = 10 + slope[0] * xy[:, 0] + slope[1] * xy[:, 1] + rng.normal(0, noise, n) if noise else \
        10 + slope[0] * xy[:, 0] + slope[1] * xy[:, 1]
    return np.column_stack([xy, z])


@pytest.mark.parametrize("mode", ["triangle", "plane"])
def test_normal_distance_on_a_plane(mode):
    surf = _plane_cloud()
    rng = np.random.default_rng(1)
    pts = _plane_cloud(500, seed=2, extent=40.0)
    pts[:, :2] += 5
    pts[:, 2] = 10 + 0.3 * pts[:, 0] - 0.2 * pts[:, 1]
    true_n = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    offs = rng.uniform(-0.5, 0.5, pts.shape[0])
    pts = pts + offs[:, None] * true_n        # move each point along the normal by a known amount
    cor = point_to_patch(pts, surf, max_distance=1.0, normal=mode)
    assert cor.n > 0.95 * pts.shape[0]
    np.testing.assert_allclose(cor.distance, offs[cor.idx_a], atol=1e-9)
    np.testing.assert_allclose(cor.normal, np.broadcast_to(true_n, cor.normal.shape), atol=1e-9)
    # the pseudo-conjugate vertex is a vertex of the surface near the point
    assert np.all(np.linalg.norm(surf[cor.idx_b, :2] - pts[cor.idx_a, :2], axis=1) < 5.0)


def test_threshold_and_outside_rejected():
    surf = _plane_cloud(slope=(0, 0))
    pts = np.array([[25, 25, 10.3], [25, 25, 12.0], [80, 80, 10.0]])
    cor = point_to_patch(pts, surf, max_distance=1.0)
    assert list(cor.idx_a) == [0]
    assert cor.stats["outside_tin"] == 1 and cor.stats["too_far"] == 1
    assert cor.distance[0] == pytest.approx(0.3)


def test_long_triangles_over_gaps_are_rejected():
    surf = _plane_cloud(slope=(0, 0))
    surf = surf[(surf[:, 0] < 20) | (surf[:, 0] > 35)]      # a 15 m gap
    pts = np.array([[27.5, 25, 10.1], [10, 25, 10.1]])
    cor = point_to_patch(pts, surf, max_distance=1.0, max_edge=6.0)
    assert list(cor.idx_a) == [1]


def test_flat_noisy_patches_snap_to_vertical_and_rough_ones_are_dropped():
    surf = _plane_cloud(n=6000, slope=(0, 0), noise=0.02)
    pts = _plane_cloud(300, slope=(0, 0), seed=3, extent=40.0) + [5, 5, 0.1]
    cor = point_to_patch(pts, surf, max_distance=1.0, normal="plane")
    assert cor.stats["snapped_vertical"] > 0.9 * cor.n
    # vegetation-like surface: heights jump by metres between neighbours
    rng = np.random.default_rng(4)
    veg = surf.copy()
    veg[:, 2] += rng.uniform(0, 3, veg.shape[0])
    cor2 = point_to_patch(pts + [0, 0, 1.5], veg, max_distance=3.0, normal="plane", max_roughness=0.2)
    assert cor2.n < 0.05 * pts.shape[0]


def test_plane_fit_exact():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, (10, 6, 2))
    z = 0.5 * xy[..., 0] + 2.0
    cen, nrm, rough, lam = plane_fit(np.concatenate([xy, z[..., None]], axis=-1))
    np.testing.assert_allclose(nrm, np.broadcast_to(np.array([-0.5, 0, 1]) / np.sqrt(1.25), nrm.shape), atol=1e-12)
    np.testing.assert_allclose(rough, 0, atol=1e-7)


def test_plane_fit_matches_eigh_and_rejects_degenerate_neighbourhoods():
    """The closed-form eigen-decomposition of plane_fit against np.linalg.eigh on rough,
    tilted neighbourhoods at map coordinates; degenerate ones give finite normals."""
    rng = np.random.default_rng(3)
    n, k = 2000, 8
    xy = rng.uniform(-1.5, 1.5, (n, k, 2)) + [501220.0, 5455250.0]
    tilt = rng.normal(0, 0.3, (n, 1, 2))
    z = 40.0 + np.sum(tilt * (xy - xy.mean(axis=1, keepdims=True)), axis=-1) + rng.normal(0, 0.05, (n, k))
    nb = np.concatenate([xy, z[..., None]], axis=-1)
    cen, nrm, rough, lam = plane_fit(nb)
    d = nb - nb.mean(axis=1, keepdims=True)
    w, v = np.linalg.eigh(np.einsum("nki,nkj->nij", d, d) / k)
    ref = v[:, :, 0] * np.where(v[:, 2:3, 0] < 0, -1.0, 1.0)
    np.testing.assert_allclose(nrm, ref, atol=1e-9)
    np.testing.assert_allclose(rough, np.sqrt(np.maximum(w[:, 0], 0) * k / (k - 3)), rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(lam, w[:, 1], rtol=1e-10)
    line = np.zeros((3, k, 3))
    line[..., 0] = np.arange(k)          # collinear: no plane
    line[2] = 7.0                        # coincident points
    _, n2, r2, lam2 = plane_fit(line)
    assert np.all(np.isfinite(n2))
    assert np.all(lam2[:2] <= 1e-12)      # no in-plane spread: the tilt test snaps it vertical
    assert np.isinf(r2[2])                # no plane at all: rejected as rough


def test_tiles_cover_the_overlap_once():
    a = _plane_cloud(20000, extent=300.0)
    b = _plane_cloud(20000, extent=300.0, seed=9) + [150, 0, 0]
    tiles = make_tiles(a, b, tile_size=50.0, margin=5.0)
    ia = np.concatenate([t.idx_a for t in tiles])
    assert ia.size == np.unique(ia).size                     # each S1 point in one tile
    inside = (a[:, 0] >= 150 + 50) & (a[:, 0] < 300)          # well inside the overlap
    assert np.isin(np.flatnonzero(inside), ia).all()
    for t in tiles[:5]:                                       # S2 points carry the margin
        x0, y0, x1, y1 = t.bounds
        bb = b[t.idx_b]
        assert bb[:, 0].min() >= x0 - 5 and bb[:, 0].max() < x1 + 5
    g = tile_groups(a, a[:, :2].min(0), 50.0)
    assert sum(v.size for v in g.values()) == a.shape[0]
    assert overlap_fraction(a, b) == pytest.approx(0.5, abs=0.08)
    assert overlap_fraction(a, b + [1000, 0, 0]) == 0.0


def test_triangulate_transform_equals_scipy_and_locates_points():
    """The vectorised barycentric transforms equal scipy's own (computed lazily per simplex)."""
    from scipy.spatial import Delaunay

    from lidarcal.correspondence import triangulate

    rng = np.random.default_rng(3)
    xy = np.vstack([rng.uniform(0, 50, (3000, 2)), [[0, 0], [1, 1], [2, 2]]])  # with collinear points
    fast = triangulate(xy)
    ref = Delaunay(xy)
    ok = np.all(np.isfinite(ref.transform), axis=(1, 2))
    assert ok.mean() > 0.99
    np.testing.assert_allclose(fast.transform[ok], ref.transform[ok], rtol=1e-9, atol=1e-9)
    q = rng.uniform(-5, 55, (5000, 2))
    np.testing.assert_array_equal(fast.find_simplex(q), ref.find_simplex(q))


def test_neighbour_memo_gives_the_query_and_fit_answer_as_points_move():
    """The remembered k nearest points and their plane are reused only while a point cannot
    have changed its set: after every move the planes are those of a fresh query and fit, bit
    for bit, and small moves are answered from the memory."""
    from scipy.spatial import cKDTree

    from lidarcal.correspondence import NeighbourMemo, _plane_patches

    rng = np.random.default_rng(5)
    dense = np.column_stack([rng.uniform(0, 30, (3000, 2)), rng.normal(0, 0.05, 3000)])
    tree = cKDTree(dense)
    q = np.column_stack([rng.uniform(2, 28, (500, 2)), np.zeros(500)])
    memo = NeighbourMemo(q.shape[0], 8)
    ids = np.arange(q.shape[0])
    tile = np.zeros(q.shape[0], np.int64)
    reused = 0
    for step in (0.0, 1e-3, 1e-2, 0.1, 0.5, 1e-4):
        q = q + rng.normal(0, step, q.shape) if step else q
        before = memo.at.copy()
        got = _plane_patches(q, tile, ids, [0], [dense], [tree], [None], 8, [memo])
        reused += int(np.all(memo.at == before, axis=1).sum())
        ref = _plane_patches(q, tile, ids, [0], [dense], [tree], [None], 8, [None])
        for g, r in zip(got, ref):
            np.testing.assert_array_equal(g, r)
    assert reused > 500            # small moves were answered from the memory


@pytest.mark.parametrize("mode", ["triangle", "plane"])
def test_batch_search_is_each_tiles_search_bit_for_bit(mode):
    """point_to_patch_batch over tiles in different frames (map coordinates, a rough and a
    degenerate tile among them) returns each tile's point_to_patch answer exactly, and
    leaves the same walk hints."""
    from lidarcal.correspondence import ShiftedTIN, point_to_patch_batch

    rng = np.random.default_rng(8)
    pts, surfs, tins, hints1, hints2 = [], [], [], [], []
    for i in range(5):
        s = _plane_cloud(1500, slope=(0.1 * i, -0.05 * i), noise=0.03 * (i == 2), seed=10 + i, extent=40.0)
        s[:, :2] += [501_000.0 + 37.0 * i, 5_455_000.0 - 11.0 * i]
        p = s[rng.choice(s.shape[0], 300, replace=False)] + rng.normal(0, [0.3, 0.3, 0.05], (300, 3))
        if i == 4:
            p = p[:0]                         # a tile without S1 points
        pts.append(p)
        surfs.append(s)
        tins.append(ShiftedTIN(s[:, :2]))
        hints1.append(np.full(p.shape[0], -1, np.int64))
        hints2.append(np.full(p.shape[0], -1, np.int64))
    for _ in range(2):                        # the second pass starts from the hints
        batch = point_to_patch_batch(pts, surfs, tins=tins, hints=hints2, normal=mode, max_distance=0.5)
        for i in range(5):
            one = point_to_patch(pts[i], surfs[i], tin=tins[i], simplex_hint=hints1[i], normal=mode,
                                 max_distance=0.5)
            assert one.stats == batch[i].stats
            for f in ("idx_a", "idx_b", "anchor", "normal", "distance", "roughness"):
                assert np.array_equal(getattr(one, f), getattr(batch[i], f)), (i, f)
            assert np.array_equal(hints1[i], hints2[i])
        pts = [p + [0.002, -0.001, 0.0] for p in pts]
    assert sum(c.n for c in batch) > 800


def test_overlap_fraction_and_groups_match_their_definitions():
    """The bitmap count of occupied cells and the one-key grouping against plain set logic."""
    from lidarcal.correspondence import _group

    rng = np.random.default_rng(4)
    a = rng.uniform(0, 900, (5000, 2)) + [501_000.0, 5_455_000.0]
    b = rng.uniform(300, 1300, (4000, 2)) + [501_000.0, 5_455_000.0]
    for far in (0.0, 3e6):                    # the second one is too wide for a bitmap
        bb = b + [far, 0.0]
        o = np.minimum(a.min(axis=0), bb.min(axis=0))
        sa = {tuple(c) for c in np.floor((a - o) / 10.0).astype(int)}
        sb = {tuple(c) for c in np.floor((bb - o) / 10.0).astype(int)}
        assert overlap_fraction(a, bb) == len(sa & sb) / min(len(sa), len(sb))
    cells = rng.integers(-3, 4, (2000, 2))
    g = _group(cells)
    assert list(g) == sorted(g)
    for key, idx in g.items():
        assert np.array_equal(idx, np.flatnonzero((cells[:, 0] == key[0]) & (cells[:, 1] == key[1])))
    assert sum(v.size for v in g.values()) == cells.shape[0]


def test_column_extremes_are_numpys():
    """lidarcal.arrays: the column-by-column extremes equal numpy's axis-0 ones (ints, floats,
    strided columns, NaN)."""
    from lidarcal.arrays import col_max, col_min

    rng = np.random.default_rng(3)
    ints = rng.integers(-1000, 1000, (5000, 2))
    floats = rng.normal(size=(5000, 3)) * 1e6
    floats[17, 1] = np.nan
    for a in (ints, floats, floats[::3], floats[:, :2]):
        np.testing.assert_array_equal(col_min(a), a.min(axis=0))
        np.testing.assert_array_equal(col_max(a), a.max(axis=0))
        assert col_min(a).dtype == a.min(axis=0).dtype
    np.testing.assert_array_equal(col_min(floats, 2), floats[:, :2].min(axis=0))


def test_blocks_cover_the_range_once():
    from lidarcal.arrays import blocks

    assert list(blocks(10, 4)) == [(0, 4), (4, 8), (8, 10)]
    assert list(blocks(8, 4)) == [(0, 4), (4, 8)]
    assert list(blocks(0, 4)) == []
