"""Quasi-rigorous LiDAR system calibration (Habib Section 2, steps 1-7) and reconstruction (Eq. 13).

``calibrate`` ties together :mod:`lidarcal.trajectory` (x, z, k, beta per point,
docs/conventions.md Section 1), :mod:`lidarcal.correspondence` (point-to-TIN-patch pairs, Habib Section 2.3.1),
:mod:`lidarcal.biasmodel` (Habib Eq. 8 design blocks) and :mod:`lidarcal.adjustment` (the
modified least squares of Habib Eq. 25, 26, 28):

1. per strip pair and per tile, pairs of S1 points with S2 TIN patches; Habib Eq. 11
   observation ``X_A - X_B = (A_A - A_B) delta`` reduced along the patch normal;
2. per control point and strip covering it, Habib Eq. 12 ``X_c - X_B = -A_B delta``;
3. the tiles' partial normal equations are added (threads), the estimable parameters are
   chosen (Habib Section 2.2 rules, then the normal matrix), the system is solved;
4. the strips are reconstructed with the estimate (Habib Eq. 13), correspondences are found
   again, and the estimate refined until the change is below ``tol`` standard deviations.

Decisions where the paper is silent are listed in docs/calibration.md; the important ones:
observations use the *biased* coordinates while correspondences are searched on the
*corrected* ones (so the estimate is always the total bias); from the second iteration on,
pairs get Tukey biweights on their normal distance (robust scale from the previous
iteration) so vegetation and changed ground fall out; the GNSS/INS trajectory errors are
nuisance parameters (``nuisance=True``): per strip six error series sampled every
``nuisance_seconds`` and interpolated linearly, with the exact precision of a first-order
Gauss-Markov process as prior (:func:`gauss_markov_precision`), so the bias sigmas include
them; each reported sigma is the larger of the augmented model's and a cluster-robust one over
blocks of ``cluster_seconds``, plus the "consider" effect of parameters held fixed
(``consider_sigma``); the range bias is estimated from the control only
(``dr_from_strips=False``) but its effect on the strip pairs is carried at the current
estimate, never dropped.
"""
from __future__ import annotations

import concurrent.futures as cf
import datetime as _dt
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
from scipy.spatial import cKDTree

from . import __version__
from .adjustment import (NormalEquations, analyse, correlation, robust_scale, solve, tukey_weights)
from .biasmodel import ANGLE_PARAMS, ARCSEC, PARAM_NAMES, PARAM_UNITS, correction, design_matrix
from .correspondence import make_tiles, overlap_fraction, point_to_patch, tile_groups, triangulate
from .pairs import parse_pairs, relation
from .trajectory import Geometry, point_geometry
from .errors import DegenerateError, InputError
from .io.atomic import atomic_write_json
from .progress import check, tick

log = logging.getLogger(__name__)
M = len(PARAM_NAMES)

DEFAULTS = {
    "dt": 0.5,                   # s, half window of the local trajectory line (Habib step I)
    "max_distance": 1.5,         # m, point-patch normal distance threshold (Habib 2.3.1)
    "max_edge": 6.0,             # m, longest TIN edge of an acceptable patch
    "normal": "plane",           # 'plane' | 'triangle' (see lidarcal.correspondence)
    "k_plane": 8,
    "max_roughness": 0.2,        # m, RMS of the patch plane fit above which a patch is rejected
    "tilt_snr": 3.0,
    "tile_size": 40.0,           # m (small tiles: the TIN of S2 is only built where S1 points are used)
    "max_tiles_per_pair": 30,
    "tin_points": 4000,          # most S2 points in one tile's TIN (plane fits use all of them)
    "max_points_per_pair": 25_000,
    "min_overlap": 0.05,         # share of the smaller footprint for an automatic pair
    "min_pairs": 200,            # fewest accepted point-patch pairs for a strip pair to count
    "iterations": 10,
    "tol": 0.25,                 # stop when every change is below tol * sigma (honest sigmas)
    "robust": True,
    "cluster_seconds": 5.0,      # s, time blocks of the cluster-robust covariance
    "sigma_control": 0.03,       # m, a-priori precision of control heights
    "workers": 2,
    "seed": 0,
    "min_visibility": 1e-3,
    "max_condition": 1e6,
    "min_beta_spread_deg": 3.0,  # dS needs well-spread scan angles (Habib 2.2 remark 8)
    "corr_warn": 0.9,
    "last_returns": True,        # correspondences on last returns only
    "exclude_classes": (4, 5, 7, 18),  # LAS medium/high vegetation and noise
    "nuisance": True,            # per-strip trajectory errors as nuisance parameters (honest sigmas)
    "nuisance_seconds": 3.0,     # s, node spacing of the Gauss-Markov nuisances; 0: one set per strip
    "position_tau_s": 30.0,      # s, correlation time of the GNSS position errors (first-order GM)
    "attitude_tau_s": 60.0,      # s, correlation time of the INS attitude errors
    "attitude_sigma_deg": (0.0025, 0.0025, 0.005),  # roll, pitch, heading (POS AV 610 class)
    "position_sigma_m": (0.02, 0.02, 0.03),         # E, N, U nuisance priors; 0 = not a nuisance
    "vertical_nuisance": True,   # per-strip vertical shift nuisance ('auto': only without control)
    "dr_from_strips": False,     # Habib 2.2 remark 2: strips barely see dr; take it from control
    "vertical_sigma_m": 0.03,    # without it: GNSS vertical error per strip, added to dr/dZ
    "consider_sigma": {"dZ": 0.01, "dr": 0.10},  # a-priori sigmas of parameters held fixed
}


@dataclass
class CalibrationResult:
    """The outcome of :func:`calibrate`; ``save``/``load`` as ``calibration.json``.

    ``delta`` (8,) in docs/conventions.md Section 2 order and units; ``covariance`` (8, 8) honest
    (cluster-robust, zeros for fixed parameters); ``covariance_formal`` = sigma0^2 N^-1;
    ``status`` name -> 'estimated' | 'fixed'; ``reasons`` name -> why fixed.
    """

    delta: np.ndarray
    covariance: np.ndarray
    covariance_formal: np.ndarray = None
    status: Dict[str, str] = field(default_factory=dict)
    reasons: Dict[str, str] = field(default_factory=dict)
    sigma0: float = float("nan")
    q: int = 0
    m: int = 0
    iterations: int = 0
    converged: bool = False
    pairs: List[dict] = field(default_factory=list)
    control: Optional[dict] = None
    estimability: dict = field(default_factory=dict)
    warnings: List[str] = field(default_factory=list)
    options: dict = field(default_factory=dict)
    inputs: dict = field(default_factory=dict)
    history: List[List[float]] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    version: str = __version__
    trajectory_errors: List[dict] = field(default_factory=list)

    def __post_init__(self):
        self.delta = np.asarray(self.delta, float).reshape(M)
        self.covariance = np.asarray(self.covariance, float).reshape(M, M)
        if self.covariance_formal is None:
            self.covariance_formal = self.covariance.copy()
        self.covariance_formal = np.asarray(self.covariance_formal, float).reshape(M, M)
        for name in PARAM_NAMES:
            self.status.setdefault(name, "fixed")

    @property
    def sigmas(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0, None))

    @property
    def solved(self) -> List[str]:
        return [n for n in PARAM_NAMES if self.status.get(n) == "estimated"]

    @property
    def correlation(self) -> np.ndarray:
        """Correlations of the solved parameters (in ``solved`` order)."""
        idx = [PARAM_NAMES.index(n) for n in self.solved]
        return correlation(self.covariance)[np.ix_(idx, idx)]

    def value(self, name: str) -> float:
        return float(self.delta[PARAM_NAMES.index(name)])

    def to_dict(self) -> dict:
        sig = self.sigmas
        sig_f = np.sqrt(np.clip(np.diag(self.covariance_formal), 0, None))
        params = {}
        for j, name in enumerate(PARAM_NAMES):
            params[name] = {"value": float(self.delta[j]), "sigma": float(sig[j]),
                            "sigma_formal": float(sig_f[j]), "status": self.status[name],
                            "unit": PARAM_UNITS[j]}
            if name in ANGLE_PARAMS:
                params[name]["value_arcsec"] = float(self.delta[j] / ARCSEC)
                params[name]["sigma_arcsec"] = float(sig[j] / ARCSEC)
            if self.status[name] != "estimated":
                params[name]["reason"] = self.reasons.get(name, "held fixed")
        return {
            "software": "lidarcal", "version": self.version, "kind": "calibration",
            "model": "Habib et al. 2011 quasi-rigorous (Eq. 8, 25, 26, 28)",
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "parameters": params,
            "parameter_order": list(PARAM_NAMES),
            "correlation": {"names": self.solved, "matrix": self.correlation.tolist()},
            "covariance": self.covariance.tolist(),
            "covariance_formal": self.covariance_formal.tolist(),
            "sigma0": self.sigma0, "q": self.q, "m": self.m, "iterations": self.iterations,
            "converged": self.converged, "pairs": self.pairs, "control": self.control,
            "estimability": self.estimability, "warnings": self.warnings,
            "options": self.options, "inputs": self.inputs, "history": self.history,
            "timings": self.timings, "trajectory_errors": self.trajectory_errors,
        }

    def save(self, path) -> Path:
        """Write ``calibration.json`` atomically."""
        return atomic_write_json(path, self.to_dict())

    @classmethod
    def from_dict(cls, d: dict) -> "CalibrationResult":
        try:
            params = d["parameters"]
            delta = [params[n]["value"] for n in PARAM_NAMES]
            status = {n: params[n]["status"] for n in PARAM_NAMES}
            reasons = {n: params[n]["reason"] for n in PARAM_NAMES if "reason" in params[n]}
            cov = d.get("covariance") or np.diag([params[n]["sigma"] ** 2 for n in PARAM_NAMES])
        except (KeyError, TypeError) as exc:
            raise InputError(f"not a lidarcal calibration file (missing {exc}); produce one with "
                             "`lidarcal calibrate`") from exc
        # values must be finite numbers and the covariance 8 x 8 (a text value or NaN would be
        # written as INT_MIN coordinates by apply; docs/inputs-outputs.md)
        fix = "; use a calibration.json written by `lidarcal calibrate`"
        for n, v in zip(PARAM_NAMES, delta):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise InputError(f"parameter {n} of the calibration has value {v!r}, not a finite "
                                 f"number{fix}")
        for n, v in status.items():
            if v not in ("estimated", "fixed"):
                raise InputError(f"parameter {n} of the calibration has status {v!r} (estimated or "
                                 f"fixed){fix}")
        for key, mat in (("covariance", cov), ("covariance_formal", d.get("covariance_formal"))):
            if mat is None and key == "covariance_formal":
                continue
            try:
                arr = np.asarray(mat, dtype=float)
            except (TypeError, ValueError):
                raise InputError(f"the {key} of the calibration is not a matrix of numbers{fix}") from None
            if arr.shape != (M, M) or not np.all(np.isfinite(arr)):
                raise InputError(f"the {key} of the calibration must be {M} x {M} finite numbers "
                                 f"(got shape {arr.shape}){fix}")
        return cls(delta=delta, covariance=cov, covariance_formal=d.get("covariance_formal"),
                   status=status, reasons=reasons, sigma0=d.get("sigma0", float("nan")),
                   q=d.get("q", 0), m=d.get("m", 0), iterations=d.get("iterations", 0),
                   converged=d.get("converged", False), pairs=d.get("pairs", []),
                   control=d.get("control"), estimability=d.get("estimability", {}),
                   warnings=d.get("warnings", []), options=d.get("options", {}),
                   inputs=d.get("inputs", {}), history=d.get("history", []),
                   timings=d.get("timings", {}), version=d.get("version", "?"),
                   trajectory_errors=d.get("trajectory_errors", []))

    @classmethod
    def load(cls, path) -> "CalibrationResult":
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path} does not exist; run `lidarcal calibrate ... --out {path.name}` first")
        try:
            d = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{path} is not valid JSON ({exc}); use a calibration.json written by "
                             "`lidarcal calibrate`") from exc
        if not isinstance(d, dict):
            raise InputError(f"{path} is not a lidarcal calibration file (a JSON object written by "
                             "`lidarcal calibrate`)")
        return cls.from_dict(d)


# --------------------------------------------------------------------------------------------
def fast_geometry(xyz, t, trajectory, dt: float = 0.5, step: float = 0.01, time_system=None,
                  check: bool = True):
    """Conventions Section 1 geometry for many points; kept for compatibility, it is
    :func:`lidarcal.trajectory.point_geometry` (which fits the local lines once per trajectory
    sample and interpolates their heading). ``step`` is ignored."""
    return point_geometry(xyz, t, trajectory, dt=dt, check=check, time_system=time_system)


def trajectory_error_at(result: CalibrationResult, t, max_gap_s: float = 30.0) -> np.ndarray:
    """The estimated GNSS/INS errors (N, 6: shift E, N, U in m; pitch, roll, heading in rad) at
    GPS times ``t``, interpolated linearly between the nuisance nodes.

    Each point takes the calibrated strip whose node span is nearest in time (so a file
    holding several flight lines is handled point by point); beyond the span's ends, where
    the strip had no correspondences, the end values are held. Decision: up to ``max_gap_s``
    (30 s, about the GNSS correlation time) from a span; farther the estimate says nothing.
    Raises :class:`InputError` for points farther from every span (the calibration was made
    with ``nuisance=False``, or the points belong to another flight).
    """
    t = np.asarray(t, float).reshape(-1)
    entries = list(result.trajectory_errors or [])
    if entries and t.size:
        spans = np.array([[float(e["t0"]), float(e["t0"]) + float(e["step"]) * (int(e["nodes"]) - 1)]
                          for e in entries])
        dist = np.maximum(np.maximum(spans[None, :, 0] - t[:, None], t[:, None] - spans[None, :, 1]), 0.0)
        owner = np.argmin(dist, axis=1)
        far = dist[np.arange(t.size), owner] > max_gap_s
    else:
        owner = np.zeros(t.size, np.int64)
        far = np.ones(t.size, bool)
    if far.any():
        raise InputError(f"the calibration holds no GNSS/INS error estimate for {int(far.sum())} of "
                         f"{t.size} points (their GPS times lie more than {max_gap_s:g} s from every "
                         "calibrated strip); it needs the calibration of these very strips made with "
                         "nuisance=True (the default), or apply without --trajectory-errors")
    out = np.zeros((t.size, 6))
    for i, e in enumerate(entries):
        sel = owner == i
        if not sel.any():
            continue
        v = np.asarray(e["values"], float).reshape(-1, 6)
        k, t0, step = v.shape[0], float(e["t0"]), float(e["step"])
        if k == 1 or step <= 0:
            out[sel] = v[0]
            continue
        f = np.clip((t[sel] - t0) / step, 0.0, k - 1.0)
        jj = np.minimum(np.floor(f).astype(np.int64), k - 2)
        w = (f - jj)[:, None]
        out[sel] = v[jj] * (1.0 - w) + v[jj + 1] * w
    return out


def apply_calibration(strip, trajectory, result: CalibrationResult, dt: Optional[float] = None,
                      return_geometry: bool = False, workers: int = 2, chunk: int = 250_000,
                      trajectory_errors: bool = False):
    """Habib Eq. 13 on every point of ``strip``: returns ``(xyz_corrected (N,3), correction (N,3))``
    (and the per-point :class:`lidarcal.trajectory.Geometry` when ``return_geometry``).

    ``correction = A(x, z, k, beta) @ delta_hat`` with x, z, k, beta from the trajectory
    (docs/conventions.md Section 1, :func:`fast_geometry`); ``xyz_corrected = xyz - correction``.
    The points are processed in chunks of ``chunk`` on ``workers`` threads (numpy releases the
    GIL; the result does not depend on either).

    ``trajectory_errors``: also remove the GNSS/INS errors the calibration estimated for this
    strip (its nuisance parameters, :func:`trajectory_error_at`): a ground shift plus the
    attitude errors through the boresight columns of Eq. 8, i.e. the strip adjustment of the
    same model. Decision: off by default, because these are estimates of one flight's errors
    (valid for the strips calibrated, not for other flights) and only their strip-to-strip
    differences are well determined. The strip is not modified. Raises
    :class:`lidarcal.errors.TimeSpanError` when the trajectory does not cover the points or
    the time systems differ.
    """
    if dt is None:
        dt = float(result.options.get("dt", DEFAULTS["dt"]))
    xyz_in, t = strip.xyz, strip.require_time()
    trajectory.check_covers(t, time_system=strip.time_system)
    trajectory._sample_lines(dt)            # the local lines, fitted once before the threads
    n = xyz_in.shape[0]
    out = np.empty((n, 3))
    corr = np.empty((n, 3))
    geoms = {}

    if trajectory_errors:
        trajectory_error_at(result, t[:: max(1, n // 10_000)])   # refuse early, before any work

    def _part(a):
        b = min(a + chunk, n)
        g = point_geometry(xyz_in[a:b], t[a:b], trajectory, dt=dt, check=False)
        c = correction(g, result.delta)
        if trajectory_errors:
            e = trajectory_error_at(result, t[a:b])
            ang = np.zeros((b - a, M))
            ang[:, 3:6] = e[:, 3:6]          # pitch, roll, heading act like dw, dphi, dk
            c = c + e[:, :3] + correction(g, ang)
        corr[a:b] = c
        np.subtract(xyz_in[a:b], c, out=out[a:b])
        if return_geometry:
            geoms[a] = g

    starts = range(0, n, max(1, int(chunk)))
    if workers > 1 and n > chunk:
        with cf.ThreadPoolExecutor(max_workers=int(workers)) as ex:
            list(ex.map(_part, starts))
    else:
        for a in starts:
            _part(a)
    if return_geometry:
        geom = Geometry.concatenate(geoms[a] for a in sorted(geoms)) if geoms else \
            point_geometry(xyz_in, t, trajectory, dt=dt, check=False)
        return out, corr, geom
    return out, corr


# --------------------------------------------------------------------------------------------
NUISANCE_NAMES = ("shift_X", "shift_Y", "shift_Z", "pitch", "roll", "heading")
_NUI_COLS = (3, 4, 5)  # design columns dw, dphi, dk: a strip's attitude error acts like them


@dataclass
class _StripData:
    """A strip reduced to the points the calibration uses (``used``: sorted indices)."""

    name: str
    xyz: np.ndarray      # (n_used, 3) biased coordinates
    t: np.ndarray
    geom: object         # Geometry of the used points
    heading: float       # circular mean of k
    used: np.ndarray
    node: Optional[np.ndarray] = None   # global nuisance node before every used point
    node1: Optional[np.ndarray] = None  # and after it (the same for one node per strip)
    frac: Optional[np.ndarray] = None   # linear interpolation weight of ``node1``

    def local(self, gidx):
        return np.searchsorted(self.used, gidx)


@dataclass
class _Pair:
    a: int
    b: int
    name: str
    relation: str      # 'opposite' | 'same' | 'crossing'
    tiles: list


class _TileCache:
    """TIN and kd-tree of one tile's S2 points, built once and reused by every iteration.

    The TIN is built on S2's *biased* coordinates; each iteration S1's points are carried into
    that frame (``X_A - A_A delta + c_B``, with ``c_B`` the S2 correction ``A_B delta`` fitted
    as a linear function of X, Y, Z over the tile, exact to about a millimetre because the
    correction field is smooth), so triangulation and plane fits need not be redone.
    """

    def __init__(self):
        self.tin = None
        self.tree = None
        self.tin_idx = None
        self.tree2 = None   # 2D kd-tree (control: carrying the control into the strip's frame)

    def build(self, surf, tin_idx=None) -> bool:
        """Build (once) the TIN of ``surf[tin_idx]`` and the kd-tree of ``surf``; False when
        the points cannot be triangulated (collinear or too few)."""
        if self.tin is None:
            from scipy.spatial import QhullError

            self.tin_idx = np.arange(surf.shape[0]) if tin_idx is None else tin_idx
            try:
                self.tin = triangulate(surf[self.tin_idx, :2])
            except (QhullError, ValueError):
                self.tin = False
            self.tree = cKDTree(surf)
        return self.tin is not False


def error_model_options(gnss_sigma_h=None, gnss_sigma_v=None, gnss_tau_s=None,
                        ins_sigma_rp_arcsec=None, ins_sigma_heading_arcsec=None,
                        ins_tau_s=None) -> dict:
    """Calibration options of the GNSS/INS error model from the figures of a trajectory
    processing report: position sigmas (m), attitude sigmas (arc-seconds: roll/pitch and
    heading), correlation times (s). A pair left at None keeps the defaults (``DEFAULTS``)."""
    out = {}
    if gnss_sigma_h is not None or gnss_sigma_v is not None:
        d = DEFAULTS["position_sigma_m"]
        h = d[0] if gnss_sigma_h is None else float(gnss_sigma_h)
        v = d[2] if gnss_sigma_v is None else float(gnss_sigma_v)
        out["position_sigma_m"] = (h, h, v)
    if ins_sigma_rp_arcsec is not None or ins_sigma_heading_arcsec is not None:
        d = DEFAULTS["attitude_sigma_deg"]
        rp = d[0] if ins_sigma_rp_arcsec is None else float(ins_sigma_rp_arcsec) / 3600.0
        hd = d[2] if ins_sigma_heading_arcsec is None else float(ins_sigma_heading_arcsec) / 3600.0
        out["attitude_sigma_deg"] = (rp, rp, hd)
    if gnss_tau_s is not None:
        out["position_tau_s"] = float(gnss_tau_s)
    if ins_tau_s is not None:
        out["attitude_tau_s"] = float(ins_tau_s)
    return out


def _select_params(params) -> Optional[np.ndarray]:
    if params is None:
        return None
    names = params.split(",") if isinstance(params, str) else list(params)
    names = [n.strip() for n in names if n.strip()]
    bad = [n for n in names if n not in PARAM_NAMES]
    if bad:
        raise InputError(f"unknown parameter(s) {bad}; choose from {', '.join(PARAM_NAMES)}")
    if not names:
        raise InputError("--params lists no parameter")
    return np.array([n in names for n in PARAM_NAMES])


def _options(options: dict) -> dict:
    unknown = sorted(set(options) - set(DEFAULTS))
    if unknown:
        raise InputError(f"unknown calibration option(s) {unknown}; known: {', '.join(sorted(DEFAULTS))}")
    opts = dict(DEFAULTS)
    opts.update(options)
    if opts["normal"] not in ("plane", "triangle"):
        raise InputError("normal must be 'plane' or 'triangle'")
    for key in ("max_distance", "max_edge", "tile_size", "cluster_seconds", "dt", "position_tau_s",
                "attitude_tau_s"):
        if not float(opts[key]) > 0:
            raise InputError(f"option {key} must be positive (got {opts[key]})")
    opts["attitude_sigma_deg"] = [float(v) for v in opts["attitude_sigma_deg"]]
    opts["exclude_classes"] = [int(v) for v in (opts["exclude_classes"] or ())]
    opts["position_sigma_m"] = [float(v) for v in opts["position_sigma_m"]]
    cs = opts["consider_sigma"] or {}
    if not isinstance(cs, dict) or any(k not in PARAM_NAMES for k in cs) or any(
            not float(v) >= 0 for v in cs.values()):
        raise InputError("consider_sigma must map parameter names (dX ... dS) to a-priori sigmas >= 0 "
                         "(m, rad, unitless), e.g. {'dZ': 0.02, 'dr': 0.1}")
    opts["consider_sigma"] = {k: float(v) for k, v in cs.items()}
    if len(opts["attitude_sigma_deg"]) != 3 or len(opts["position_sigma_m"]) != 3 or min(
            opts["attitude_sigma_deg"]) <= 0 or min(opts["position_sigma_m"]) < 0:
        raise InputError("attitude_sigma_deg needs three positive values and position_sigma_m three "
                         "values >= 0 (0: no nuisance for that axis)")
    return opts


def _linear_field(xyz, values):
    """Least-squares fit ``values ~ c0 + C (xyz - mean)``; returns a function of xyz."""
    mu = xyz.mean(axis=0)
    X = np.column_stack([np.ones(xyz.shape[0]), xyz - mu])
    coef, *_ = np.linalg.lstsq(X, values, rcond=None)
    return lambda p: np.column_stack([np.ones(p.shape[0]), p - mu]) @ coef


def _control_field(surf, corr, ctrl_xyz, delta, cache=None, k: int = 16):
    """The strip's correction at each control point: mean of its ``k`` nearest strip points'
    (the correction field is smooth, so this is exact to well under a millimetre)."""
    if not np.any(delta):
        return 0.0
    tree = getattr(cache, "tree2", None)
    if tree is None:
        tree = cKDTree(surf[:, :2])
        if cache is not None:
            cache.tree2 = tree
    k = min(k, surf.shape[0])
    _, nn = tree.query(ctrl_xyz[:, :2], k=k)
    nn = nn.reshape(ctrl_xyz.shape[0], k)
    return corr[nn].mean(axis=1)


def _search_opts(opts):
    return dict(max_distance=opts["max_distance"], max_edge=opts["max_edge"], normal=opts["normal"],
                k_plane=opts["k_plane"], max_roughness=opts["max_roughness"], tilt_snr=opts["tilt_snr"])


def _nuisance_block(d: "_StripData", rows, normal, gs, sign, n_nui):
    """Sparse nuisance columns of pairs on strip ``d`` (``rows``: local indices of its points).

    The strip's trajectory errors are sampled at nodes and interpolated linearly in time
    (weights ``1 - frac`` and ``frac``); per node six columns: ground shift E, N, U (the patch
    normal) and pitch, roll, heading (``A^T n`` of dw, dphi, dk: an INS attitude error moves a
    point like a boresight error at that instant)."""
    import scipy.sparse as sp

    nrow = normal.shape[0]
    eff = np.column_stack([normal, gs[:, _NUI_COLS[0]], gs[:, _NUI_COLS[1]], gs[:, _NUI_COLS[2]]]) * sign
    f1 = d.frac[rows]
    r = np.repeat(np.arange(nrow), 6)
    c = np.arange(6)
    m0 = sp.csr_matrix(((eff * (1.0 - f1)[:, None]).ravel(),
                        (r, (6 * d.node[rows][:, None] + c).ravel())), shape=(nrow, n_nui))
    m1 = sp.csr_matrix(((eff * f1[:, None]).ravel(),
                        (r, (6 * d.node1[rows][:, None] + c).ravel())), shape=(nrow, n_nui))
    return m0 + m1


def _with_nuisances(g, blocks):
    import scipy.sparse as sp

    nui = blocks[0]
    for b in blocks[1:]:
        nui = nui + b
    return sp.hstack([sp.csr_matrix(g), nui], format="csr")


def gauss_markov_precision(n_nodes: int, step: float, sigma: float, tau: float) -> np.ndarray:
    """Precision matrix of a stationary first-order Gauss-Markov process (standard deviation
    ``sigma``, correlation time ``tau``) sampled at ``n_nodes`` nodes ``step`` apart:
    ``x_1 ~ N(0, sigma^2)``, ``x_{i+1} = rho x_i + w``, ``rho = exp(-step / tau)``,
    ``w ~ N(0, sigma^2 (1 - rho^2))``: tridiagonal, its inverse is ``sigma^2 rho^|i-j|``."""
    Q = np.zeros((n_nodes, n_nodes))
    if n_nodes == 1 or step <= 0:
        Q[:] = 1.0 / sigma ** 2 if n_nodes == 1 else 0.0
        return Q
    rho = float(np.exp(-step / tau))
    c = 1.0 / (sigma ** 2 * (1.0 - rho ** 2))
    i = np.arange(n_nodes)
    Q[i, i] = c * (1.0 + rho ** 2)
    Q[0, 0] = Q[-1, -1] = c
    Q[i[:-1], i[1:]] = Q[i[1:], i[:-1]] = -c * rho
    return Q


def _pair_tile_task(sa: _StripData, sb: _StripData, ca, cb, tile, cache: _TileCache, group,
                    delta, scale, iteration, opts, P, n_strips, ia_strip, ib_strip, xfull):
    """One independent task: correspondences in one tile of one strip pair -> partial sums.

    ``ca``, ``cb``: current corrections ``A delta`` of the used points of S1 and S2.
    """
    la = sa.local(tile.idx_a)
    lb = sb.local(tile.idx_b)
    surf = sb.xyz[lb]
    if cache.tin is None:
        # TIN on at most tin_points of S2 (about 4 per S1 point), plane fits on all of them
        cap = max(int(opts["tin_points"]), 4 * la.size)
        tin_idx = None
        if lb.size > cap:
            r = np.random.default_rng(abs(hash(tile.key)) % (2 ** 32))
            tin_idx = np.sort(r.choice(lb.size, cap, replace=False))
        cache.build(surf, tin_idx)
    if cache.tin is False:
        return None
    field_b = _linear_field(surf, cb[lb]) if np.any(delta) else (lambda p: 0.0)
    pa_b = sa.xyz[la]
    search = pa_b - ca[la] + field_b(pa_b)   # S1 corrected, carried into S2's biased frame
    cor = point_to_patch(search, surf[cache.tin_idx], tin=cache.tin, tree=cache.tree,
                         plane_surface=surf if opts["normal"] == "plane" else None, **_search_opts(opts))
    ia = la[cor.idx_a]
    ib = lb[cache.tin_idx[cor.idx_b]]
    ga, gb = sa.geom, sb.geom
    AA = design_matrix(ga.x[ia], ga.z[ia], ga.k[ia], ga.beta[ia])
    AB = design_matrix(gb.x[ib], gb.z[ib], gb.k[ib], gb.beta[ib])
    gA = np.einsum("nij,ni->nj", AA, cor.normal)
    gB = np.einsum("nij,ni->nj", AB, cor.normal)
    g = gA - gB                                                     # Habib Eq. 11, along n
    l = np.einsum("ni,ni->n", sa.xyz[ia] - cor.anchor, cor.normal)  # biased discrepancy along n
    a_full = g.copy()
    if not opts["dr_from_strips"]:
        # The range bias is estimated from the control only, but its effect on the strip
        # discrepancies (sin/cos of beta differ between the strips) is real: it is moved to the
        # observation side at the current (control-determined) estimate instead of being
        # dropped, which would leak it into dS (dS error ~ dr / 2|z|) and from there into dY, dw.
        l = l - g[:, 6] * delta[6]
        g[:, 6] = 0.0
    if P > M:
        g = _with_nuisances(g, [_nuisance_block(sa, ia, cor.normal, gA, 1.0, P - M),
                                _nuisance_block(sb, ib, cor.normal, gB, -1.0, P - M)])
    cluster = np.floor(sa.t[ia] / opts["cluster_seconds"]).astype(np.int64)
    resid = l - g @ xfull                    # residual with biases and strip errors removed
    w = np.full(l.size, 1.0 / scale ** 2)
    if opts["robust"] and iteration > 0 and resid.size:
        w *= tukey_weights(resid - np.median(resid), scale)
    a2 = ((AA - AB) ** 2).sum(axis=1)
    if not opts["dr_from_strips"]:
        a2[:, 6] = 0.0
    ne = NormalEquations.from_pairs(g, l, w, cluster, group, a2=a2,
                                    resid=resid if P > M else None, a_full=a_full)
    return ne, resid, cor.stats, ga.beta[ia]


def _control_task(si: int, sd: _StripData, cs, ctrl_xyz, near_local, delta, scale, opts, P, n_strips,
                  xfull, cache: Optional[_TileCache] = None):
    """Habib Eq. 12 pairs of control points with the TIN patches of one strip (TIN and kd-tree
    on the strip's biased points, built once in ``cache``; the control is carried into that
    frame by the strip's local correction field, as in :class:`_TileCache`)."""
    if near_local.size < 3:
        return None
    surf = sd.xyz[near_local]
    cache = cache if cache is not None else _TileCache()
    if not cache.build(surf):
        return None
    cor = point_to_patch(ctrl_xyz + _control_field(surf, cs[near_local], ctrl_xyz, delta, cache), surf,
                         tin=cache.tin, tree=cache.tree, **_search_opts(opts))
    if cor.n == 0:
        return None
    ib = near_local[cor.idx_b]
    gg = sd.geom
    AB = design_matrix(gg.x[ib], gg.z[ib], gg.k[ib], gg.beta[ib])
    gB = np.einsum("nij,ni->nj", AB, cor.normal)
    g = -gB                                                         # Habib Eq. 12, along n
    l = np.einsum("ni,ni->n", ctrl_xyz[cor.idx_a] - cor.anchor, cor.normal)
    w = np.full(l.size, 1.0 / (opts["sigma_control"] ** 2 + scale ** 2 / 2.0))
    if P > M:
        g = _with_nuisances(g, [_nuisance_block(sd, ib, cor.normal, gB, -1.0, P - M)])
    resid = l - g @ xfull
    return g, l, w, cor.idx_a, resid, (AB ** 2).sum(axis=1)


def _eligible(strip, opts) -> np.ndarray:
    """Indices of the points that may form correspondences: last returns only (earlier
    returns are canopy) and not in ``exclude_classes`` (LAS 4/5 vegetation, 7/18 noise), when
    the file records them. Decision: vegetation does not make planar patches."""
    keep = np.ones(strip.n, bool)
    d = strip.dims
    if opts["last_returns"] and "return_number" in d and "number_of_returns" in d:
        keep &= np.asarray(d["return_number"]) >= np.asarray(d["number_of_returns"])
    if opts["exclude_classes"] and "classification" in d:
        keep &= ~np.isin(np.asarray(d["classification"]), list(opts["exclude_classes"]))
    if keep.sum() < 0.05 * strip.n:      # nothing sensible left: do not filter
        keep[:] = True
    return np.flatnonzero(keep)


def _choose_tiles(tiles, opts, rng):
    """Spread at most ``max_tiles_per_pair`` tiles over the overlap (random, seeded) and thin S1
    inside them to about ``max_points_per_pair`` points."""
    if len(tiles) > opts["max_tiles_per_pair"]:
        pick = np.sort(rng.choice(len(tiles), size=int(opts["max_tiles_per_pair"]), replace=False))
        tiles = [tiles[i] for i in pick]
    total = sum(t.idx_a.size for t in tiles)
    frac = min(1.0, opts["max_points_per_pair"] / max(total, 1))
    if frac < 1.0:
        for t in tiles:
            keep = rng.random(t.idx_a.size) < frac
            t.idx_a = t.idx_a[keep]
    return tiles


def calibrate(strips, trajectory, control=None, pairs="auto", params=None, progress=None,
              cancel=None, **options) -> CalibrationResult:
    """Estimate the 8 biases of Habib Eq. 8 from overlapping strips (and control).

    ``strips``: list of :class:`lidarcal.io.las.Strip` (one flight line each, with GPS time);
    ``trajectory``: :class:`lidarcal.trajectory.Trajectory`; ``control``:
    :class:`lidarcal.io.control.ControlPoints` or None; ``pairs``: 'auto' or '1-2,3-4' (1-based,
    in the order of ``strips``) or a list of tuples; ``params``: names to solve (overrides the
    estimability analysis) or None; options: see ``DEFAULTS``.

    Raises :class:`DegenerateError` (one strip, no overlap, nothing estimable),
    :class:`TimeSpanError` (trajectory does not cover the points or time systems differ),
    :class:`InputError` (bad options).
    """
    from .trajectory import point_geometry

    t_start = time.perf_counter()
    opts = _options(options)
    forced = _select_params(params)
    strips = list(strips)
    if len(strips) == 0:
        raise InputError("no strips given; pass at least two overlapping flight lines")
    if len(strips) < 2 and control is None:
        raise DegenerateError(f"only one strip ({strips[0].name or 'strip 1'}) was given: the quasi-"
                              "rigorous calibration needs at least two overlapping strips (or one strip "
                              "with control points); if one file holds several flight lines, give them "
                              "distinct point source ids")
    tick(progress, 0.0, "checking times")
    n = len(strips)
    names = [s.name or f"strip{i + 1}" for i, s in enumerate(strips)]
    for s in strips:
        trajectory.check_covers(s.require_time(), what=f"points of {s.name or 'a strip'}",
                                time_system=s.time_system)
    rng = np.random.default_rng(opts["seed"])

    # --- strip pairs and their tiles (fixed for all iterations) ------------------------------
    given = parse_pairs(pairs, n)
    thin = [s.xyz[:: max(1, s.n // 200_000), :2] for s in strips]
    cand = given if given is not None else [(a, b) for a in range(n) for b in range(a + 1, n)]
    headings = []
    for s in strips:
        sub = np.arange(0, s.n, max(1, s.n // 20_000))
        g0 = point_geometry(s.xyz[sub], s.gps_time[sub], trajectory, dt=opts["dt"], check=False)
        headings.append(float(np.arctan2(np.sin(g0.k).mean(), np.cos(g0.k).mean())))
    pair_list: List[_Pair] = []
    skipped = []
    origin = np.min([s.xyz[:, :2].min(axis=0) for s in strips], axis=0)
    groups = {}
    elig = [_eligible(s, opts) for s in strips]

    def _groups(i):
        if i not in groups:
            g = tile_groups(strips[i].xyz[elig[i]], origin, opts["tile_size"])
            groups[i] = {k: elig[i][v] for k, v in g.items()}   # back to strip indices
        return groups[i]

    for a, b in cand:
        check(cancel)
        frac = overlap_fraction(thin[a], thin[b])
        if frac < (opts["min_overlap"] if given is None else 1e-3):
            skipped.append((a, b, frac))
            continue
        tiles = make_tiles(strips[a].xyz, strips[b].xyz, opts["tile_size"], margin=opts["max_edge"],
                           min_points=20, origin=origin, groups_a=_groups(a), groups_b=_groups(b))
        tiles = _choose_tiles(tiles, opts, rng)
        if not tiles:
            skipped.append((a, b, frac))
            continue
        pair_list.append(_Pair(a, b, f"{a + 1}&{b + 1}", relation(headings[a], headings[b]), tiles))
    if given is not None and skipped:
        txt = ", ".join(f"{a + 1}-{b + 1}" for a, b, _ in skipped)
        raise DegenerateError(f"strip pair(s) {txt} do not overlap; choose pairs that share ground "
                              "(or use --pairs auto)")
    ctrl_ok = None
    if control is not None:
        ctrl_ok = np.flatnonzero(control.has_xy & control.has_z)
        if ctrl_ok.size == 0:
            raise InputError("the control file has no point with x, y and z; vertical control needs x "
                             "and y to locate the point on the strips")
    if not pair_list and control is None:
        raise DegenerateError("no two strips overlap (" + ", ".join(
            f"{a + 1}-{b + 1}: {100 * f:.1f}%" for a, b, f in skipped) + "); the calibration needs "
            "overlapping flight lines: check that the strips belong to the same block")

    # --- the points used, and their geometry (docs/conventions.md Section 1) ---------
    t_pairs = time.perf_counter() - t_start
    tick(progress, 0.02, "geometry")
    used = [[] for _ in range(n)]
    for p in pair_list:
        for t in p.tiles:
            used[p.a].append(t.idx_a)
            used[p.b].append(t.idx_b)
    ctrl_near = [None] * n
    has_vctrl = control is not None
    if has_vctrl:
        ctrl_tree = cKDTree(control.xyz[ctrl_ok, :2])
        for i, s in enumerate(strips):
            d, _ = ctrl_tree.query(s.xyz[:, :2], distance_upper_bound=3 * opts["max_edge"])
            ctrl_near[i] = np.flatnonzero(np.isfinite(d))
            used[i].append(ctrl_near[i])
    data: List[_StripData] = []
    for i, s in enumerate(strips):
        check(cancel)
        u = np.unique(np.concatenate(used[i])) if used[i] else np.zeros(0, np.int64)
        if u.size:
            geom = fast_geometry(s.xyz[u], s.gps_time[u], trajectory, dt=opts["dt"], check=False)
        else:
            geom = point_geometry(s.xyz[:1], s.gps_time[:1], trajectory, dt=opts["dt"], check=False)
            u = np.zeros(1, np.int64)
        data.append(_StripData(names[i], s.xyz[u], s.gps_time[u], geom, headings[i], u))
    near_local = [None if ctrl_near[i] is None else data[i].local(ctrl_near[i]) for i in range(n)]

    t_geom = time.perf_counter() - t_start - t_pairs
    # --- structural rules (Habib Section 2.2) ------------------------------------------------
    rules: Dict[str, str] = {}
    cands = np.ones(M, bool)
    if not has_vctrl:
        rules["dZ"] = "needs vertical control: a lever-arm Z bias causes no strip discrepancy (Habib 2.2 remark 1)"
        rules["dr"] = "needs vertical control: a range bias causes almost no strip discrepancy (Habib 2.2 remarks 2, 7)"
    else:
        rules["dZ"] = ("not solved together with dr (almost identical effect, Habib 2.2 remark 7); the "
                       "in-situ lever arm is kept. Use --params to solve dZ instead of dr")
    rels = {p.relation for p in pair_list}
    if pair_list and rels == {"opposite"}:
        rules["dk"] = ("needs parallel strips flown in the same direction or crossing strips: for opposite "
                       "strips its effect cancels (Habib 2.2 remarks 3, 6)")
    for name in rules:
        cands[PARAM_NAMES.index(name)] = False
    if forced is not None:
        cands = forced.copy()

    # --- nuisance parameters: the trajectory errors as a Gauss-Markov process ----------------
    # Decision: GNSS/INS errors are first-order Gauss-Markov processes with correlation times of
    # tens of seconds (as POS error models and the simulator have them), independent between
    # strips (minutes of turn apart). Each strip's six errors (E, N, U shift, pitch, roll,
    # heading) are sampled at nodes at most ``nuisance_seconds`` apart and interpolated
    # linearly; their prior is the exact GM precision of the nodes (``gauss_markov_precision``),
    # so neighbouring nodes are tied together as strongly as the process ties them.
    node_dt = float(opts.get("nuisance_seconds") or 0.0)
    n_node = 0
    strip_nodes = []
    for d in data:
        t0s = float(d.t.min()) if d.t.size else 0.0
        span = (float(d.t.max()) - t0s) if d.t.size else 0.0
        k = max(2, int(np.ceil(span / node_dt)) + 1) if node_dt > 0 and span > 0 else 1
        step = span / (k - 1) if k > 1 else 0.0
        if k > 1:
            f = (d.t - t0s) / step
            j = np.clip(np.floor(f).astype(np.int64), 0, k - 2)
            d.frac = np.clip(f - j, 0.0, 1.0)
            d.node, d.node1 = n_node + j, n_node + j + 1
        else:
            d.frac = np.zeros(d.t.size)
            d.node = d.node1 = np.full(d.t.size, n_node, np.int64)
        strip_nodes.append((n_node, k, step))
        n_node += k
    P = M + (6 * n_node if opts["nuisance"] else 0)
    prior = None
    if opts["nuisance"]:
        att = np.radians(opts["attitude_sigma_deg"])        # roll, pitch, heading
        pos = np.asarray(opts["position_sigma_m"], float).copy()
        vn = opts["vertical_nuisance"]
        if vn is False or (vn == "auto" and has_vctrl):
            pos[2] = 0.0
        sig = np.concatenate([pos, [att[1], att[0], att[2]]])  # order: shifts, pitch, roll, heading
        taus = [opts["position_tau_s"]] * 3 + [opts["attitude_tau_s"]] * 3
        prior = np.zeros((6 * n_node, 6 * n_node))
        for o, k, step in strip_nodes:
            for c in range(6):
                ix = 6 * (o + np.arange(k)) + c
                if sig[c] > 0:
                    prior[np.ix_(ix, ix)] = gauss_markov_precision(k, step, sig[c], taus[c])
                else:   # sigma 0: that error is not a nuisance (held at zero)
                    prior[ix, ix] = 1e16

    # --- consider parameters: what a parameter held fixed may be off by ----------------------
    # Decision: a fixed parameter is not known exactly (the in-situ lever arm dZ to ~1 cm; a
    # range bias without control, Habib found 0.118 m); its possible error moves the estimates
    # through the correlations (e.g. dr into dS, Habib Table 2 experiment I), which is added to
    # their covariance ("consider" parameters, adjustment._consider).
    consider = np.array([opts["consider_sigma"].get(nm, 0.0) for nm in PARAM_NAMES])

    # --- iterations ----------------------------------------------------------------------------
    delta = np.zeros(M)
    xfull = np.zeros(P)          # biases and nuisances of the last solution
    solved = None
    est = None
    scale = 0.1  # a-priori normal-distance precision (m) for the first iteration's weights
    history = []
    first_groups = None
    first_stats = {}
    caches = {(p.name, j): _TileCache() for p in pair_list for j in range(len(p.tiles))}
    ctrl_caches = [_TileCache() for _ in data]
    sol = None
    converged = False
    warnings: List[str] = []
    rel = np.array([np.inf])
    n_iter = int(opts["iterations"])
    it = 0
    t_iter = []
    for it in range(n_iter):
        t_it0 = time.perf_counter()
        check(cancel)
        corr = [correction(d.geom, delta) for d in data]  # A delta per used point (Habib Eq. 13)
        tasks = [(p, j, t) for p in pair_list for j, t in enumerate(p.tiles)]
        ne_total = NormalEquations()
        resid_all, betas = [], []
        pair_stats: Dict[str, dict] = {p.name: {} for p in pair_list}
        done = 0
        with cf.ThreadPoolExecutor(max_workers=max(1, int(opts["workers"]))) as ex:
            futs = {ex.submit(_pair_tile_task, data[p.a], data[p.b], corr[p.a], corr[p.b], t,
                              caches[(p.name, j)], p.name, delta, scale, it, opts, P, n, p.a, p.b,
                              xfull): p
                    for p, j, t in tasks}
            for fut in cf.as_completed(futs):
                check(cancel)
                out = fut.result()
                done += 1
                tick(progress, 0.05 + 0.95 * (it + done / max(len(tasks), 1)) / (n_iter + 1),
                     f"iteration {it + 1}: tile {done}/{len(tasks)}")
                if out is None:
                    continue
                ne, resid, stats, beta = out
                ne_total = ne_total + ne
                resid_all.append(resid)
                betas.append(beta)
                ps = pair_stats[futs[fut].name]
                for key, v in stats.items():
                    ps[key] = ps.get(key, 0) + v
        ctrl_info = None
        if has_vctrl:
            parts = [_control_task(si, d, corr[si], control.xyz[ctrl_ok], near_local[si], delta, scale,
                                   opts, P, n, xfull, ctrl_caches[si]) for si, d in enumerate(data)]
            parts = [q for q in parts if q is not None]
            if parts:
                import scipy.sparse as sp
                g = sp.vstack([q[0] for q in parts], format="csr") if P > M else \
                    np.concatenate([q[0] for q in parts])
                l, w, cid, cres, a2 = (np.concatenate([q[k] for q in parts]) for k in range(1, 6))
                if opts["robust"] and it > 0:
                    csc = max(robust_scale(cres), opts["sigma_control"], 0.01)
                    w = w * tukey_weights(cres - np.median(cres), csc)
                ne_total = ne_total + NormalEquations.from_pairs(
                    g, l, w, ctrl_ok[cid], "control", a2=a2, resid=cres if P > M else None)
                ctrl_info = {"points": int(np.unique(cid).size), "observations": int(l.size)}
            else:
                ctrl_info = {"points": 0, "observations": 0}
        if ne_total.q == 0:
            if not pair_list:
                raise DegenerateError("no control point lies on a strip; check the control coordinates "
                                      "and CRS against the point clouds")
            raise DegenerateError("no point-patch correspondences were found between the strips; check "
                                  "that they overlap and are in the same CRS, or raise max_distance")
        for p in pair_list:
            gs = ne_total.groups.get(p.name)
            cnt = 0 if gs is None else gs.count
            if cnt < opts["min_pairs"]:
                msg = (f"strip pair {p.name}: only {cnt} point-patch pairs (< min_pairs "
                       f"{opts['min_pairs']}); the strips barely overlap or the thresholds are too tight")
                if msg not in warnings:
                    warnings.append(msg)
                    log.warning(msg)
        if it == 0:
            first_groups = dict(ne_total.groups)
            first_stats = pair_stats
            reasons = dict(rules)
            bcat = np.concatenate(betas) if betas else np.zeros(0)
            spread = float(np.degrees(np.std(bcat))) if bcat.size else 0.0
            if forced is None and cands[7] and spread < opts["min_beta_spread_deg"]:
                cands[7] = False
                reasons["dS"] = (f"needs well-spread scan angles (std {spread:.1f} deg < "
                                 f"{opts['min_beta_spread_deg']} deg, Habib 2.2 remark 8)")
            est = analyse(ne_total, cands, min_visibility=opts["min_visibility"],
                          max_condition=opts["max_condition"], reasons=reasons,
                          forced=cands if forced is not None else ())
            solved = est.solved
            if forced is not None:
                blind = [nm for j, nm in enumerate(PARAM_NAMES)
                         if forced[j] and est.visibility[nm] < opts["min_visibility"]]
                if blind:
                    raise DegenerateError(
                        f"--params asks for {', '.join(blind)}, which these data cannot determine (the "
                        "patch normals see " + ", ".join(f"{nm}: {est.visibility[nm]:.1e}" for nm in blind)
                        + " of their effect; flat terrain or an unsuitable flight configuration); drop them "
                        "from --params or add strips over sloped terrain")
            if not solved.any():
                raise DegenerateError("no bias parameter is determinable from these strips: " + "; ".join(
                    f"{k}: {v}" for k, v in est.reasons.items()) + ". Add strips with other directions, "
                    "heights or sloped terrain, or vertical control")
        sol = solve(ne_total, solved, prior=prior, consider=consider,
                    carried=np.array([j == 6 and not opts["dr_from_strips"] for j in range(M)]))
        step = sol.delta - delta
        delta = sol.delta
        xfull = np.concatenate([delta, sol.nuisance])
        r = np.concatenate(resid_all) if resid_all else np.zeros(0)
        if r.size:
            scale = max(robust_scale(r), 0.005)
        history.append(delta.tolist())
        t_iter.append(round(time.perf_counter() - t_it0, 2))
        sig = np.sqrt(np.diag(sol.covariance))
        rel = np.abs(step[solved]) / np.maximum(sig[solved], 1e-12)
        log.info("iteration %d: delta=%s max change %.3g sigma, q=%d, scale %.4f m", it + 1,
                 np.array2string(delta, precision=6), rel.max(), sol.q, scale)
        if it >= 1 and rel.max() < opts["tol"]:
            converged = True
            break
    if not converged:
        warnings.append(f"not converged after {n_iter} iterations (last change {rel.max():.2g} sigma); "
                        "raise iterations or check the data")
    tick(progress, 1.0, "done")

    cov_final = sol.covariance.copy()
    if opts["nuisance"] and (prior is not None and prior[2, 2] > 1e15) and opts["vertical_sigma_m"] > 0:
        # the per-strip vertical GNSS errors are not nuisances: their mean over the strips acts
        # like dZ (and, cos(beta) ~ 1, like dr) and cannot be separated from them; add it
        for name in ("dZ", "dr"):
            j = PARAM_NAMES.index(name)
            if solved[j]:
                cov_final[j, j] += opts["vertical_sigma_m"] ** 2 / n
    sol.covariance = cov_final
    cor = correlation(sol.covariance)
    idx = np.flatnonzero(solved)
    for i in range(idx.size):
        for j in range(i + 1, idx.size):
            c = cor[idx[i], idx[j]]
            if abs(c) > opts["corr_warn"]:
                msg = (f"correlation {c:+.2f} between {PARAM_NAMES[idx[i]]} and {PARAM_NAMES[idx[j]]}: "
                       "their estimates are not separable with this flight configuration")
                warnings.append(msg)
                log.warning(msg)
    pairs_out = []
    for p in pair_list:
        g0 = first_groups.get(p.name)
        g1 = ne_total.groups.get(p.name)
        pairs_out.append({"pair": p.name, "strips": [data[p.a].name, data[p.b].name],
                          "relation": p.relation, "tiles": len(p.tiles),
                          "n_before": 0 if g0 is None else g0.count,
                          "rms_before": None if g0 is None else g0.rms(None),
                          "n_after": 0 if g1 is None else g1.count,
                          "rms_after": None if g1 is None else g1.rms(delta),
                          "search": dict(first_stats.get(p.name, {}))})
    control_out = None
    if has_vctrl:
        g0, g1 = first_groups.get("control"), ne_total.groups.get("control")
        control_out = dict(ctrl_info or {})
        control_out.update({"n_before": 0 if g0 is None else g0.count,
                            "rms_before": None if g0 is None else g0.rms(None),
                            "n_after": 0 if g1 is None else g1.count,
                            "rms_after": None if g1 is None else g1.rms(delta)})
    status = {name: ("estimated" if solved[j] else "fixed") for j, name in enumerate(PARAM_NAMES)}
    reasons = {k: v for k, v in est.reasons.items() if status.get(k) == "fixed"}
    for name in PARAM_NAMES:
        if status[name] == "fixed" and name not in reasons:
            reasons[name] = ("held fixed by --params" if forced is not None
                             else "held fixed: the normal matrix does not determine it in this configuration")
    estimability = {"rank": est.rank, "condition": est.condition, "visibility": est.visibility,
                    "clusters": sol.clusters, "sigma_inflation": sol.inflation.tolist(),
                    "sigma_model": sol.sigma_model.tolist(), "sigma_cluster_robust": sol.sigma_robust.tolist(),
                    "sigma_consider": sol.sigma_consider.tolist(),
                    "nuisance": bool(opts["nuisance"])}
    if opts["nuisance"]:
        nu = sol.nuisance.reshape(n_node, 6)
        estimability["strip_errors"] = {
            names[i]: dict(zip(NUISANCE_NAMES, nu[o:o + k].mean(axis=0).tolist()))
            for i, (o, k, _) in enumerate(strip_nodes)}
        estimability["nuisance_nodes"] = [k for _, k, _ in strip_nodes]
        traj_errors = [{"strip": names[i], "t0": float(data[i].t.min()) if data[i].t.size else 0.0,
                        "step": float(step), "nodes": int(k), "names": list(NUISANCE_NAMES),
                        "values": nu[o:o + k].tolist()}
                       for i, (o, k, step) in enumerate(strip_nodes)]
    else:
        traj_errors = []
    warnings.extend(est.warnings)
    opts_out = dict(opts)
    opts_out["pairs"] = pairs if isinstance(pairs, str) or pairs is None else [list(map(int, q)) for q in pairs]
    opts_out["params"] = None if forced is None else [nm for nm, f in zip(PARAM_NAMES, forced) if f]
    return CalibrationResult(
        delta=delta, covariance=sol.covariance, covariance_formal=sol.covariance_formal,
        status=status, reasons=reasons, sigma0=sol.sigma0, q=sol.q, m=sol.m, iterations=it + 1,
        converged=converged, pairs=pairs_out, control=control_out, estimability=estimability,
        warnings=warnings, options=opts_out,
        inputs={"strips": names, "points": [int(s.n) for s in strips],
                "points_used": [int(d.used.size) for d in data],
                "control_points": 0 if control is None else int(len(control))},
        trajectory_errors=traj_errors,
        history=history, timings={"calibrate_s": time.perf_counter() - t_start,
                                            "pairs_and_tiles_s": t_pairs, "geometry_s": t_geom,
                                            "iterations_s": t_iter})
