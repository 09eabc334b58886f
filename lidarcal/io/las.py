"""LAS/LAZ 1.2-1.4 reading and writing through laspy (lazrs for LAZ).

A :class:`Strip` is the engine's view of a point cloud: coordinates as float64, GPS time,
every other dimension as a numpy array under its laspy name, the CRS and the GPS time system.
It keeps the laspy data it came from, so :func:`write_las` writes a faithful copy (header,
VLRs, EVLRs, scale, offset, every standard and extra dimension, point order) with only what
was changed replaced and added dimensions stored as LAS extra bytes.

Decisions:
- ``dims['scan_angle']`` is always the scan angle in **degrees** (float64), whatever the point
  format stores (int8 ``scan_angle_rank`` for formats 0-5, int16 in 0.006 degree steps for
  formats 6-10). On writing, a changed ``scan_angle`` is converted back.
- The GPS time system comes from global encoding bit 0 (LAS 1.2+): ``'adjusted'`` (standard
  GPS time minus 1e9) when set, ``'week'`` (seconds of the GPS week) otherwise; ``None`` when
  the format has no GPS time.
- Outputs are written under a temporary name in the target folder and renamed when complete.
"""
from __future__ import annotations

import copy
import logging
from collections.abc import MutableMapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterable, List, Optional

import numpy as np

from ..errors import InputError
from .atomic import atomic_path

log = logging.getLogger(__name__)

SCAN_ANGLE_STEP_14 = 0.006  # degrees per unit of the int16 scan angle (formats 6-10)
_COORDS = {"X", "Y", "Z", "x", "y", "z"}


def _time_system(header) -> Optional[str]:
    if not header.point_format.dimension_names or "gps_time" not in header.point_format.dimension_names:
        return None
    import laspy

    gtt = header.global_encoding.gps_time_type
    return "adjusted" if gtt == laspy.header.GpsTimeType.STANDARD else "week"


def _parse_crs(header):
    try:
        return header.parse_crs()
    except Exception as exc:  # a malformed GeoTIFF/WKT VLR should not stop a read
        log.warning("could not parse the CRS of the LAS header: %s", exc)
        return None


class LazyDims(MutableMapping):
    """The dimensions of a ``laspy.LasData`` as name -> array, each read on first access.

    Decision: unpacking every bit field of a LAZ file (return numbers, flags, classification,
    ...) costs almost as much as decompressing it, and ``apply`` needs none of them; so a
    :class:`Strip` read from a file fetches a dimension only when asked. Behaves as the dict
    of earlier versions: ``scan_angle`` in degrees, assignments and deletions stay local.
    """

    def __init__(self, las):
        self._las = las
        self._cache: Dict[str, np.ndarray] = {}
        names = [n for n in las.point_format.dimension_names if n not in _COORDS and n != "gps_time"]
        self._keys = names + (["scan_angle"] if "scan_angle_rank" in names and "scan_angle" not in names
                              else [])

    def __getitem__(self, key):
        if key in self._cache:
            return self._cache[key]
        if key not in self._keys:
            raise KeyError(key)
        if key == "scan_angle":
            if "scan_angle_rank" in self._las.point_format.dimension_names:
                value = np.asarray(self._las["scan_angle_rank"]).astype(np.float64)
            else:
                value = np.asarray(self._las["scan_angle"]).astype(np.float64) * SCAN_ANGLE_STEP_14
        else:
            value = np.asarray(self._las[key])
        self._cache[key] = value
        return value

    def __setitem__(self, key, value):
        self._cache[key] = value
        if key not in self._keys:
            self._keys.append(key)

    def __delitem__(self, key):
        self._keys.remove(key)
        self._cache.pop(key, None)

    def __iter__(self):
        return iter(list(self._keys))

    def __len__(self):
        return len(self._keys)

    def __contains__(self, key):
        return key in self._keys

    def __repr__(self):
        return f"LazyDims({self._keys})"


@dataclass
class Strip:
    """A point cloud (one flight line, or one file) as numpy arrays.

    Attributes: ``xyz`` (N, 3) float64; ``gps_time`` (N,) float64 or None; ``dims`` name ->
    array for every other dimension; ``crs`` (pyproj.CRS or None); ``time_system``
    ('week' | 'adjusted' | None); ``path``; ``las`` (the laspy data for faithful writes, or
    None for a strip built from arrays).
    """

    xyz: np.ndarray
    gps_time: Optional[np.ndarray] = None
    dims: Dict[str, np.ndarray] = field(default_factory=dict)
    crs: object = None
    time_system: Optional[str] = None
    path: Optional[str] = None
    las: object = None
    name: str = ""

    def __post_init__(self):
        self.xyz = np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3)
        if self.gps_time is not None:
            self.gps_time = np.asarray(self.gps_time, dtype=np.float64)
            if self.gps_time.shape != (self.n,):
                raise InputError(f"gps_time has {self.gps_time.size} values for {self.n} points")
        for key, arr in ({} if isinstance(self.dims, LazyDims) else self.dims).items():
            if len(arr) != self.n:
                raise InputError(f"dimension {key} has {len(arr)} values for {self.n} points")
        if not self.name and self.path:
            self.name = Path(self.path).stem

    @property
    def n(self) -> int:
        return int(self.xyz.shape[0])

    def __len__(self) -> int:
        return self.n

    @property
    def intensity(self) -> Optional[np.ndarray]:
        return self.dims.get("intensity")

    @property
    def scan_angle_deg(self) -> Optional[np.ndarray]:
        return self.dims.get("scan_angle")

    @property
    def point_source_ids(self) -> np.ndarray:
        psid = self.dims.get("point_source_id")
        return np.unique(psid) if psid is not None else np.array([], dtype=np.uint16)

    def require_time(self) -> np.ndarray:
        """GPS times, or an :class:`InputError` saying the file has none."""
        if self.gps_time is None:
            raise InputError(f"{self.name or 'the point cloud'} has no GPS time (LAS point format "
                             "0 or 2); time-tagged points are needed: re-export with GPS time")
        return self.gps_time

    def subset(self, index) -> "Strip":
        """A new strip with the points selected by a boolean mask or index array (order kept)."""
        index = np.asarray(index)
        las = None
        if self.las is not None:
            import laspy

            las = laspy.LasData(header=copy.deepcopy(self.las.header), points=self.las.points[index])
            las.vlrs = copy.deepcopy(self.las.vlrs)
            if getattr(self.las, "evlrs", None) is not None:
                las.evlrs = copy.deepcopy(self.las.evlrs)
        return Strip(
            xyz=self.xyz[index],
            gps_time=None if self.gps_time is None else self.gps_time[index],
            dims={k: v[index] for k, v in self.dims.items()},
            crs=self.crs,
            time_system=self.time_system,
            path=self.path,
            las=las,
            name=self.name,
        )


def _check_readable(path: Path) -> None:
    if not path.exists():
        raise InputError(f"{path} does not exist; check the path")
    if path.is_dir():
        raise InputError(f"{path} is a folder; give a .las or .laz file")
    if path.stat().st_size == 0:
        raise InputError(f"{path} is empty (0 bytes); re-export or copy the file again")


def read_las(path) -> Strip:
    """Read a LAS/LAZ file into a :class:`Strip`; :class:`InputError` if missing or corrupt."""
    import laspy

    path = Path(path)
    _check_readable(path)
    try:
        las = laspy.read(str(path))
    except Exception as exc:
        raise InputError(f"{path} is not a readable LAS/LAZ file ({exc}); check that the file is "
                         "complete and really LAS 1.0-1.4 / LAZ") from None
    if len(las.points) == 0:
        raise InputError(f"{path} holds no points")
    return strip_from_lasdata(las, path=str(path))


def strip_from_lasdata(las, path: Optional[str] = None) -> Strip:
    """Build a :class:`Strip` from a ``laspy.LasData``."""
    header = las.header
    xyz = np.column_stack([np.asarray(las.x, float), np.asarray(las.y, float), np.asarray(las.z, float)])
    gps_time = None
    if "gps_time" in las.point_format.dimension_names:
        gps_time = np.asarray(las["gps_time"], dtype=np.float64)
    dims = LazyDims(las)
    return Strip(xyz=xyz, gps_time=gps_time, dims=dims, crs=_parse_crs(header),
                 time_system=_time_system(header), path=path, las=las)


def read_strips(paths: Iterable, split_by_source: bool = True, reader=None) -> List[Strip]:
    """Read several files; a file holding several point source ids is split into strips.

    Strips are named ``<file stem>`` or ``<file stem>#<point source id>`` and ordered by file,
    then by point source id. ``reader``: the function reading one file (default
    :func:`read_las`; :func:`lidarcal.io.slim.read_las_slim` for the calibration's fields).
    """
    strips: List[Strip] = []
    for p in paths:
        s = (reader or read_las)(p)
        ids = s.point_source_ids
        if split_by_source and ids.size > 1:
            for pid in ids:
                sub = s.subset(s.dims["point_source_id"] == pid)
                sub.name = f"{s.name}#{int(pid)}"
                strips.append(sub)
        else:
            strips.append(s)
    return strips


def _raw_scan_angle(point_format_id: int, degrees: np.ndarray) -> np.ndarray:
    if point_format_id >= 6:
        return np.clip(np.round(degrees / SCAN_ANGLE_STEP_14), -30000, 30000).astype(np.int16)
    return np.clip(np.round(degrees), -90, 90).astype(np.int8)


def _ensure_extra_dims(las, extra_dims: Dict[str, np.ndarray]) -> None:
    import laspy

    existing = set(las.point_format.dimension_names)
    params = []
    for name, arr in extra_dims.items():
        if name not in existing:
            arr = np.asarray(arr)
            if arr.ndim != 1:
                raise InputError(f"extra dimension {name} must be one value per point")
            params.append(laspy.ExtraBytesParams(name=name, type=arr.dtype))
    if params:
        las.add_extra_dims(params)


def _fit_offsets(las, xyz: np.ndarray) -> None:
    """Keep the template's scale; move the offset when the new coordinates would overflow."""
    h = las.header
    scales = np.asarray(h.scales, float)
    offsets = np.asarray(h.offsets, float)
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    limit = 2 ** 31 - 2
    if np.any((lo - offsets) / scales < -limit) or np.any((hi - offsets) / scales > limit):
        h.offsets = np.floor((lo + hi) / 2.0)
        # the point record keeps its own copy of the offsets, and laspy's writer rescales the raw
        # integers from it to the header's: both must hold the new offsets (the raw X, Y, Z are
        # then computed against them by _set_xyz)
        las.points.offsets = np.array(h.offsets, dtype=float)


def _set_xyz(las, xyz: np.ndarray) -> None:
    """Store ``xyz`` as the raw integers of ``las`` (laspy's rounding), keeping the scale and
    moving the offset only when the coordinates would overflow (:func:`_fit_offsets`)."""
    scales = np.asarray(las.header.scales, float)
    offsets = np.asarray(las.header.offsets, float)
    raw = [np.round((xyz[:, j] - offsets[j]) / scales[j]) for j in range(3)]
    limit = 2 ** 31 - 2
    if any(r.min() < -limit or r.max() > limit for r in raw):
        _fit_offsets(las, xyz)
        offsets = np.asarray(las.header.offsets, float)
        raw = [np.round((xyz[:, j] - offsets[j]) / scales[j]) for j in range(3)]
    for name, r in zip("XYZ", raw):
        las[name] = r.astype(np.int32)


def write_las(path, template: Strip, xyz=None, dims: Optional[Dict[str, np.ndarray]] = None,
              extra_dims: Optional[Dict[str, np.ndarray]] = None, crs=None,
              point_format: Optional[int] = None) -> Path:
    """Write a copy of ``template`` to ``path`` (LAZ when it ends in .laz), atomically.

    Everything of the template survives (header, VLRs, scale/offset, dimensions, order);
    ``xyz`` replaces the coordinates, ``dims`` replaces existing dimensions (laspy names;
    ``scan_angle`` in degrees), ``extra_dims`` adds LAS extra-bytes dimensions with the arrays'
    dtypes (or replaces them when the name exists). A template built from arrays (no laspy
    data) is written with :func:`new_las`.
    """
    import laspy

    dims = dict(dims or {})
    extra_dims = dict(extra_dims or {})
    n = template.n
    for key, arr in list(dims.items()) + list(extra_dims.items()):
        if len(arr) != n:
            raise InputError(f"{key} has {len(arr)} values for {n} points")
    if template.las is None:
        all_dims = dict(template.dims)
        all_dims.update(dims)
        return new_las(path, template.xyz if xyz is None else xyz, all_dims,
                       crs if crs is not None else template.crs,
                       gps_time=template.gps_time,
                       gps_time_type=template.time_system or "adjusted",
                       point_format=point_format or 6, extra_dims=extra_dims)
    src = template.las
    header = copy.deepcopy(src.header)
    if point_format is not None and point_format != header.point_format.id:
        las = laspy.convert(laspy.LasData(header=header, points=src.points.copy()),
                            point_format_id=point_format)
    else:
        las = laspy.LasData(header=header, points=src.points.copy())
    las.vlrs = copy.deepcopy(src.vlrs)
    if getattr(src, "evlrs", None):
        las.evlrs = copy.deepcopy(src.evlrs)
    if crs is not None:
        las.header.add_crs(crs)
    _ensure_extra_dims(las, extra_dims)
    if xyz is not None:
        xyz = np.asarray(xyz, float).reshape(-1, 3)
        if xyz.shape[0] != n:
            raise InputError(f"xyz has {xyz.shape[0]} points for {n}")
        _set_xyz(las, xyz)
    pfid = las.header.point_format.id
    for key, arr in dims.items():
        if key == "scan_angle":
            raw_name = "scan_angle" if pfid >= 6 else "scan_angle_rank"
            las[raw_name] = _raw_scan_angle(pfid, np.asarray(arr, float))
        elif key == "gps_time":
            las.gps_time = np.asarray(arr, float)
        else:
            las[key] = np.asarray(arr).astype(las[key].dtype if key in las.point_format.dimension_names else np.asarray(arr).dtype, copy=False)
    for key, arr in extra_dims.items():
        las[key] = np.asarray(arr)
    return _write(las, path)


def _write(las, path) -> Path:
    path = Path(path)
    # laspy's LasWriter recomputes the header's bounds and return counts while it writes
    with atomic_path(path) as tmp:
        try:
            las.write(str(tmp), do_compress=path.suffix.lower() == ".laz")
        except Exception as exc:
            raise InputError(f"could not write {path}: {exc}") from exc
    return path


def new_las(path, xyz, dims: Optional[Dict[str, np.ndarray]] = None, crs=None, gps_time=None,
            gps_time_type: str = "adjusted", point_format: int = 6,
            extra_dims: Optional[Dict[str, np.ndarray]] = None, scale: float = 0.001,
            version: str = "1.4") -> Path:
    """Write a fresh LAS/LAZ file from arrays, atomically.

    ``dims`` uses laspy names (``intensity``, ``return_number``, ``classification``,
    ``point_source_id``, ``scan_angle`` in degrees, ...; ``gps_time`` may be passed here or
    as ``gps_time``); names the point format lacks are written as extra bytes. The offset is
    the floor of the minimum coordinate; ``gps_time_type`` is 'adjusted' or 'week'.
    """
    import laspy

    xyz = np.asarray(xyz, float).reshape(-1, 3)
    n = xyz.shape[0]
    dims = dict(dims or {})
    extra_dims = dict(extra_dims or {})
    if gps_time is not None:
        dims["gps_time"] = gps_time
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.array([scale, scale, scale])
    header.offsets = np.floor(xyz.min(axis=0)) if n else np.zeros(3)
    if gps_time_type not in ("adjusted", "week"):
        raise InputError("gps_time_type must be 'adjusted' or 'week'")
    header.global_encoding.gps_time_type = (laspy.header.GpsTimeType.STANDARD if gps_time_type == "adjusted"
                                            else laspy.header.GpsTimeType.WEEK_TIME)
    if crs is not None:
        import pyproj

        header.add_crs(pyproj.CRS.from_user_input(crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    names = set(las.point_format.dimension_names)
    for key, arr in dims.items():
        arr = np.asarray(arr)
        if len(arr) != n:
            raise InputError(f"{key} has {len(arr)} values for {n} points")
        if key == "scan_angle":
            raw = "scan_angle" if point_format >= 6 else "scan_angle_rank"
            las[raw] = _raw_scan_angle(point_format, arr.astype(float))
        elif key == "scan_angle_rank" and point_format >= 6:
            continue
        elif key in names:
            las[key] = arr.astype(las[key].dtype, copy=False)
        else:
            extra_dims.setdefault(key, arr)
    _ensure_extra_dims(las, extra_dims)
    for key, arr in extra_dims.items():
        las[key] = np.asarray(arr)
    return _write(las, path)
