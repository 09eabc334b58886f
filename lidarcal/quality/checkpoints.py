"""Absolute accuracy: check points against the TIN surface of every strip covering them
(Habib Table 4). Decisions: :mod:`lidarcal.quality` and docs/quality.md.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
from scipy.spatial import QhullError, cKDTree

from ..correspondence import triangulate
from ..errors import InputError
from .icpatch import _as_xyz

AXES = ("X", "Y", "Z")


def _tin_heights(xyz: np.ndarray, query: np.ndarray, max_edge: float):
    """Linear TIN interpolation of ``xyz`` at ``query`` XY: heights and unit normals (NaN outside)."""
    z = np.full(query.shape[0], np.nan)
    nrm = np.full((query.shape[0], 3), np.nan)
    if xyz.shape[0] < 3:
        return z, nrm
    # qhull on coordinates shifted by a nearby whole metre (exact): at map coordinates it
    # silently leaves points out of the triangulation (correspondence.ShiftedTIN)
    shift = np.floor(xyz[:, :2].mean(axis=0))
    q = query[:, :2] - shift
    try:
        tin = triangulate(xyz[:, :2] - shift)
    except (QhullError, ValueError):
        return z, nrm
    s = tin.find_simplex(q)
    inside = s >= 0
    if not inside.any():
        return z, nrm
    tri = tin.simplices[s[inside]]
    v0, v1, v2 = xyz[tri[:, 0]], xyz[tri[:, 1]], xyz[tri[:, 2]]
    edge = np.maximum.reduce([np.linalg.norm(v1[:, :2] - v0[:, :2], axis=1),
                              np.linalg.norm(v2[:, :2] - v1[:, :2], axis=1),
                              np.linalg.norm(v0[:, :2] - v2[:, :2], axis=1)])
    T = tin.transform[s[inside]]                      # barycentric transform (n, 3, 2)
    bary = np.einsum("nij,nj->ni", T[:, :2, :], q[inside] - T[:, 2, :])
    w = np.column_stack([bary, 1.0 - bary.sum(axis=1)])
    zi = w[:, 0] * v0[:, 2] + w[:, 1] * v1[:, 2] + w[:, 2] * v2[:, 2]
    n = np.cross(v1 - v0, v2 - v0)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n *= np.where(n[:, 2:3] < 0, -1.0, 1.0)
    ok = edge <= max_edge
    zi[~ok] = np.nan
    n[~ok] = np.nan
    z[inside] = zi
    nrm[inside] = n
    return z, nrm


def _stats(values: np.ndarray) -> dict:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"n": 0, "mean": None, "std": None, "rmse": None, "min": None, "max": None}
    return {"n": int(v.size), "mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else None,
            "rmse": float(np.sqrt(np.mean(v ** 2))), "min": float(v.min()), "max": float(v.max())}


def check_point_accuracy(strips_xyz: Sequence, control, *, max_edge: float = 5.0, radius: float = 15.0,
                         names: Optional[Sequence[str]] = None) -> dict:
    """Habib Table 4: check points against the TIN surface of every strip covering them.

    ``strips_xyz``: list of (n, 3) arrays; ``control``: :class:`lidarcal.io.control.ControlPoints`
    (or an (m, 3) array). For each strip, points within ``radius`` of a check point are
    triangulated; the height at the check point's XY is linear in its triangle (longest edge
    <= ``max_edge``, else the point counts as not covered). Residual = LiDAR - control.

    Returns ``{'axes': {'X': None, 'Y': None, 'Z': stats, 'N': stats}, 'total': {'rmse'},
    'per_strip': {name: stats of dZ}, 'points': [{'id', 'x', 'y', 'z', 'dZ': {strip: value},
    'dZ_mean'}], 'n_points', 'n_observations', 'not_covered': [ids], 'notes': [...]}``;
    stats = n, mean, std (ddof=1), rmse, min, max over every (point, strip) observation.
    Raises :class:`InputError` when no check point lies inside any strip.
    """
    from ..io.control import ControlPoints

    if not isinstance(control, ControlPoints):
        arr = np.asarray(control, float).reshape(-1, 3)
        control = ControlPoints(np.array([str(i + 1) for i in range(arr.shape[0])]), arr)
    if len(control) == 0:
        raise InputError("no check points were given; give a control file with id,x,y,z rows")
    strips = [_as_xyz(s, f"strip {i + 1}") for i, s in enumerate(strips_xyz)]
    if not strips:
        raise InputError("no strips were given to check against")
    names = list(names) if names is not None else [f"strip{i + 1}" for i in range(len(strips))]
    usable = control.has_xy & control.has_z
    notes = []
    if (~usable).any():
        notes.append(f"{int((~usable).sum())} check point(s) without X, Y and Z skipped "
                     "(a surface check needs the position and the height)")
    cp = control.subset(usable)
    if len(cp) == 0:
        raise InputError("no check point has X, Y and Z; a surface check needs all three")
    dz = np.full((len(cp), len(strips)), np.nan)
    dn = np.full((len(cp), len(strips)), np.nan)
    cp_tree = cKDTree(cp.xyz[:, :2])             # a few check points: query the strip against them
    for j, s in enumerate(strips):
        d, _ = cp_tree.query(s[:, :2], distance_upper_bound=radius * (1 + 1e-12))
        sel = np.flatnonzero(np.isfinite(d))     # the points within ``radius`` of a check point
        if len(sel) < 3:
            continue
        z, n = _tin_heights(s[sel], cp.xyz, max_edge)
        dz[:, j] = z - cp.xyz[:, 2]
        dn[:, j] = dz[:, j] * n[:, 2]          # normal distance of the surface from the point
    covered = np.isfinite(dz).any(axis=1)
    if not covered.any():
        raise InputError(f"none of the {len(cp)} check points lies on any strip's surface (inside its TIN "
                         f"with triangle edges <= {max_edge:g} m); check that the control file and the "
                         "strips use the same CRS and area")
    notes.append("a TIN fixes a height at a given X, Y, not a planimetric position: dX and dY are not "
                 "measurable from surface check points; total RMSE = RMSE of dZ")
    points = []
    for i in range(len(cp)):
        row = {"id": str(cp.ids[i]), "x": float(cp.xyz[i, 0]), "y": float(cp.xyz[i, 1]),
               "z": float(cp.xyz[i, 2]),
               "dZ": {names[j]: float(dz[i, j]) for j in range(len(strips)) if np.isfinite(dz[i, j])}}
        row["dZ_mean"] = float(np.nanmean(dz[i])) if covered[i] else None
        points.append(row)
    zs = _stats(dz.ravel())
    return {"axes": {"X": None, "Y": None, "Z": zs, "N": _stats(dn.ravel())},
            "total": {"rmse": zs["rmse"], "axes_used": ["Z"]},
            "per_strip": {names[j]: _stats(dz[:, j]) for j in range(len(strips))},
            "points": points, "n_points": int(covered.sum()), "n_observations": int(np.isfinite(dz).sum()),
            "not_covered": [str(v) for v in cp.ids[~covered]], "residual": "lidar - control",
            "notes": notes}

