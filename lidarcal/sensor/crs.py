"""Coordinate conversions for the sensor model, all through pyproj (docs/conventions.md Section 4).

Coordinates are (…,3) arrays in the units and the *x, y, z* order of their CRS as pyproj's
``always_xy=True`` sees them: easting, northing, height for projected CRSs; longitude,
latitude (degrees) and ellipsoidal height for EPSG:4979; X, Y, Z metres for ECEF (EPSG:4978).
A 2D CRS (e.g. a UTM zone, EPSG:32611) is promoted with ``CRS.to_3d()`` so that its third
coordinate is the ellipsoidal height of its datum. A compound CRS with a vertical datum
(e.g. 'EPSG:32611+5703', NAVD88) needs PROJ's geoid grid; without it PROJ copies the heights
unchanged ("ballpark") and a warning is logged. No ellipsoid is hand-coded here.
"""
from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError

from lidarcal.errors import InputError

log = logging.getLogger(__name__)

ECEF = "EPSG:4978"
GEOGRAPHIC_3D = "EPSG:4979"

__all__ = ["ECEF", "GEOGRAPHIC_3D", "as_crs3d", "transform", "to_ecef", "from_ecef",
           "geodetic_latlon", "grid_north_azimuth"]


@lru_cache(maxsize=64)
def _crs3d_from_wkt(text: str) -> CRS:
    crs = CRS.from_user_input(text)
    if len(crs.axis_info) < 3 and not crs.is_geocentric:
        crs = crs.to_3d()
    return crs


def as_crs3d(crs) -> CRS:
    """A 3D pyproj CRS from anything ``pyproj.CRS.from_user_input`` accepts (2D -> ``to_3d``)."""
    if crs is None:
        raise InputError("no coordinate reference system given: pass an EPSG code, WKT or "
                         "pyproj.CRS (e.g. 'EPSG:32611' for UTM zone 11N, 'EPSG:4978' for ECEF)")
    try:
        key = crs.to_wkt() if isinstance(crs, CRS) else str(crs)
        return _crs3d_from_wkt(key)
    except CRSError as exc:
        raise InputError(f"unknown coordinate reference system {crs!r}: {exc}; pass an EPSG code "
                         "such as 'EPSG:32611' or a WKT string") from exc


@lru_cache(maxsize=64)
def _transformer(src_wkt: str, dst_wkt: str) -> Transformer:
    src, dst = _crs3d_from_wkt(src_wkt), _crs3d_from_wkt(dst_wkt)
    t = Transformer.from_crs(src, dst, always_xy=True)
    if "ballpark vertical" in (t.description or "").lower():
        log.warning("%s -> %s: PROJ found no geoid model for the vertical datum and uses a "
                    "ballpark transformation (heights copied unchanged, errors of tens of metres); "
                    "install the geoid grid (PROJ_DATA) or give ellipsoidal heights",
                    src.name, dst.name)
    return t


def as_points(xyz, what="points") -> np.ndarray:
    """(N,3) float array from (3,) or (N,3) input; InputError on a wrong shape or non-finite."""
    a = np.asarray(xyz, dtype=float)
    if a.ndim == 1 and a.shape[0] == 3:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{what} must be an (N, 3) array of x, y, z; got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = int((~np.isfinite(a)).any(axis=1).sum())
        raise InputError(f"{what} contain NaN or infinite values ({bad} rows); remove or fill "
                         "them first")
    return a


def transform(xyz, src_crs, dst_crs) -> np.ndarray:
    """Transform (N,3) coordinates between two CRSs with pyproj (3D; see module docstring)."""
    a = as_points(xyz)
    src, dst = as_crs3d(src_crs), as_crs3d(dst_crs)
    if src == dst:
        return a.copy()
    t = _transformer(src.to_wkt(), dst.to_wkt())
    x, y, z = t.transform(a[:, 0], a[:, 1], a[:, 2])
    out = np.column_stack([x, y, z])
    if not np.all(np.isfinite(out)):
        raise InputError(f"coordinates could not be transformed from {src.name} to {dst.name} "
                         "(outside the CRS's area, wrong axis order, or a vertical datum whose "
                         "geoid grid PROJ cannot find?); coordinates are x, y, z = easting, "
                         "northing, height or lon, lat (degrees), height")
    return out


def to_ecef(xyz, crs) -> np.ndarray:
    """(N,3) coordinates in ``crs`` -> ECEF (EPSG:4978) metres."""
    return transform(xyz, crs, ECEF)


def from_ecef(xyz, crs) -> np.ndarray:
    """(N,3) ECEF metres -> coordinates in ``crs``."""
    return transform(xyz, ECEF, crs)


def geodetic_latlon(xyz, crs):
    """Geodetic (lat, lon) in radians and ellipsoidal height (m) of (N,3) points in ``crs``."""
    g = transform(xyz, crs, GEOGRAPHIC_3D)
    return np.radians(g[:, 1]), np.radians(g[:, 0]), g[:, 2]


def grid_north_azimuth(xyz, crs, step_deg: float = 1e-5) -> np.ndarray:
    """Grid azimuth (rad, clockwise from grid north) of true north at (N,3) points of ``crs``.

    Computed numerically with pyproj by projecting a short step along the meridian, so it does
    not depend on a library's sign convention for the meridian convergence. A true heading
    converts to a grid heading as ``grid = true + grid_north_azimuth`` (azimuths add). Zero
    for geographic CRSs.
    """
    a = as_points(xyz)
    c = as_crs3d(crs)
    if c.is_geographic or c.is_geocentric:
        return np.zeros(a.shape[0])
    g = transform(a, c, GEOGRAPHIC_3D)
    g2 = g.copy()
    g2[:, 1] += step_deg
    p1 = transform(g, GEOGRAPHIC_3D, c)
    p2 = transform(g2, GEOGRAPHIC_3D, c)
    d = p2 - p1
    return np.arctan2(d[:, 0], d[:, 1])
