"""Local surface normals for the incidence angle (Habib Section 3: "the angle between the
surface normal and the direction of the laser pulse").

Method (decision where the spec is silent; chosen for speed, O(N) with no neighbour search):
a neighbourhood plane fit by principal components on a horizontal grid. The points are binned
into square cells of side ``cell``; per cell the ten moments (n, sum x, y, z, xx, xy, xz, yy,
yz, zz) are accumulated with ``np.bincount``; each cell's neighbourhood is its 3 x 3 block of
cells; the normal is the eigenvector of the smallest eigenvalue of the block's covariance,
oriented upwards (n_z >= 0). Every point takes the normal of its cell's block, so the fit
window is ``3 * cell`` wide (default ``cell`` gives ~4 points per cell, ~36 per block).

The grid and the moment centre (decision where the spec is silent, docs/radiometry.md):
they come from the *head* of the cloud, its first :data:`FRAME_POINTS` points in file order
(:func:`normal_frame`): the cell size from their density, the grid origin at their minimum x, y
and the centre at their mean. A cloud of at most that many points uses all its points, as
before; a larger one gets the same frame whether it is corrected whole or streamed chunk by
chunk in one pass (:mod:`lidarcal.radiometry.streamed`), so both give the same bytes.

A block gives no normal when it has fewer than ``min_points`` points or its points are
(nearly) collinear (middle eigenvalue below ``1e-6`` of the largest): those points are
returned with a NaN normal and the caller falls back to a range-only correction.
"""
from __future__ import annotations

import numpy as np

from ..arrays import blocks, col_max, col_min, floor_cells
from ..errors import InputError

FRAME_POINTS = 1_000_000     # the head of a cloud that fixes its normal grid (module docstring)


def default_cell(xy: np.ndarray, points_per_cell: float = 4.0) -> float:
    """Cell side (m) that puts about ``points_per_cell`` points in an occupied cell.

    Estimated on a regular subsample of at most ~300 000 points (density scales with the
    subsampling step), so it costs little on large clouds.
    """
    n = xy.shape[0]
    step = max(1, n // 300_000)
    return default_cell_from_sample(xy[::step], step, points_per_cell)


def default_cell_from_sample(sub, step, points_per_cell=4.0) -> float:
    """:func:`default_cell` from its subsample ``sub = xy[::step]``."""
    m = sub.shape[0]
    mn, mx = col_min(sub), col_max(sub)
    span = np.maximum(mx - mn, 1e-6)
    cell = max(float(np.sqrt(points_per_cell * span[0] * span[1] / max(m, 1))), 1e-3)
    # refine with the occupied area at that cell size (voids do not count as area)
    ij = floor_cells(sub, mn, cell, np.empty((2, m), np.int64).T)      # columns contiguous
    i, j = ij[:, 0], ij[:, 1]
    w = int(i.max()) + 1
    j *= w
    j += i
    occupied = int(np.count_nonzero(np.bincount(j)))
    density = m / (occupied * cell * cell)
    return float(np.sqrt(points_per_cell / (density * step)))


def normal_frame(xyz, cell: float = None, points_per_cell: float = 4.0):
    """``(cell, origin (2,), centre (3,))`` of the normal grid of ``xyz`` from its head
    ``xyz[:FRAME_POINTS]`` (module docstring): :func:`default_cell` of the head (unless ``cell``
    is given), the head's minimum x, y and its mean, each column summed in point order
    (:func:`_column_means`), whatever the array's layout, so a streamed caller that stacks the
    same rows gets the same numbers)."""
    head = np.asarray(xyz[:FRAME_POINTS], dtype=float)
    if cell is None:
        cell = default_cell(head[:, :2], points_per_cell)
    if not cell > 0:
        raise InputError(f"normal cell size must be positive, got {cell}")
    return float(cell), col_min(head[:, :2]), _column_means(head)


def _column_means(a) -> np.ndarray:
    """The mean of each column, its sum taken in row order (``np.cumsum``: sequential), over the
    number of rows: the numbers of ``np.ascontiguousarray(a).mean(axis=0)``, whose reduction
    over the rows of a row-major array is sequential too (tested), without the copy."""
    n = a.shape[0]
    return np.array([np.cumsum(a[:, j])[-1] if n else np.nan for j in range(a.shape[1])]) / n


def grid_normals(xyz, cell: float = None, min_points: int = 5, max_rms: float = 0.15,
                 max_offset: float = 0.25, points_per_cell: float = 4.0):
    """Unit normals (N, 3) of a 3 x 3-cell plane fit around each point; NaN where none.

    Returns ``(normals, cell)``. See the module docstring for the method. A fit is refused
    (NaN) where the block is not planar (rms distance of its points from the plane, i.e.
    sqrt of the smallest eigenvalue, above ``max_rms`` m: tree crowns, roof ridges, building
    edges mixing roof and ground) and for a point farther than ``max_offset`` m from its
    block's plane (it lies on another surface than most of its neighbours).
    """
    xyz = np.asarray(xyz, float)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"points must be an (N, 3) array, got shape {xyz.shape}")
    n = xyz.shape[0]
    if n == 0:
        raise InputError("no points: cannot estimate surface normals of an empty cloud")
    cell, origin, c0 = normal_frame(xyz, cell, points_per_cell)
    ij = floor_cells(xyz, origin, cell, np.empty((n, 2), np.int64))
    ij -= col_min(ij) - 1                                       # 1-cell border for the 3x3 block
    w = int(ij[:, 0].max()) + 2
    h = int(ij[:, 1].max()) + 2
    if w > 100_000_000 or h > 100_000_000:
        raise InputError(f"normal grid of {w} x {h} cells is too large; give a larger cell size")
    # local coordinates about the head's centre keep the moment sums well conditioned
    p = centred(xyz, c0)
    if w * h <= BAND_CELLS:
        flat = ij[:, 1] * w + ij[:, 0]
        normals = _block_normals(flat, p, w * h, w, slice(None), min_points, max_rms, max_offset)
    else:
        normals = _banded_normals(ij, p, w, h, min_points, max_rms, max_offset)
    return normals, float(cell)


BAND_CELLS = 1_000_000   # a grid up to this many cells in one piece, a larger one in bands of rows (80 bytes
#                        a cell for each of the moments, the row sums and the block sums)


def _block_normals(flat, p, size, w, own, min_points, max_rms, max_offset):
    """The normals of the points ``own`` (a slice) of the points in the cells ``flat`` of a grid
    of ``size`` cells in rows of ``w`` (``p``: their centred coordinates): the moments, the block
    sums, the planes of the occupied cells and each point's plane."""
    M = cell_moments(flat, p, size)
    B = block_sums(M, w)
    cells = np.flatnonzero(M[0] > 0)          # occupied cells only
    inverse = cell_columns(cells, size, flat[own])
    S = B.take(cells, axis=1)
    return normals_from_moments(S, tuple(c[own] for c in p), inverse, min_points, max_rms, max_offset)


def cell_columns(cells, size, flat):
    """The column of each point's cell ``flat`` among the sorted cells ``cells`` of a grid of
    ``size`` cells (the block sums gathered to those cells: ``B.take(cells, axis=1)``)."""
    lut = np.full(size, -1, dtype=np.int64)
    lut[cells] = np.arange(cells.size)
    return np.take(lut, flat)


def _banded_normals(ij, p, w, h, min_points, max_rms, max_offset):
    """:func:`grid_normals` on a grid of more than :data:`BAND_CELLS` cells, band of rows by band
    of rows, each with the row above and the row below it: the memory of a band, whatever the
    cloud's extent (a long line at an angle to the grid covers a box many times its area). The
    points are ordered by row with a stable sort, so each cell still adds its points in file
    order: the same sums, the same normals."""
    rows = ij[:, 1]
    order = np.argsort(rows, kind="stable")
    srows = rows[order]
    R = max(1, BAND_CELLS // w - 2)
    out = np.empty((rows.size, 3))
    for r0 in range(1, h - 1, R):
        r1 = min(r0 + R, h - 1)                                # the band's own rows r0 .. r1 - 1
        a, s0, s1, b = np.searchsorted(srows, [r0 - 1, r0, r1, r1 + 1])
        if s1 == s0:
            continue
        idx = order[a:b]
        flat = np.take(rows, idx) - (r0 - 1)
        flat *= w
        flat += np.take(ij[:, 0], idx)
        pb = tuple(np.take(c, idx) for c in p)
        out[order[s0:s1]] = _block_normals(flat, pb, (r1 - r0 + 2) * w, w, slice(s0 - a, s1 - a),
                                           min_points, max_rms, max_offset)
    return out


def centred(xyz, c0):
    """The columns ``(xyz - c0)[:, j]`` as three contiguous arrays (the same numbers)."""
    return tuple(np.subtract(xyz[:, j], c0[j]) for j in range(3))


def cell_moments(flat, p, size):
    """(10, size): count and the sums of x, y, z, xx, xy, xz, yy, yz, zz of the points of each
    cell (``flat``: a point's cell), by ``np.bincount`` (in point order)."""
    px, py, pz = p
    M = np.empty((10, size))
    M[0] = np.bincount(flat, minlength=size)
    for j, v in enumerate((px, py, pz), start=1):
        M[j] = np.bincount(flat, v, minlength=size)
    ab = np.empty_like(px)
    for j, (a, b) in enumerate(((px, px), (px, py), (px, pz), (py, py), (py, pz), (pz, pz)), start=4):
        M[j] = np.bincount(flat, np.multiply(a, b, out=ab), minlength=size)
    return M


def block_sums(M, w, block: int = 0):
    """The 3 x 3-block sums of cell moments ``M`` (10, h * w, rows of ``w`` cells), separably:
    each cell's row of three ``H = (M[-1] + M[0]) + M[+1]``, then the column of three rows
    ``B = (H[-w] + H[0]) + H[+w]`` (four additions a cell instead of nine; the streamed path sums
    in this order too, :func:`block_sums_sparse`). Row-major shifts of the flat grid, correct for
    every cell off the grid's one-cell border (the border holds no point whose normal is asked
    for; it is zero).

    One moment at a time, in runs of ``block`` cells (default :data:`_SUM_BLOCK`, at least
    ``4 w``) with the row sums of the ``w`` cells either side, so that what a run reads and
    writes stays in the processor's cache (a grid of 145,000 cells: 1.16 MB a moment); the same
    additions, so the same numbers."""
    size = M.shape[1]
    B = np.empty_like(M)
    a, b = w + 1, size - w - 1
    if b <= a:
        B[:] = 0.0
        return B
    B[:, :a] = 0.0
    B[:, b:] = 0.0
    block = max(block or _SUM_BLOCK, 4 * w)
    H = np.empty(min(block, b - a) + 2 * w)
    for m, out_row in zip(M, B):
        for c0 in range(a, b, block):
            c1 = min(c0 + block, b)
            n = c1 - c0
            h = H[:n + 2 * w]                      # h[k]: the row sum of cell c0 - w + k
            np.add(m[c0 - w - 1:c1 + w - 1], m[c0 - w:c1 + w], out=h)
            h += m[c0 - w + 1:c1 + w + 1]
            out = out_row[c0:c1]
            np.add(h[:n], h[w:w + n], out=out)
            out += h[2 * w:2 * w + n]
    return B


_SUM_BLOCK = 16_384     # cells a run of block_sums (with its 2 w cells of row sums: in cache)


def block_sums_sparse(M, cells, w):
    """:func:`block_sums` at the sorted flat cells ``cells`` of a grid of rows of ``w`` cells whose
    moments are the columns of ``M`` (10, cells.size + 1; the last column zero, for cells absent):
    the same additions in the same order, so the same numbers."""
    def column(of, targets):
        idx = np.minimum(np.searchsorted(of, targets), of.size - 1)
        return np.where(of[idx] == targets, idx, -1)        # -1: the zero column

    rows = np.unique(np.concatenate([cells - w, cells, cells + w]))
    H = M[:, column(cells, rows - 1)] + M[:, column(cells, rows)]
    H += M[:, column(cells, rows + 1)]
    S = H[:, column(rows, cells - w)] + H[:, column(rows, cells)]
    S += H[:, column(rows, cells + w)]
    return S


def smallest_eigenvector(a00, a01, a02, a11, a12, a22):
    """Unit eigenvector of the smallest eigenvalue of symmetric 3 x 3 matrices, closed form.

    Eigenvalues by the trigonometric solution of the characteristic cubic (Smith 1961), the
    eigenvector as the longest cross product of two rows of ``A - lambda_min I``. Returns
    ``(normals (K, 3) with n_z >= 0, (lambda_max, lambda_mid, lambda_min))``. Much faster
    than ``np.linalg.eigh`` on (K, 3, 3) stacks; tested against it.
    """
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv_p = np.where(p > 0, 1.0 / p, 0.0)
        c00, c11, c22 = b00 * inv_p, b11 * inv_p, b22 * inv_p
        c01, c02, c12 = a01 * inv_p, a02 * inv_p, a12 * inv_p
        det = (c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) + c02 * (c01 * c12 - c11 * c02))
        phi = np.arccos(np.clip(det / 2.0, -1.0, 1.0)) / 3.0
        lam1 = q + 2.0 * p * np.cos(phi)
        lam3 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
        lam2 = 3.0 * q - lam1 - lam3
        # rows of A - lambda_min I and their three cross products, component by component
        b0, b1, b2 = a00 - lam3, a11 - lam3, a22 - lam3
        x01, y01, z01 = a01 * a12 - a02 * b1, a02 * a01 - b0 * a12, b0 * b1 - a01 * a01
        x02, y02, z02 = a01 * b2 - a02 * a12, a02 * a02 - b0 * b2, b0 * a12 - a01 * a02
        x12, y12, z12 = b1 * b2 - a12 * a12, a12 * a02 - a01 * b2, a01 * a12 - b1 * a02
        n01 = x01 * x01 + y01 * y01 + z01 * z01
        n02 = x02 * x02 + y02 * y02 + z02 * z02
        n12 = x12 * x12 + y12 * y12 + z12 * z12
        use02 = n02 > n01
        bx, by, bz, bn = (np.where(use02, x02, x01), np.where(use02, y02, y01), np.where(use02, z02, z01),
                          np.maximum(n01, n02))
        use12 = n12 > bn
        bx, by, bz, bn = (np.where(use12, x12, bx), np.where(use12, y12, by), np.where(use12, z12, bz),
                          np.maximum(bn, n12))
        inv = 1.0 / np.sqrt(bn)
        v = np.stack([bx * inv, by * inv, bz * inv], axis=1)
    sign = np.where(v[:, 2] < 0, -1.0, 1.0)
    for j in range(3):        # column by column (a broadcast of sign[:, None] runs row by row)
        np.multiply(v[:, j], sign, out=v[:, j])
    return v, (lam1, lam2, lam3)


def normals_from_moments(S, p, inverse, min_points, max_rms, max_offset):
    """Per-point plane normals from the 3x3-block moment sums ``S`` (10 x cells: count, sums of
    x, y, z and of the six products) of the cells; ``inverse`` maps each point of ``p`` to its
    cell (``p``: the three coordinate columns, :func:`centred`). A cell's normal is NaN with fewer
    than ``min_points``, collinear or rough (plane rms > ``max_rms``) points; a point's normal is
    NaN farther than ``max_offset`` from its plane."""
    K = S.shape[1]
    normal = np.empty((K, 3))
    d_cell = np.empty(K)
    for a, b in blocks(K, _CELL_BLOCK):       # in blocks that stay in cache (the same numbers)
        normal[a:b], d_cell[a:b] = _cell_planes(S[:, a:b], min_points, max_rms)
    n = inverse.shape[0]
    out = np.empty((n, 3))
    for a, b in blocks(n, _POINT_BLOCK):
        idx = inverse[a:b]
        # normal[inverse] into the output (mode "wrap": unbuffered; the indices are valid)
        o = np.take(normal, idx, axis=0, out=out[a:b], mode="wrap")
        # distance of each point from its block's plane: |n . p - n . centroid|
        offset = p[0][a:b] * o[:, 0]
        offset += p[1][a:b] * o[:, 1]
        offset += p[2][a:b] * o[:, 2]
        offset -= np.take(d_cell, idx)
        np.abs(offset, out=offset)
        o[~(offset <= max_offset)] = np.nan
    return out


_CELL_BLOCK = 32_768      # cells, and points, a block (lidarcal.arrays.blocks)
_POINT_BLOCK = 65_536


def _cell_planes(S, min_points, max_rms):
    """The unit normal (NaN where refused) and ``n . centroid`` of each cell (columns of ``S``)."""
    cnt = S[0]
    ok = cnt >= min_points
    safe = np.where(ok, cnt, 1.0)
    mx, my, mz = S[1] / safe, S[2] / safe, S[3] / safe
    cov = (S[4] / safe - mx * mx, S[5] / safe - mx * my, S[6] / safe - mx * mz,
           S[7] / safe - my * my, S[8] / safe - my * mz, S[9] / safe - mz * mz)
    normal, lam = smallest_eigenvector(*cov)
    collinear = ~(lam[1] > 1e-6 * np.maximum(lam[0], 1e-300))
    rough = ~(np.sqrt(np.maximum(lam[2], 0.0)) <= max_rms)
    bad = ~ok | collinear | rough
    for j in range(3):
        bad |= ~np.isfinite(normal[:, j])
    normal[bad] = np.nan
    return normal, normal[:, 0] * mx + normal[:, 1] * my + normal[:, 2] * mz
