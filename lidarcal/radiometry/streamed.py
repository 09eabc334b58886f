"""``lidarcal intensity`` streamed: the file :func:`correct_by_source` + :func:`write_corrected_strip`
write, chunk by chunk in one pass (Habib Eq. 35-36, docs/conventions.md Section 5; docs/scale.md).

The correction is point-wise except for two whole-cloud quantities, per flight line (point
source id, as :func:`lidarcal.radiometry.strips.correct_by_source` does):

- the normal grid (:func:`lidarcal.radiometry.normals.normal_frame`): cell size, origin and
  moment centre from the line's first :data:`~lidarcal.radiometry.normals.FRAME_POINTS` points
  in file order. The chunks are held until each of their lines has that many points (or the
  file ends), then corrected; at most about that many points are held besides the halo;
- the Intensity rescaling ``u16_scale`` (99.99th percentile of the corrected values): the
  top 0.01 % of the values are kept while streaming and the percentile interpolated as
  ``np.quantile`` does; when it exceeds 65535 (the scale is not 1) the pass runs again with
  the scale known.

Normals with a halo (:func:`lidarcal.radiometry.normals.grid_normals`: the plane of each
cell's 3 x 3 block): the normals of chunk k are fitted on chunks k-1, k, k+1 of the same
flight line, which holds every point of a block when the points are in time order (a cell
is swept within a few scan lines). That is verified, not assumed: every chunk's cells are
marked on a coarse bitmap over the header's bounds and a chunk whose cells come within one
super-cell of a chunk two or more chunks away (a flight line crossing itself, points sorted
spatially, chunks shorter than the sweep of a cell) makes the run fall back to the whole-file
path, with a warning (:mod:`lidarcal.radiometry.locality`). Each cell's moments are then summed
over the same points in the same order as the whole-file ``np.bincount``
(:mod:`lidarcal.radiometry.halo`), so the normals, and the file, are identical byte for byte
(``tests/test_scale.py``).
"""
from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np

from ..arrays import take_rows
from ..errors import InputError
from ..io.chunked import DEFAULT_CHUNK, ChunkWriter, OffsetOverflow, open_chunks
from ..progress import check, tick
from . import normals as _normals
from .halo import chunk_halo, window_normals
from .locality import NO_CELLS, check_locality, chunk_cells
from .locality import NotLocal as _NotLocal
from .normals import normal_frame
from .strips import EXTRA_DIMS, output_dims

log = logging.getLogger(__name__)

_EXTRA_DTYPES = {"intensity_corrected": "f4", "intensity_original": "u2", "incidence_angle": "f4",
                 "range_m": "f4", "radiometric_flags": "u1"}
_BITMAP_CELLS = 16_000_000  # at most this many super-cells in a locality bitmap (16 MB)
_Q = 0.9999                # the percentile of correct_intensity's u16 scale
_HELD = 3                  # more than this many heads of points held waiting for frames: not local


@dataclass
class _Line:
    """One flight line (point source id): its head until the frame is known, then the frame."""

    n: int = 0
    head: list = field(default_factory=list)     # the first normals.FRAME_POINTS points (views)
    held: int = 0
    cell: float = float("nan")
    lo: Optional[np.ndarray] = None              # grid origin (x, y)
    c0: Optional[np.ndarray] = None              # moment centre
    ready: bool = False
    # streaming state
    top: Optional[np.ndarray] = None       # the largest corrected values (float32)
    g: int = 1                             # super-cell of the locality bitmap, in cells
    b0: Optional[np.ndarray] = None        # the cell of the bitmap's corner
    seen: Optional[np.ndarray] = None      # dilated super-cells of chunks <= k - 2
    marks: list = field(default_factory=list)

    def feed(self, xyz):
        self.n += xyz.shape[0]
        head = _normals.FRAME_POINTS
        if not self.ready and self.held < head and xyz.shape[0]:
            part = xyz[:head - self.held]
            self.head.append(part)        # a view: the chunk is held (not changed) until the frame is known
            self.held += part.shape[0]

    def settle(self, normal_cell, bounds):
        """The frame from the head (as :func:`normal_frame` on the whole line) and the bitmap."""
        self.cell, self.lo, self.c0 = normal_frame(np.concatenate(self.head), normal_cell)
        self.head, self.ready = [], True
        lo, hi = bounds
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
            lo = hi = self.lo          # a broken header: a one-cell bitmap (every chunk falls back)
        self.b0 = np.floor((lo - self.lo) / self.cell).astype(np.int64) + 1
        span = np.floor((hi - lo) / self.cell).astype(np.int64) + 3
        w, h = int(span[0]), int(span[1])
        self.g = max(1, int(math.ceil(math.sqrt(w * h / _BITMAP_CELLS))))
        self.seen = np.zeros((h // self.g + 3, w // self.g + 3), bool)


def _source_ids(c):
    psid = c.dims.get("point_source_id") if "point_source_id" in c.dims else None
    return None if psid is None else np.asarray(psid)


def _parts(c):
    """``{line key: (selection, xyz)}`` of a chunk: the point source ids (-1 when there are none);
    one line is the whole chunk (no copy)."""
    ids = _source_ids(c)
    if ids is None:
        return {-1: (slice(None), c.xyz)}
    lo, hi = int(ids.min()), int(ids.max())
    if lo == hi:
        return {lo: (slice(None), c.xyz)}
    out = {}
    for sid in np.unique(ids):
        sel = np.flatnonzero(ids == sid)
        out[int(sid)] = (sel, take_rows(c.xyz, sel))
    return out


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
    """Keep the ``k`` largest values seen on the line (a multiset: a value equal to the smallest
    kept one changes no order statistic of them, so only larger ones are added)."""
    k = int(math.ceil((1.0 - _Q) * n_total)) + 2
    if line.top is not None and line.top.size >= k:
        values = values[values > line.top.min()]
    v = values if line.top is None else np.concatenate([line.top, values])
    if v.size > k:
        v = np.partition(v, v.size - k)[v.size - k:]
    line.top = v


def correct_intensity_file(in_path, out_path, trajectory, chunk_size: int = DEFAULT_CHUNK, progress=None,
                           cancel=None, diagnostics: bool = False, **options) -> dict:
    """Stream ``in_path`` through the intensity correction into ``out_path`` (atomic).

    ``options`` are those of :func:`lidarcal.radiometry.correction.correct_intensity`
    (``prf`` a scalar); ``diagnostics`` as :func:`lidarcal.radiometry.strips.write_corrected_strip`.
    Returns ``{"points", "reference_range", "extinction", "n_clipped", "n_no_normal",
    "u16_scale", "normal_cell", "streamed", "dims"}``; ``streamed`` is False when the points
    were not local enough for the halo and the whole-file path ran instead.
    """
    if options.get("normals") is not None or np.ndim(options.get("prf")) > 0:
        raise InputError("the streamed intensity correction takes a scalar --prf and fitted normals")
    options = dict(options)
    normal_cell = options.pop("normal_cell", None)      # checked by normals.normal_frame
    try:
        s, lines = _main_pass(in_path, out_path, trajectory, chunk_size, normal_cell, None, diagnostics,
                              progress, cancel, options)
        scale = min(_scale(v) for v in lines.values())
        if scale != 1.0:
            s, lines = _main_pass(in_path, out_path, trajectory, chunk_size, normal_cell, scale, diagnostics,
                                  progress, cancel, options)
        s["u16_scale"] = scale
        s["streamed"] = True
        return s
    except _NotLocal:
        log.warning("intensity: %s is not in time order (a chunk meets a chunk two chunks away); the "
                    "normals are fitted on the whole file instead (memory grows with the file)", in_path)
        return _whole_file(in_path, out_path, trajectory, diagnostics, dict(options, normal_cell=normal_cell))


def _scale(line):
    top = _quantile_from_top(line.top, line.n)
    return 1.0 if top <= 65535 else 65535.0 / top


def _whole_file(in_path, out_path, trajectory, diagnostics, options):
    from ..io.las import read_las
    from .strips import correct_by_source, write_corrected_strip

    strip = read_las(in_path)
    res = correct_by_source(strip, trajectory, **options)
    write_corrected_strip(out_path, strip, res, diagnostics=diagnostics)
    return {"points": strip.n, "reference_range": res.reference_range, "extinction": res.extinction,
            "n_clipped": res.n_clipped, "n_no_normal": res.n_no_normal, "u16_scale": res.u16_scale,
            "normal_cell": res.normal_cell, "streamed": False,
            "dims": list(output_dims(diagnostics, res.u16_scale))}


class _Pipeline:
    """Read the next chunks and compress the previous one on threads while the current one is
    computed, as :func:`lidarcal.streaming.map_file` does (lazrs holds the interpreter lock while
    it codes: docs/scale.md, section 1); the records are written in file order, one at a time.
    ``enabled=False``: in line."""

    def __init__(self, writer, enabled: bool = True):
        self.writer, self.enabled, self.n = writer, enabled, 0
        self._ex = self._pending = None

    def __enter__(self):
        if self.enabled:
            import concurrent.futures as cf

            self._ex = cf.ThreadPoolExecutor(max_workers=1)      # the writes (the reads: read_ahead)
        return self

    def read_ahead(self, it, depth: int = 2):
        """The chunks of ``it``, read up to ``depth`` ahead on a thread of their own (the frame,
        the cells and the first corrections then run while the next chunks decompress)."""
        if not self.enabled:
            yield from it
            return
        import queue
        import threading

        q = queue.Queue(maxsize=depth)
        stop = threading.Event()

        def put(item):
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.05)
                    return True
                except queue.Full:
                    continue
            return False

        def reader():
            try:
                for c in it:
                    if not put((c, None)):
                        return
                put((None, None))
            except BaseException as exc:       # re-raised by the consumer
                put((None, exc))

        th = threading.Thread(target=reader, name="lidarcal-read-ahead", daemon=True)
        th.start()
        try:
            while True:
                c, exc = q.get()
                if exc is not None:
                    raise exc
                if c is None:
                    return
                yield c
        finally:
            stop.set()
            th.join()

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


def _main_pass(in_path, out_path, trajectory, chunk_size, normal_cell, scale, diagnostics, progress, cancel,
               options, pipeline=True, workers: int = 2):
    """One pass over the file (module docstring); returns ``(summary, lines)``.

    With ``pipeline``, ``workers`` chunks are corrected at the same time on threads (numpy
    releases the interpreter lock in its loops; each chunk's correction depends only on its
    window), and their records written in file order."""
    import concurrent.futures as cf

    with open_chunks(in_path, order="F") as src:         # coordinates by column (the halo's arithmetic)
        hdr = src.header
        run = _Pass(trajectory, normal_cell, scale, diagnostics, cancel, options, src.n,
                    (np.array(hdr.mins[:2], float), np.array(hdr.maxs[:2], float)))
        dims = run.dims
        try:
            with ChunkWriter(out_path, src, {k: _EXTRA_DTYPES[k] for k in dims}) as w, \
                    _Pipeline(w, pipeline) as pipe, \
                    (cf.ThreadPoolExecutor(max_workers=workers) if pipeline and workers > 1 else _Inline()) as pool:
                pending = deque()        # (sequence number, future) of the chunks being corrected
                seq = [0]

                def finish():
                    done_seq, fut = pending.popleft()
                    pipe.write(run.take(fut.result()))
                    run.release(done_seq)
                    tick(progress, pipe.n / run.n_file, "intensity")

                in_flight = workers if pipeline and workers > 1 else 1

                def submit(c, window):
                    seq[0] += 1
                    pending.append((seq[0], pool.submit(run.emit, w, c, window)))
                    while len(pending) > in_flight:
                        finish()

                run.submit, run.seq = submit, seq
                for c in pipe.read_ahead(src.chunks(chunk_size)):
                    run.read(c)
                run.end()
                while pending:
                    finish()
        except OffsetOverflow:     # coordinates are not changed here
            raise InputError(f"{in_path}: coordinates outside the header's range") from None
    return ({"points": run.n_file, **run.info, **run.totals, "dims": list(dims),
             "normal_cell": float(np.mean([v.cell for v in run.lines.values()]))}, run.lines)


class _Inline:
    """``concurrent.futures``' executor interface, run in the caller (no pipeline)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    @staticmethod
    def submit(fn, *args):
        import concurrent.futures as cf

        f = cf.Future()
        try:
            f.set_result(fn(*args))
        except BaseException as exc:      # re-raised by result(), in order
            f.set_exception(exc)
        return f


class _Pass:
    """The state of one pass: the flight lines, the chunks held and admitted, their cells."""

    def __init__(self, trajectory, normal_cell, scale, diagnostics, cancel, options, n_file, bounds):
        self.trajectory, self.normal_cell, self.scale, self.cancel = trajectory, normal_cell, scale, cancel
        self.options, self.n_file, self.bounds = options, n_file, bounds
        self.dims = output_dims(diagnostics, 1.0 if scale is None else scale)
        self.totals = {"n_clipped": 0, "n_no_normal": 0}
        self.info = {}
        self.lines: Dict[int, _Line] = {}
        # keyed by id(chunk): safe because a chunk is referenced (held, in the window, or in a
        # pending correction's window) until release() removes its entries
        self.cells = {}      # (id(chunk), line key) -> the cells of the chunk's points of that line
        self.parts = {}      # id(chunk) -> {line key: (selection, xyz)}
        self.held = deque()  # chunks read whose lines' frames are not all known yet
        self.win = []        # the admitted chunks k-1, k, k+1: chunk k is corrected
        self.retired = []    # (sequence number of the last correction that reads it, chunk)
        self.submit = self.seq = None

    # -- reading and admitting, in file order (the caller's thread)
    def read(self, c):
        self.parts[id(c)] = _parts(c)
        for k, (_, xyz) in self.parts[id(c)].items():
            line = self.lines.setdefault(k, _Line())
            line.feed(xyz)
            if not line.ready and line.held >= _normals.FRAME_POINTS:
                line.settle(self.normal_cell, self.bounds)
        self.held.append(c)
        while self.held and all(self.lines[k].ready for k in self.parts[id(self.held[0])]):
            self.admit(self.held.popleft())
        if sum(x.n for x in self.held) > _HELD * _normals.FRAME_POINTS:
            raise _NotLocal()

    def end(self):
        for line in self.lines.values():      # the file ended: every line's head is complete
            if not line.ready:
                line.settle(self.normal_cell, self.bounds)
        while self.held:
            self.admit(self.held.popleft())
        if self.win:
            self.submit(self.win[-1], self.win[-2:])

    def admit(self, c):
        """Cells and locality of the next chunk, then the chunk before it is corrected."""
        for k, line in self.lines.items():
            if line.ready:     # a line not ready has no points in c (c would be held)
                cc = chunk_cells(self.parts[id(c)][k][1][:, :2], line) if k in self.parts[id(c)] else NO_CELLS
                self.cells[(id(c), k)] = cc
                check_locality(line, cc)
        self.win.append(c)
        if len(self.win) == 4:
            self.retired.append((self.seq[0], self.win.pop(0)))
        if len(self.win) >= 2:
            self.submit(self.win[-2], list(self.win))

    def release(self, done_seq):
        """Forget the chunks no correction still to finish reads."""
        while self.retired and self.retired[0][0] <= done_seq:
            _, gone = self.retired.pop(0)
            for k in self.lines:
                self.cells.pop((id(gone), k), None)
            self.parts.pop(id(gone), None)

    # -- correcting (any thread; reads only the state of its window)
    def correct(self, c, k, window):
        """The correction of chunk ``c``'s points of line ``k``, its neighbours in ``window``."""
        from .correction import correct_intensity

        sel, xyz = self.parts[id(c)][k]
        normals = window_normals(chunk_halo(window, c, k, self.cells, self.parts), self.lines[k])
        part = c if isinstance(sel, slice) else c.subset(sel)
        inten = part.dims.get("intensity_original", part.dims.get("intensity"))
        if inten is None:
            raise InputError(f"{part.name or 'the point cloud'} has no Intensity dimension to correct")
        r = correct_intensity(xyz, part.require_time(), inten, self.trajectory, check_time=False, normals=normals,
                              u16_scale=1.0 if self.scale is None else self.scale, **self.options)
        return sel, r

    def emit(self, w, c, window):
        """Correct chunk ``c`` given the neighbouring chunks in ``window``: its output record and
        what :meth:`take` adds up in file order."""
        check(self.cancel)
        t = c.require_time()
        if hasattr(self.trajectory, "check_covers"):
            self.trajectory.check_covers(t, f"points of {c.name or 'the strip'}", time_system=c.time_system)
        m = c.n
        out = {"intensity_corrected": np.empty(m, np.float32), "intensity": np.empty(m, np.uint16),
               "range_m": np.empty(m, np.float32), "incidence_angle": np.empty(m, np.float32),
               "radiometric_flags": np.empty(m, np.uint8)}
        results = []
        for k in self.parts[id(c)]:
            sel, r = self.correct(c, k, window)
            out["intensity"][sel] = r.intensity_u16
            out["radiometric_flags"][sel] = r.flags
            if "intensity_corrected" in self.dims:
                out["intensity_corrected"][sel] = r.corrected
            if "range_m" in self.dims:
                out["range_m"][sel] = r.range
            if "incidence_angle" in self.dims:
                out["incidence_angle"][sel] = np.degrees(r.incidence)
            results.append((k, r.corrected, r.n_clipped, r.n_no_normal, r.reference_range, r.extinction))
        orig = c.dims.get("intensity_original", c.dims.get("intensity"))
        out["intensity_original"] = np.asarray(orig).astype(np.uint16, copy=False)
        rec = w.record(c, dims={"intensity": out["intensity"]}, extra={k: out[k] for k in self.dims})
        return rec, results

    def take(self, done):
        """The sums of one corrected chunk, in file order; its record."""
        rec, results = done
        for k, corrected, n_clipped, n_no_normal, reference_range, extinction in results:
            self.totals["n_clipped"] += n_clipped
            self.totals["n_no_normal"] += n_no_normal
            self.info.update(reference_range=reference_range, extinction=extinction)
            if self.scale is None:
                _keep_top(self.lines[k], corrected, self.n_file)
        return rec



__all__ = ["correct_intensity_file", "EXTRA_DIMS"]
