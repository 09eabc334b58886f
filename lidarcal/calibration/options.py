"""Calibration options (``DEFAULTS``), their checks, and the GNSS/INS error model options.

Every option is documented in docs/calibration.md (*How it works*, *Decisions where the paper
is silent*, *Honest sigmas*).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from ..biasmodel import PARAM_NAMES
from ..errors import InputError

M = len(PARAM_NAMES)


def _default_workers() -> int:
    """The cores this process may use, at least 2 and at most 8 (the tile tasks' results do not
    depend on the number of workers; docs/scale.md, *Local worker processes*)."""
    import os

    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 2
    return int(min(8, max(2, n)))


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
    "workers": _default_workers(),  # tile tasks in parallel on this machine (2-8: its cores)
    "engine": "auto",            # 'auto' | 'processes' | 'threads' (calibration/processes.py; docs/scale.md)
    "seed": 0,
    "min_visibility": 1e-3,
    "max_condition": 1e6,
    "min_beta_spread_deg": 3.0,  # dS needs well-spread scan angles (Habib 2.2 remark 8)
    "corr_warn": 0.9,
    "last_returns": True,        # correspondences on last returns only
    "exclude_classes": (4, 5, 7, 18),  # LAS medium/high vegetation and noise
    "nuisance": True,            # per-strip trajectory errors as nuisance parameters (honest sigmas)
    "strip_adjustment_seconds": 0.0,  # s, node spacing of the strip adjustment (trajectory_errors; 0: off)
    "nuisance_seconds": 3.0,     # s, node spacing of the Gauss-Markov nuisances; 0: one set per strip
    "position_tau_s": 30.0,      # s, correlation time of the GNSS position errors (first-order GM)
    "attitude_tau_s": 60.0,      # s, correlation time of the INS attitude errors
    "attitude_sigma_deg": (0.0025, 0.0025, 0.005),  # roll, pitch, heading (POS AV 610 class)
    "position_sigma_m": (0.02, 0.02, 0.03),         # E, N, U nuisance priors; 0 = not a nuisance
    "vertical_nuisance": True,   # per-strip vertical shift nuisance ('auto': only without control)
    "dr_from_strips": False,     # Habib 2.2 remark 2: strips barely see dr; take it from control
    "vertical_sigma_m": 0.03,    # without it: GNSS vertical error per strip, added to dr/dZ
    "consider_sigma": {"dZ": 0.01, "dr": 0.10},  # a-priori sigmas of parameters held fixed
    "guard_sigma": 1.0,
    "switch_to_plain": False,    # fall back to nuisance=False where the error model fails (core.py)
    "switch_sigma": 2.0,         # ... a bias moved by more than this from the plain solution
    "switch_variance_factor": 9.0,  # nuisances this far above their prior reject it ('auto'; switch_to_plain)
    "switch_max_sigma": 5.0,     # ... but not when the plain solution is farther than this          # warn where the nuisances move a bias > this many sigma from plain
    "error_model": "auto",       # 'auto' | 'prior' | 'estimate' (REML from the data, error_model.py; docs)
    "error_model_iteration": 1,  # iteration (0-based) whose normal equations estimate the model
    "error_model_fit": "tau",    # 'tau': correlation times (sigmas: the priors); 'all': sigmas too; 'auto'
    "error_model_seconds": 0.5,  # s, finest node spacing of the estimation layout
    "error_model_min_gain": 10.0,  # 2 delta log L_R the estimate must gain over the prior model
    "max_nuisance_nodes": 160,   # most nodes of all strips (dense normal matrix: 6 per node)
    "attitude_model": "auto",
    "attitude_auto_deg": 1.0,    # 'auto': full attitude when a strip's crab or pitch exceeds this    # 'auto' | 'full' | 'quasi': bias partials (calibration/attitude.py)
}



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
    if opts["error_model"] not in ("auto", "estimate", "prior"):
        raise InputError("error_model must be 'auto' (the --gnss-*/--ins-* figures unless the data reject "
                         "them, then estimated), 'estimate' (from the data, the figures as priors) or "
                         "'prior' (the figures as they are)")
    if opts["error_model_fit"] not in ("tau", "all", "auto"):
        raise InputError("error_model_fit must be 'tau' (correlation times), 'all' (sigmas too) or 'auto'")
    if not int(opts["max_nuisance_nodes"]) >= 2 or not float(opts["error_model_seconds"]) > 0:
        raise InputError("max_nuisance_nodes must be at least 2 and error_model_seconds positive")
    if opts["engine"] not in ("auto", "processes", "threads"):
        raise InputError("engine must be 'auto' (worker processes where fork is available, else threads), "
                         "'processes' or 'threads'")
    if opts["normal"] not in ("plane", "triangle"):
        raise InputError("normal must be 'plane' or 'triangle'")
    for key in ("max_distance", "max_edge", "tile_size", "cluster_seconds", "dt", "position_tau_s",
                "attitude_tau_s"):
        if not float(opts[key]) > 0:
            raise InputError(f"option {key} must be positive (got {opts[key]})")
    try:
        sa = float(opts["strip_adjustment_seconds"] or 0.0)
    except (TypeError, ValueError):
        sa = float("nan")
    if not (np.isfinite(sa) and sa >= 0):
        raise InputError(f"option strip_adjustment_seconds must be a number of seconds >= 0 (0: off), "
                         f"got {opts['strip_adjustment_seconds']!r}")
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
