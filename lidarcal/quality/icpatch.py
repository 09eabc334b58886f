"""ICPatch: the rigid-body transformation co-aligning two overlapping strips (Habib Section 2.4,
Table 3). Conventions and decisions: :mod:`lidarcal.quality` and docs/quality.md.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Optional, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from ..correspondence import TileSurface, make_tiles, point_to_patch
from ..errors import DegenerateError, InputError
from ..progress import check, tick
from ..robust import robust_scale, tukey_weights
from ..sensor.rotations import rot_x, rot_y, rot_z

log = logging.getLogger(__name__)

TRANSFORM_NAMES = ("XT", "YT", "ZT", "omega", "phi", "kappa")
TRANSFORM_UNITS = ("m", "m", "m", "rad", "rad", "rad")
ARCSEC = np.pi / (180.0 * 3600.0)


# ----------------------------------------------------------------------------- transforms
def rotation_matrix(omega: float, phi: float, kappa: float) -> np.ndarray:
    """``R = R_x(omega) R_y(phi) R_z(kappa)`` (right-handed, counter-clockwise positive; the active
    rotations of :mod:`lidarcal.sensor.rotations`, docs/conventions.md Section 4)."""
    return rot_x(omega) @ rot_y(phi) @ rot_z(kappa)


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
    last_update: float = float("nan")
    #: the warning given when the iteration did not converge ('' otherwise)
    warning: str = ""

    def to_dict(self) -> dict:
        out = {"centroid": [float(v) for v in self.centroid], "rms_before": float(self.rms_before),
               "rms_after": float(self.rms_after), "mean_distance_before": _num(self.mean_before),
               "mean_distance_after": _num(self.mean_after), "n": int(self.n),
               "n_before": int(self.n_before), "iterations": int(self.iterations),
               "converged": bool(self.converged), "sigma0": _num(self.sigma0),
               "last_update_m": _num(self.last_update), "parameters": {}}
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



def _tukey(r: np.ndarray, scale: float) -> np.ndarray:
    """Tukey biweights of the normal distances (c = 4.685; a zero scale counts as 1 um)."""
    return tukey_weights(r, scale, min_scale=1e-6)


def _match(tiles, surfaces, moved_a, opts):
    """Point-to-patch pairs of the moved A points on B, all tiles: (idx_a, normal, distance)."""
    ia, nn, dd = [], [], []
    for tile, surf in zip(tiles, surfaces):
        if not surf.ok or tile.idx_a.size == 0:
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
                         seed: int = 0, label: str = "", progress=None, cancel=None) -> PairTransform:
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
    jitter of re-selected point-patch pairs). ``label`` names the pair in the warning given when
    the iteration does not converge (e.g. ``"pair 1-2 (strip1, strip2) before calibration"``). Raises :class:`InputError` when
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
    surfaces = [TileSurface(b[t.idx_b]) for t in tiles]    # B never moves: built once

    T = np.zeros(3)
    R = np.eye(3)
    fixed = np.zeros(6, bool)
    converged = False
    rms_before = mean_before = float("nan")
    n_before = 0
    it = 0
    prev_update = update = float("inf")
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
            w = _tukey(dist - np.median(dist), robust_scale(dist))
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
        w = _tukey(dist - np.median(dist), robust_scale(dist))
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
    warning = ""
    if not converged:
        warning = (f"{label + ': ' if label else ''}ICPatch did not converge in {it} iterations (last update "
                   f"{update:.2g} m, tolerance {tol:g} m); the transformation is the last iterate")
        log.warning(warning)
    return PairTransform(params=params, sigmas=sig, rms_before=rms_before,
                         rms_after=float(np.sqrt(np.mean(dist ** 2))), n=int(idx.size), iterations=it,
                         centroid=centroid, status=tuple("fixed" if f else "estimated" for f in fixed),
                         converged=converged, n_before=n_before, mean_before=mean_before,
                         mean_after=float(np.mean(dist)), sigma0=sigma0, last_update=update,
                         warning=warning)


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

