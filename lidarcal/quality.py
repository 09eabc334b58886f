"""Strip and control quality assessment (Habib Section 2.4 and 5.2, Tables 3-4, Figure 4).

Owned by the *quality* helper (lead's ownership note): please do not overwrite this module;
ask for what you need. The functions other rooms call are listed in docs/engine-api.md
(``strip_pair_transform``, ``check_point_accuracy``, ``profile_figure``, ``assess_quality``);
``assess``, ``quality_report`` and ``calibration_report`` at the end keep the calibration
room's ``cmd_calibrate.py`` working.

* **Relative accuracy** (Habib Section 2.4, Table 3): for a pair of overlapping strips, the
  3D rigid-body transformation ``(XT, YT, ZT, omega, phi, kappa)`` that co-aligns them,
  estimated by iterative closest patch (ICPatch): points of strip A are paired with TIN
  patches of strip B (:func:`lidarcal.correspondence.point_to_patch`, Habib Section 2.3.1),
  the six parameters are estimated by least squares on the normal distances, A is moved,
  the pairs are searched again, until the update is negligible (:func:`strip_pair_transform`).
* **Absolute accuracy** (Habib Table 4): check points against the strips' TIN surfaces
  (:func:`check_point_accuracy`): mean, standard deviation and RMSE per axis and in total.
* **Profiles** across a building through the overlapping strips, before and after (Habib
  Figure 4, :func:`profile_figure`).
* :func:`assess_quality` runs all of it for a set of strips, before and (given a
  calibration) after the Habib Eq. 13 reconstruction, and returns a :class:`QualityResult`.

Decisions where the paper is silent (also in docs/quality.md):

- The transformation maps strip A onto strip B:
  ``X_B = c + T + R(omega, phi, kappa) (X_A - c)``, ``c`` the centroid of A's overlap
  points, ``R = R_x(omega) R_y(phi) R_z(kappa)`` with right-handed, counter-clockwise
  positive rotations about the ground X, Y, Z axes (scipy ``from_euler('XYZ')``). A
  discrepancy "B lies 0.3 m east of A" is ``XT = +0.3``.
- Linearisation of one ICPatch step (about the current estimate, ``r = X_A' - c``):
  ``n . dT + (r x n) . dtheta = -d`` with ``d`` the signed normal distance of the moved A
  point to its B patch; the update is composed exactly (``R <- dR R``, ``T <- dT + dR T``).
- Parameters the overlap cannot determine (flat terrain gives no planimetric shift and no
  kappa) are held at zero, flagged ``'fixed'`` and given no sigma, never solved into noise.
- From the second iteration on the pairs get Tukey biweights (c = 4.685) on their normal
  distance, scale = 1.4826 MAD; ``Cov = sigma0^2 N^-1`` (Habib Eq. 26 / 28 analogue) with
  ``sigma0^2 = sum w e^2 / (q - m)``. Neighbouring points are correlated, so the sigmas are
  formal (optimistic).
- ``rms_before``/``rms_after``: RMS normal distance of the accepted pairs at the identity and
  at the final transformation (pairs within ``max_distance``; rough patches are rejected).
- Check-point residuals are LiDAR minus control. A TIN fixes a height at a given XY, not a
  planimetric position, so a check point on a surface measures dZ only; dX and dY are
  reported as not measurable (``None``), ``total`` is then the RMSE of dZ. For points with
  full 3D coordinates the normal distance to the TIN triangle is also reported (axis
  ``'N'``). The standard deviation uses ``ddof=1`` (Habib Table 4 reads that way).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial import QhullError, cKDTree
from scipy.spatial.transform import Rotation

from .correspondence import make_tiles, overlap_fraction, point_to_patch, triangulate
from .pairs import is_auto, parse_pairs, relation
from .errors import DegenerateError, InputError
from .progress import check, sub_progress, tick

log = logging.getLogger(__name__)

TRANSFORM_NAMES = ("XT", "YT", "ZT", "omega", "phi", "kappa")
TRANSFORM_UNITS = ("m", "m", "m", "rad", "rad", "rad")
ARCSEC = np.pi / (180.0 * 3600.0)
AXES = ("X", "Y", "Z")


# ----------------------------------------------------------------------------- transforms
def rotation_matrix(omega: float, phi: float, kappa: float) -> np.ndarray:
    """``R = R_x(omega) R_y(phi) R_z(kappa)`` (right-handed, counter-clockwise positive)."""
    return Rotation.from_euler("XYZ", [omega, phi, kappa]).as_matrix()


def apply_transform(xyz, params, centroid) -> np.ndarray:
    """``c + T + R (X - c)`` for (n, 3) points, ``params`` = (XT, YT, ZT, omega, phi, kappa)."""
    p = np.asarray(params, float).reshape(6)
    c = np.asarray(centroid, float).reshape(3)
    return c + p[:3] + (np.asarray(xyz, float) - c) @ rotation_matrix(*p[3:]).T


@dataclass
class PairTransform:
    """ICPatch result for one strip pair (Habib Table 3 entry).

    ``params`` (6,) = XT, YT, ZT (m), omega, phi, kappa (rad) mapping A onto B about
    ``centroid``; ``sigmas`` (6,) formal standard deviations (NaN when fixed); ``status``
    per parameter 'estimated' | 'fixed'; ``rms_before`` / ``rms_after`` RMS normal distance
    (m) at the identity / the final transform; ``n`` accepted point-patch pairs at the end.
    """

    params: np.ndarray
    sigmas: np.ndarray
    rms_before: float
    rms_after: float
    n: int
    iterations: int
    centroid: np.ndarray = field(default_factory=lambda: np.zeros(3))
    status: Tuple[str, ...] = ("estimated",) * 6
    converged: bool = True
    n_before: int = 0
    mean_before: float = float("nan")
    mean_after: float = float("nan")
    sigma0: float = float("nan")

    def to_dict(self) -> dict:
        out = {"centroid": [float(v) for v in self.centroid], "rms_before": float(self.rms_before),
               "rms_after": float(self.rms_after), "mean_distance_before": _num(self.mean_before),
               "mean_distance_after": _num(self.mean_after), "n": int(self.n),
               "n_before": int(self.n_before), "iterations": int(self.iterations),
               "converged": bool(self.converged), "sigma0": _num(self.sigma0), "parameters": {}}
        for j, name in enumerate(TRANSFORM_NAMES):
            d = {"value": float(self.params[j]), "sigma": _num(self.sigmas[j]), "status": self.status[j],
                 "unit": TRANSFORM_UNITS[j]}
            if j >= 3:
                d["value_arcsec"] = float(self.params[j] / ARCSEC)
                d["value_deg"] = float(np.degrees(self.params[j]))
                d["sigma_arcsec"] = _num(self.sigmas[j] / ARCSEC)
            out["parameters"][name] = d
        return out


def _num(v):
    """JSON-safe float (None for NaN/inf)."""
    v = float(v)
    return v if np.isfinite(v) else None


def _as_xyz(a, what: str) -> np.ndarray:
    a = np.asarray(a, float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{what} must be an (n, 3) array of X, Y, Z; got shape {a.shape}")
    if a.shape[0] == 0:
        raise InputError(f"{what} holds no points; give a non-empty strip")
    if not np.isfinite(a).all():
        raise InputError(f"{what} holds NaN or infinite coordinates; remove them first")
    return a


def _robust_scale(d: np.ndarray) -> float:
    med = np.median(d)
    return float(1.4826 * np.median(np.abs(d - med)))


def _tukey(r: np.ndarray, scale: float, c: float = 4.685) -> np.ndarray:
    u = r / (c * max(scale, 1e-6))
    return np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)


class _TileSurface:
    """TIN and kd-tree of strip B inside one tile, built once (B never moves)."""

    def __init__(self, tile, b_xyz):
        self.tile = tile
        self.surface = b_xyz[tile.idx_b]
        try:
            self.tin = triangulate(self.surface[:, :2])
        except (QhullError, ValueError):
            self.tin = None
        self.tree = cKDTree(self.surface) if self.tin is not None else None


def _match(tiles, surfaces, moved_a, opts):
    """Point-to-patch pairs of the moved A points on B, all tiles: (idx_a, normal, distance)."""
    ia, nn, dd = [], [], []
    for tile, surf in zip(tiles, surfaces):
        if surf.tin is None or tile.idx_a.size == 0:
            continue
        c = point_to_patch(moved_a[tile.idx_a], surf.surface, tin=surf.tin, tree=surf.tree, **opts)
        if c.n:
            ia.append(tile.idx_a[c.idx_a])
            nn.append(c.normal)
            dd.append(c.distance)
    if not ia:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
    return np.concatenate(ia), np.concatenate(nn), np.concatenate(dd)


def strip_pair_transform(strip_a_xyz, strip_b_xyz, *, max_distance: float = 1.5, max_iterations: int = 20,
                         tol: float = 5e-4, tile_size: Optional[float] = None, margin: float = 10.0,
                         max_tiles: int = 12, max_tile_points: int = 30_000, max_density: float = 6.0,
                         max_points: int = 20_000, min_pairs: int = 50, robust: bool = True,
                         min_visibility: float = 1e-3, max_edge: float = 6.0, normal: str = "plane",
                         k_plane: int = 8, max_roughness: float = 0.2, tilt_snr: float = 3.0,
                         seed: int = 0, progress=None, cancel=None) -> PairTransform:
    """ICPatch (Habib Section 2.4, refs [26, 27]): the rigid transformation co-aligning two strips.

    ``strip_a_xyz``, ``strip_b_xyz``: (n, 3) ground coordinates. Returns a
    :class:`PairTransform` whose ``params`` map A onto B (module docstring). At most
    ``max_points`` A points of the overlap are used (random, ``seed``). The overlap is cut into
    square tiles (B's TIN and kd-tree are built once per tile); ``tile_size=None`` picks it so
    a tile holds about ``max_tile_points`` B points (40-150 m), and at most ``max_tiles`` tiles,
    evenly spread over the overlap, are used: the cost stays bounded on dense, long strips
    (a transform needs spread, not every point). B denser than ``max_density`` points per m^2
    is thinned at random to it (the 8-point patch planes then span ~1.2 m instead of a few
    decimetres of noise). Iteration stops when the translation update and the rotation update
    times the overlap radius are both below ``tol`` metres, or, from the sixth iteration on, when
    they no longer contract (an update above 0.8 of the previous one and below 5 tol: the
    jitter of re-selected point-patch pairs). Raises :class:`InputError` when
    the strips do not overlap and :class:`DegenerateError` when too few point-patch pairs are
    found.
    """
    a = _as_xyz(strip_a_xyz, "strip A")
    b = _as_xyz(strip_b_xyz, "strip B")
    opts = dict(max_distance=max_distance, max_edge=max_edge, normal=normal, k_plane=k_plane,
                max_roughness=max_roughness, tilt_snr=tilt_snr)
    cells = np.unique(np.floor(b[:, :2] / 10.0).astype(np.int64), axis=0).shape[0]
    density = b.shape[0] / max(cells * 100.0, 1.0)
    if max_density and density > max_density:
        rng_b = np.random.default_rng(seed + 1)
        b = b[np.sort(rng_b.choice(b.shape[0], int(b.shape[0] * max_density / density), replace=False))]
        density = max_density
    if tile_size is None:
        tile_size = float(np.clip(np.sqrt(max_tile_points / density) - 2 * margin, 40.0, 150.0))
    tiles = make_tiles(a[:, :2], b[:, :2], tile_size=tile_size, margin=margin, min_points=10)
    if len(tiles) > max_tiles:
        pick = np.unique(np.round(np.linspace(0, len(tiles) - 1, max_tiles)).astype(int))
        tiles = [tiles[i] for i in pick]
    if not tiles:
        raise InputError("the two strips do not overlap (no common tile of "
                         f"{tile_size:g} m holding points of both); choose overlapping strips or "
                         "check that both are in the same CRS")
    used = np.concatenate([t.idx_a for t in tiles])
    if used.size > max_points:
        rng = np.random.default_rng(seed)
        keep = np.zeros(a.shape[0], bool)
        keep[rng.choice(used, max_points, replace=False)] = True
        for t in tiles:
            t.idx_a = t.idx_a[keep[t.idx_a]]
        used = np.concatenate([t.idx_a for t in tiles])
    used = np.unique(used)
    for t in tiles:                      # tile indices now refer to the used points only
        t.idx_a = np.searchsorted(used, t.idx_a)
    a = a[used]
    centroid = a.mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum((a - centroid) ** 2, axis=1)))) or 1.0
    surfaces = [_TileSurface(t, b) for t in tiles]

    T = np.zeros(3)
    R = np.eye(3)
    fixed = np.zeros(6, bool)
    converged = False
    rms_before = mean_before = float("nan")
    n_before = 0
    it = 0
    prev_update = float("inf")
    for it in range(1, max_iterations + 1):
        check(cancel)
        tick(progress, (it - 1) / (max_iterations + 1), f"ICPatch iteration {it}")
        moved = centroid + T + (a - centroid) @ R.T if it > 1 else a
        idx, nrm, dist = _match(tiles, surfaces, moved, opts)
        if it == 1:
            n_before = int(idx.size)
            if idx.size:
                rms_before = float(np.sqrt(np.mean(dist ** 2)))
                mean_before = float(np.mean(dist))
        if idx.size < min_pairs:
            raise DegenerateError(f"only {idx.size} point-to-patch pairs found between the strips (at least "
                                  f"{min_pairs} needed): the overlap is too small, too rough or the strips are "
                                  f"more than max_distance={max_distance:g} m apart; raise max_distance or "
                                  "check the strip pair")
        w = np.ones(idx.size)
        if robust and it > 1:
            w = _tukey(dist - np.median(dist), _robust_scale(dist))
        r = moved[idx] - centroid
        G = np.concatenate([nrm, np.cross(r, nrm) / radius], axis=1)   # angle columns in metres
        N = G.T @ (G * w[:, None])
        rhs = G.T @ (w * -dist)
        dx, fixed = _solve(N, rhs, min_visibility)
        dT = dx[:3]
        dtheta = dx[3:] / radius
        dR = Rotation.from_rotvec(dtheta).as_matrix()
        T = dT + dR @ T
        R = dR @ R
        update = max(float(np.linalg.norm(dT)), float(np.linalg.norm(dtheta)) * radius)
        if update < tol:
            converged = True
            break
        if it >= 6 and update < 5 * tol and update > 0.8 * prev_update:
            # no longer contracting: the updates are the jitter of re-selected point-patch
            # pairs (about a millimetre), below which iterating does not improve the estimate
            log.info("ICPatch stopped at the matching noise (update %.2g m) after %d iterations", update, it)
            converged = True
            break
        prev_update = update
    # final matching at the estimate: rms_after, n, sigmas
    moved = centroid + T + (a - centroid) @ R.T
    idx, nrm, dist = _match(tiles, surfaces, moved, opts)
    if idx.size < min_pairs:
        raise DegenerateError(f"the ICPatch estimate left only {idx.size} point-to-patch pairs; the strips "
                              "cannot be co-aligned reliably (check the overlap and max_distance)")
    w = np.ones(idx.size)
    if robust:
        w = _tukey(dist - np.median(dist), _robust_scale(dist))
    r = moved[idx] - centroid
    G = np.concatenate([nrm, np.cross(r, nrm) / radius], axis=1)
    N = G.T @ (G * w[:, None])
    free = ~fixed
    q = int((w > 0).sum())
    m = int(free.sum())
    sigma0 = float(np.sqrt(np.sum(w * dist ** 2) / max(q - m, 1)))
    sig = np.full(6, np.nan)
    Nf = N[np.ix_(free, free)]
    try:
        sig[free] = sigma0 * np.sqrt(np.clip(np.diag(np.linalg.inv(Nf)), 0, None))
    except np.linalg.LinAlgError:  # pragma: no cover - _solve already refused singular systems
        pass
    sig[3:] /= radius
    params = np.concatenate([T, Rotation.from_matrix(R).as_euler("XYZ")])
    tick(progress, 1.0, "ICPatch done")
    if not converged:
        log.warning("ICPatch did not converge in %d iterations (last update above %g m)", max_iterations, tol)
    return PairTransform(params=params, sigmas=sig, rms_before=rms_before,
                         rms_after=float(np.sqrt(np.mean(dist ** 2))), n=int(idx.size), iterations=it,
                         centroid=centroid, status=tuple("fixed" if f else "estimated" for f in fixed),
                         converged=converged, n_before=n_before, mean_before=mean_before,
                         mean_after=float(np.mean(dist)), sigma0=sigma0)


def _solve(N: np.ndarray, rhs: np.ndarray, min_visibility: float):
    """Solve the 6x6 normal equations, holding at zero the parameters the data cannot see.

    A parameter is fixed when its diagonal (columns scaled to metres) is below
    ``min_visibility`` times the largest one, or when it lies in a near-null eigen-direction
    of the rest (condition number above 1e8).
    """
    diag = np.diag(N)
    if diag.max() <= 0:
        raise DegenerateError("the point-to-patch pairs carry no information (all weights zero)")
    fixed = diag < min_visibility * diag.max()
    while True:
        free = ~fixed
        if not free.any():  # pragma: no cover - the largest diagonal is always free
            raise DegenerateError("the point-to-patch pairs determine none of the six parameters")
        Nf = N[np.ix_(free, free)]
        ev, evec = np.linalg.eigh(Nf)
        if ev[0] > 1e-8 * ev[-1]:
            break
        # fix the parameter that dominates the weakest direction
        j = np.flatnonzero(free)[np.argmax(np.abs(evec[:, 0]))]
        fixed[j] = True
    dx = np.zeros(6)
    dx[free] = np.linalg.solve(Nf, rhs[free])
    return dx, fixed


# ----------------------------------------------------------------------------- check points
def _tin_heights(xyz: np.ndarray, query: np.ndarray, max_edge: float):
    """Linear TIN interpolation of ``xyz`` at ``query`` XY: heights and unit normals (NaN outside)."""
    z = np.full(query.shape[0], np.nan)
    nrm = np.full((query.shape[0], 3), np.nan)
    if xyz.shape[0] < 3:
        return z, nrm
    try:
        tin = triangulate(xyz[:, :2])
    except (QhullError, ValueError):
        return z, nrm
    s = tin.find_simplex(query[:, :2])
    inside = s >= 0
    if not inside.any():
        return z, nrm
    tri = tin.simplices[s[inside]]
    v0, v1, v2 = xyz[tri[:, 0]], xyz[tri[:, 1]], xyz[tri[:, 2]]
    edge = np.maximum.reduce([np.linalg.norm(v1[:, :2] - v0[:, :2], axis=1),
                              np.linalg.norm(v2[:, :2] - v1[:, :2], axis=1),
                              np.linalg.norm(v0[:, :2] - v2[:, :2], axis=1)])
    T = tin.transform[s[inside]]                      # barycentric transform (n, 3, 2)
    bary = np.einsum("nij,nj->ni", T[:, :2, :], query[inside, :2] - T[:, 2, :])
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
    from .io.control import ControlPoints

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
    for j, s in enumerate(strips):
        tree = cKDTree(s[:, :2])
        near = tree.query_ball_point(cp.xyz[:, :2], r=radius)
        sel = np.unique(np.concatenate([np.asarray(x, np.int64) for x in near])) if len(near) else []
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


# ----------------------------------------------------------------------------- profiles
STRIP_COLOURS = ("tab:blue", "tab:red", "tab:green", "m", "tab:orange", "tab:cyan", "tab:brown", "k")


def auto_profile_line(strips_xyz: Sequence, **options):
    """The first line of :func:`auto_profile_lines`: ``(start_xy, end_xy)`` across the largest
    building seen by the overlapping strips."""
    return auto_profile_lines(strips_xyz, n=1, **options)[0]


def auto_profile_lines(strips_xyz: Sequence, n: int = 3, cell: float = 2.0, min_height: float = 2.5,
                       max_spread: float = 2.5, margin: float = 10.0, ground_window: float = 50.0,
                       min_cells: int = 10):
    """Pick up to ``n`` profile lines across buildings seen by overlapping strips (Habib Figure 4).

    Decision (the paper picks its building by hand): on a ``cell`` grid of all points, a cell
    is *solid and raised* when its height above the local ground (grey opening of the cell
    minima with a ``ground_window`` square, which follows sloping terrain and removes objects
    narrower than the window) exceeds ``min_height`` and its points spread less than
    ``max_spread`` in height (a roof slope of 45 deg spreads ``cell``; a tree cell with
    ground returns spreads by the tree height). Connected clusters of such cells covered by
    at least two strips are ranked by size (the first always counts; further ones need
    ``min_cells``); each line runs along X (as in Habib Figure 4) through the cluster centroid,
    ``margin`` beyond its extent. Returns a list of ``(start_xy, end_xy)``; without any such
    cluster, one line across the centre of the common area, 60 m long.
    """
    from scipy import ndimage

    strips = [np.asarray(s, float) for s in strips_xyz if len(s)]
    if not strips:
        raise InputError("no points to choose a profile line from")
    allp = np.concatenate(strips)
    origin = allp[:, :2].min(axis=0)
    ij_all = np.floor((allp[:, :2] - origin) / cell).astype(np.int64)
    shape = tuple(ij_all.max(axis=0) + 1)
    flat = np.ravel_multi_index((ij_all[:, 0], ij_all[:, 1]), shape)
    zmax = np.full(int(np.prod(shape)), -np.inf)
    zmin = np.full(int(np.prod(shape)), np.inf)
    np.maximum.at(zmax, flat, allp[:, 2])
    np.minimum.at(zmin, flat, allp[:, 2])
    cover = np.zeros(int(np.prod(shape)), np.int64)
    for s in strips:
        ij = np.floor((s[:, :2] - origin) / cell).astype(np.int64)
        ij = np.clip(ij, 0, np.array(shape) - 1)
        f = np.unique(np.ravel_multi_index((ij[:, 0], ij[:, 1]), shape))
        cover[f] += 1
    zmax, zmin, cover = zmax.reshape(shape), zmin.reshape(shape), cover.reshape(shape)
    has = np.isfinite(zmax)
    lowest = np.where(has, zmin, np.nanmax(np.where(has, zmin, np.nan)))
    win = max(3, int(round(ground_window / cell)) | 1)
    ground = ndimage.grey_opening(lowest, size=(win, win), mode="nearest")
    solid = has & (zmax - ground > min_height) & (zmax - zmin < max_spread) & (cover >= min(2, len(strips)))
    labels, nlab = ndimage.label(solid)
    if nlab:
        sizes = ndimage.sum(solid, labels, index=np.arange(1, nlab + 1))
        order = np.argsort(-sizes, kind="stable")
        lines = []
        for rank, k in enumerate(order[:max(1, n)]):
            if rank > 0 and sizes[k] < min_cells:
                break
            ii, jj = np.nonzero(labels == k + 1)
            cy = origin[1] + (jj.mean() + 0.5) * cell
            x0 = origin[0] + ii.min() * cell - margin
            x1 = origin[0] + (ii.max() + 1) * cell + margin
            lines.append((np.array([x0, cy]), np.array([x1, cy])))
        return lines
    common = cover >= min(2, len(strips))
    ii, jj = np.nonzero(common if common.any() else has)
    cx = origin[0] + (ii.mean() + 0.5) * cell
    cy = origin[1] + (jj.mean() + 0.5) * cell
    return [(np.array([cx - 30.0, cy]), np.array([cx + 30.0, cy]))]


def profile_points(xyz, start_xy, end_xy, width: float = 2.0):
    """Points of ``xyz`` within ``width / 2`` of the segment start-end: (distance along, Z)."""
    xyz = np.asarray(xyz, float)
    p0 = np.asarray(start_xy, float)[:2]
    d = np.asarray(end_xy, float)[:2] - p0
    length = float(np.hypot(*d))
    if length <= 0:
        raise InputError("the profile line needs two different end points")
    u = d / length
    rel = xyz[:, :2] - p0
    s = rel @ u
    t = rel @ np.array([-u[1], u[0]])
    m = (np.abs(t) <= width / 2.0) & (s >= 0) & (s <= length)
    return s[m], xyz[m, 2]


def _steepest_step(d: np.ndarray, z: np.ndarray, step: float = 0.5):
    """(distance, z low, z high) of the largest jump of the upper profile between neighbouring
    ``step`` bins (a building wall), or None when the profile is too short."""
    if d.size < 4:
        return None
    b = np.floor((d - d.min()) / step).astype(np.int64)
    top = np.full(b.max() + 1, -np.inf)
    np.maximum.at(top, b, z)
    ok = np.flatnonzero(np.isfinite(top))
    if ok.size < 2:
        return None
    jump = np.abs(np.diff(top[ok]))
    k = int(np.argmax(jump))
    lo, hi = sorted((top[ok[k]], top[ok[k + 1]]))
    return (d.min() + (ok[k] + ok[k + 1] + 1) * step / 2.0, lo, hi)


def profile_figure(strips_before, strips_after=None, start_xy=None, end_xy=None, width: float = 2.0,
                   names: Optional[Sequence[str]] = None, title: Optional[str] = None):
    """Habib Figure 4: profile through the overlapping strips before (and after) calibration.

    ``strips_before`` / ``strips_after``: lists of (n, 3) arrays (same strips, same order).
    Without ``start_xy``/``end_xy`` the line is chosen by :func:`auto_profile_line`. Points
    within ``width / 2`` of the line are drawn, one colour per strip. Returns a matplotlib
    ``Figure`` (Agg, not registered with pyplot); raises :class:`InputError` when the line
    holds no point.
    """
    from matplotlib.figure import Figure

    before = [np.asarray(s, float) for s in strips_before]
    after = [np.asarray(s, float) for s in strips_after] if strips_after is not None else None
    if start_xy is None or end_xy is None:
        start_xy, end_xy = auto_profile_line(before)
    names = list(names) if names is not None else [f"strip {i + 1}" for i in range(len(before))]
    panels = [("before calibration", before)] + ([("after calibration", after)] if after is not None else [])
    prof = [[profile_points(s, start_xy, end_xy, width) for s in strips] for _, strips in panels]
    total = sum(d.size for row in prof for d, _ in row)
    if total == 0:
        raise InputError(f"no point lies within {width / 2:g} m of the profile line {tuple(np.round(start_xy, 2))} "
                         f"- {tuple(np.round(end_xy, 2))}; choose a line inside the strips")
    wall = _steepest_step(np.concatenate([d for d, _ in prof[0]]), np.concatenate([z for _, z in prof[0]]))
    fig = Figure(figsize=(11, 3.2 * len(panels)))
    grid = fig.subplots(len(panels), 2, squeeze=False, gridspec_kw={"width_ratios": [3, 1]})
    for r, (label, _) in enumerate(panels):
        for col, ax in enumerate(grid[r]):
            for i, (d, z) in enumerate(prof[r]):
                ax.scatter(d, z, s=6 if col == 0 else 12, color=STRIP_COLOURS[i % len(STRIP_COLOURS)],
                           label=names[i], alpha=0.8, linewidths=0)
            ax.grid(True, alpha=0.3)
        grid[r, 0].set_ylabel("Z (m)")
        grid[r, 0].set_title(label, fontsize=10)
        grid[r, 1].set_title("detail at the steepest step" if wall is not None else "detail", fontsize=9)
        if wall is not None:
            grid[r, 1].set_xlim(wall[0] - 3.0, wall[0] + 3.0)
            grid[r, 1].set_ylim(wall[1] - 1.0, wall[2] + 1.0)
    for c in range(2):
        for r in range(1, len(panels)):
            grid[r, c].sharex(grid[0, c])
            grid[r, c].sharey(grid[0, c])
    grid[0, 0].legend(loc="upper right", fontsize=8, markerscale=2)
    grid[-1, 0].set_xlabel(f"distance along the profile (m) from ({start_xy[0]:.1f}, {start_xy[1]:.1f}) "
                           f"to ({end_xy[0]:.1f}, {end_xy[1]:.1f}), width {width:g} m")
    grid[-1, 1].set_xlabel("distance (m)")
    fig.suptitle(title or "Profile across overlapping strips (Habib Figure 4)", fontsize=11)
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------- assessment




def _flight_heading(strip) -> float:
    """Grid heading (docs/conventions.md Section 1: ``k = atan2(-dX, dY)``) of a strip from XY against time."""
    t = getattr(strip, "gps_time", None)
    if t is None or len(t) < 2:
        return float("nan")
    tc = t - t.mean()
    den = float(np.dot(tc, tc)) or 1.0
    vx = float(np.dot(tc, strip.xyz[:, 0] - strip.xyz[:, 0].mean()) / den)
    vy = float(np.dot(tc, strip.xyz[:, 1] - strip.xyz[:, 1].mean()) / den)
    return float(np.arctan2(-vx, vy))




def _calibration_delta(calibration):
    """(delta (8,), dt, description) from a CalibrationResult, a calibration.json path, a dict
    (calibration JSON or name -> value) or an (8,) array."""
    from .biasmodel import PARAM_NAMES

    if calibration is None:
        return None, None, None
    if isinstance(calibration, (str, Path)):
        try:
            from .calibration import CalibrationResult
        except ImportError:  # pragma: no cover - calibration module not present
            CalibrationResult = None
        if CalibrationResult is not None:
            res = CalibrationResult.load(calibration)
            return res.delta.copy(), float(res.options.get("dt", 0.5)), str(calibration)
        import json

        path = Path(calibration)
        if not path.is_file():
            raise InputError(f"{path} does not exist; give the calibration.json written by `lidarcal calibrate`")
        calibration = json.loads(path.read_text())
    if hasattr(calibration, "delta"):
        opts = getattr(calibration, "options", {}) or {}
        return np.asarray(calibration.delta, float).reshape(8), float(opts.get("dt", 0.5)), "calibration result"
    if isinstance(calibration, dict):
        if "parameters" in calibration:
            try:
                delta = [float(calibration["parameters"][n]["value"]) for n in PARAM_NAMES]
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(f"not a lidarcal calibration (missing {exc}); use `lidarcal calibrate` output") from None
            dt = float((calibration.get("options") or {}).get("dt", 0.5))
            return np.array(delta), dt, "calibration JSON"
        bad = [k for k in calibration if k not in PARAM_NAMES]
        if bad:
            raise InputError(f"unknown bias name(s) {bad}; use {', '.join(PARAM_NAMES)}")
        return np.array([float(calibration.get(n, 0.0)) for n in PARAM_NAMES]), 0.5, "given biases"
    delta = np.asarray(calibration, float)
    if delta.shape != (8,):
        raise InputError(f"a calibration as an array must hold the 8 biases {PARAM_NAMES}; got shape {delta.shape}")
    return delta, 0.5, "given biases"


def _last_returns(strip) -> Optional[np.ndarray]:
    """Mask of last returns for the check-point TIN (canopy first returns are not the terrain
    surface), or None when the strip records no returns."""
    dims = getattr(strip, "dims", None) or {}
    rn, nr = dims.get("return_number"), dims.get("number_of_returns")
    if rn is None or nr is None:
        return None
    last = np.asarray(rn) >= np.asarray(nr)
    return last if last.sum() >= 3 else None


@dataclass
class QualityResult:
    """The outcome of :func:`assess_quality`; ``to_dict``/``save`` (JSON), ``report(Report)``.

    ``pairs``: one dict per strip pair (``pair`` '1-2', ``a``, ``b``, ``relation``, ``overlap``,
    ``before``/``after`` :class:`PairTransform` or None, ``error`` when it failed);
    ``control_before``/``control_after``: :func:`check_point_accuracy` dicts.
    """

    strips: List[str]
    pairs: List[dict] = field(default_factory=list)
    control_before: Optional[dict] = None
    control_after: Optional[dict] = None
    calibration: Optional[dict] = None
    profile_line: Optional[Tuple[List[float], List[float]]] = None
    profile_png: Optional[bytes] = None
    profiles: List[dict] = field(default_factory=list)   # {'line': ([x0, y0], [x1, y1]), 'png': bytes}
    figures: List[str] = field(default_factory=list)
    warnings: List[str] = field(default_factory=list)
    timings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        from . import __version__

        pairs = []
        for p in self.pairs:
            d = {k: v for k, v in p.items() if k not in ("before", "after")}
            for state in ("before", "after"):
                if p.get(state) is not None:
                    d[state] = p[state].to_dict()
            pairs.append(d)
        return {"software": "lidarcal", "version": __version__, "kind": "quality",
                "method": "Habib et al. 2011 Section 2.4 (ICPatch, Table 3; check points, Table 4; Figure 4)",
                "transform": "X_B = c + T + R_x(omega) R_y(phi) R_z(kappa) (X_A - c)",
                "strips": list(self.strips), "pairs": pairs, "control_before": self.control_before,
                "control_after": self.control_after, "calibration": self.calibration,
                "profile_line": self.profile_line, "profile_lines": [p["line"] for p in self.profiles],
                "figures": list(self.figures),
                "warnings": list(self.warnings), "timings": self.timings}

    def save(self, path) -> Path:
        """Write ``quality.json`` atomically."""
        from .io.atomic import atomic_write_json

        return atomic_write_json(path, self.to_dict())

    def save_profiles(self, directory) -> List[Path]:
        """Write the profile figures as ``profile.png``, ``profile_2.png``, ... in ``directory``
        (atomic); returns the paths."""
        from .io.atomic import atomic_path

        pngs = [p["png"] for p in self.profiles] or ([self.profile_png] if self.profile_png else [])
        if not pngs:
            return []
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        paths = []
        for k, png in enumerate(pngs):
            out = directory / ("profile.png" if k == 0 else f"profile_{k + 1}.png")
            with atomic_path(out) as tmp:
                Path(tmp).write_bytes(png)
            if str(out) not in self.figures:
                self.figures.append(str(out))
            paths.append(out)
        return paths

    def pair_table(self) -> List[list]:
        rows = []
        for p in self.pairs:
            for state in ("before", "after"):
                t = p.get(state)
                if t is None:
                    continue
                rows.append([p["pair"], p.get("relation", ""), state, *[float(v) for v in t.params[:3]],
                             *[float(v / ARCSEC) for v in t.params[3:]], t.rms_before, t.rms_after, t.n])
        return rows

    def control_table(self) -> List[list]:
        rows = []
        states = [(s, c) for s, c in (("before", self.control_before), ("after", self.control_after))
                  if c is not None]
        if not states:
            return rows
        for label, key, axis in (("Mean dZ (m)", "mean", "Z"), ("sigma Z (m)", "std", "Z"),
                                 ("RMSE Z (m)", "rmse", "Z"), ("Mean normal distance (m)", "mean", "N"),
                                 ("RMSE normal distance (m)", "rmse", "N")):
            rows.append([label] + [_val(c["axes"][axis], key) for _, c in states])
        rows.append(["RMSE total (m)"] + [_val(c["total"], "rmse") for _, c in states])
        rows.append(["check points / observations"] + [f"{c['n_points']} / {c['n_observations']}" for _, c in states])
        return rows

    def point_rows(self) -> List[list]:
        if self.control_before is None:
            return []
        after = {p["id"]: p for p in (self.control_after or {}).get("points", [])}
        rows = []
        for p in self.control_before["points"]:
            row = [p["id"], _nan(p["dZ_mean"])]
            if self.control_after is not None:
                row.append(_nan(after.get(p["id"], {}).get("dZ_mean")))
            rows.append(row)
        return rows

    def report(self, report):
        """Add the quality sections (Habib Tables 3-4, Figure 4) to a :class:`lidarcal.report.Report`."""
        report.heading("Relative accuracy: strip-pair discrepancies (Habib Section 2.4, Table 3)")
        report.paragraph("ICPatch rigid-body transformation mapping the first strip of each pair onto the second "
                         "(X_B = c + T + R (X_A - c) about the overlap centroid c), and the RMS normal distance "
                         "of the point-to-patch pairs at the identity and after the transformation.")
        if self.pairs:
            report.table(self.pair_table(), header=["pair", "directions", "state", "XT (m)", "YT (m)", "ZT (m)",
                                                    "omega (\")", "phi (\")", "kappa (\")", "RMS before (m)",
                                                    "RMS after ICPatch (m)", "pairs"],
                         caption="Discrepancies between overlapping strips before and after calibration")
        else:
            report.paragraph("No overlapping strip pair was assessed.")
        for p in self.pairs:
            if p.get("error"):
                report.warning(f"pair {p['pair']}: {p['error']}")
        if self.control_before is not None:
            report.heading("Absolute accuracy: check points (Habib Table 4)")
            report.paragraph("Residuals LiDAR minus check point, heights from each covering strip's TIN. A surface "
                             "fixes a height, not a planimetric position: dX and dY are not measurable here.")
            header = ["statistic", "before"] + (["after"] if self.control_after is not None else [])
            report.table(self.control_table(), header=header, caption="Check-point accuracy")
            report.table(self.point_rows(), header=["check point", "dZ before (m)"]
                         + (["dZ after (m)"] if self.control_after is not None else []),
                         caption="Residual of each check point (mean over the strips covering it)")
        pngs = [p["png"] for p in self.profiles] or ([self.profile_png] if self.profile_png else [])
        if pngs:
            report.heading("Profiles through overlapping strips (Habib Figure 4)")
            for k, png in enumerate(pngs):
                report.figure(png, f"Profile {k + 1} across a building, strips in colour, before and after")
        for w in self.warnings:
            report.warning(w)
        return report


def _nan(v):
    return float("nan") if v is None else float(v)


def _val(d, key):
    if d is None or d.get(key) is None:
        return float("nan")
    return float(d[key])


def assess_arrays(before: Sequence, after: Optional[Sequence] = None, names=None, control=None, pairs="auto",
                  progress=None, cancel=None, *, min_overlap: float = 0.05, profile: bool = True,
                  profile_line=None, profile_width: float = 2.0, n_profiles: int = 3,
                  icpatch: Optional[dict] = None, check_options: Optional[dict] = None, headings=None,
                  surface_masks=None,
                  result: Optional[QualityResult] = None) -> QualityResult:
    """The work of :func:`assess_quality` on strips given as (n, 3) arrays (before and after).

    ``n_profiles``: profiles across the largest buildings when no ``profile_line`` is given;
    ``headings``: grid heading per strip (for the pair relation); ``surface_masks``: per strip
    a boolean mask of the points the check-point TIN uses (None: all).
    """
    import time

    before = [_as_xyz(x, f"strip {i + 1}") for i, x in enumerate(before)]
    if not before:
        raise InputError("no strips were given; pass one or more strips")
    if after is not None:
        after = [_as_xyz(x, f"corrected strip {i + 1}") for i, x in enumerate(after)]
        if len(after) != len(before):
            raise InputError(f"{len(after)} corrected strips for {len(before)} originals; give them in the same order")
    names = list(names) if names is not None else [f"strip{i + 1}" for i in range(len(before))]
    result = result or QualityResult(strips=names)
    if isinstance(control, (str, Path)):
        from .io.control import read_control

        control = read_control(control)
    t1 = time.time()
    chosen = parse_pairs(pairs, len(before))
    overlaps = {}
    if chosen is None:
        chosen = []
        sub = [b[:: max(1, b.shape[0] // 20000)] for b in before]
        for i in range(len(before)):
            for j in range(i + 1, len(before)):
                f = overlap_fraction(sub[i], sub[j])
                if f >= min_overlap:
                    chosen.append((i, j))
                    overlaps[(i, j)] = float(f)
        if not chosen and len(before) > 1:
            msg = (f"no two of the {len(before)} strips overlap (by at least {min_overlap:.0%} of the smaller "
                   "footprint); relative accuracy needs overlapping strips (check their CRS)")
            if control is None:
                raise InputError(msg + "; or give check points (--control) for the absolute accuracy")
            result.warnings.append(msg)
    if len(before) == 1 and control is None:
        raise InputError("one strip and no check points: nothing to assess; give two or more overlapping "
                         "strips (relative accuracy) or check points (--control) for the absolute accuracy")
    headings = list(headings) if headings is not None else [float("nan")] * len(before)
    opts = dict(icpatch or {})
    n_runs = max(len(chosen) * (2 if after is not None else 1), 1)
    run = 0
    for (i, j) in chosen:
        entry = {"pair": f"{i + 1}-{j + 1}", "a": names[i], "b": names[j],
                 "relation": relation(headings[i], headings[j]), "overlap": overlaps.get((i, j))}
        for state, clouds in (("before", before), ("after", after)):
            if clouds is None:
                continue
            check(cancel)
            sp = sub_progress(progress, 0.1 + 0.75 * run / n_runs, 0.1 + 0.75 * (run + 1) / n_runs)
            try:
                entry[state] = strip_pair_transform(clouds[i], clouds[j], progress=sp, cancel=cancel, **opts)
            except (InputError, DegenerateError) as exc:
                if not is_auto(pairs):
                    raise type(exc)(f"strip pair {entry['pair']} ({names[i]}, {names[j]}): {exc}") from None
                entry["error"] = f"{state}: {exc}"
                entry[state] = None
                log.warning("pair %s %s: %s", entry["pair"], state, exc)
            run += 1
        result.pairs.append(entry)
    result.timings["pairs_s"] = round(time.time() - t1, 3)

    t2 = time.time()
    if control is not None:
        copts = dict(check_options or {})
        masks = list(surface_masks) if surface_masks is not None else [None] * len(before)
        surf_b = [x if m is None else x[m] for x, m in zip(before, masks)]
        result.control_before = check_point_accuracy(surf_b, control, names=names, **copts)
        if after is not None:
            surf_a = [x if m is None else x[m] for x, m in zip(after, masks)]
            result.control_after = check_point_accuracy(surf_a, control, names=names, **copts)
    tick(progress, 0.9, "check points done")
    result.timings["control_s"] = round(time.time() - t2, 3)

    t3 = time.time()
    if profile:
        from .report import figure_png

        try:
            if profile_line is not None:
                lines = [(np.asarray(profile_line[0], float), np.asarray(profile_line[1], float))]
            else:
                lines = auto_profile_lines(before, n=n_profiles)
            for start, end in lines:
                fig = profile_figure(before, after, start, end, width=profile_width, names=names)
                result.profiles.append({"line": ([float(v) for v in start], [float(v) for v in end]),
                                        "png": figure_png(fig)})
            result.profile_png = result.profiles[0]["png"]
            result.profile_line = result.profiles[0]["line"]
        except InputError as exc:
            result.warnings.append(f"no profile figure: {exc}")
    result.timings["profile_s"] = round(time.time() - t3, 3)
    tick(progress, 1.0, "quality assessment done")
    return result


def assess_quality(strips, trajectory=None, control=None, calibration=None, pairs="auto", progress=None,
                   cancel=None, *, min_overlap: float = 0.05, profile: bool = True, profile_line=None,
                   profile_width: float = 2.0, n_profiles: int = 3, icpatch: Optional[dict] = None,
                   check_options: Optional[dict] = None, corrected=None) -> QualityResult:
    """Relative and absolute accuracy of strips before and after calibration (Habib Section 2.4, 5.2).

    ``strips``: :class:`lidarcal.io.las.Strip` objects or LAS/LAZ paths; ``trajectory``: a
    :class:`lidarcal.trajectory.Trajectory` or path (needed with ``calibration``); ``control``:
    ControlPoints or path of check points; ``calibration``: CalibrationResult, calibration.json
    path, dict (calibration JSON or name -> bias) or (8,) biases -- the strips are then
    reconstructed by Habib Eq. 13 and everything is reported before and after. ``pairs``:
    'auto' (every pair whose footprints overlap by ``min_overlap`` of the smaller one) or
    '1-2,3-4'. ``icpatch``: options of :func:`strip_pair_transform`. Check points are compared
    with the TIN of the last returns when the strips record returns. ``corrected``: instead of
    ``calibration``, the already corrected strips (Strips, paths or (n, 3) arrays, same order
    and points as ``strips``, e.g. written by ``lidarcal apply``).
    """
    import time

    from .biasmodel import PARAM_NAMES, reconstruct
    from .io.las import Strip, read_strips

    t0 = time.time()
    strips = list(strips)
    if not strips:
        raise InputError("no strips were given; pass one or more LAS/LAZ strips")
    strips = [s for p in strips for s in ([p] if isinstance(p, Strip) else read_strips([p]))]
    names = [s.name or f"strip{i + 1}" for i, s in enumerate(strips)]
    delta, dt, cal_desc = _calibration_delta(calibration)
    if isinstance(trajectory, (str, Path)):
        from .trajectory import read_trajectory

        trajectory = read_trajectory(trajectory, crs=strips[0].crs)
    result = QualityResult(strips=names)
    after = None
    if delta is not None:
        if trajectory is None:
            raise InputError("applying a calibration needs the trajectory (Habib Eq. 13 uses each point's "
                             "x, z, k, beta): pass --trajectory")
        from .trajectory import strip_geometry

        after = []
        for i, s in enumerate(strips):
            check(cancel)
            after.append(reconstruct(s.xyz, strip_geometry(s, trajectory, dt=dt), delta))
            tick(progress, 0.1 * (i + 1) / len(strips), f"reconstructed {names[i]}")
        result.calibration = {"source": cal_desc, "dt": dt, "delta": dict(zip(PARAM_NAMES, map(float, delta)))}
    if corrected is not None:
        if delta is not None:
            raise InputError("give either a calibration or the corrected strips, not both")
        corrected = [s for p in corrected
                     for s in ([p] if isinstance(p, (Strip, np.ndarray)) else read_strips([p]))]
        after = [np.asarray(c.xyz if isinstance(c, Strip) else c, float) for c in corrected]
        if len(after) != len(strips) or any(x.shape != s.xyz.shape for x, s in zip(after, strips)):
            raise InputError(f"the {len(after)} corrected strips do not match the {len(strips)} originals point "
                             "for point; give the files written by `lidarcal apply`, in the same order")
        result.calibration = {"source": "corrected strips"}
    result.timings["reconstruct_s"] = round(time.time() - t0, 3)
    assess_arrays([s.xyz for s in strips], after, names, control, pairs, progress, cancel,
                  min_overlap=min_overlap, profile=profile, profile_line=profile_line,
                  profile_width=profile_width, n_profiles=n_profiles, icpatch=icpatch, check_options=check_options,
                  headings=[_flight_heading(s) for s in strips],
                  surface_masks=[_last_returns(s) for s in strips], result=result)
    result.timings["total_s"] = round(time.time() - t0, 3)
    return result


# ----------------------------------------------------------------------------- compatibility
# ``lidarcal/cli/cmd_calibrate.py`` (calibration room) imports these three names; they are kept
# here so that module works while the lead settles which ``quality`` sub-command stays.
def assess(before: Sequence, after: Optional[Sequence] = None, names=None, checkpoints=None, pairs="auto",
           figures=None, progress=None, **icp_options) -> QualityResult:
    """:func:`assess_arrays` with the calibration room's argument names; ``figures``: folder
    for ``profile.png`` (none written when None)."""
    res = assess_arrays(before, after, names, checkpoints, pairs, progress, profile=figures is not None,
                        icpatch=icp_options or None)
    if figures is not None:
        res.save_profiles(figures)
    return res


def quality_report(q: QualityResult, report=None):
    """The quality sections on ``report`` (a new :class:`lidarcal.report.Report` when None)."""
    from .report import Report

    return q.report(report or Report("lidarcal quality"))


def calibration_report(res, report=None):
    """The calibration result as report sections (angles in arc-seconds). Written by the
    calibration room (kept verbatim here for ``lidarcal calibrate --report``)."""
    from .biasmodel import ANGLE_PARAMS, PARAM_NAMES, PARAM_UNITS
    from .report import Report

    rep = report or Report("lidarcal calibration")
    rep.heading("Estimated biases (Habib Eq. 8, Table 2)")
    rows = []
    for j, name in enumerate(PARAM_NAMES):
        v, s = res.delta[j], res.sigmas[j]
        unit = PARAM_UNITS[j]
        if name in ANGLE_PARAMS:
            v, s, unit = v / ARCSEC, s / ARCSEC, '"'
        rows.append([name, res.status[name], f"{v:.6g}", f"{s:.3g}" if res.status[name] == "estimated" else "",
                     unit, res.reasons.get(name, "")])
    rep.table(rows, ["parameter", "status", "value", "sigma", "unit", "reason"])
    rep.paragraph(f"sigma0 = {res.sigma0:.4f}, q = {res.q}, m = {res.m}, iterations = {res.iterations}"
                  f" ({'converged' if res.converged else 'NOT converged'}); software {res.version}.")
    est = res.estimability or {}
    if est.get("sigma_model") is not None and res.solved:
        # where each reported sigma comes from (docs/calibration.md, Honest sigmas)
        f_sig = np.sqrt(np.clip(np.diag(res.covariance_formal), 0, None))
        src = []
        for j, name in enumerate(PARAM_NAMES):
            if res.status[name] != "estimated":
                continue
            k = 1 / ARCSEC if name in ANGLE_PARAMS else 1.0
            vals = [f_sig[j], est["sigma_model"][j], (est.get("sigma_cluster_robust") or [0] * 8)[j],
                    (est.get("sigma_consider") or [0] * 8)[j], res.sigmas[j]]
            src.append([name] + [f"{v * k:.3g}" if v else "-" for v in vals])
        rep.table(src, ["parameter", "formal (Eq. 26)", "with GNSS/INS nuisances", "cluster-robust",
                        "from fixed parameters", "reported"],
                  caption="Sources of the reported sigmas (angles in arc-seconds)")
    names = res.solved
    if names:
        C = res.correlation
        rep.table([[n] + [f"{C[i, j]:+.2f}" for j in range(len(names))] for i, n in enumerate(names)],
                  [""] + names, caption="Correlations of the estimated parameters")
    rows = [[p["pair"], p["relation"], p["n_before"], f"{p['rms_before']:.4f}", p["n_after"],
             f"{p['rms_after']:.4f}"] for p in res.pairs]
    if res.control:
        c = res.control
        rows.append(["control", "", c.get("n_before"), f"{c['rms_before'] or float('nan'):.4f}",
                     c.get("n_after"), f"{c['rms_after'] or float('nan'):.4f}"])
    rep.table(rows, ["pair", "relation", "pairs before", "RMS normal distance before (m)", "pairs after",
                     "RMS after (m)"])
    for w in res.warnings:
        rep.warning(w)
    return rep
