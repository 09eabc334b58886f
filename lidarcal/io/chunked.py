"""Chunked LAS/LAZ reading and writing: peak memory set by the chunk size, not the file size.

:func:`open_chunks` reads a file ``chunk_size`` points at a time (laspy's
``laspy.open(path).chunk_iterator(n)``) and yields each chunk as a
:class:`lidarcal.io.las.Strip` (``first``: the index of its first point in the file).
:class:`ChunkWriter` writes a copy of the input chunk by chunk (laspy's ``LasWriter``,
``write_points``) under a temporary name and renames it when complete.

The output is the file :func:`lidarcal.io.las.write_las` writes from the whole strip,
byte for byte: the same header (laspy recomputes the bounds and return counts while it
writes; min and max are exact whatever the chunking), VLRs and EVLRs, the same coordinate
rounding (``round((x - offset) / scale)``), dimension casts and extra-bytes layout (tested in
``tests/test_scale.py``; docs/scale.md).

Decision (offsets): ``write_las`` keeps the template's offset and moves it to
``floor((lo + hi) / 2)`` of the new coordinates only when they would overflow the int32 raw
values. A stream cannot know ``lo, hi`` before it has seen every point, so the writer raises
:class:`OffsetOverflow` at the first chunk that would overflow, and the caller runs a first
pass for the bounds (:func:`stream_bounds`) and writes again with ``offsets=`` set; for
corrections of metres on coordinates the header bounds already hold, this never happens.
"""
from __future__ import annotations

import contextlib
import copy
from pathlib import Path
from typing import Dict, Iterator, Optional

import numpy as np

from ..errors import InputError
from . import header_stats
from .atomic import atomic_path
from .las import LazyDims, Strip, _check_readable, _parse_crs, _raw_scan_angle, _time_system

DEFAULT_CHUNK = 500_000
_LIMIT = 2 ** 31 - 2


def _chunk(chunk_size) -> int:
    try:
        n = int(chunk_size)
    except (TypeError, ValueError):
        n = 0
    if n < 1:
        raise InputError(f"chunk size {chunk_size!r}: give a positive number of points (e.g. 500000)")
    return n


class OffsetOverflow(Exception):
    """A chunk's coordinates do not fit the header offset (see the module docstring)."""


class ChunkSource:
    """An open LAS/LAZ file read in chunks: ``header``, ``n``, ``crs``, ``time_system``.

    ``order``: the memory layout of each chunk's coordinates (N, 3): ``"C"`` (rows, as
    :func:`lidarcal.io.las.read_las` gives them) or ``"F"`` (columns, and the GPS times copied
    out of the records: for a caller that works column by column, such as the streamed
    intensity; the same numbers)."""

    def __init__(self, path, decompression_selection=None, order: str = "C"):
        import laspy

        if order not in ("C", "F"):
            raise ValueError(f"order must be 'C' or 'F', got {order!r}")
        self.order = order
        self.path = Path(path)
        _check_readable(self.path)
        kw = {} if decompression_selection is None else {"decompression_selection": decompression_selection}
        try:
            self._reader = laspy.open(str(self.path), **kw)
        except Exception as exc:
            raise InputError(f"{self.path} is not a readable LAS/LAZ file ({exc}); check that the file is "
                             "complete and really LAS 1.0-1.4 / LAZ") from None
        self.header = self._reader.header
        self.n = int(self.header.point_count)
        if self.n == 0:
            self._reader.close()
            raise InputError(f"{self.path} holds no points")
        self.crs = _parse_crs(self.header)
        self.time_system = _time_system(self.header)
        self.name = self.path.stem

    def close(self):
        self._reader.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def chunks(self, chunk_size: int = DEFAULT_CHUNK) -> Iterator[Strip]:
        """Yield the points as :class:`Strip` chunks of at most ``chunk_size`` points, in order.

        Each chunk has ``first`` (index of its first point in the file) and ``las`` (a
        ``laspy.LasData`` sharing the file header), so it can be written by :class:`ChunkWriter`.
        """
        import laspy

        chunk_size = _chunk(chunk_size)
        first = 0
        try:
            for rec in self._reader.chunk_iterator(chunk_size):
                if len(rec) == 0:
                    continue
                las = laspy.LasData(header=self.header, points=rec)
                yield chunk_strip(las, self, first)
                first += len(rec)
        except InputError:
            raise
        except Exception as exc:
            if isinstance(exc, (MemoryError, KeyboardInterrupt)):
                raise
            raise InputError(f"{self.path}: could not read points {first}.. ({exc}); the file may be "
                             "truncated or corrupt") from None


    def chunk_at(self, first: int, count: int) -> Strip:
        """The chunk of ``count`` points from point ``first`` (laspy seek; LAZ through its chunk table)."""
        import laspy

        self._reader.seek(int(first))
        rec = self._reader.read_points(int(count))
        return chunk_strip(laspy.LasData(header=self.header, points=rec), self, int(first))

    def ranges(self, chunk_size: int = DEFAULT_CHUNK):
        """``(first, count)`` of every chunk of ``chunk_size`` points."""
        chunk_size = _chunk(chunk_size)
        return [(a, min(chunk_size, self.n - a)) for a in range(0, self.n, chunk_size)]


def chunk_strip(las, source: ChunkSource, first: int) -> Strip:
    """A :class:`Strip` of one chunk (coordinates as float64, GPS time, lazy dimensions)."""
    pts = las.points
    raw = pts.array
    n = len(raw)
    columns = getattr(source, "order", "C") == "F"
    xyz = np.empty((3, n)).T if columns else np.empty((n, 3))
    col = None if columns else np.empty(n)
    for j, name in enumerate("XYZ"):      # laspy's (raw * scale) + offset, a contiguous column at a time
        c = xyz[:, j] if columns else col
        np.multiply(raw[name], pts.scales[j], out=c)
        c += pts.offsets[j]
        if not columns:
            xyz[:, j] = c
    gps = np.asarray(las["gps_time"], dtype=np.float64) if "gps_time" in las.point_format.dimension_names else None
    if columns and gps is not None:       # a contiguous copy for the column-wise caller
        gps = np.ascontiguousarray(gps)
    s = Strip(xyz=xyz, gps_time=gps, dims=LazyDims(las), crs=source.crs, time_system=source.time_system,
              path=str(source.path), las=las, name=source.name)
    s.first = first
    return s


def open_chunks(path, decompression_selection=None, order: str = "C") -> ChunkSource:
    """Open ``path`` for chunked reading (use as a context manager); ``order`` as :class:`ChunkSource`."""
    return ChunkSource(path, decompression_selection, order)


def stream_bounds(path, fn=None, chunk_size: int = DEFAULT_CHUNK):
    """``(lo, hi)`` of ``fn(chunk)`` (default: the chunk's coordinates) over the whole file."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    with open_chunks(path) as src:
        for c in src.chunks(chunk_size):
            xyz = c.xyz if fn is None else fn(c)
            lo = np.minimum(lo, xyz.min(axis=0))
            hi = np.maximum(hi, xyz.max(axis=0))
    return lo, hi


def output_header(src_header, extra_dtypes: Optional[Dict[str, object]] = None, offsets=None):
    """A copy of ``src_header`` with the extra-bytes dimensions ``extra_dtypes`` (name -> dtype)
    added (those it lacks) and, when given, ``offsets``."""
    import laspy

    header = copy.deepcopy(src_header)
    existing = set(header.point_format.dimension_names)
    params = [laspy.ExtraBytesParams(name=k, type=np.dtype(v)) for k, v in (extra_dtypes or {}).items()
              if k not in existing]
    if params:
        header.add_extra_dims(params)
    if offsets is not None:
        header.offsets = np.asarray(offsets, float)
    return header


def output_record(header, chunk: Strip, xyz=None, dims: Optional[Dict[str, np.ndarray]] = None,
                  extra: Optional[Dict[str, np.ndarray]] = None, reuse: bool = False):
    """The output point record of ``chunk`` in ``header``'s point format, as
    :func:`lidarcal.io.las.write_las` builds it; :class:`OffsetOverflow` when ``xyz`` does not fit.

    ``reuse``: when the point formats agree, write into the chunk's own record instead of a copy
    (for a caller that is done with the chunk's dimensions, e.g. :func:`lidarcal.streaming.map_file`)."""
    import laspy

    src = chunk.las.points
    n = len(src)
    h = header
    if src.point_format == h.point_format and np.all(src.offsets == h.offsets):
        rec = laspy.ScaleAwarePointRecord(src.array if reuse else src.array.copy(), h.point_format,
                                          scales=h.scales, offsets=h.offsets)
    else:
        rec = laspy.ScaleAwarePointRecord.zeros(n, header=h)
        if _is_prefix(src.array.dtype, rec.array.dtype):    # extra bytes appended: copy the rows' bytes
            k = src.array.dtype.itemsize                     # as one k-byte element a row (not k uint8)
            head = np.dtype({"names": ["head"], "formats": [f"V{k}"], "offsets": [0],
                             "itemsize": rec.array.dtype.itemsize})
            rec.array.view(head)["head"] = src.array.view(f"V{k}")
        else:
            for name in src.array.dtype.names:
                rec.array[name] = src.array[name]
    if xyz is not None:
        xyz = np.asarray(xyz, float).reshape(-1, 3)
        if xyz.shape[0] != n:
            raise InputError(f"xyz has {xyz.shape[0]} points for {n}")
        scales = np.asarray(h.scales, float)
        offsets = np.asarray(h.offsets, float)
        r = np.empty(n)
        for j, name in enumerate("XYZ"):     # round((x - offset) / scale), in place
            np.subtract(xyz[:, j], offsets[j], out=r)
            r /= scales[j]
            np.round(r, out=r)
            if r.min() < -_LIMIT or r.max() > _LIMIT:
                raise OffsetOverflow(name)
            np.copyto(rec.array[name], r, casting="unsafe")     # r.astype(np.int32): integral values
    elif not np.all(src.offsets == h.offsets):
        raise InputError("the output offset differs from the input's; give the coordinates (xyz)")
    pfid = h.point_format.id
    for key, arr in (dims or {}).items():
        if len(arr) != n:
            raise InputError(f"{key} has {len(arr)} values for {n} points")
        if key == "scan_angle":
            rec["scan_angle" if pfid >= 6 else "scan_angle_rank"] = _raw_scan_angle(pfid, np.asarray(arr, float))
        elif key == "gps_time":
            rec["gps_time"] = np.asarray(arr, float)
        else:
            arr = np.asarray(arr)
            rec[key] = arr.astype(rec[key].dtype if key in h.point_format.dimension_names else arr.dtype,
                                  copy=False)
    for key, arr in (extra or {}).items():
        if len(arr) != n:
            raise InputError(f"{key} has {len(arr)} values for {n} points")
        rec[key] = np.asarray(arr)
    return rec


def _is_prefix(a: np.dtype, b: np.dtype) -> bool:
    """Whether the record dtype ``a`` is the first bytes of ``b``: the same fields at the same
    offsets, with no gap in ``a`` (so copying those bytes is copying field by field)."""
    if a.names is None or b.names is None or a.itemsize > b.itemsize:
        return False
    fields_a = a.fields
    if sum(fields_a[nm][0].itemsize for nm in a.names) != a.itemsize:
        return False
    return all(nm in b.fields and b.fields[nm][:2] == fields_a[nm][:2] for nm in a.names)


class ChunkWriter:
    """Write a modified copy of a chunked source, chunk by chunk, atomically.

    ``extra_dtypes`` name -> dtype declares the LAS extra-bytes dimensions to add (as
    :func:`lidarcal.io.las.write_las` does with ``extra_dims``); ``offsets`` overrides the
    header offset (after an :class:`OffsetOverflow`). Use as a context manager: the file
    appears under its name only when the block completes.
    """

    def __init__(self, path, source: ChunkSource, extra_dtypes: Optional[Dict[str, object]] = None,
                 offsets=None):
        self.path = Path(path)
        self.header = output_header(source.header, extra_dtypes, offsets)
        self._evlrs = copy.deepcopy(source.header.evlrs)
        self._ctx = None
        self._writer = None
        self.n = 0

    def __enter__(self):
        import laspy

        self._ctx = atomic_path(self.path)
        tmp = self._ctx.__enter__()
        try:
            self._fh = open(tmp, "wb+")
            self._writer = laspy.LasWriter(self._fh, self.header, do_compress=self.path.suffix.lower() == ".laz",
                                           closefd=False)
            header_stats.install(self._writer.header)     # laspy's statistics, faster (same bytes)
        except Exception as exc:
            self._ctx.__exit__(type(exc), exc, exc.__traceback__)
            raise InputError(f"could not write {self.path}: {exc}") from exc
        return self

    def __exit__(self, etype, exc, tb):
        try:
            if etype is None:
                try:
                    if self.header.version.minor >= 4 and self._evlrs is not None:
                        self._writer.write_evlrs(self._evlrs)
                    self._writer.close()
                finally:
                    self._fh.close()
            else:
                with contextlib.suppress(Exception):
                    self._writer.close()
                self._fh.close()
        except Exception as exc2:
            self._ctx.__exit__(type(exc2), exc2, exc2.__traceback__)
            raise InputError(f"could not write {self.path}: {exc2}") from exc2
        return self._ctx.__exit__(etype, exc, tb)

    def record(self, chunk: Strip, xyz=None, dims: Optional[Dict[str, np.ndarray]] = None,
               extra: Optional[Dict[str, np.ndarray]] = None, reuse: bool = False):
        """The output point record of ``chunk`` (:func:`output_record`)."""
        return output_record(self.header, chunk, xyz, dims, extra, reuse=reuse)

    def write(self, chunk: Strip, xyz=None, dims=None, extra=None) -> None:
        """Append ``chunk`` with ``xyz`` / ``dims`` / ``extra`` replaced (see :meth:`record`)."""
        self.write_record(self.record(chunk, xyz, dims, extra))

    def write_record(self, rec) -> None:
        self._writer.write_points(rec)
        self.n += len(rec)
        _keep_first_extra_stats(self._writer.header, self)


def _scalar_eb_structs(header):
    vlrs = header.vlrs.get("ExtraBytesVlr")
    if not vlrs:
        return []
    return [s for s in vlrs[0].extra_bytes_structs if s.data_type != 0 and s.num_elements() == 1]


def _keep_first_extra_stats(header, state) -> None:
    """Make the extra-bytes min/max of a chunked write what one ``write_points`` call writes.

    laspy (2.7) takes, for a scalar extra dimension, the value of the *first* point of each
    ``write_points`` call as that call's min and max (``pts[..., 0]``) and combines calls;
    the whole-file writer makes one call. So the statistics after the first chunk are kept
    (only when the installed laspy behaves so: :func:`_laspy_first_point_stats`).
    """
    if not _laspy_first_point_stats():
        return
    structs = _scalar_eb_structs(header)
    if not structs:
        return
    snap = getattr(state, "_eb_snapshot", None)
    if snap is None:
        state._eb_snapshot = [(bytes(s._min), bytes(s._max)) for s in structs]
        return
    import ctypes

    for s, (mn, mx) in zip(structs, snap):
        ctypes.memmove(s._min, mn, len(mn))
        ctypes.memmove(s._max, mx, len(mx))


_FIRST_POINT_STATS = None


def _laspy_first_point_stats() -> bool:
    """Whether laspy's writer takes a call's extra-bytes min/max from its first point (probe)."""
    global _FIRST_POINT_STATS
    if _FIRST_POINT_STATS is None:
        import io

        import laspy

        h = laspy.LasHeader(point_format=6, version="1.4")
        h.add_extra_dims([laspy.ExtraBytesParams("probe", np.float32)])
        with laspy.LasWriter(io.BytesIO(), h, closefd=False) as w:
            r = laspy.ScaleAwarePointRecord.zeros(2, header=w.header)
            r["probe"] = np.array([5.0, 6.0], np.float32)
            w.write_points(r)
            s = _scalar_eb_structs(w.header)[0]
            _FIRST_POINT_STATS = bool(s._raw_max()[0] == 5.0)
    return _FIRST_POINT_STATS


__all__ = ["ChunkSource", "ChunkWriter", "OffsetOverflow", "open_chunks", "stream_bounds", "chunk_strip",
           "output_header", "output_record", "DEFAULT_CHUNK"]
