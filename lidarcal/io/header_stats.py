"""The header statistics of a chunked LAS write, computed faster than laspy's ``LasHeader.grow``
and to the same numbers (docs/scale.md, "Intensity, sixth round").

``laspy.LasWriter.write_points`` calls ``header.grow(points)`` on every call: the extremes of
X, Y, Z and GPS time, the point count by return number and the extra bytes' statistics. laspy
reduces the fields in place, where each is a strided view into the records (30 to 45 bytes
apart), and counts the return numbers with ``np.unique``, which sorts them. On a chunk of
500,000 points that took 20 ms, a fifth of the chunk's compression time. :func:`grow` copies each
field into a contiguous buffer before it reduces it, and counts the return numbers by
comparison. It then combines the results with the header's values as laspy does, with the same
operations on the same scalars, so the header is the same, byte for byte.

:func:`install` puts :func:`grow` on a writer's header (an instance attribute, which
``write_points`` finds before the class's method). It does so only when a probe on a synthetic
record (:func:`_agrees`) gives laspy's own result, so a laspy that grows differently keeps its
own method.
"""
from __future__ import annotations

import types

import numpy as np

_AGREES = None


def grow(header, points) -> None:
    """``laspy.LasHeader.grow(points)`` (laspy 2.4 to 2.7): the same statistics, the same numbers."""
    a = points.array
    n = len(a)
    buf = np.empty(n, a.dtype["X"])
    ext = []
    for name in ("X", "Y", "Z"):
        np.copyto(buf, a[name])
        ext.append((buf.min(), buf.max()))
    (x0, x1), (y0, y1), (z0, z1) = ext
    header.x_max = max(header.x_max, (x1 * header.x_scale) + header.x_offset)
    header.y_max = max(header.y_max, (y1 * header.y_scale) + header.y_offset)
    header.z_max = max(header.z_max, (z1 * header.z_scale) + header.z_offset)
    header.x_min = min(header.x_min, (x0 * header.x_scale) + header.x_offset)
    header.y_min = min(header.y_min, (y0 * header.y_scale) + header.y_offset)
    header.z_min = min(header.z_min, (z0 * header.z_scale) + header.z_offset)
    if "gps_time" in a.dtype.names:
        t = np.empty(n, a.dtype["gps_time"])
        np.copyto(t, a["gps_time"])
        header.max_gps_time = max(header.max_gps_time, t.max())
        header.min_gps_time = min(header.min_gps_time, t.min())
    by_return = header.number_of_points_by_return
    rn = np.asarray(points.return_number)
    left = n
    for r in range(int(rn.max()) + 1 if n else 0):     # in increasing order, as np.unique gives them
        count = np.count_nonzero(rn == r)
        left -= count
        if count and r != 0:
            if r > len(by_return):
                break
            by_return[r - 1] += count
        if left == 0:
            break
    header.point_count += n
    vlrs = header.vlrs.get("ExtraBytesVlr")
    if vlrs:
        vlrs[0].grow(points)


def install(header) -> bool:
    """Make ``header.grow`` :func:`grow` (this header only) when it agrees with laspy's; returns
    whether it was installed."""
    if not _agrees():
        return False
    header.grow = types.MethodType(grow, header)
    return True


def _agrees() -> bool:
    """Whether :func:`grow` gives laspy's ``LasHeader.grow`` on probe records (once a process):
    the statistics after three calls, in point formats 6, 1 and 3, with an extra dimension,
    return numbers 0 to 5 and a NaN time in the last call."""
    global _AGREES
    if _AGREES is None:
        _AGREES = _probe()
    return _AGREES


def _probe() -> bool:
    import copy

    import laspy

    rng = np.random.default_rng(7)
    try:
        for fmt, version in ((6, "1.4"), (1, "1.2"), (3, "1.2")):
            h = laspy.LasHeader(point_format=fmt, version=version)
            h.add_extra_dims([laspy.ExtraBytesParams("probe", np.float32)])
            h.scales, h.offsets = np.array([0.01, 0.01, 0.001]), np.array([500000.0, 5450000.0, 0.0])
            h.partial_reset()
            records = []
            for k in range(3):
                r = laspy.ScaleAwarePointRecord.zeros(1000, header=h)
                for name in "XYZ":
                    r.array[name] = rng.integers(-10**6, 10**6, 1000)
                r.return_number = rng.integers(0, 6, 1000)
                r.gps_time = rng.normal(1e8, 10, 1000)
                r["probe"] = rng.normal(0, 1, 1000).astype(np.float32)
                if k == 2:
                    r.gps_time[5] = np.nan
                records.append(r)
            theirs, ours = copy.deepcopy(h), copy.deepcopy(h)
            for r in records:
                theirs.grow(r)
                grow(ours, r)
            if _stats(theirs) != _stats(ours):
                return False
        return True
    except Exception:       # a laspy this was not written for: keep its own grow
        return False


def _stats(h):
    eb = h.vlrs.get("ExtraBytesVlr")
    return repr((h.mins.tolist(), h.maxs.tolist(), h.min_gps_time, h.max_gps_time,
                 h.number_of_points_by_return.tolist(), h.point_count,
                 [(bytes(s._min), bytes(s._max)) for s in eb[0].extra_bytes_structs] if eb else None))
