"""Point-to-TIN-patch correspondences between a strip and an overlapping one (Habib Section 2.3.1).

One strip (S1) is represented by its original points, the other (S2) by a TIN built with
``scipy.spatial.Delaunay`` over the XY of its points, tile by tile so memory stays bounded.
A point of S1 is paired with the TIN triangle of S2 that

1. contains the point's projection onto the triangle's plane (the triangle holding the XY
   of the point and its three neighbours are the candidates; the closest valid one wins),
2. lies within ``max_distance`` along its normal (Habib: "normal distance under a threshold"),
3. is not a sliver across a data gap (longest edge <= ``max_edge``).

The nearest vertex of that triangle is the pseudo-conjugate point of Habib Fig. 2b (any vertex
may stand in, Habib Section 2.3.1); its index is returned so the caller can evaluate the
design block ``A_B`` with that vertex's own x, z, k, beta.

Decisions where the paper is silent (recorded here and in docs/calibration.md):

- ``normal='plane'`` (default): the patch normal is the least-squares plane through the
  ``k_plane`` points of S2 nearest to the projection (which include the triangle's vertices),
  and the pseudo-conjugate point is their centroid. A single triangle's normal carries the
  noise of three points (several degrees at 1 m spacing and 5 cm noise); on flat ground those
  random tilts would make the planimetric biases look determinable when they are not, and
  they attenuate every estimate (errors in variables). ``normal='triangle'`` gives the plain
  docs/conventions.md Section 3 triangle normal and triangle vertex.
- A normal whose tilt is not significant (below ``tilt_snr`` times its own standard error
  ``roughness / sqrt(k * lambda_mid)``) is snapped to vertical: flat patches then carry
  vertical information only, and flat terrain yields exactly zero planimetric information,
  which :mod:`lidarcal.adjustment` reports as "not determinable" instead of inventing values.
- Patches whose plane-fit roughness (RMS residual) exceeds ``max_roughness`` are rejected:
  vegetation, roof edges, walls and changed ground do not make a planar patch.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

from .arrays import col_max, col_min
from .delaunay import delaunay

log = logging.getLogger(__name__)

NORMAL_MODES = ("plane", "triangle")


@dataclass
class Correspondences:
    """Point-patch pairs of one tile (indices refer to the arrays given to :func:`point_to_patch`).

    ``idx_a``: index of the S1 point; ``idx_b``: index of the nearest triangle vertex in S2
    (the pseudo-conjugate point whose geometry enters A_B); ``anchor``: (n, 3) the point on the
    S2 patch used in the observation (vertex or plane centroid); ``normal``: (n, 3) unit normal,
    z >= 0; ``distance``: signed normal distance ``normal . (p_a - anchor)``; ``roughness``:
    RMS residual of the patch plane fit (0 for ``normal='triangle'``).
    """

    idx_a: np.ndarray
    idx_b: np.ndarray
    anchor: np.ndarray
    normal: np.ndarray
    distance: np.ndarray
    roughness: np.ndarray
    stats: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.idx_a.size)

    @classmethod
    def empty(cls, stats=None) -> "Correspondences":
        z = np.zeros(0)
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)),
                   z, z, dict(stats or {}))


def triangulate(xy: np.ndarray) -> Delaunay:
    """scipy Delaunay TIN of (n, 2) points with its barycentric transforms precomputed.

    Decision: scipy (1.10) fills ``Delaunay.transform`` lazily with a per-simplex LAPACK call
    the first time ``find_simplex`` runs (about 12 us a triangle, more than the triangulation
    itself); here the 2 x 2 inverses are computed vectorised with numpy in the same layout
    (``transform[i, :2, :]`` = inverse of ``[v0 - v2, v1 - v2]``, ``transform[i, 2, :]`` = v2;
    NaN for degenerate triangles, as scipy does). Raises QhullError / ValueError as Delaunay.
    """
    tin = Delaunay(np.asarray(xy, float)[:, :2])
    if getattr(tin, "_transform", 0) is None and tin.ndim == 2:
        pts, sx = tin.points, tin.simplices
        r = pts[sx[:, 2]]
        a = pts[sx[:, 0]] - r
        b = pts[sx[:, 1]] - r
        det = a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]
        scale = np.maximum(np.abs(a).max(axis=1), np.abs(b).max(axis=1)) ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_det = np.where(np.abs(det) > 1e3 * np.finfo(float).eps * scale, 1.0 / det, np.nan)
        tr = np.empty((sx.shape[0], 3, 2))
        tr[:, 0, 0] = b[:, 1] * inv_det
        tr[:, 0, 1] = -b[:, 0] * inv_det
        tr[:, 1, 0] = -a[:, 1] * inv_det
        tr[:, 1, 1] = a[:, 0] * inv_det
        tr[:, 2, :] = r
        tin._transform = tr
    return tin


class ShiftedTIN:
    """A Delaunay TIN of ``xy`` (:func:`lidarcal.delaunay.delaunay`: CDT, or qhull) that keeps
    only its points, ``simplices`` and ``neighbors`` (what :func:`point_to_patch` uses), with its
    own point location (:meth:`find_simplex`).

    Decisions:

    - The triangulation runs on ``xy - shift`` (``shift`` the floor of the mean). At map
      coordinates (5e6 m) the lifted points of qhull lose precision and it silently leaves about
      a quarter of the points out of the triangulation ("coplanar"), and it is twice as slow; the
      subtraction of the nearby whole-metre ``shift`` is exact in floating point for map
      coordinates (Sterbenz), so the TIN is the Delaunay triangulation of all the points.
    - No scipy Delaunay object is kept: its hyperplane ``equations`` and barycentric
      ``transform`` (80 bytes a triangle) made up most of the calibration's memory (a TIN per
      tile, kept for all iterations). :meth:`find_simplex` walks instead (a visibility walk,
      vectorised over the points: into the neighbour opposite the most negative barycentric
      coordinate; it terminates on a Delaunay triangulation), from a triangle at a vertex of
      the point's cell of a coarse grid (or the triangle found for the same point in the last
      iteration; locating each cell's centre first shortened the first walk but cost more
      than it saved: 4 of the 15 ms a tile took to build); a point is in a triangle when its
      barycentric coordinates are >= -1e-12 (scipy: 100 machine epsilons), and outside (-1)
      when the walk leaves through the hull.
    """

    EPS = 100 * np.finfo(float).eps
    PER_CELL = 2.0   # vertices per cell of the start grid

    def __init__(self, xy):
        from scipy import ndimage

        xy = np.asarray(xy, float)[:, :2]
        self.shift = np.floor(xy.mean(axis=0)) if xy.size else np.zeros(2)
        self.points, self.simplices, self.neighbors = delaunay(xy - self.shift)
        # start triangles: a coarse grid of about two vertices a cell, every cell pointing to a
        # triangle at a vertex in it (or in the nearest cell that has one)
        lo = col_min(self.points)
        span = np.maximum(col_max(self.points) - lo, 1e-9)
        cell = max(float(np.sqrt(span[0] * span[1] * self.PER_CELL / max(self.points.shape[0], 1))), 1e-9)
        shape = np.maximum(np.ceil(span / cell).astype(int), 1)
        vertex_tri = np.full(self.points.shape[0], -1, np.int64)
        vertex_tri[self.simplices.ravel()] = np.repeat(np.arange(self.simplices.shape[0]), 3)
        used = np.flatnonzero(vertex_tri >= 0)
        ij = self._cells(self.points[used], lo, cell, shape)
        grid = np.full(tuple(shape), -1, np.int64)
        grid[ij[:, 0], ij[:, 1]] = vertex_tri[used]
        empty = grid < 0
        if empty.all():
            grid[:] = 0
        elif empty.any():
            idx = ndimage.distance_transform_edt(empty, return_distances=False, return_indices=True)
            grid = grid[idx[0], idx[1]]
        self._lo, self._cell, self._shape, self._grid = lo, cell, shape, grid.astype(np.int32)

    @staticmethod
    def _cells(q, lo, cell, shape):
        ij = np.floor((q - lo) / cell).astype(np.int64)
        return np.clip(ij, 0, np.asarray(shape) - 1)

    def start(self, q) -> np.ndarray:
        """The start grid's triangle for each point ``q`` (n, 2), already in the TIN's frame."""
        return self._grid[tuple(self._cells(q, self._lo, self._cell, self._shape).T)].astype(np.int64)

    def find_simplex(self, xi, start=None) -> np.ndarray:
        """Index of the triangle holding each point (n, 2+) in the original frame, -1 outside.
        ``start`` (n,): a triangle near each point to walk from (-1: the start grid's), e.g.
        the one found for the same point in the previous iteration."""
        q = np.asarray(xi, float).reshape(-1, np.shape(xi)[-1])[:, :2] - self.shift
        if self.simplices.shape[0] == 0 or q.shape[0] == 0:
            return np.full(q.shape[0], -1, np.int64)
        cur = self.start(q)
        if start is not None:
            cur = np.where(start >= 0, start, cur)
        return _walk(self.points, self.simplices, self.neighbors, q, cur, self.EPS)


def _barycentric(points, tri, q):
    """Barycentric coordinates ``(c0, c1, c2)`` (each (n,)) of the points ``q`` in the triangles
    ``tri`` (n, 3) of ``points``."""
    p0, p1, p2 = (np.take(points, tri[:, c], axis=0) for c in range(3))   # np.take: a faster gather
    a, b, d = p0 - p2, p1 - p2, q - p2
    det = a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        c0 = (b[:, 1] * d[:, 0] - b[:, 0] * d[:, 1]) / det
        c1 = (a[:, 0] * d[:, 1] - a[:, 1] * d[:, 0]) / det
    return c0, c1, 1.0 - c0 - c1


def _walk(points, simplices, neighbors, q, cur, eps) -> np.ndarray:
    """The visibility walk of :class:`ShiftedTIN` from the triangles ``cur`` (n,) to the one
    holding each point ``q`` (n, 2, in the TIN's frame); -1 where it leaves through the hull.
    A point's steps use its own triangles only, so it gets the same answer walked alone or
    with others (:class:`TINBatch`)."""
    out = np.full(q.shape[0], -1, np.int64)
    act = np.arange(q.shape[0])
    for step in range(4 * simplices.shape[0] + 8):
        c0, c1, c2 = _barycentric(points, np.take(simplices, cur, axis=0), np.take(q, act, axis=0))
        f0, f1, f2 = np.isfinite(c0), np.isfinite(c1), np.isfinite(c2)
        finite = f0 & f1 & f2
        inside = finite & (c0 >= -eps) & (c1 >= -eps) & (c2 >= -eps)
        out[act[inside]] = cur[inside]
        # the neighbour opposite the most negative coordinate (the first of equal ones)
        c0, c1, c2 = np.where(f0, c0, np.inf), np.where(f1, c1, np.inf), np.where(f2, c2, np.inf)
        j = np.where(c1 < c0, 1, 0)
        j = np.where(c2 < np.minimum(c0, c1), 2, j)
        j = np.where(finite, j, step % 3)
        nxt = np.take(neighbors.reshape(-1), cur * 3 + j)
        go = ~inside & (nxt >= 0)
        act, cur = act[go], nxt[go]
        if act.size == 0:
            break
    return out


class TINBatch:
    """The :class:`ShiftedTIN` of several tiles as one disjoint triangulation (vertex and
    triangle indices offset tile by tile), so that the point location and patch search of all
    their points run in one vectorised pass (:func:`point_to_patch_batch`) instead of a pass
    per tile. A point keeps its own tile's frame (``shift``), start grid and triangles, so its
    arithmetic, and its answer, are those of its tile's TIN alone. ``surfaces``: each tile's
    TIN vertices in 3D (original frame), concatenated in ``surface``."""

    EPS = ShiftedTIN.EPS

    def __init__(self, tins: List[ShiftedTIN], surfaces: List[np.ndarray]):
        self.tins = tins
        self.pt_off = np.concatenate([[0], np.cumsum([t.points.shape[0] for t in tins])]).astype(np.int64)
        self.tri_off = np.concatenate([[0], np.cumsum([t.simplices.shape[0] for t in tins])]).astype(np.int64)
        self.points = np.concatenate([t.points for t in tins])
        self.simplices = np.concatenate([t.simplices + o for t, o in zip(tins, self.pt_off)])
        self.neighbors = np.concatenate([np.where(t.neighbors >= 0, t.neighbors + o, -1)
                                         for t, o in zip(tins, self.tri_off)])
        self.surface = np.concatenate(surfaces)
        self.shift = np.array([t.shift for t in tins], float).reshape(-1, 2)

    def find_simplex(self, xi, tile, start=None) -> np.ndarray:
        """Triangle (batch index) holding each point ``xi`` (n, 2+) of the tiles ``tile`` (n,),
        -1 outside; ``start`` (n,): batch triangles to walk from (-1: the tile's start grid)."""
        q = np.asarray(xi, float)[:, :2] - self.shift[tile]
        if q.shape[0] == 0 or self.simplices.shape[0] == 0:
            return np.full(q.shape[0], -1, np.int64)
        cur = np.full(q.shape[0], -1, np.int64) if start is None else np.array(start, np.int64)
        need = np.flatnonzero(cur < 0)
        if need.size:
            need = need[np.argsort(tile[need], kind="stable")]
            tn = tile[need]
            cut = np.flatnonzero(np.diff(tn)) + 1
            for rows in np.split(need, cut):
                i = tile[rows[0]]
                cur[rows] = self.tins[i].start(q[rows]) + self.tri_off[i]
        return _walk(self.points, self.simplices, self.neighbors, q, cur, self.EPS)

class TileSurface:
    """TIN and kd-tree of one tile's surface points, built once and reused by every iteration
    (the calibration's strip and control tiles, the ICPatch tiles of :mod:`lidarcal.quality`).

    ``build(surf, tin_idx)`` triangulates ``surf[tin_idx]`` (all points by default) in XY and puts
    every point of ``surf`` in a kd-tree (the plane fits use them all); ``tin`` is ``False`` when
    the points cannot be triangulated (collinear or too few), ``None`` before ``build``.
    """

    def __init__(self, surf=None, tin_idx=None):
        self.tin = None
        self.tree = None
        self.tin_idx = None
        self.tree2 = None   # optional 2D kd-tree (the calibration's control tiles)
        self.hint = None    # optional: the triangles last found for the calibration's S1 points
        self.memo = None    # optional: their plane fits and where they were searched (NeighbourMemo)
        self.field = None   # optional: the calibration's linear correction field of the tile
        if surf is not None:
            self.build(surf, tin_idx)

    def build(self, surf, tin_idx=None) -> bool:
        """Build once; True when the tile has a usable TIN."""
        if self.tin is None:
            self.tin_idx = np.arange(surf.shape[0]) if tin_idx is None else tin_idx
            try:
                self.tin = ShiftedTIN(surf[self.tin_idx, :2])
            except (QhullError, ValueError):
                self.tin = False
            self.tree = cKDTree(surf)
        return self.tin is not False

    @property
    def surface(self):
        """The tile's points (the kd-tree's own array: no second copy is kept)."""
        return None if self.tree is None else self.tree.data

    @property
    def ok(self) -> bool:
        return self.tin is not None and self.tin is not False


def _cross(a, b):
    """``np.cross`` of (..., 3) arrays, the same arithmetic without its axis handling."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def _norm(x, keepdims=False):
    """``np.linalg.norm(x, axis=-1)`` of (..., 3) arrays: the same sum of squares, in the same
    order, and square root, without the slow reduction over a length-3 axis."""
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    out = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    return out[..., None] if keepdims else out


def _dot(a, b):
    """``einsum('...i,...i', a, b)`` of (..., 3) arrays, component by component."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _triangle_normals(v0, v1, v2):
    nrm = _cross(v1 - v0, v2 - v0)
    length = _norm(nrm, keepdims=True)
    length[length == 0] = np.inf
    nrm = nrm / length
    nrm *= np.where(nrm[..., 2:3] < 0, -1.0, 1.0)
    return nrm


def _inside(p, v0, v1, v2, tol=1e-9):
    """Barycentric test of the (already projected) points p in the 3D triangles (v0, v1, v2)."""
    with np.errstate(invalid="ignore", over="ignore"):
        return _inside_impl(p, v0, v1, v2, tol)


def _inside_impl(p, v0, v1, v2, tol):
    e0, e1, ep = v1 - v0, v2 - v0, p - v0
    d00, d01, d11, d20, d21 = _dot(e0, e0), _dot(e0, e1), _dot(e1, e1), _dot(ep, e0), _dot(ep, e1)
    den = d00 * d11 - d01 * d01
    with np.errstate(invalid="ignore", divide="ignore"):
        v = (d11 * d20 - d01 * d21) / den
        w = (d00 * d21 - d01 * d20) / den
    u = 1.0 - v - w
    return (u >= -tol) & (v >= -tol) & (w >= -tol) & np.isfinite(den) & (den > 0)


def plane_fit(points_nbr: np.ndarray):
    """Least-squares planes of (n, k, 3) neighbourhoods: centroid, unit normal (z >= 0),
    roughness (RMS residual, corrected for the 3 fitted parameters) and the middle eigenvalue
    (spread of the neighbourhood along its shorter in-plane axis, m^2).

    The eigen-decomposition of the 3 x 3 scatter matrices is closed form
    (:func:`lidarcal.radiometry.normals.smallest_eigenvector`, tested against
    ``np.linalg.eigh``; about 6 times faster on these stacks, and the estimates on the 6-strip
    mission of docs/scale.md move by 1e-9 sigma). Collinear points give a finite normal with a
    zero middle eigenvalue, which the tilt test snaps vertical, as with ``eigh``. Decision:
    where no eigenvector exists (coincident points), the normal is vertical and the roughness
    infinite, so the patch is rejected as rough instead of yielding NaN."""
    from .radiometry.normals import smallest_eigenvector

    k = points_nbr.shape[1]
    centroid = points_nbr.mean(axis=1)
    d = points_nbr - centroid[:, None, :]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]

    def moment(a, b):
        return np.add.reduce(a * b, axis=1) / k

    normal, (_, lam_mid, lam_min) = smallest_eigenvector(moment(dx, dx), moment(dx, dy), moment(dx, dz),
                                                         moment(dy, dy), moment(dy, dz), moment(dz, dz))
    rough = np.sqrt(np.maximum(lam_min, 0.0) * k / max(k - 3, 1))
    bad = ~np.all(np.isfinite(normal), axis=1)
    if bad.any():
        normal[bad] = (0.0, 0.0, 1.0)
        rough[bad] = np.inf
    return centroid, normal, rough, np.maximum(lam_mid, 1e-12)


def _best_triangle(tin, surface, p, simplex, max_edge):
    """Among ``simplex`` and its three neighbours, the closest triangle that contains the foot of
    the point's normal and has no edge above ``max_edge``. Returns vertex indices (n, 3),
    normals, signed distances, feet and a validity mask."""
    cand = np.concatenate([simplex[:, None], np.take(tin.neighbors, simplex, axis=0)], axis=1)  # (n, 4)
    valid = cand >= 0
    candc = np.where(valid, cand, 0)
    tri = np.take(tin.simplices, candc, axis=0)      # (n, 4, 3)
    v0, v1, v2 = (np.take(surface, tri[..., c], axis=0) for c in range(3))
    nrm = _triangle_normals(v0, v1, v2)
    dist = _dot(p[:, None, :] - v0, nrm)
    proj = p[:, None, :] - dist[..., None] * nrm
    edge = np.maximum(np.maximum(_norm(v1 - v0), _norm(v2 - v1)), _norm(v0 - v2))
    ok = valid & _inside(proj, v0, v1, v2) & (edge <= max_edge) & np.isfinite(dist)
    score = np.where(ok, np.abs(dist), np.inf)
    best = np.argmin(score, axis=1)
    rows = np.arange(p.shape[0])
    good = np.isfinite(score[rows, best])
    return tri[rows, best], nrm[rows, best], dist[rows, best], proj[rows, best], good


def point_to_patch(points: np.ndarray, surface: np.ndarray, *, max_distance: float = 1.0,
                   max_edge: float = 6.0, normal: str = "plane", k_plane: int = 8,
                   max_roughness: float = 0.2, tilt_snr: float = 3.0,
                   tin: Optional[ShiftedTIN] = None, tree: Optional[cKDTree] = None,
                   plane_surface: Optional[np.ndarray] = None,
                   simplex_hint: Optional[np.ndarray] = None) -> Correspondences:
    """Habib Section 2.3.1 closest-patch correspondences of ``points`` (S1) on the TIN of ``surface`` (S2).

    Both arrays are (n, 3) in the same ground frame. Returns a :class:`Correspondences` with
    ``stats`` counting why candidates were dropped. No Python loop over points. ``tin``
    (:class:`ShiftedTIN` of ``surface[:, :2]``) and ``tree`` (cKDTree of ``surface``) may be given
    to reuse them across iterations. ``plane_surface`` (with ``normal='plane'``): a denser point
    set of the same strip for the plane fits (``tree`` then indexes it), so the TIN may be built
    on a thinned ``surface``. ``simplex_hint`` (n,) int64: the triangles found for the same
    points by the previous call (-1 at first), where the point location starts; updated in
    place (the calibration's iterations move the points by millimetres). The search of one
    tile is :func:`point_to_patch_batch` of a batch of one.
    """
    return point_to_patch_batch([points], [surface], tins=[tin], trees=[tree], plane_surfaces=[plane_surface],
                                hints=[simplex_hint], max_distance=max_distance, max_edge=max_edge,
                                normal=normal, k_plane=k_plane, max_roughness=max_roughness,
                                tilt_snr=tilt_snr)[0]


def _live_tiles(points_list, surfaces, tins, min_surface):
    """Per tile: the points and surface as (n, 3) floats, the TIN (built when missing) and its
    stats; tiles without a usable surface get their (empty) result at once."""
    pts, surfs, out, live = [], [], [], []
    for i, (p, s) in enumerate(zip(points_list, surfaces)):
        p = np.asarray(p, float).reshape(-1, 3)
        s = np.asarray(s, float).reshape(-1, 3)
        pts.append(p)
        surfs.append(s)
        stats = {"candidates": int(p.shape[0])}
        tin = tins[i]
        if p.shape[0] and s.shape[0] >= min_surface and tin is None:
            try:
                tin = tins[i] = ShiftedTIN(s[:, :2])
            except (QhullError, ValueError):  # collinear or too few points
                tin = None
        if p.shape[0] == 0 or s.shape[0] < min_surface or tin is None:
            stats["no_surface"] = int(p.shape[0])
            out.append(Correspondences.empty(stats))
            continue
        out.append(stats)
        live.append(i)
    return pts, surfs, out, live


def _counts(tile, mask, n):
    """Per-tile counts of ``mask`` (ints, one per tile)."""
    return np.bincount(tile[mask], minlength=n)


def _locate(tb: "TINBatch", P, tile, surface, max_edge, start):
    """Point location and closest valid triangle of each point (:func:`_best_triangle`), with the
    second chance of a foot of the normal two triangles away."""
    simp0 = tb.find_simplex(P, tile, start)
    keep = np.flatnonzero(simp0 >= 0)
    p = P[keep]
    tri_b, n_tri, d_tri, proj_b, good = _best_triangle(tb, surface, p, simp0[keep], max_edge)
    fail = np.flatnonzero(~good)
    if fail.size:
        # second chance: the triangle under the projection onto the first candidate's plane
        # (steep or skinny triangles can put the foot of the normal two triangles away)
        t0 = tb.simplices[simp0[keep][fail]]
        v0 = surface[t0[:, 0]]
        n0 = _triangle_normals(v0, surface[t0[:, 1]], surface[t0[:, 2]])
        foot = p[fail] - np.einsum("ni,ni->n", p[fail] - v0, n0)[:, None] * n0
        s2 = tb.find_simplex(foot[:, :2], tile[keep][fail])
        ok2 = s2 >= 0
        if ok2.any():
            sub = fail[ok2]
            r = _best_triangle(tb, surface, p[sub], s2[ok2], max_edge)
            tri_b[sub], n_tri[sub], d_tri[sub], proj_b[sub], good[sub] = r
    return simp0, keep, tri_b, n_tri, proj_b, good


class NeighbourMemo:
    """For each of a tile's S1 points: where its k nearest dense points were last searched from
    (``at``), how far that point may move before the set can change (``slack``: half the gap
    between the k-th and the (k+1)-th distance; by the triangle inequality no other point can
    come nearer than one of the set while the query point moves less than that), and the plane
    fitted to that set (``centroid``, ``normal``, ``rough``, ``lam``: :func:`plane_fit`). The
    calibration's iterations move the points by millimetres, so most kd-tree queries and plane
    fits are skipped, and the answer is the one a query and a fit would give (the same
    neighbours in the same order, so the same arithmetic, bit for bit)."""

    def __init__(self, n: int, k: int):
        self.at = np.zeros((n, 3))
        self.slack = np.full(n, -1.0)
        self.centroid = np.zeros((n, 3))
        self.normal = np.zeros((n, 3))
        self.rough = np.zeros(n)
        self.lam = np.zeros(n)


def _neighbours(tree, q, k):
    """Indices (sorted) of the ``k`` points of the tree nearest to each ``q``."""
    _, nn = tree.query(q, k=k)
    return np.sort(np.reshape(nn, (q.shape[0], k)), axis=1)


def _requery(tree, dense, q, k, memo, ids):
    """The rows of ``q`` (S1 points ``ids``) that moved more than their slack, and their ``k``
    nearest points (sorted); ``memo.at`` and ``memo.slack`` updated for them."""
    moved = _norm(q - memo.at[ids])
    redo = np.flatnonzero(~(moved < memo.slack[ids]))
    if redo.size == 0:
        return redo, np.zeros((0, k), np.int64)
    kk = min(k + 1, dense.shape[0])
    dd, nn = tree.query(q[redo], k=kk)
    dd, nn = np.reshape(dd, (redo.size, kk)), np.reshape(nn, (redo.size, kk))
    r = ids[redo]
    memo.at[r] = q[redo]
    memo.slack[r] = (dd[:, k] - dd[:, k - 1]) * (0.5 * (1.0 - 1e-9)) if kk > k else np.inf
    return redo, np.sort(nn[:, :k], axis=1)


def _plane_patches(proj_b, tile_p, ids, live, surfs, trees, plane_surfaces, k_plane, memos, tb=None):
    """Least-squares planes (:func:`plane_fit`) through the ``k_plane`` points of each tile's
    dense set nearest to each projection (one kd-tree query per tile, one batched fit). The
    neighbours are taken in index order, so a fit does not depend on the order a query
    returns them in. With a tile's :class:`NeighbourMemo`, only its points that moved more than
    their slack are queried and fitted; the others keep their remembered plane. ``tb``: the
    batch's :class:`TINBatch`, whose joined surface is the dense set when no tile has its own."""
    dense = [surfs[i] if plane_surfaces[i] is None else np.asarray(plane_surfaces[i], float) for i in live]
    joined = tb is not None and all(plane_surfaces[i] is None for i in live)
    off = tb.pt_off if joined else np.concatenate([[0], np.cumsum([d.shape[0] for d in dense])]).astype(np.int64)
    bounds = np.searchsorted(tile_p, np.arange(len(live) + 1))
    n = proj_b.shape[0]
    todo = []         # (tile slot, memo, rows of the batch to fit now, their neighbours)
    for j, i in enumerate(live):
        a, b = bounds[j], bounds[j + 1]
        if a == b:
            continue
        tree = trees[i] if trees[i] is not None else cKDTree(dense[j])
        if memos[i] is None:
            todo.append((j, None, np.arange(a, b), _neighbours(tree, proj_b[a:b], k_plane) + off[j]))
        else:
            redo, fresh = _requery(tree, dense[j], proj_b[a:b], k_plane, memos[i], ids[a:b])
            todo.append((j, memos[i], a + redo, fresh + off[j]))
    rows = np.concatenate([t[2] for t in todo]) if todo else np.zeros(0, np.int64)
    if all(t[1] is None for t in todo):     # no memories: one fit of every row, in row order
        points = tb.surface if joined else np.concatenate(dense)
        fit = plane_fit(np.take(points, np.concatenate([t[3] for t in todo]), axis=0)) if todo else \
            plane_fit(np.zeros((0, k_plane, 3)))
        return fit
    centroid, normal, rough, lam = np.empty((n, 3)), np.empty((n, 3)), np.empty(n), np.empty(n)
    for j, memo, _, _ in todo:
        if memo is not None:
            a, b = bounds[j], bounds[j + 1]
            sid = ids[a:b]
            centroid[a:b], normal[a:b] = np.take(memo.centroid, sid, axis=0), np.take(memo.normal, sid, axis=0)
            rough[a:b], lam[a:b] = np.take(memo.rough, sid), np.take(memo.lam, sid)
    if rows.size:
        points = tb.surface if joined else np.concatenate(dense)
        c, nv, r, lm = plane_fit(np.take(points, np.concatenate([t[3] for t in todo]), axis=0))
        centroid[rows], normal[rows], rough[rows], lam[rows] = c, nv, r, lm
        for j, memo, rr, _ in todo:           # remember the new fits
            if memo is not None and rr.size:
                sid = ids[rr]
                memo.centroid[sid], memo.normal[sid], memo.rough[sid], memo.lam[sid] = \
                    centroid[rr], normal[rr], rough[rr], lam[rr]
    return centroid, normal, rough, lam


def point_to_patch_batch(points_list, surfaces, *, tins=None, trees=None, plane_surfaces=None, hints=None,
                         memos=None, max_distance: float = 1.0, max_edge: float = 6.0, normal: str = "plane",
                         k_plane: int = 8, max_roughness: float = 0.2,
                         tilt_snr: float = 3.0) -> List[Correspondences]:
    """:func:`point_to_patch` of several tiles at once: one vectorised pass over all their
    points (:class:`TINBatch`) instead of one per tile. Each point is located, matched and
    fitted with its own tile's TIN, kd-tree and frame only, so every tile's
    :class:`Correspondences` is the one :func:`point_to_patch` gives for it alone, bit for bit.
    Lists are per tile; ``tins``, ``trees``, ``plane_surfaces``, ``hints`` and ``memos`` (a
    :class:`NeighbourMemo` per tile, kept by the caller between calls on the same points) may
    hold None."""
    if normal not in NORMAL_MODES:
        from .errors import InputError
        raise InputError(f"normal={normal!r} is not one of {NORMAL_MODES}")
    T = len(points_list)
    tins = list(tins) if tins is not None else [None] * T
    trees = list(trees) if trees is not None else [None] * T
    plane_surfaces = list(plane_surfaces) if plane_surfaces is not None else [None] * T
    hints = list(hints) if hints is not None else [None] * T
    memos = list(memos) if memos is not None else [None] * T
    pts, surfs, out, live = _live_tiles(points_list, surfaces, tins, max(3, k_plane if normal == "plane" else 3))
    if not live:
        return out
    L = len(live)
    tb = TINBatch([tins[i] for i in live], [surfs[i] for i in live])
    surface = tb.surface
    n_pts = np.array([pts[i].shape[0] for i in live], np.int64)
    p_off = np.concatenate([[0], np.cumsum(n_pts)])
    P = np.concatenate([pts[i] for i in live])
    tile = np.repeat(np.arange(L), n_pts)
    start = None
    if any(hints[i] is not None for i in live):
        start = np.concatenate([np.where(hints[i] >= 0, hints[i] + tb.tri_off[j], -1) if hints[i] is not None
                                else np.full(n_pts[j], -1, np.int64) for j, i in enumerate(live)])
    simp0, keep, tri_b, n_tri, proj_b, good = _locate(tb, P, tile, surface, max_edge, start)
    if start is not None:
        local = np.where(simp0 >= 0, simp0 - tb.tri_off[tile], -1)
        for j, i in enumerate(live):
            if hints[i] is not None:
                hints[i][:] = local[p_off[j]:p_off[j + 1]]
    outside = _counts(tile, simp0 < 0, L)
    no_patch = _counts(tile[keep], ~good, L)
    keep = keep[good]
    tile_p = tile[keep]
    p = P[keep]
    tri_b, n_tri, proj_b = tri_b[good], n_tri[good], proj_b[good]
    # nearest vertex of the triangle = pseudo-conjugate point (Habib Fig. 2b)
    vd = _norm(surface[tri_b] - proj_b[:, None, :])
    idx_b = tri_b[np.arange(tri_b.shape[0]), np.argmin(vd, axis=1)]
    extra = {}
    if normal == "triangle":
        anchor = surface[idx_b]
        nvec = n_tri
        distance = np.einsum("ni,ni->n", p - anchor, nvec)
        rough = np.zeros(p.shape[0])
        tilt_ok = np.ones(p.shape[0], bool)
    else:
        anchor, nvec, rough, lam_mid = _plane_patches(proj_b, tile_p, keep - p_off[tile_p], live, surfs, trees,
                                                      plane_surfaces, k_plane, memos, tb)
        # snap statistically insignificant tilts to vertical (module docstring)
        tilt = np.hypot(nvec[:, 0], nvec[:, 1])
        sigma_tilt = rough / np.sqrt(k_plane * lam_mid)
        flat = tilt < tilt_snr * sigma_tilt
        nvec = nvec.copy()
        nvec[flat] = (0.0, 0.0, 1.0)
        extra["snapped_vertical"] = _counts(tile_p, flat, L)
        distance = np.einsum("ni,ni->n", p - anchor, nvec)
        tilt_ok = rough <= max_roughness
        extra["rough"] = _counts(tile_p, ~tilt_ok, L)
    far = np.abs(distance) > max_distance
    too_far = _counts(tile_p, far & tilt_ok, L)
    sel = tilt_ok & ~far
    accepted = _counts(tile_p, sel, L)
    ts = tile_p[sel]
    idx_a = keep[sel] - p_off[ts]
    idx_b = idx_b[sel] - tb.pt_off[ts]
    anchor, nvec, distance, rough = anchor[sel], nvec[sel], distance[sel], rough[sel]
    cut = np.searchsorted(ts, np.arange(L + 1))
    for j, i in enumerate(live):
        stats = out[i]
        stats["outside_tin"] = int(outside[j])
        stats["no_patch"] = int(no_patch[j])
        for key, v in extra.items():
            stats[key] = int(v[j])
        stats["too_far"] = int(too_far[j])
        stats["accepted"] = int(accepted[j])
        s = slice(cut[j], cut[j + 1])
        out[i] = Correspondences(idx_a=idx_a[s].astype(np.int64), idx_b=idx_b[s].astype(np.int64),
                                 anchor=anchor[s], normal=nvec[s], distance=distance[s], roughness=rough[s],
                                 stats=stats)
    return out


@dataclass
class Tile:
    """One square of the overlap: ``idx_a`` points of S1 inside it, ``idx_b`` points of S2 inside
    it grown by the margin (so triangles at the tile edge are complete)."""

    key: Tuple[int, int]
    bounds: Tuple[float, float, float, float]
    idx_a: np.ndarray
    idx_b: np.ndarray


def _group(cells: np.ndarray):
    """Map (n, 2) integer cells to {cell: sorted indices} without a loop over points."""
    if cells.shape[0] == 0:
        return {}
    c0, c1 = cells[:, 0], cells[:, 1]
    lo0, lo1 = int(c0.min()), int(c1.min())
    span1 = int(c1.max()) - lo1 + 1
    if (int(c0.max()) - lo0 + 1) * span1 < 2 ** 62:
        # one int64 key in (row, column) order; a stable sort keeps each cell's indices sorted
        key = (c0 - lo0) * span1 + (c1 - lo1)
        order = np.argsort(key, kind="stable")
        sk = key[order]
        brk = np.flatnonzero(sk[1:] != sk[:-1]) + 1
        starts = np.concatenate([[0], brk])
        stops = np.concatenate([brk, [sk.size]])
        first = order[starts]
        return {(int(c0[i]), int(c1[i])): order[a:b] for i, a, b in zip(first, starts, stops)}
    order = np.lexsort((c1, c0))
    sc = cells[order]
    brk = np.flatnonzero(np.any(np.diff(sc, axis=0) != 0, axis=1)) + 1
    starts = np.concatenate([[0], brk])
    stops = np.concatenate([brk, [sc.shape[0]]])
    return {(int(sc[a, 0]), int(sc[a, 1])): np.sort(order[a:b]) for a, b in zip(starts, stops)}


def tile_groups(xy: np.ndarray, origin, tile_size: float):
    """Group points by square tile: {(i, j): sorted indices}. Computed once per strip and
    shared by all its pairs (the expensive sort of :func:`make_tiles`)."""
    xy = np.asarray(xy, float)[:, :2]
    cells = np.floor((xy - np.asarray(origin, float)) / tile_size).astype(np.int64)
    return _group(cells)


def make_tiles(xy_a: np.ndarray, xy_b: np.ndarray, tile_size: float = 250.0,
               margin: float = 10.0, min_points: int = 10, origin=None, groups_a=None,
               groups_b=None, select=None) -> List[Tile]:
    """Split the overlap of two point sets into square tiles (independent tasks).

    Only tiles holding at least ``min_points`` of both sets are returned. The loop is over
    tiles, never over points. ``groups_a``/``groups_b`` (from :func:`tile_groups` with the same
    ``origin`` and ``tile_size``) avoid regrouping a strip for every pair. ``select``: a
    function of the list of tiles returning the ones to keep (the calibration's choice of a
    few tiles per pair); it sees every tile's ``idx_a`` and receives the tiles before their
    ``idx_b`` is gathered, which is then done for the kept ones only (the same tiles and
    points as selecting afterwards: a tile whose own square holds ``min_points`` of S2 is
    kept whatever its margin holds).
    """
    xy_a = np.asarray(xy_a, float)[:, :2]
    xy_b = np.asarray(xy_b, float)[:, :2]
    if xy_a.shape[0] == 0 or xy_b.shape[0] == 0:
        return []
    if origin is None:
        origin = np.minimum(xy_a.min(axis=0), xy_b.min(axis=0))
    origin = np.asarray(origin, float)
    ga = groups_a if groups_a is not None else tile_groups(xy_a, origin, tile_size)
    gb = groups_b if groups_b is not None else tile_groups(xy_b, origin, tile_size)

    def gather(key):
        cand = [gb[(key[0] + i, key[1] + j)] for i in (-1, 0, 1) for j in (-1, 0, 1)
                if (key[0] + i, key[1] + j) in gb]
        ib = np.concatenate(cand)
        x0 = origin[0] + key[0] * tile_size
        y0 = origin[1] + key[1] * tile_size
        b = xy_b[ib]
        m = ((b[:, 0] >= x0 - margin) & (b[:, 0] < x0 + tile_size + margin)
             & (b[:, 1] >= y0 - margin) & (b[:, 1] < y0 + tile_size + margin))
        return np.sort(ib[m])

    tiles = []
    for key, ia in sorted(ga.items()):
        if ia.size < min_points or key not in gb:
            continue
        ib = None
        if gb[key].size < min_points or select is None:
            ib = gather(key)
            if ib.size < min_points:
                continue
        x0 = origin[0] + key[0] * tile_size
        y0 = origin[1] + key[1] * tile_size
        tiles.append(Tile(key, (x0, y0, x0 + tile_size, y0 + tile_size), ia, ib))
    if select is not None:
        tiles = select(tiles)
        for t in tiles:
            if t.idx_b is None:
                t.idx_b = gather(t.key)
    return tiles


def overlap_fraction(xy_a: np.ndarray, xy_b: np.ndarray, cell: float = 10.0) -> float:
    """Share of the smaller footprint (occupied ``cell`` x ``cell`` squares) covered by both."""
    xy_a = np.asarray(xy_a, float)[:, :2]
    xy_b = np.asarray(xy_b, float)[:, :2]
    if xy_a.shape[0] == 0 or xy_b.shape[0] == 0:
        return 0.0
    origin = np.minimum(col_min(xy_a), col_min(xy_b))
    ca = [np.floor((xy_a[:, j] - origin[j]) / cell).astype(np.int64) for j in (0, 1)]
    cb = [np.floor((xy_b[:, j] - origin[j]) / cell).astype(np.int64) for j in (0, 1)]
    n0 = int(max(ca[0].max(), cb[0].max())) + 1
    n1 = int(max(ca[1].max(), cb[1].max())) + 1
    if n0 * n1 <= 50_000_000:
        # the occupied cells as bitmaps (the same sets as np.unique of the cell codes)
        ga = np.zeros(n0 * n1, bool)
        gb = np.zeros(n0 * n1, bool)
        ga[ca[0] * n1 + ca[1]] = True
        gb[cb[0] * n1 + cb[1]] = True
        na, nb, both = int(np.count_nonzero(ga)), int(np.count_nonzero(gb)), int(np.count_nonzero(ga & gb))
        return both / max(1, min(na, nb))
    a = np.unique(ca[0] * 10_000_019 + ca[1])
    b = np.unique(cb[0] * 10_000_019 + cb[1])
    both = np.intersect1d(a, b, assume_unique=True).size
    return both / max(1, min(a.size, b.size))


