"""``lidarcal intensity`` streamed: the file :func:`correct_by_source` + :func:`write_corrected_strip`
write, chunk by chunk (Habib Eq. 35-36, docs/conventions.md Section 5; docs/scale.md).

The correction is point-wise except for three whole-cloud quantities, found by a first pass
that reads only X, Y, Z and the point source id (LAZ layers skipped), per flight line
(point source id, as :func:`lidarcal.radiometry.strips.correct_by_source` does):

- the normal grid: minimum x, y, the cell of :func:`lidarcal.radiometry.normals.default_cell`
  (from the same regular subsample) and the centre ``c0`` (the mean, summed in the order
  numpy sums it, so every moment is the same number);
- the Intensity rescaling ``u16_scale`` (99.99th percentile of the corrected values): the
  top 0.01 % of the values are kept while streaming and the percentile interpolated as
  ``np.quantile`` does; when it exceeds 65535 (the scale is not 1) the main pass runs again
  with the scale known.

Normals with a halo (:func:`lidarcal.radiometry.normals.grid_normals`: the plane of each
cell's 3 x 3 block): the normals of chunk k are fitted on chunks k-1, k, k+1 of the same
flight line, which holds every point of a block when the points are in time order (a cell
is swept within a few scan lines). That is verified, not assumed: every chunk's cells are
marked on a coarse bitmap and a chunk whose cells come within one super-cell of a chunk two
or more chunks away (a flight line crossing itself, points sorted spatially, chunks shorter
than the sweep of a cell) makes the run fall back to the whole-file path, with a warning.
Each cell's moments are then summed over the same points in the same order as the
whole-file ``np.bincount`` (on a dense local grid of the chunk's bounding box, or on its
sorted cells when the chunk is spread over a large area), so the normals, and the file, are
identical byte for byte (``tests/test_scale.py``).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np

from ..arrays import col_max, col_min
from ..errors import InputError
from ..io.chunked import DEFAULT_CHUNK, ChunkWriter, OffsetOverflow, open_chunks
from ..progress import check, tick
from .normals import default_cell_from_sample, normals_from_moments
from .strips import EXTRA_DIMS

log = logging.getLogger(__name__)

_EXTRA_DTYPES = {"intensity_corrected": "f4", "intensity_original": "u2", "incidence_angle": "f4",
                 "range_m": "f4", "radiometric_flags": "u1"}
_SAMPLE = 300_000          # default_cell's subsample (lidarcal.radiometry.normals.default_cell)
_BITMAP_CELLS = 16_000_000  # at most this many super-cells in a locality bitmap (16 MB)
_Q = 0.9999                # the percentile of correct_intensity's u16 scale


class _NotLocal(Exception):
    """The points are not local enough in file order for the chunk halo (module docstring)."""


@dataclass
class _Line:
    """What the first pass finds of one flight line (point source id)."""

    n: int = 0
    lo: np.ndarray = field(default_factory=lambda: np.full(2, np.inf))
    hi: np.ndarray = field(default_factory=lambda: np.full(2, -np.inf))
    total: Optional[np.ndarray] = None     # sequential sum of x, y, z (numpy's order)
    sample: list = field(default_factory=list)
    cell: float = float("nan")
    c0: Optional[np.ndarray] = None
    width: int = 0
    height: int = 0
    # streaming state
    top: Optional[np.ndarray] = None       # the largest corrected values (float32)
    g: int = 1                             # super-cell of the locality bitmap, in cells
    seen: Optional[np.ndarray] = None      # dilated super-cells of chunks <= k - 2
    marks: list = field(default_factory=list)

    def add(self, xyz):
        if xyz.shape[0] == 0:
            return
        self.n += xyz.shape[0]
        cols = [xyz[:, j] for j in range(3)]     # column by column: the same numbers, faster
        self.lo = np.minimum(self.lo, [cols[0].min(), cols[1].min()])
        self.hi = np.maximum(self.hi, [cols[0].max(), cols[1].max()])
        # np.add.reduce(rows, axis=0) adds the rows one after the other (numpy's order, that of
        # xyz.mean(axis=0)); np.add.accumulate of each column is that same sequential sum
        start = [] if self.total is None else self.total
        self.total = np.array([np.add.accumulate(np.concatenate((start[j:j + 1], c)))[-1]
                               for j, c in enumerate(cols)])


def _source_ids(c):
    psid = c.dims.get("point_source_id") if "point_source_id" in c.dims else None
    return None if psid is None else np.asarray(psid)


def _first_pass(path, chunk_size, normal_cell, points_per_cell=4.0):
    """Per flight line: count, bounds, centre, cell (module docstring)."""
    import laspy

    sel = laspy.DecompressionSelection.XY_RETURNS_CHANNEL | laspy.DecompressionSelection.Z | \
        laspy.DecompressionSelection.POINT_SOURCE_ID
    lines: Dict[int, _Line] = {}
    whole = _Line()          # the file as one flight line (the usual case), sampled on the way
    with open_chunks(path, decompression_selection=sel) as src, _Pipeline(None) as pipe:
        n_file = src.n
        step = max(1, n_file // _SAMPLE)
        for c in pipe.read_ahead(src.chunks(chunk_size)):     # the next chunk decompressed meanwhile
            ids = _source_ids(c)
            if normal_cell is None:
                whole.sample.append(c.xyz[(-c.first) % step::step, :2])
            if ids is None or ids.min() == ids.max():
                key = -1 if ids is None else int(ids[0])
                lines.setdefault(key, _Line()).add(c.xyz)
            else:
                for sid in np.unique(ids):
                    lines.setdefault(int(sid), _Line()).add(c.xyz[ids == sid])
    one = len(lines) == 1
    if one:      # correct_by_source: a single flight line is corrected as one strip
        (line,) = lines.values()
        line.sample = whole.sample
        lines = {-1: line}
    elif normal_cell is None:
        whole.sample = []
    if normal_cell is None and not one:
        # the subsample of default_cell: every step-th point of each flight line
        steps = {k: max(1, v.n // _SAMPLE) for k, v in lines.items()}
        counts = {k: 0 for k in lines}
        with open_chunks(path, decompression_selection=sel) as src:
            for c in src.chunks(chunk_size):
                ids = _source_ids(c)
                for k, v in lines.items():
                    xy = c.xyz[:, :2] if k == -1 else c.xyz[ids == k, :2]
                    first = (-counts[k]) % steps[k]
                    v.sample.append(xy[first::steps[k]])
                    counts[k] += xy.shape[0]
    if normal_cell is None:
        for k, v in lines.items():
            v.cell = default_cell_from_sample(np.vstack(v.sample), max(1, v.n // _SAMPLE), points_per_cell)
            v.sample = []
    for v in lines.values():
        if normal_cell is not None:
            v.cell = float(normal_cell)
        if not v.cell > 0:
            raise InputError(f"normal cell size must be positive, got {v.cell}")
        v.c0 = v.total / v.n
        ij_hi = np.floor((v.hi - v.lo) / v.cell).astype(np.int64) + 1
        v.width, v.height = int(ij_hi[0]) + 2, int(ij_hi[1]) + 2
        v.g = max(1, int(math.ceil(math.sqrt(v.width * v.height / _BITMAP_CELLS))))
        v.seen = np.zeros((v.height // v.g + 3, v.width // v.g + 3), bool)
    return lines, n_file


def _cells(xy, line):
    ij = np.floor((xy - line.lo) / line.cell).astype(np.int64) + 1
    return ij


def _window_normals(xyz, line, first, count, min_points=5, max_rms=0.15, max_offset=0.25, ij=None):
    """Normals of ``xyz[first:first+count]`` from the cell moments of all of ``xyz`` (the
    halo), as :func:`lidarcal.radiometry.normals.grid_normals` computes them (same sums,
    same order)."""
    if ij is None:
        ij = _cells(xyz[:, :2], line)
    own = ij[first:first + count]
    lo = col_min(own) - 1
    hi = col_max(own) + 1
    wl, hl = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
    if _DENSE_CELLS > 0 and wl * hl <= max(_DENSE_CELLS, count):
        S, inverse, p, first = _dense_block_sums(xyz, ij, first, count, line, lo, hi, wl, hl)
    else:
        S, inverse, p, first = _sparse_block_sums(xyz, ij, first, count, line)
    return normals_from_moments(S, p[first:first + count], inverse[first:first + count], min_points, max_rms,
                                max_offset)


# a dense local grid over the chunk's bounding box up to this many cells (or one a point;
# 160 bytes a cell), else the sorted sparse cells
_DENSE_CELLS = 250_000


def _moment_weights(p):
    px, py, pz = p[:, 0], p[:, 1], p[:, 2]
    return (px, py, pz, px * px, px * py, px * pz, py * py, py * pz, pz * pz)


def _dense_block_sums(xyz, ij, first, count, line, lo, hi, wl, hl):
    """Block sums (10, K) of the K occupied cells of the chunk's bounding box (plus one cell),
    on a dense local grid: the moments per cell by ``np.bincount`` over the window's points
    in the box (file order), the 3 x 3 block by shifted slices as ``grid_normals`` adds them."""
    inside = _in_box(ij, lo, hi, first, count)
    first = int(np.count_nonzero(inside[:first]))
    keep = np.flatnonzero(inside)
    xyz = np.take(xyz, keep, axis=0)
    col = np.take(ij[:, 1], keep)
    col -= lo[1]
    col *= wl
    local = np.take(ij[:, 0], keep)
    local -= lo[0]
    local += col
    size = wl * hl
    p = xyz - line.c0
    M = np.empty((10, size))
    M[0] = np.bincount(local, minlength=size)
    for j, v in enumerate(_moment_weights(p), start=1):
        M[j] = np.bincount(local, v, minlength=size)
    M = M.reshape(10, hl, wl)
    B = np.zeros_like(M)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            B[:, 1:-1, 1:-1] += M[:, 1 + di:hl - 1 + di, 1 + dj:wl - 1 + dj]
    B = B.reshape(10, size)
    cells = np.flatnonzero(M[0].reshape(size) > 0)
    lut = np.full(size, -1, dtype=np.int64)
    lut[cells] = np.arange(cells.size)
    return B[:, cells], lut[local], p, first


def _in_box(ij, lo, hi, first, count):
    """``np.all((ij >= lo) & (ij <= hi), axis=1)`` column by column; the chunk's own points
    ``first:first + count`` are inside by construction (the box is their cells plus one)."""
    inside = np.empty(ij.shape[0], bool)
    inside[first:first + count] = True
    for a, b in ((0, first), (first + count, ij.shape[0])):
        if b > a:
            part = ij[a:b]
            m = inside[a:b]
            np.greater_equal(part[:, 0], lo[0], out=m)
            m &= part[:, 0] <= hi[0]
            m &= part[:, 1] >= lo[1]
            m &= part[:, 1] <= hi[1]
    return inside


def _halo(window, c, k, cells):
    """The points of flight line ``k`` of the chunks ``window`` (in file order) that can enter
    the normals of chunk ``c``: all of ``c`` and those of its neighbours within the bounding box
    of its cells plus one cell (both block-sum paths use no others), with their cells. Returns
    ``(xyz, index of c's first point, cells)``; the neighbours are cut to the box before they
    are stacked (a stack of three whole chunks cost more than the sums)."""
    own = cells[(id(c), k)]
    lo = np.array([own[:, 0].min(), own[:, 1].min()]) - 1
    hi = np.array([own[:, 0].max(), own[:, 1].max()]) + 1
    xyzs, ijs = [], []
    for x in window:
        xyz = x.xyz if k == -1 else x.xyz[_source_ids(x) == k]
        ij = cells[(id(x), k)]
        if x is not c:
            keep = np.flatnonzero(_in_box(ij, lo, hi, 0, 0))
            xyz, ij = np.take(xyz, keep, axis=0), np.take(ij, keep, axis=0)
        xyzs.append(xyz)
        ijs.append(ij)
    at = next(i for i, x in enumerate(window) if x is c)
    before = sum(a.shape[0] for a in xyzs[:at])
    return np.concatenate(xyzs), before, np.concatenate(ijs)


def _sparse_block_sums(xyz, ij, first, count, line):
    """:func:`_dense_block_sums` for a chunk spread over a large area: the cells within one
    cell of the chunk's cells, found by sorting."""
    w = line.width
    flat = ij[:, 1] * w + ij[:, 0]
    own = np.unique(flat[first:first + count])
    near = np.unique((own[:, None] + (np.array([-w, 0, w])[:, None] + np.array([-1, 0, 1])).ravel()).ravel())
    pos = np.minimum(np.searchsorted(near, flat), near.size - 1)
    keep = near[pos] == flat
    first = int(np.count_nonzero(keep[:first]))
    xyz, flat = xyz[keep], flat[keep]
    uniq, inverse = np.unique(flat, return_inverse=True)
    size = uniq.size
    p = xyz - line.c0
    # moments as rows (cell, 10) plus a zero row for absent neighbours (adding 0.0 is exact)
    M = np.zeros((size + 1, 10))
    M[:size, 0] = np.bincount(inverse, minlength=size)
    for j, v in enumerate(_moment_weights(p), start=1):
        M[:size, j] = np.bincount(inverse, v, minlength=size)
    S = np.zeros((size, 10))
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            target = uniq + di * w + dj
            idx = np.minimum(np.searchsorted(uniq, target), size - 1)
            S += M[np.where(uniq[idx] == target, idx, size)]
    return S.T, inverse, p, first


def _mark(line, ij):
    """The super-cells of a chunk (its cells ``ij``), dilated by one (locality bitmap)."""
    ij = ij // line.g + 1
    m = np.zeros_like(line.seen)
    m[ij[:, 1], ij[:, 0]] = True
    d = m.copy()
    d[1:, :] |= m[:-1, :]
    d[:-1, :] |= m[1:, :]
    e = d.copy()
    e[:, 1:] |= d[:, :-1]
    e[:, :-1] |= d[:, 1:]
    return m, e


def _check_locality(line, ij):
    """Mark the next chunk of the file (``ij``: the cells of its points of this line, maybe none);
    :class:`_NotLocal` when they come near a chunk two or more chunks before."""
    if len(line.marks) == 2:
        old = line.marks.pop(0)
        if old is not None:
            line.seen |= old
    if ij.shape[0] == 0:
        line.marks.append(None)
        return
    m, dilated = _mark(line, ij)
    if np.any(m & line.seen):
        raise _NotLocal()
    line.marks.append(dilated)


def _quantile_from_top(top, n, q=_Q):
    """``np.quantile(values, q)`` (linear) from the ``top`` largest of ``n`` values (sorted here)."""
    top = np.sort(top)
    k = top.size
    virtual = (n - 1) * np.asarray(q, float)
    prev = int(np.floor(virtual))
    nxt = min(prev + 1, n - 1)
    a, b = top[prev - (n - k)], top[nxt - (n - k)]
    gamma = np.asarray(virtual - np.floor(virtual))
    from numpy.lib.function_base import _lerp

    return float(_lerp(np.asarray(a), np.asarray(b), gamma))


def _keep_top(line, values, n_total):
    k = int(math.ceil((1.0 - _Q) * n_total)) + 2
    v = values if line.top is None else np.concatenate([line.top, values])
    if v.size > k:
        v = np.partition(v, v.size - k)[v.size - k:]
    line.top = v


def correct_intensity_file(in_path, out_path, trajectory, chunk_size: int = DEFAULT_CHUNK, progress=None,
                           cancel=None, **options) -> dict:
    """Stream ``in_path`` through the intensity correction into ``out_path`` (atomic).

    ``options`` are those of :func:`lidarcal.radiometry.correction.correct_intensity`
    (``prf`` a scalar). Returns ``{"points", "reference_range", "extinction", "n_clipped",
    "n_no_normal", "u16_scale", "normal_cell", "streamed"}``; ``streamed`` is False when the
    points were not local enough for the halo and the whole-file path ran instead.
    """
    if options.get("normals") is not None or np.ndim(options.get("prf")) > 0:
        raise InputError("the streamed intensity correction takes a scalar --prf and fitted normals")
    options = dict(options)
    normal_cell = options.pop("normal_cell", None)
    lines, n = _first_pass(in_path, chunk_size, normal_cell)
    tick(progress, 0.1, "intensity: first pass")
    try:
        s = _main_pass(in_path, out_path, trajectory, chunk_size, lines, n, None, progress, cancel, options)
        scale = min(_scale(v) for v in lines.values())
        if scale != 1.0:
            for v in lines.values():
                v.top, v.marks = None, []
                v.seen[:] = False
            s = _main_pass(in_path, out_path, trajectory, chunk_size, lines, n, scale, progress, cancel, options)
        s["u16_scale"] = scale
        s["streamed"] = True
        return s
    except _NotLocal:
        log.warning("intensity: %s is not in time order (a chunk meets a chunk two chunks away); the "
                    "normals are fitted on the whole file instead (memory grows with the file)", in_path)
        return _whole_file(in_path, out_path, trajectory, dict(options, normal_cell=normal_cell))


def _scale(line):
    top = _quantile_from_top(line.top, line.n)
    return 1.0 if top <= 65535 else 65535.0 / top


def _whole_file(in_path, out_path, trajectory, options):
    from ..io.las import read_las
    from .strips import correct_by_source, write_corrected_strip

    strip = read_las(in_path)
    res = correct_by_source(strip, trajectory, **options)
    write_corrected_strip(out_path, strip, res)
    return {"points": strip.n, "reference_range": res.reference_range, "extinction": res.extinction,
            "n_clipped": res.n_clipped, "n_no_normal": res.n_no_normal, "u16_scale": res.u16_scale,
            "normal_cell": res.normal_cell, "streamed": False}


class _Pipeline:
    """Read the next chunk and compress the previous one on two threads while the current one
    is computed (laspy/lazrs and numpy release the GIL), as :func:`lidarcal.streaming.map_file`
    does; the records are written in file order, one at a time. ``enabled=False``: in line."""

    def __init__(self, writer, enabled: bool = True):
        self.writer, self.enabled, self.n = writer, enabled, 0
        self._ex = self._pending = None

    def __enter__(self):
        if self.enabled:
            import concurrent.futures as cf

            self._ex = cf.ThreadPoolExecutor(max_workers=2)
        return self

    def read_ahead(self, it):
        if not self.enabled:
            yield from it
            return
        nxt = self._ex.submit(next, it, None)
        while True:
            c = nxt.result()
            if c is None:
                return
            nxt = self._ex.submit(next, it, None)
            yield c

    def write(self, rec):
        self.n += len(rec)
        if not self.enabled:
            self.writer.write_record(rec)
            return
        if self._pending is not None:
            self._pending.result()
        self._pending = self._ex.submit(self.writer.write_record, rec)

    def __exit__(self, etype, exc, tb):
        try:
            if self._pending is not None and etype is None:
                self._pending.result()
        finally:
            if self._ex is not None:
                self._ex.shutdown(wait=True, cancel_futures=True)
        return False


def _main_pass(in_path, out_path, trajectory, chunk_size, lines, n, scale, progress, cancel, options,
               pipeline=True):
    from .correction import correct_intensity

    totals = {"n_clipped": 0, "n_no_normal": 0}
    info = {}

    cells = {}     # (id(chunk), line key) -> the cells of the chunk's points of that line

    def correct(part, line, xyz_win, first, ij_win):
        """The correction of the points ``part`` (a Strip) whose coordinates are
        ``xyz_win[first:first + part.n]``."""
        normals = _window_normals(xyz_win, line, first, part.n, ij=ij_win)
        t = part.require_time()
        inten = part.dims.get("intensity_original", part.dims.get("intensity"))
        if inten is None:
            raise InputError(f"{part.name or 'the point cloud'} has no Intensity dimension to correct")
        r = correct_intensity(part.xyz, t, inten, trajectory, check_time=False, normals=normals,
                              u16_scale=1.0 if scale is None else scale, **options)
        info.update(reference_range=r.reference_range, extinction=r.extinction)
        return r

    def emit(w, c, window):
        """Correct chunk ``c`` given the neighbouring chunks in ``window``; its output record."""
        check(cancel)
        t = c.require_time()
        if hasattr(trajectory, "check_covers"):
            trajectory.check_covers(t, f"points of {c.name or 'the strip'}", time_system=c.time_system)
        ids = _source_ids(c)
        keys = [-1] if -1 in lines else [int(k) for k in np.unique(ids)]
        m = c.n
        corrected = np.empty(m, np.float32)
        u16 = np.empty(m, np.uint16)
        rng = np.empty(m)
        inc = np.empty(m)
        flags = np.empty(m, np.uint8)
        for k in keys:
            line = lines[k]
            sel = slice(None) if k == -1 else np.flatnonzero(ids == k)
            xyz_win, before, ij_win = _halo(window, c, k, cells)
            part = c if k == -1 else c.subset(sel)
            r = correct(part, line, xyz_win, before, ij_win)
            corrected[sel], u16[sel], rng[sel], inc[sel], flags[sel] = (r.corrected, r.intensity_u16, r.range,
                                                                         r.incidence, r.flags)
            totals["n_clipped"] += r.n_clipped
            totals["n_no_normal"] += r.n_no_normal
            if scale is None:
                _keep_top(line, r.corrected, line.n)
        orig = c.dims.get("intensity_original", c.dims.get("intensity"))
        extra = {
            "intensity_corrected": corrected,
            "intensity_original": np.asarray(orig).astype(np.uint16),
            "incidence_angle": np.degrees(inc).astype(np.float32),
            "range_m": rng.astype(np.float32),
            "radiometric_flags": flags,
        }
        return w.record(c, dims={"intensity": u16}, extra=extra)

    with open_chunks(in_path) as src:
        try:
            with ChunkWriter(out_path, src, _EXTRA_DTYPES) as w, _Pipeline(w, pipeline) as pipe:
                prev = cur = None
                for c in pipe.read_ahead(src.chunks(chunk_size)):
                    ids = _source_ids(c)
                    for k, line in lines.items():
                        ij = _cells(c.xyz[:, :2] if k == -1 else c.xyz[ids == k, :2], line)
                        cells[(id(c), k)] = ij
                        _check_locality(line, ij)
                    if cur is not None:
                        pipe.write(emit(w, cur, [x for x in (prev, cur, c) if x is not None]))
                        tick(progress, 0.1 + 0.9 * pipe.n / n, "intensity")
                    if prev is not None:
                        for k in lines:
                            cells.pop((id(prev), k), None)
                    prev, cur = cur, c
                if cur is not None:
                    pipe.write(emit(w, cur, [x for x in (prev, cur) if x is not None]))
        except OffsetOverflow:     # coordinates are not changed here
            raise InputError(f"{in_path}: coordinates outside the header's range") from None
    return {"points": n, **info, **totals,
            "normal_cell": float(np.mean([v.cell for v in lines.values()]))}


__all__ = ["correct_intensity_file", "EXTRA_DIMS"]
