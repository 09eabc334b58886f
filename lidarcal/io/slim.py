"""Reading strips for the calibration: only the fields it uses (docs/scale.md *Calibration*).

The calibration needs the coordinates, the GPS time and the few fields of the eligibility
test (return number, number of returns, classification; the point source id to split a file
holding several flight lines). :func:`read_strips_slim` reads those and nothing else: for LAZ
1.4 (point formats 6-10, layered compression) only their layers are decompressed (laspy's
``DecompressionSelection``), chunk by chunk into preallocated arrays, so neither the other
fields nor a laspy copy of the whole point record are kept. The strips are plain
:class:`lidarcal.io.las.Strip` objects (``las`` None, ``dims`` those four arrays), with the
same coordinates, times, CRS, time system and names as :func:`lidarcal.io.las.read_strips`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, List

import numpy as np

from ..errors import InputError
from .las import Strip, _check_readable, _parse_crs, _time_system, read_strips

#: the fields kept besides x, y, z and gps_time (the eligibility test and the strip split)
SLIM_DIMS = ("return_number", "number_of_returns", "classification", "point_source_id")
CHUNK = 1_000_000


def _selection():
    import laspy

    D = laspy.DecompressionSelection
    return D.XY_RETURNS_CHANNEL | D.Z | D.CLASSIFICATION | D.GPS_TIME | D.POINT_SOURCE_ID


def read_las_slim(path, chunk: int = CHUNK) -> Strip:
    """One file as a slim :class:`Strip` (module docstring); :class:`InputError` if missing or corrupt."""
    import laspy

    path = Path(path)
    _check_readable(path)
    try:
        with laspy.open(str(path), decompression_selection=_selection()) as reader:
            header = reader.header
            n = int(header.point_count)
            if n == 0:
                raise InputError(f"{path} holds no points")
            names = set(header.point_format.dimension_names)
            xyz = np.empty((n, 3))
            t = np.empty(n) if "gps_time" in names else None
            dims = {k: None for k in SLIM_DIMS if k in names}
            a = 0
            for pts in reader.chunk_iterator(chunk):
                m = len(pts)
                if m == 0:
                    break
                xyz[a:a + m, 0] = pts.x
                xyz[a:a + m, 1] = pts.y
                xyz[a:a + m, 2] = pts.z
                if t is not None:
                    t[a:a + m] = pts["gps_time"]
                for k in dims:
                    v = np.asarray(pts[k])
                    if dims[k] is None:
                        dims[k] = np.empty(n, v.dtype)
                    dims[k][a:a + m] = v
                a += m
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{path} is not a readable LAS/LAZ file ({exc}); check that the file is "
                         "complete and really LAS 1.0-1.4 / LAZ") from None
    if a != n:
        raise InputError(f"{path} is truncated: its header announces {n} points, {a} could be read")
    return Strip(xyz=xyz, gps_time=t, dims={k: v for k, v in dims.items() if v is not None},
                 crs=_parse_crs(header), time_system=_time_system(header), path=str(path))


def read_strips_slim(paths: Iterable, split_by_source: bool = True) -> List[Strip]:
    """:func:`lidarcal.io.las.read_strips` with slim strips (the same strips, names and order)."""
    return read_strips(paths, split_by_source, reader=read_las_slim)
