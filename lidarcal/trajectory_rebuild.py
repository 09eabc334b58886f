"""Sensor positions rebuilt from multiple-return pulses (docs/trajectory-rebuild.md).

The first and the last return of one laser pulse lie on one beam through the laser's
firing point. Per flight line the sensor path ``P(t)`` is a cubic B-spline in time (knots
every ``knot_spacing`` s) fitted by robust least squares to the beams: each pulse ``i`` with
anchor ``A_i`` (the midpoint of its two returns), unit direction ``u_i`` (last -> first
return, towards the sensor), separation ``L_i`` and time ``t_i`` contributes the two
components of its perpendicular miss distance::

    r_i = E_i^T (P(t_i) - A_i),     E_i = (3, 2) orthonormal basis of the plane normal to u_i

which is *linear* in the spline coefficients (Karney & Kim's joint fit, as in PDAL's
``filters.trajectory``; Gatziolis & McGaughey 2019 intersect pulse pairs instead). Returns
``s`` off the beam axis (per axis; estimated from the data) give the miss a standard deviation
``s * sqrt(1/2 + 2 R_i^2 / L_i^2)`` (``R_i`` the range from the current estimate), and a
direction noise that biases the plain fit towards the ground; the normal equations are
corrected for it (errors in variables, see ``_normal`` in :func:`fit_line`). IRLS: two Huber
iterations (``huber_k``), then Tukey's biweight (``tukey_c``) on the normalised misses
(``robust="huber"`` keeps Huber throughout).

Where few beams constrain the path (gaps in the canopy, the line ends) the smoothing term
``integral |P''(t)|^2 dt / accel_psd`` (an integrated random walk of the acceleration with
power spectral density ``accel_psd`` in m^2/s^3; evaluated per knot interval with at least
the nominal spacing, so a short line is held nearly straight) bridges the gap and the
covariance shows how weakly it is known.

Output per epoch (every ``rate`` s over the line's points): GpsTime, X, Y, Z, the standard
deviations SigmaX/Y/Z from the least-squares covariance (scaled by the a-posteriori variance
factor when it exceeds 1), Pulses (inlier pulses within half a knot spacing of the epoch)
and, where the beams span enough scan angle, the heading (clockwise from grid north) and
pitch of the scan plane's normal (the smallest eigenvector of ``sum u u^T`` over the window,
oriented along the velocity). The CSV starts with ``#`` comment lines carrying a JSON summary
(:func:`read_rebuild_metadata`); :func:`lidarcal.trajectory.read_text_trajectory` skips them,
so every command reads a rebuilt trajectory like any other.

Decisions where the literature is silent: pulses are the groups of points with the same GPS
time (exactly equal, as the LAS writes them) in the same flight line; first = lowest return
number, last = highest; a pair is used only when the returns are at least
``min_separation`` m apart; flight lines are point source ids, split further at time gaps
longer than ``gap`` s. The rebuilt positions are the *laser's firing point* (the origin of
the beams), not the GNSS antenna or IMU: the lever arm is not known from the points.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from .errors import InputError
from .io.atomic import atomic_path

log = logging.getLogger(__name__)

#: first line of a rebuilt trajectory CSV; the JSON summary follows on the next comment line
MARKER = "# lidarcal trajectory rebuilt from multiple-return pulses (docs/trajectory-rebuild.md)"
META_PREFIX = "# rebuild: "

DEFAULTS = dict(knot_spacing=2.0, rate=0.1, min_separation=3.0, min_pulses=20, gap=5.0,
                sigma_lateral=0.05, accel_psd=0.05, robust="tukey", huber_k=2.0, tukey_c=4.685,
                iterations=8, attitude=True, attitude_min_pulses=15, attitude_min_spread_deg=10.0)


# --- pulses -----------------------------------------------------------------------------------
@dataclass
class Beams:
    """Multiple-return pulses of one flight line: time (N,), anchor = last return (N,3),
    first return (N,3), unit direction last -> first (N,3), separation (N,), scan angle (N,)
    in degrees or None."""

    time: np.ndarray
    last: np.ndarray
    first: np.ndarray
    u: np.ndarray
    sep: np.ndarray
    scan_angle: Optional[np.ndarray] = None

    @property
    def n(self) -> int:
        return int(self.time.size)


def pulse_pairs(xyz, t, return_number, number_of_returns=None, scan_angle=None,
                min_separation: float = DEFAULTS["min_separation"]):
    """Pair the first and last returns of every pulse with two or more returns.

    A pulse is the set of points with the same GPS time. Returns ``(Beams, counts)`` with
    ``counts`` = {'pulses': pulses seen, 'multiple': pulses with >= 2 returns, 'used':
    pairs at least ``min_separation`` m apart}.
    """
    xyz = np.asarray(xyz, float)
    t = np.asarray(t, float)
    rn = np.asarray(return_number).astype(np.int64)
    order = np.lexsort((rn, t))
    ts = t[order]
    start = np.concatenate([[True], ts[1:] != ts[:-1]])
    gid = np.cumsum(start) - 1
    n_groups = int(gid[-1] + 1) if gid.size else 0
    cnt = np.bincount(gid, minlength=n_groups)
    first_i = order[np.nonzero(start)[0]]                      # lowest return number
    last_i = order[np.concatenate([np.nonzero(start)[0][1:] - 1, [ts.size - 1]])] if ts.size else first_i
    multi = cnt >= 2
    fi, li = first_i[multi], last_i[multi]
    d = xyz[fi] - xyz[li]
    sep = np.linalg.norm(d, axis=1)
    ok = sep >= float(min_separation)
    # a "first" return below its "last" one is no beam towards an airborne sensor
    ok &= d[:, 2] > 0
    fi, li, d, sep = fi[ok], li[ok], d[ok], sep[ok]
    sa = None if scan_angle is None else np.asarray(scan_angle, float)[li]
    beams = Beams(time=t[li], last=xyz[li], first=xyz[fi], u=d / sep[:, None], sep=sep, scan_angle=sa)
    counts = {"pulses": n_groups, "multiple": int(multi.sum()), "used": beams.n}
    return beams, counts


def _split_lines(t, gap: float):
    """Index arrays of runs of ``t`` (sorted order) without gaps longer than ``gap`` s."""
    order = np.argsort(t, kind="stable")
    ts = t[order]
    cut = np.nonzero(np.diff(ts) > gap)[0] + 1
    return np.split(order, cut)


# --- the spline ---------------------------------------------------------------------------------
def _knots(t0: float, t1: float, spacing: float):
    """Clamped cubic knot vector over [t0, t1]: interior knots about ``spacing`` apart."""
    span = max(t1 - t0, 1e-6)
    n_int = max(1, int(np.ceil(span / spacing - 1e-9)))
    inner = np.linspace(t0, t1, n_int + 1)
    return np.concatenate([[t0] * 3, inner, [t1] * 3]), n_int


def _basis(knots, t, nu: int = 0):
    """Dense (len(t), n_basis) B-spline basis (or its ``nu``-th derivative) at ``t``."""
    from scipy.interpolate import BSpline

    nb = knots.size - 4
    tt = np.clip(np.asarray(t, float), knots[3], knots[-4])
    out = np.empty((tt.size, nb))
    eye = np.eye(nb)
    for k in range(nb):
        spl = BSpline(knots, eye[k], 3, extrapolate=False)
        out[:, k] = np.nan_to_num(spl(tt, nu) if nu else spl(tt))
    return out


def _basis_sparse(knots, t):
    """Sparse CSR (len(t), n_basis) cubic B-spline basis at ``t`` (four non-zeros a row)."""
    from scipy.interpolate import BSpline

    tt = np.clip(np.asarray(t, float), knots[3], knots[-4])
    return BSpline.design_matrix(tt, knots, 3).tocsr()


def _four(B, n):
    """Column indices and values (n, 4) of a basis matrix with four entries a row."""
    B = B.tocsr()
    B.sort_indices()
    counts = np.diff(B.indptr)
    if np.all(counts == 4):
        return B.indices.reshape(n, 4), B.data.reshape(n, 4)
    dense_idx = np.zeros((n, 4), np.int64)
    dense_val = np.zeros((n, 4))
    for i in range(n):                                   # not reached for a clamped cubic basis
        a, b = B.indptr[i], B.indptr[i + 1]
        dense_idx[i, :b - a] = B.indices[a:b]
        dense_val[i, :b - a] = B.data[a:b]
    return dense_idx, dense_val


def _penalty(knots, n_int: int, spacing: float, accel_psd: float):
    """Normal-matrix block of ``integral |P''|^2 dt / accel_psd`` (3 Gauss points per interval,
    each interval weighted by at least the nominal knot spacing)."""
    inner = np.unique(knots)
    gx, gw = np.polynomial.legendre.leggauss(3)
    nb = knots.size - 4
    S = np.zeros((nb, nb))
    for a, b in zip(inner[:-1], inner[1:]):
        h = b - a
        tq = 0.5 * (a + b) + 0.5 * h * gx
        B2 = _basis(knots, tq, 2)
        w = 0.5 * gw * max(h, spacing) / accel_psd
        # a short interval's second derivative is the same polynomial: weight as if nominal
        S += (B2 * w[:, None]).T @ B2
    return S


def _plane_basis(u):
    """Two unit vectors (N,3) each, orthogonal to ``u`` and to each other."""
    ref = np.where(np.abs(u[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    e1 = np.cross(u, ref)
    e1 /= np.linalg.norm(e1, axis=1)[:, None]
    e2 = np.cross(u, e1)
    return e1, e2


@dataclass
class LineFit:
    """Robust spline fit of one flight line (see the module docstring)."""

    knots: np.ndarray
    coef: np.ndarray                 # (n_basis, 3), centred coordinates
    cov: np.ndarray                  # (3 n_basis, 3 n_basis), coefficient order (k, xyz)
    centre: np.ndarray
    beams: Beams
    inlier: np.ndarray
    sigma0: float
    span: tuple
    t_range: tuple
    counts: Dict[str, int] = field(default_factory=dict)
    miss_rms: float = float("nan")
    sigma_lateral: float = float("nan")

    def position(self, t) -> np.ndarray:
        return _basis_sparse(self.knots, t) @ self.coef + self.centre

    def velocity(self, t) -> np.ndarray:
        return _basis(self.knots, t, 1) @ self.coef

    def sigma(self, t) -> np.ndarray:
        """Standard deviations (N, 3) of the positions at ``t`` from the LS covariance."""
        B = _basis(self.knots, t)
        out = np.empty((B.shape[0], 3))
        for c in range(3):
            Cc = self.cov[c::3, c::3]
            out[:, c] = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", B, Cc, B), 0.0))
        return out


def fit_line(beams: Beams, t_range=None, counts=None, **options) -> LineFit:
    """Fit the sensor path of one flight line to its beams (robust IRLS; module docstring)."""
    from scipy import sparse

    o = dict(DEFAULTS, **options)
    if beams.n < int(o["min_pulses"]):
        raise InputError(_too_few(beams.n, counts, o))
    t = beams.time
    t0, t1 = (float(t.min()), float(t.max())) if t_range is None else (float(t_range[0]), float(t_range[1]))
    t0, t1 = min(t0, float(t.min())), max(t1, float(t.max()))
    spacing = float(o["knot_spacing"])
    knots, n_int = _knots(t0, t1, spacing)
    nb = knots.size - 4
    centre = beams.last.mean(axis=0)
    # anchor at the midpoint of the two returns: its error is uncorrelated with the direction's
    A = 0.5 * (beams.last + beams.first) - centre
    e1, e2 = _plane_basis(beams.u)
    B = _basis_sparse(knots, t)                                        # (N, nb), 4 per row
    n = beams.n
    kidx, bval = _four(B, n)                                           # (n, 4) each
    # rows 2i, 2i+1: sum_k B_k(t_i) (e . c_k) = e . A_i, columns 3k + xyz
    E = np.stack([e1, e2], axis=1)                                     # (n, 2, 3)
    vals = bval[:, None, :, None] * E[:, :, None, :]                   # (n, 2, 4, 3)
    cols = 3 * kidx[:, None, :, None] + np.arange(3)[None, None, None, :]
    cols = np.broadcast_to(cols, vals.shape)
    rows = np.broadcast_to(np.arange(2 * n).reshape(n, 2, 1, 1), vals.shape)
    M = sparse.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(2 * n, 3 * nb))
    y = np.einsum("nrc,nc->nr", E, A).ravel()
    # along-beam rows for the errors-in-variables correction (see _normal)
    uvals = bval[:, :, None] * beams.u[:, None, :]                     # (n, 4, 3)
    ucols = 3 * kidx[:, :, None] + np.arange(3)[None, None, :]
    urows = np.broadcast_to(np.arange(n).reshape(n, 1, 1), uvals.shape)
    U = sparse.csr_matrix((uvals.ravel(), (urows.ravel(), ucols.ravel())), shape=(n, 3 * nb))
    uy = np.einsum("ij,ij->i", beams.u, A)
    L2 = beams.sep ** 2

    def _normal(w_pulse, s_lat):
        """Normal equations of sum w |E^T (P - A)|^2, corrected for the noise of the directions.

        With returns ``s_lat`` off the beam axis (per axis) the measured direction scatters
        by ``2 s_lat^2 / L^2`` per axis, so ``E[I - u u^T] = (I - u0 u0^T)(1 - c/2) + c u0 u0^T``
        with ``c = 4 s_lat^2 / L^2``: the extra ``c u0 u0^T`` pulls the sensor down the beams
        towards the ground (attenuation bias of errors in variables, strongest for a narrow fan
        of scan angles). Subtracting it is the corrected least squares of errors in variables.
        """
        w2 = np.repeat(w_pulse, 2)
        c = w_pulse * 4.0 * s_lat ** 2 / L2
        N = (M.T @ sparse.diags(w2) @ M - U.T @ sparse.diags(c) @ U).toarray() + S
        rhs = M.T @ (w2 * y) - U.T @ (c * uy)
        return N, rhs
    S1 = _penalty(knots, n_int, spacing, float(o["accel_psd"]))
    S = np.kron(S1, np.eye(3))
    # a-priori sigmas: ranges not known yet -> take 1000 m for both returns
    r_guess = np.full(n, 1000.0)
    s_lat = float(o["sigma_lateral"])
    sig = s_lat * np.sqrt(0.5 + 2.0 * r_guess ** 2 / L2)
    w_rob = np.ones(n)
    coef = np.zeros(3 * nb)
    for it in range(int(o["iterations"])):
        N, rhs = _normal(w_rob / sig ** 2, s_lat)
        coef_new = np.linalg.solve(N, rhs)
        P = B @ coef_new.reshape(nb, 3)
        # ranges from the current sensor estimate -> a-priori sigmas of the beams
        # error across the beam at the sensor, per axis and per unit s_lat: the midpoint's
        # error plus the range times the direction's (2 s_lat^2 / L^2 per axis)
        rM = np.linalg.norm(P - A, axis=1)
        geom = np.sqrt(0.5 + 2.0 * rM ** 2 / L2)
        res = (M @ coef_new - y).reshape(n, 2)
        miss = np.linalg.norm(res, axis=1)
        # robust scale of the lateral return error: the median of a 2-D Rayleigh is 1.1774 sigma
        s_lat = max(float(np.median(miss / geom)) / 1.1774, 1e-6)
        sig = s_lat * geom
        zz = miss / sig
        if o["robust"] == "tukey" and it >= 2:
            c = float(o["tukey_c"])
            w_rob = np.where(zz < c, (1 - (zz / c) ** 2) ** 2, 0.0)
        else:
            k = float(o["huber_k"])
            w_rob = np.where(zz <= k, 1.0, k / np.maximum(zz, 1e-12))
        done = np.max(np.abs(coef_new - coef)) < 1e-4
        coef = coef_new
        if done and it >= 2:
            break
    inlier = w_rob > 0.01                     # Tukey: not rejected; Huber: z < 200 k
    N, _ = _normal(w_rob / sig ** 2, s_lat)
    w = np.repeat(w_rob / sig ** 2, 2)
    res = (M @ coef - y)
    dof = max(2 * n - 3 * nb, 1)
    s0sq = float((w * res * res).sum()) / dof
    cov = np.linalg.inv(N) * max(s0sq, 1.0)
    miss = np.linalg.norm(res.reshape(n, 2), axis=1)
    return LineFit(knots=knots, coef=coef.reshape(nb, 3), cov=cov, centre=centre, beams=beams,
                   inlier=inlier, sigma0=float(np.sqrt(s0sq)), span=(float(t.min()), float(t.max())),
                   t_range=(t0, t1), counts=dict(counts or {}), sigma_lateral=s_lat,
                   miss_rms=float(np.sqrt(np.mean(miss[inlier] ** 2))) if inlier.any() else float("nan"))


def _too_few(found: int, counts, o) -> str:
    c = counts or {}
    extra = ""
    if c:
        extra = (f" ({c.get('pulses', 0)} pulses, {c.get('multiple', 0)} with two or more returns, "
                 f"{c.get('used', found)} of them with returns at least {o['min_separation']:g} m apart)")
    return (f"only {found} multiple-return pulses usable{extra}; at least {int(o['min_pulses'])} are "
            "needed to rebuild the trajectory: open terrain gives single returns, so use strips over "
            "canopy, a lower min_separation, or the delivered trajectory")


# --- attitude of the scan plane -------------------------------------------------------------------
def _scan_plane_attitude(fit: LineFit, times, half: float, o) -> tuple:
    """Heading (clockwise from grid north) and pitch (rad) of the scan plane's normal per epoch."""
    b = fit.beams
    sel = fit.inlier
    tb, U = b.time[sel], b.u[sel]
    order = np.argsort(tb)
    tb, U = tb[order], U[order]
    outer = U[:, :, None] * U[:, None, :]
    cs = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(outer, axis=0)])
    lo = np.searchsorted(tb, times - half)
    hi = np.searchsorted(tb, times + half)
    vel = fit.velocity(times)
    head = np.full(times.size, np.nan)
    pitch = np.full(times.size, np.nan)
    min_n = int(o["attitude_min_pulses"])
    spread = np.radians(float(o["attitude_min_spread_deg"]))
    for i in range(times.size):
        m = hi[i] - lo[i]
        if m < min_n:
            continue
        C = (cs[hi[i]] - cs[lo[i]]) / m
        wv, V = np.linalg.eigh(C)
        # the beams must fan out in the scan plane: second eigenvalue ~ spread^2 / 12
        if wv[1] < (spread ** 2) / 12.0:
            continue
        f = V[:, 0]
        if f @ vel[i] < 0:
            f = -f
        head[i] = np.arctan2(f[0], f[1])
        pitch[i] = np.arctan2(f[2], np.hypot(f[0], f[1]))
    return head, pitch


# --- the whole thing -----------------------------------------------------------------------------
@dataclass
class RebuiltTrajectory:
    """Rebuilt trajectory: per-epoch arrays and the per-line summaries."""

    time: np.ndarray
    xyz: np.ndarray
    sigma: np.ndarray
    pulses: np.ndarray
    heading: Optional[np.ndarray]
    pitch: Optional[np.ndarray]
    lines: List[dict]
    fits: List[LineFit] = field(default_factory=list, repr=False)
    crs: object = None
    options: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-able summary (written into the CSV's header comment and calibration.json)."""
        sig3 = np.sqrt((self.sigma ** 2).sum(axis=1))
        return {
            "method": "robust B-spline fit to first/last-return beams (docs/trajectory-rebuild.md)",
            "epochs": int(self.time.size),
            "lines": self.lines,
            "pulses_used": int(sum(ln["pulses_used"] for ln in self.lines)),
            "sigma_3d_median_m": float(np.median(sig3)) if sig3.size else None,
            "sigma_3d_max_m": float(np.max(sig3)) if sig3.size else None,
            "attitude": self.heading is not None,
            "options": {k: self.options[k] for k in ("knot_spacing", "rate", "min_separation",
                                                      "sigma_lateral", "accel_psd", "robust")},
        }

    def compare(self, trajectory) -> List[dict]:
        """Per line: 3-D RMS and mean difference (m) of the rebuilt positions from another
        trajectory (e.g. the delivered one) at the times of the pulses used."""
        out = []
        for fit, ln in zip(self.fits, self.lines):
            t = fit.beams.time[fit.inlier]
            d = fit.position(t) - trajectory.position(t)
            out.append({"name": ln["name"], "pulses": int(t.size),
                        "rms_3d_m": float(np.sqrt(np.mean(np.sum(d * d, axis=1)))),
                        "mean_m": [float(v) for v in d.mean(axis=0)]})
        return out

    def to_trajectory(self):
        """A :class:`lidarcal.trajectory.Trajectory` (positions, heading/pitch when rebuilt)."""
        from .trajectory import Trajectory, detect_time_system

        return Trajectory(time=self.time, xyz=self.xyz, pitch=self.pitch, heading=self.heading,
                          crs=self.crs, time_system=detect_time_system(self.time))

    def save(self, path) -> Path:
        """Write the CSV (header comments, then GpsTime,X,Y,Z[,Heading,Pitch],SigmaX,...), atomically."""
        cols = [self.time, self.xyz[:, 0], self.xyz[:, 1], self.xyz[:, 2]]
        names = ["GpsTime", "X", "Y", "Z"]
        fmts = ["%.6f", "%.4f", "%.4f", "%.4f"]
        if self.heading is not None:
            cols += [np.degrees(self.heading), np.degrees(self.pitch)]
            names += ["Heading", "Pitch"]
            fmts += ["%.5f", "%.5f"]
        cols += [self.sigma[:, 0], self.sigma[:, 1], self.sigma[:, 2], self.pulses]
        names += ["SigmaX", "SigmaY", "SigmaZ", "Pulses"]
        fmts += ["%.4f", "%.4f", "%.4f", "%d"]
        header = "\n".join([MARKER, META_PREFIX + json.dumps(self.summary()), ",".join(names)])
        with atomic_path(path) as tmp:
            np.savetxt(tmp, np.column_stack(cols), delimiter=",", header=header, comments="", fmt=fmts)
        return Path(path)


def _pool_lines(strips, gap: float):
    """Flight lines over all inputs: [(name, point source id, (t0, t1), pulses, xyz, t, rn, sa)].

    Points are pooled by point source id across files (tiles of one flight line, or channels
    written to separate files, join), then split at time gaps longer than ``gap`` s. Only
    points of pulses with two or more returns are kept (``number_of_returns`` when present);
    the line's time span and pulse count come from all its points.
    """
    by_id = {}
    for s in strips:
        t = s.require_time()
        rn = s.dims.get("return_number")
        if rn is None:
            raise InputError(f"{s.name or 'the point cloud'} has no return numbers; the rebuild pairs "
                             "the first and last returns of each pulse")
        psid = s.dims.get("point_source_id")
        psid = np.full(s.n, -1, np.int64) if psid is None else np.asarray(psid).astype(np.int64)
        nr = s.dims.get("number_of_returns")
        multi = np.ones(s.n, bool) if nr is None else np.asarray(nr) >= 2
        sa = s.dims.get("scan_angle")
        stem = (s.name or "points").split("#")[0]
        for pid in np.unique(psid):
            m = psid == pid
            mm = m & multi
            e = by_id.setdefault(int(pid), {"t_all": [], "xyz": [], "t": [], "rn": [], "sa": [], "names": []})
            e["t_all"].append(t[m])
            e["xyz"].append(s.xyz[mm])
            e["t"].append(t[mm])
            e["rn"].append(np.asarray(rn)[mm])
            e["sa"].append(np.full(int(mm.sum()), np.nan) if sa is None else np.asarray(sa, float)[mm])
            if stem not in e["names"]:
                e["names"].append(stem)
    lines = []
    for pid, e in sorted(by_id.items()):
        T = np.sort(np.concatenate(e["t_all"]))
        cut = np.nonzero(np.diff(T) > gap)[0]
        starts = np.concatenate([[0], cut + 1])
        ends = np.concatenate([cut, [T.size - 1]])
        xyz, t = np.concatenate(e["xyz"]), np.concatenate(e["t"])
        rn, sa = np.concatenate(e["rn"]), np.concatenate(e["sa"])
        base = "+".join(e["names"][:3]) + ("+..." if len(e["names"]) > 3 else "")
        name = base + (f"#{pid}" if pid >= 0 else "")
        for j, (i0, i1) in enumerate(zip(starts, ends)):
            t0, t1 = float(T[i0]), float(T[i1])
            seg = T[i0:i1 + 1]
            pulses = int(1 + np.count_nonzero(np.diff(seg)))
            sel = (t >= t0) & (t <= t1)
            label = name + (f" part {j + 1}" if len(starts) > 1 else "")
            lines.append((label, None if pid < 0 else pid, (t0, t1), pulses, xyz[sel], t[sel], rn[sel], sa[sel]))
    return lines


def rebuild_trajectory(strips, progress=None, **options) -> RebuiltTrajectory:
    """Rebuild the laser's path from the multiple-return pulses of ``strips``.

    ``strips``: :class:`lidarcal.io.las.Strip` objects (one or several flight lines each;
    lines are point source ids split at time gaps longer than ``gap`` s). Options: see
    ``DEFAULTS`` and docs/trajectory-rebuild.md. Raises :class:`InputError` (how many
    multiple-return pulses were found) where a line has fewer than ``min_pulses``.
    """
    from .progress import tick

    if not isinstance(strips, (list, tuple)):
        strips = [strips]
    o = dict(DEFAULTS, **options)
    unknown = sorted(set(o) - set(DEFAULTS))
    if unknown:
        raise InputError(f"unknown trajectory rebuild option(s) {', '.join(unknown)}; known: "
                         f"{', '.join(sorted(DEFAULTS))}")
    groups = _pool_lines(strips, float(o["gap"]))
    if not groups:
        raise InputError("no points to rebuild a trajectory from")
    rate = float(o["rate"])
    fits, lines, parts = [], [], []
    for k, (name, pid, (tmin, tmax), n_pulses, xyz, tt, rn, sa) in enumerate(groups):
        beams, counts = pulse_pairs(xyz, tt, rn, scan_angle=None if np.all(np.isnan(sa)) else sa,
                                    min_separation=float(o["min_separation"])) if tt.size else \
            (Beams(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)),
             {"multiple": 0, "used": 0})
        counts["pulses"] = n_pulses
        t = np.array([tmin, tmax])
        if beams.n < int(o["min_pulses"]):
            raise InputError(f"{name} ({t.min():.2f}-{t.max():.2f} s): " + _too_few(beams.n, counts, o))
        # integer epoch numbers: np.arange on 3e8 s values drifts by microseconds
        k0, k1 = int(np.floor(t.min() / rate)), int(np.ceil(t.max() / rate))
        ep = np.arange(k0, max(k1, k0 + 1) + 1) * rate
        ep = ep[(ep <= t.max() + rate) & (ep >= t.min() - rate)]
        fit = fit_line(beams, t_range=(ep[0], ep[-1]), counts=counts, **{kk: o[kk] for kk in DEFAULTS})
        xyz = fit.position(ep)
        sig = fit.sigma(ep)
        tb = np.sort(beams.time[fit.inlier])
        half = 0.5 * float(o["knot_spacing"])
        npul = np.searchsorted(tb, ep + half) - np.searchsorted(tb, ep - half)
        head = pitch = None
        if o["attitude"]:
            head, pitch = _scan_plane_attitude(fit, ep, half, o)
        parts.append((ep, xyz, sig, npul, head, pitch))
        fits.append(fit)
        lines.append({"name": name, "point_source_id": pid, "gps_time": [float(t.min()), float(t.max())],
                      "pulses": counts["pulses"], "multiple_return_pulses": counts["multiple"],
                      "pulses_used": int(fit.inlier.sum()), "pulses_rejected": int((~fit.inlier).sum()),
                      "beam_miss_rms_m": fit.miss_rms, "sigma0": fit.sigma0,
                      "sigma_lateral_m": fit.sigma_lateral,
                      "sigma_3d_median_m": float(np.median(np.sqrt((sig ** 2).sum(axis=1))))})
        log.info("%s: %d of %d multiple-return pulses used, median 3-D sigma %.3f m", name,
                 lines[-1]["pulses_used"], counts["multiple"], lines[-1]["sigma_3d_median_m"])
        tick(progress, (k + 1) / len(groups), f"{name}: rebuilt")
    # attitude columns only when every line could give some; gaps filled from neighbours
    have_att = bool(o["attitude"]) and all(p[4] is not None and np.isfinite(p[4]).any() for p in parts)
    if have_att:
        filled = []
        for ep, _x, _s, _n, h, p in parts:
            ok = np.isfinite(h)
            hu = np.unwrap(h[ok])
            filled.append((np.interp(ep, ep[ok], hu), np.interp(ep, ep[ok], p[ok])))
    order = np.argsort([p[0][0] for p in parts])
    for a, b in zip(order[:-1], order[1:]):
        if parts[b][0][0] < parts[a][0][-1] - 1e-6:
            raise InputError(f"flight lines {lines[a]['name']} and {lines[b]['name']} overlap in time "
                             f"({parts[b][0][0]:.1f}-{parts[a][0][-1]:.1f} s): one trajectory cannot hold both; "
                             "give them the same point source id if they are one line, or rebuild them "
                             "separately")
    cat = lambda j: np.concatenate([parts[i][j] for i in order])  # noqa: E731
    time = cat(0)
    keep = np.concatenate([[True], np.diff(time) > 1e-9])
    head = pitch = None
    if have_att:
        head = np.concatenate([filled[i][0] for i in order])[keep]
        head = (head + np.pi) % (2 * np.pi) - np.pi
        pitch = np.concatenate([filled[i][1] for i in order])[keep]
    crs = next((s.crs for s in strips if s.crs is not None), None)
    return RebuiltTrajectory(time=time[keep], xyz=cat(1)[keep], sigma=cat(2)[keep],
                             pulses=cat(3)[keep], heading=head, pitch=pitch,
                             lines=[lines[i] for i in order], fits=[fits[i] for i in order], crs=crs,
                             options=o)


def read_rebuild_metadata(path) -> Optional[dict]:
    """The JSON summary of a rebuilt trajectory CSV, or None for any other trajectory file."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
    except OSError:
        return None
    if not head.startswith(MARKER.encode()):
        return None
    for line in head.decode(errors="replace").splitlines()[1:3]:
        if line.startswith(META_PREFIX):
            try:
                return json.loads(line[len(META_PREFIX):])
            except json.JSONDecodeError:
                return {"method": "rebuilt from multiple returns (summary unreadable)"}
    return {"method": "rebuilt from multiple returns"}


def rebuild_note(meta: dict) -> str:
    """One line for reports: the trajectory was rebuilt, from how many pulses, how well."""
    lines = meta.get("lines") or []
    sig = meta.get("sigma_3d_median_m")
    return (f"the trajectory was rebuilt from multiple-return pulses ({meta.get('pulses_used', '?')} pulses "
            f"over {len(lines)} flight line(s), median 3-D position sigma "
            f"{'?' if sig is None else f'{sig:.3f}'} m; docs/trajectory-rebuild.md), not delivered by the "
            "GNSS/INS")


def rebuild_to_file(strips, path, progress=None, **options) -> RebuiltTrajectory:
    """:func:`rebuild_trajectory` and write the CSV (atomically; nothing on failure).

    The one call the adapters (CLI, PDAL stage, QGIS algorithm) make.
    """
    res = rebuild_trajectory(strips, progress=progress, **options)
    res.save(path)
    return res
