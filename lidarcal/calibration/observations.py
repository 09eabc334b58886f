"""Observations of the calibration: point-to-patch pairs of two strips in one tile (Habib
Eq. 11 along the patch normal, Section 2.3.1) and of control points with a strip (Habib
Eq. 12), as additive partial normal equations (:class:`lidarcal.adjustment.NormalEquations`);
the per-strip nuisance columns (trajectory errors interpolated between nodes) are appended.
Decisions: docs/calibration.md (*Decisions where the paper is silent*).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from ..adjustment import NormalEquations
from ..robust import tukey_weights
from ..biasmodel import PARAM_NAMES, correction, design_blocks
from ..correspondence import NeighbourMemo, TileSurface, point_to_patch, point_to_patch_batch

from .nuisance import NUISANCE_NAMES  # noqa: F401  (order of the nuisance columns)

M = len(PARAM_NAMES)
_NUI_COLS = (3, 4, 5)  # design columns dw, dphi, dk: a strip's attitude error acts like them


@dataclass
class _StripData:
    """A strip reduced to the points the calibration uses (``used``: sorted indices)."""

    name: str
    xyz: np.ndarray      # (n_used, 3) biased coordinates
    t: np.ndarray
    geom: object         # Geometry of the used points
    heading: float       # circular mean of k
    used: np.ndarray
    node: Optional[np.ndarray] = None   # global nuisance node before every used point
    node1: Optional[np.ndarray] = None  # and after it (the same for one node per strip)
    frac: Optional[np.ndarray] = None   # linear interpolation weight of ``node1``

    def local(self, gidx):
        return np.searchsorted(self.used, gidx)


@dataclass
class _Pair:
    a: int
    b: int
    name: str
    relation: str      # 'opposite' | 'same' | 'crossing'
    tiles: list


#: TIN and kd-tree of one tile's S2 points, built once and reused by every iteration. The TIN is
#: built on S2's *biased* coordinates; each iteration S1's points are carried into that frame
#: (``X_A - A_A delta + c_B``, with ``c_B`` the S2 correction ``A_B delta`` fitted as a linear
#: function of X, Y, Z over the tile, exact to about a millimetre because the correction field is
#: smooth), so triangulation and plane fits need not be redone.
_TileCache = TileSurface



def _field_operator(xyz, geom):
    """The least-squares linear field of the S2 correction ``A_B delta`` over a tile as a linear
    operator of ``delta`` (the correction of Habib Eq. 8 is linear in the biases, so the fit
    of the corrections ``A_B delta`` on ``c0 + C (xyz - mean)`` is ``coef = F delta``):
    ``(mu, F)`` with ``F`` (4, 3, 8), computed once per tile instead of fitting the corrections
    again every iteration (the same plane to rounding)."""
    mu = xyz.mean(axis=0)
    X = np.column_stack([np.ones(xyz.shape[0]), xyz - mu])
    A = design_blocks(geom).reshape(xyz.shape[0], 24)
    F, *_ = np.linalg.lstsq(X, A, rcond=None)
    return mu, F.reshape(4, 3, 8)


def _control_field(surf, corr, ctrl_xyz, delta, cache=None, k: int = 16):
    """The strip's correction at each control point: mean of its ``k`` nearest strip points'
    (the correction field is smooth, so this is exact to well under a millimetre)."""
    if not np.any(delta):
        return 0.0
    tree = getattr(cache, "tree2", None)
    if tree is None:
        tree = cKDTree(surf[:, :2])
        if cache is not None:
            cache.tree2 = tree
    k = min(k, surf.shape[0])
    _, nn = tree.query(ctrl_xyz[:, :2], k=k)
    nn = nn.reshape(ctrl_xyz.shape[0], k)
    return corr[nn].mean(axis=1)


def _search_opts(opts):
    return dict(max_distance=opts["max_distance"], max_edge=opts["max_edge"], normal=opts["normal"],
                k_plane=opts["k_plane"], max_roughness=opts["max_roughness"], tilt_snr=opts["tilt_snr"])


def _nuisance_block(d: "_StripData", rows, normal, gs, sign, n_nui):
    """Sparse nuisance columns of pairs on strip ``d`` (``rows``: local indices of its points).

    The strip's trajectory errors are sampled at nodes and interpolated linearly in time
    (weights ``1 - frac`` and ``frac``); per node six columns: ground shift E, N, U (the patch
    normal) and pitch, roll, heading (``A^T n`` of dw, dphi, dk: an INS attitude error moves a
    point like a boresight error at that instant)."""
    import scipy.sparse as sp

    nrow = normal.shape[0]
    eff = np.column_stack([normal, gs[:, _NUI_COLS[0]], gs[:, _NUI_COLS[1]], gs[:, _NUI_COLS[2]]]) * sign
    f1 = d.frac[rows]
    r = np.repeat(np.arange(nrow), 6)
    c = np.arange(6)
    m0 = sp.csr_matrix(((eff * (1.0 - f1)[:, None]).ravel(),
                        (r, (6 * d.node[rows][:, None] + c).ravel())), shape=(nrow, n_nui))
    m1 = sp.csr_matrix(((eff * f1[:, None]).ravel(),
                        (r, (6 * d.node1[rows][:, None] + c).ravel())), shape=(nrow, n_nui))
    return m0 + m1


def _with_nuisances(g, blocks):
    import scipy.sparse as sp

    nui = blocks[0]
    for b in blocks[1:]:
        nui = nui + b
    return sp.hstack([sp.csr_matrix(g), nui], format="csr")



_UNUSED = ("range", "firing")     # geometry the calibration does not use (Habib Eq. 8 needs x, z, k, beta)


def slim_geometry(geom):
    """``geom`` with what the calibration uses only: ``range`` and ``firing`` left empty, every
    other field its own contiguous array (a ``z`` that is a column of the firing offsets
    would keep all three columns alive). The design blocks and corrections are unchanged."""
    kw = {f.name: getattr(geom, f.name) for f in fields(geom)}
    for k, v in kw.items():
        if v is not None:
            kw[k] = np.zeros(0) if k in _UNUSED else np.ascontiguousarray(v)
    return type(geom)(**kw)


def geometry_rows(geom, rows):
    """The geometry of the points ``rows`` (a slim one: :func:`slim_geometry`)."""
    kw = {f.name: getattr(geom, f.name) for f in fields(geom)}
    for k, v in kw.items():
        if v is not None:
            kw[k] = np.zeros(0) if k in _UNUSED else np.take(v, rows, axis=0)   # np.take: a faster gather
    return type(geom)(**kw)


@dataclass
class TileInput:
    """Everything one (pair, tile) task needs, fixed for the whole calibration (docs/scale.md
    *Calibration*): the S1 points of the tile and the S2 points of the tile and its margin,
    with their geometry (x, z, k, beta of Habib Eq. 8), times and nuisance nodes. Built from the
    strips' used points (:meth:`from_strips`); a Dask run scatters it once to a worker."""

    index: int
    group: str           # the strip pair's name
    key: tuple           # the tile's key (seeds its TIN thinning)
    xyz_a: np.ndarray
    t_a: np.ndarray
    geom_a: object
    xyz_b: np.ndarray
    geom_b: object
    nodes_a: Optional[tuple] = None   # (node, node1, frac) of the S1 points, with nuisances
    nodes_b: Optional[tuple] = None

    @classmethod
    def from_strips(cls, index, group, tile, sa: "_StripData", sb: "_StripData") -> "TileInput":
        la = sa.local(tile.idx_a)
        lb = sb.local(tile.idx_b)

        def nodes(d, rows):
            return None if d.node is None else (d.node[rows], d.node1[rows], d.frac[rows])

        return cls(index, group, tuple(tile.key), sa.xyz[la], sa.t[la], geometry_rows(sa.geom, la), sb.xyz[lb],
                   geometry_rows(sb.geom, lb), nodes(sa, la), nodes(sb, lb))

    def geom_b_rows(self, rows):
        """The geometry of the S2 points ``rows`` (indices into ``xyz_b``)."""
        return geometry_rows(self.geom_b, rows)

    def nodes_rows(self, side: str, rows):
        """``(node, node1, frac)`` of the points ``rows`` of S1 (``side='a'``) or S2."""
        nodes = self.nodes_a if side == "a" else self.nodes_b
        return None if nodes is None else tuple(v[rows] for v in nodes)


class StripTileInput(TileInput):
    """The local run's :class:`TileInput`: the same fields, gathered from the two strips' used
    points when first read, so an iteration that finds the tile's TIN and kd-tree in its cache
    gathers S1's points and only the S2 rows its pairs use (the same values)."""

    def __init__(self, index, group, tile, sa: "_StripData", sb: "_StripData"):   # noqa: D107
        self.index, self.group, self.key = index, group, tuple(tile.key)
        self._sa, self._sb, self._tile = sa, sb, tile
        self._got = {}

    def _get(self, name, make):
        if name not in self._got:
            self._got[name] = make()
        return self._got[name]

    la = property(lambda self: self._get("la", lambda: self._sa.local(self._tile.idx_a)))
    lb = property(lambda self: self._get("lb", lambda: self._sb.local(self._tile.idx_b)))
    xyz_a = property(lambda self: self._get("xyz_a", lambda: self._sa.xyz[self.la]))
    t_a = property(lambda self: self._get("t_a", lambda: self._sa.t[self.la]))
    geom_a = property(lambda self: self._get("geom_a", lambda: geometry_rows(self._sa.geom, self.la)))
    xyz_b = property(lambda self: self._get("xyz_b", lambda: self._sb.xyz[self.lb]))
    geom_b = property(lambda self: self._get("geom_b", lambda: geometry_rows(self._sb.geom, self.lb)))

    def geom_b_rows(self, rows):
        return geometry_rows(self._sb.geom, self.lb[rows])

    def nodes_rows(self, side: str, rows):
        d, local = (self._sa, self.la) if side == "a" else (self._sb, self.lb)
        if d.node is None:
            return None
        r = local[rows]
        return d.node[r], d.node1[r], d.frac[r]


@dataclass
class TileSums:
    """One tile task's result: its normal equations on the columns ``cols`` of the unknowns
    (the 8 biases and the nuisance nodes its pairs touch), residuals, search counts, beta."""

    cols: np.ndarray
    ne: NormalEquations
    resid: np.ndarray
    stats: dict
    beta: np.ndarray

    def full(self, P: int) -> NormalEquations:
        """The normal equations on all ``P`` unknowns (zeros outside ``cols``)."""
        return self.partial().full(P)

    def partial(self) -> "PartialSums":
        return PartialSums.of(self.cols, self.ne)


def _place(ne: NormalEquations, pos: np.ndarray, size: int) -> NormalEquations:
    """``ne`` (without its scores) on ``size`` unknowns, its own at the positions ``pos``, zeros
    elsewhere."""
    N = np.zeros((size, size))
    N[pos[:, None], pos] = ne.N
    b = np.zeros(size)
    b[pos] = ne.b
    Nx = None
    if ne.Nx is not None:
        Nx = np.zeros((size, M))
        Nx[pos] = ne.Nx
    return NormalEquations(N, b, ne.lpl, ne.q, ne.clusters, ne.groups, ne.R, {}, Nx)


def _place_rows(S, pos, size):
    if S is None or pos.size == size:
        return S
    out = np.zeros((S.shape[0], size))
    out[:, pos] = S
    return out


@dataclass
class PartialSums:
    """A partial sum of tile tasks' normal equations on the unknowns ``cols`` (sorted) they
    touch: what :class:`lidarcal.calibration.reduce.TreeSum` adds. Two are added on the union
    of their columns, each first placed there with zeros, so every sum is the one of the
    (P, P) matrices, bit for bit, at a fraction of the cost: a tile touches about 40 of the P
    unknowns, and only the partial sums near the root of the tree grow to P. The clusters'
    scores are kept as rows of one array (``keys``, ``S``) in the order the (P, P) sums keep
    them, so a merge costs a few array operations however many clusters it holds."""

    cols: np.ndarray
    ne: NormalEquations                  # its scores are in keys / S
    keys: list = field(default_factory=list)
    S: Optional[np.ndarray] = None       # (len(keys), cols.size)

    @classmethod
    def of(cls, cols, ne: NormalEquations) -> "PartialSums":
        keys = list(ne.scores)
        S = np.array([ne.scores[k] for k in keys]) if keys else None
        bare = NormalEquations(ne.N, ne.b, ne.lpl, ne.q, ne.clusters, ne.groups, ne.R, {}, ne.Nx)
        return cls(cols, bare, keys, S)

    def __add__(self, other: "PartialSums") -> "PartialSums":
        if np.array_equal(self.cols, other.cols):
            cols, ne, Sa, Sb = self.cols, self.ne + other.ne, self.S, other.S
        else:
            cols = np.array(sorted(set(self.cols.tolist()) | set(other.cols.tolist())), np.int64)
            pa, pb = np.searchsorted(cols, self.cols), np.searchsorted(cols, other.cols)
            # each placed among the union with zeros (a + 0 is a: the larger one is only copied
            # when it already spans the union)
            A = self.ne if pa.size == cols.size else _place(self.ne, pa, cols.size)
            B = other.ne if pb.size == cols.size else _place(other.ne, pb, cols.size)
            ne = A + B
            Sa, Sb = _place_rows(self.S, pa, cols.size), _place_rows(other.S, pb, cols.size)
        if Sb is None:
            return PartialSums(cols, ne, list(self.keys), Sa)
        if Sa is None:
            return PartialSums(cols, ne, list(other.keys), Sb)
        index = {k: i for i, k in enumerate(self.keys)}
        fresh = [j for j, k in enumerate(other.keys) if k not in index]
        if len(fresh) < len(other.keys):
            Sa = Sa.copy()
            for j, k in enumerate(other.keys):
                if k in index:
                    Sa[index[k]] = Sa[index[k]] + Sb[j]
        keys = list(self.keys) + [other.keys[j] for j in fresh]
        return PartialSums(cols, ne, keys, np.vstack([Sa, Sb[fresh]]) if fresh else Sa)

    def full(self, P: int) -> NormalEquations:
        """The normal equations on all ``P`` unknowns (zeros outside ``cols``)."""
        e = self.ne
        ne = (NormalEquations(e.N, e.b, e.lpl, e.q, e.clusters, e.groups, e.R, {}, e.Nx) if self.cols.size == P
              else _place(e, self.cols, P))
        S = self.S if self.cols.size == P or self.S is None else _place_rows(self.S, self.cols, P)
        ne.scores = {} if S is None else {k: S[i] for i, k in enumerate(self.keys)}
        return ne


def _local_nuisances(g, gA, gB, normal, na, nb):
    """The design rows with the nuisance columns of the nodes these pairs touch only (dense):
    the columns of :func:`_nuisance_block` (S1 with sign +1, S2 with -1), the same values.
    ``na``, ``nb``: ``(node, node1, frac)`` of the pairs' S1 points and S2 vertices. Returns
    ``(G, cols)``: (n, 8 + 6 x nodes) and the global column of each. A node's six
    columns are the sum, in the order S1 before, S1 after, S2 before, S2 after, of the terms
    of the pairs interpolated from it (the others add an exact zero)."""
    touched = np.unique(np.concatenate([na[0], na[1], nb[0], nb[1]]))
    n = g.shape[0]
    G = np.empty((n, M + 6 * touched.size))
    G[:, :M] = g
    terms = []
    for (node, node1, f1), gs, sign in ((na, gA, 1.0), (nb, gB, -1.0)):
        eff = np.empty((n, 6))
        eff[:, :3] = normal
        eff[:, 3:] = gs[:, _NUI_COLS[0]:_NUI_COLS[2] + 1]
        if sign < 0:
            eff = -eff
        terms += [(node, eff * (1.0 - f1)[:, None]), (node1, eff * f1[:, None])]
    ranges = [(int(nodes.min()), int(nodes.max())) if n else (0, -1) for nodes, _ in terms]
    for t, node in enumerate(touched):
        block = G[:, M + 6 * t:M + 6 * t + 6]
        block[:] = 0.0
        for (nodes, v), (lo, hi) in zip(terms, ranges):
            if node < lo or node > hi:
                continue
            if lo == hi:
                block += v
                continue
            hit = nodes == node
            if hit.any():
                block[hit] += v[hit]
    c = np.arange(6)
    cols = np.concatenate([np.arange(M), (M + 6 * touched[:, None] + c).ravel()])
    return G, cols


def tile_sums(inp: TileInput, cache: _TileCache, delta, scale, iteration, opts, P, xfull) -> Optional[TileSums]:
    """One independent task: correspondences in one tile of one strip pair -> partial sums
    (Habib Eq. 11 along the patch normal; the weights of Eq. 30-33). The same on the local
    thread pool and on a Dask worker; ``cache`` keeps the tile's TIN and kd-tree between
    iterations. None when the tile's S2 points cannot be triangulated. The batch of one of
    :func:`batch_tile_sums`."""
    return batch_tile_sums([inp], [cache], delta, scale, iteration, opts, P, xfull)[0]


def _search_points(inp: TileInput, cache: _TileCache, delta, opts):
    """The tile's S1 points carried into S2's biased frame (``None`` when S2 cannot be
    triangulated); builds the tile's TIN and kd-tree the first time."""
    if cache.tin is None:
        # TIN on at most tin_points of S2 (about 4 per S1 point), plane fits on all of them
        surf = inp.xyz_b
        cap = max(int(opts["tin_points"]), 4 * inp.xyz_a.shape[0])
        tin_idx = None
        if surf.shape[0] > cap:
            r = np.random.default_rng(abs(hash(inp.key)) % (2 ** 32))
            tin_idx = np.sort(r.choice(surf.shape[0], cap, replace=False))
        cache.build(surf, tin_idx)
    if cache.tin is False:
        return None
    if not np.any(delta):
        return inp.xyz_a.copy()
    if getattr(cache, "field", None) is None:
        cache.field = _field_operator(cache.surface, inp.geom_b)   # the kd-tree's copy of inp.xyz_b
    mu, F = cache.field
    coef = F @ np.asarray(delta, float)                  # (4, 3): the fit of A_B delta over the tile
    pa = inp.xyz_a
    return pa - correction(inp.geom_a, delta) + (coef[0] + (pa - mu) @ coef[1:])   # S1 corrected, in S2's frame


def batch_tile_sums(inputs, caches, delta, scale, iteration, opts, P, xfull) -> list:
    """:func:`tile_sums` of several tiles, their patch searches in one vectorised pass
    (:func:`lidarcal.correspondence.point_to_patch_batch`, bit for bit the per-tile search);
    the partial sums stay per tile, so the reduction and the results do not depend on how
    the tiles are batched. Returns one ``TileSums`` or None per input, in order."""
    search = [_search_points(inp, c, delta, opts) for inp, c in zip(inputs, caches)]
    live = [k for k, s in enumerate(search) if s is not None]
    if not live:
        return [None] * len(inputs)
    for k in live:
        c = caches[k]
        if getattr(c, "hint", None) is None or c.hint.shape[0] != search[k].shape[0]:
            c.hint = np.full(search[k].shape[0], -1, np.int64)
            c.memo = NeighbourMemo(search[k].shape[0], int(opts["k_plane"]))
    plane = opts["normal"] == "plane"
    surfs = [caches[k].surface for k in live]     # S2's points of the tile (the kd-tree's own copy)
    # a TIN on all of them needs no gather, and its points are the plane fits' points (None)
    whole = [caches[k].tin_idx.shape[0] == s.shape[0] for s, k in zip(surfs, live)]
    cors = point_to_patch_batch(
        [search[k] for k in live], [s if w else s[caches[k].tin_idx] for s, w, k in zip(surfs, whole, live)],
        tins=[caches[k].tin for k in live], trees=[caches[k].tree for k in live],
        plane_surfaces=[s if plane and not w else None for s, w in zip(surfs, whole)],
        hints=[caches[k].hint for k in live], memos=[caches[k].memo if plane else None for k in live],
        **_search_opts(opts))
    rows = _pair_rows([inputs[k] for k in live], [caches[k] for k in live], cors)
    out = [None] * len(inputs)
    for k, cor, r in zip(live, cors, rows):
        out[k] = _tile_equations(inputs[k], cor, r, delta, scale, iteration, opts, P, xfull)
    return out


def _joined(geoms):
    """The geometries' points as one (``Geometry.concatenate`` of their own type)."""
    return type(geoms[0]).concatenate(geoms)


def _pair_rows(inputs, caches, cors):
    """Per tile, what its pairs contribute row by row (Habib Eq. 11 along the patch normal):
    ``(ia, ib, gA, gB, l, a2)``, ``gA``/``gB`` the design rows ``A^T n`` of the S1 point and
    of the pseudo-conjugate S2 vertex, ``l`` the biased discrepancy along n, ``a2`` the
    squared column norms of ``A_A - A_B``. Computed for the batch's tiles at once (every row
    only from its own point, so each tile's rows are those computed for it alone)."""
    ia = [cor.idx_a for cor in cors]
    ib = [c.tin_idx[cor.idx_b] for c, cor in zip(caches, cors)]
    ga = _joined([geometry_rows(inp.geom_a, r) for inp, r in zip(inputs, ia)])
    gb = _joined([inp.geom_b_rows(r) for inp, r in zip(inputs, ib)])
    normal = np.concatenate([cor.normal for cor in cors])
    AA = design_blocks(ga)          # Habib Eq. 8, or the full attitude (calibration/attitude.py)
    AB = design_blocks(gb)
    gA = np.einsum("nij,ni->nj", AA, normal)
    gB = np.einsum("nij,ni->nj", AB, normal)
    pa = np.concatenate([inp.xyz_a[r] for inp, r in zip(inputs, ia)])
    l = np.einsum("ni,ni->n", pa - np.concatenate([cor.anchor for cor in cors]), normal)
    dA = AA - AB
    a2 = dA[:, 0] * dA[:, 0] + dA[:, 1] * dA[:, 1] + dA[:, 2] * dA[:, 2]   # ((AA - AB) ** 2).sum(axis=1)
    cut = np.concatenate([[0], np.cumsum([r.size for r in ia])])
    return [(ia[j], ib[j], gA[a:b], gB[a:b], l[a:b], a2[a:b]) for j, (a, b) in enumerate(zip(cut[:-1], cut[1:]))]


def _tile_equations(inp: TileInput, cor, rows, delta, scale, iteration, opts, P, xfull) -> TileSums:
    """The partial normal equations of one tile's correspondences ``cor`` (Habib Eq. 11) from
    their rows (:func:`_pair_rows`)."""
    ia, ib, gA, gB, l, a2 = rows
    g = gA - gB                                                      # Habib Eq. 11, along n
    a_full = g.copy()
    if not opts["dr_from_strips"]:
        # The range bias is estimated from the control only, but its effect on the strip
        # discrepancies (sin/cos of beta differ between the strips) is real: it is moved to the
        # observation side at the current (control-determined) estimate instead of being
        # dropped, which would leak it into dS (dS error ~ dr / 2|z|) and from there into dY, dw.
        l = l - g[:, 6] * delta[6]
        g[:, 6] = 0.0
    cols = np.arange(M)
    if P > M:
        g, cols = _local_nuisances(g, gA, gB, cor.normal, inp.nodes_rows("a", ia), inp.nodes_rows("b", ib))
    cluster = np.floor(inp.t_a[ia] / opts["cluster_seconds"]).astype(np.int64)
    resid = l - g @ np.asarray(xfull, float)[cols]   # residual with biases and strip errors removed
    w = np.full(l.size, 1.0 / scale ** 2)
    if opts["robust"] and iteration > 0 and resid.size:
        w *= tukey_weights(resid - np.median(resid), scale)
    if not opts["dr_from_strips"]:
        a2 = a2.copy()
        a2[:, 6] = 0.0
    ne = NormalEquations.from_pairs(g, l, w, cluster, inp.group, a2=a2,
                                    resid=resid if P > M else None, a_full=a_full)
    return TileSums(cols, ne, resid, cor.stats, inp.geom_a.beta[ia])


def _pair_tile_task(sa: _StripData, sb: _StripData, ca, cb, tile, cache: _TileCache, group,
                    delta, scale, iteration, opts, P, n_strips, ia_strip, ib_strip, xfull):
    """:func:`tile_sums` of one tile given the two strips (``ca``, ``cb``, the corrections of
    their used points, are recomputed per tile: the same values); returns ``(ne, resid,
    stats, beta)`` or None."""
    out = tile_sums(TileInput.from_strips(0, group, tile, sa, sb), cache, delta, scale, iteration, opts,
                    P, xfull)
    return None if out is None else (out.full(P), out.resid, out.stats, out.beta)


def _control_task(si: int, sd: _StripData, cs, ctrl_xyz, near_local, delta, scale, opts, P, n_strips,
                  xfull, cache: Optional[_TileCache] = None):
    """Habib Eq. 12 pairs of control points with the TIN patches of one strip (TIN and kd-tree
    on the strip's biased points, built once in ``cache``; the control is carried into that
    frame by the strip's local correction field, as in :class:`_TileCache`)."""
    if near_local.size < 3:
        return None
    surf = sd.xyz[near_local]
    cache = cache if cache is not None else _TileCache()
    if not cache.build(surf):
        return None
    cor = point_to_patch(ctrl_xyz + _control_field(surf, cs[near_local], ctrl_xyz, delta, cache), surf,
                         tin=cache.tin, tree=cache.tree, **_search_opts(opts))
    if cor.n == 0:
        return None
    ib = near_local[cor.idx_b]
    gg = sd.geom
    AB = design_blocks(gg, ib)
    gB = np.einsum("nij,ni->nj", AB, cor.normal)
    g = -gB                                                         # Habib Eq. 12, along n
    l = np.einsum("ni,ni->n", ctrl_xyz[cor.idx_a] - cor.anchor, cor.normal)
    w = np.full(l.size, 1.0 / (opts["sigma_control"] ** 2 + scale ** 2 / 2.0))
    if P > M:
        g = _with_nuisances(g, [_nuisance_block(sd, ib, cor.normal, gB, -1.0, P - M)])
    resid = l - g @ xfull
    return g, l, w, cor.idx_a, resid, (AB ** 2).sum(axis=1)


def _eligible(strip, opts) -> np.ndarray:
    """Indices of the points that may form correspondences: last returns only (earlier
    returns are canopy) and not in ``exclude_classes`` (LAS 4/5 vegetation, 7/18 noise), when
    the file records them. Decision: vegetation does not make planar patches."""
    keep = np.ones(strip.n, bool)
    d = strip.dims
    if opts["last_returns"] and "return_number" in d and "number_of_returns" in d:
        keep &= np.asarray(d["return_number"]) >= np.asarray(d["number_of_returns"])
    if opts["exclude_classes"] and "classification" in d:
        keep &= ~np.isin(np.asarray(d["classification"]), list(opts["exclude_classes"]))
    if keep.sum() < 0.05 * strip.n:      # nothing sensible left: do not filter
        keep[:] = True
    return np.flatnonzero(keep)


def _choose_tiles(tiles, opts, rng):
    """Spread at most ``max_tiles_per_pair`` tiles over the overlap (random, seeded) and thin S1
    inside them to about ``max_points_per_pair`` points."""
    if len(tiles) > opts["max_tiles_per_pair"]:
        pick = np.sort(rng.choice(len(tiles), size=int(opts["max_tiles_per_pair"]), replace=False))
        tiles = [tiles[i] for i in pick]
    total = sum(t.idx_a.size for t in tiles)
    frac = min(1.0, opts["max_points_per_pair"] / max(total, 1))
    if frac < 1.0:
        for t in tiles:
            keep = rng.random(t.idx_a.size) < frac
            t.idx_a = t.idx_a[keep]
    return tiles

