"""``calibrate``: the quasi-rigorous calibration as a sequence of named steps
(:mod:`lidarcal.calibration.steps`; Habib Section 2, steps 1-7; docs/calibration.md)."""
from __future__ import annotations

import logging
import time
from typing import List

import numpy as np

from ..adjustment import solve
from ..robust import robust_scale
from ..biasmodel import PARAM_NAMES
from ..errors import DegenerateError, InputError
from ..progress import check, tick
from .attitude import choose_model
from .error_model import estimate_error_model, node_spacing, prior_model_covariance
from .nuisance import error_model, estimated_error_model, nuisance_layout, nuisance_prior
from .options import _options, _select_params
from .result import CalibrationResult
from .strip_adjustment import with_strip_adjustment
from .steps import (Workspace, check_sums, choose_parameters, control_summary, correlation_warnings,
                    final_covariance, iteration_sums, nuisance_guard, pair_summaries,
                    plan_pairs_and_tiles, strip_geometry, structural_rules, trajectory_error_entries)

log = logging.getLogger(__name__)
M = len(PARAM_NAMES)


def _check_inputs(strips, trajectory, control):
    if len(strips) == 0:
        raise InputError("no strips given; pass at least two overlapping flight lines")
    if len(strips) < 2 and control is None:
        raise DegenerateError(f"only one strip ({strips[0].name or 'strip 1'}) was given: the quasi-"
                              "rigorous calibration needs at least two overlapping strips (or one strip "
                              "with control points); if one file holds several flight lines, give them "
                              "distinct point source ids")
    for s in strips:
        trajectory.check_covers(s.require_time(), what=f"points of {s.name or 'a strip'}",
                                time_system=s.time_system)


def calibrate(strips, trajectory, control=None, pairs="auto", params=None, progress=None,
              cancel=None, dask=None, **options) -> CalibrationResult:
    """Estimate the 8 biases of Habib Eq. 8 from overlapping strips (and control).

    ``strips``: list of :class:`lidarcal.io.las.Strip` (one flight line each, with GPS time);
    ``trajectory``: :class:`lidarcal.trajectory.Trajectory`; ``control``:
    :class:`lidarcal.io.control.ControlPoints` or None; ``pairs``: 'auto' or '1-2,3-4' (1-based,
    in the order of ``strips``) or a list of tuples; ``params``: names to solve (overrides the
    estimability analysis) or None; options: see ``DEFAULTS``.

    Raises :class:`DegenerateError` (one strip, no overlap, nothing estimable),
    :class:`TimeSpanError` (trajectory does not cover the points or time systems differ),
    :class:`InputError` (bad options).

    ``dask``: None (the tile tasks on a local thread pool), a ``dask.distributed.Client``, or a
    spec ``'local[:N]'`` / ``'tcp://host:port'`` (:func:`lidarcal.distributed.get_client`): the
    tile tasks on Dask, with the same result (docs/scale.md).
    """
    if isinstance(dask, str):
        from ..distributed import get_client

        with get_client(dask) as client:
            return calibrate(strips, trajectory, control, pairs, params, progress, cancel, dask=client, **options)
    t_start = time.perf_counter()
    opts = _options(options)
    forced = _select_params(params)
    strips = list(strips)
    tick(progress, 0.0, "checking times")
    _check_inputs(strips, trajectory, control)
    n = len(strips)
    names = [s.name or f"strip{i + 1}" for i, s in enumerate(strips)]
    rng = np.random.default_rng(opts["seed"])

    # step 1: strip pairs and their tiles (fixed for all iterations), Habib 2.3.1
    plan = plan_pairs_and_tiles(strips, trajectory, control, pairs, opts, rng, cancel)
    pair_list = plan.pairs
    t_pairs = time.perf_counter() - t_start

    # step 2: the bias model and the geometry of the points used (docs/conventions.md Section 1;
    # full attitude, NGA Eq. 3, when the trajectory carries it)
    tick(progress, 0.02, "geometry")
    model_kind, model_reason = choose_model(trajectory, opts["attitude_model"], plan.crab_deg,
                                            plan.pitch_deg, opts["attitude_auto_deg"])
    log.info("bias model: %s (%s)", model_kind, model_reason)
    data, near_local = strip_geometry(strips, trajectory, control, plan, names, opts, cancel,
                                      kind=model_kind)
    has_vctrl = control is not None
    t_geom = time.perf_counter() - t_start - t_pairs

    # step 3a: structural rules (Habib Section 2.2)
    rules, cands = structural_rules(pair_list, has_vctrl, forced)

    # step 4: nuisance parameters, the trajectory errors as Gauss-Markov series (their model
    # estimated in step 4b with error_model='estimate')
    estimate = bool(opts["nuisance"]) and opts["error_model"] == "estimate"
    strip_nodes, n_node = nuisance_layout(data, opts["nuisance_seconds"])
    P = M + (6 * n_node if opts["nuisance"] else 0)
    prior = None
    model_info = None
    if opts["nuisance"]:
        nui_sig, nui_tau = error_model(opts, has_vctrl)
        prior = nuisance_prior(strip_nodes, n_node, nui_sig, nui_tau)

    # consider parameters: what a parameter held fixed may be off by (decision: the in-situ
    # lever arm dZ to ~1 cm; a range bias without control, Habib found 0.118 m); its possible
    # error moves the estimates through the correlations (e.g. dr into dS, Habib Table 2
    # experiment I), which is added to their covariance (adjustment._consider).
    consider = np.array([opts["consider_sigma"].get(nm, 0.0) for nm in PARAM_NAMES])
    carried = np.array([j == 6 and not opts["dr_from_strips"] for j in range(M)])

    ws = Workspace(data, pair_list, opts, P,
                   control_xyz=None if not has_vctrl else control.xyz[plan.ctrl_ok],
                   ctrl_ok_ids=plan.ctrl_ok, near_local=near_local, dask=dask)

    # step 5: iterations (Habib steps 5-7)
    delta = np.zeros(M)
    xfull = np.zeros(P)          # biases and nuisances of the last solution
    solved = est = sol = None
    scale = 0.1  # a-priori normal-distance precision (m) for the first iteration's weights
    history, t_iter = [], []
    first_groups, first_stats = None, {}
    converged = False
    warnings: List[str] = []
    rel = np.array([np.inf])
    n_iter = int(opts["iterations"])
    it = 0
    sums = None
    ws0 = ws   # step 4b may replace ws; both share the worker processes
    try:
        for it in range(n_iter):
            t_it0 = time.perf_counter()
            check(cancel)
            sums = iteration_sums(ws, it, n_iter, delta, scale, xfull, progress, cancel)
            check_sums(sums, pair_list, opts, warnings)
            if it == 0:
                # step 3b: estimability on the first iteration's normal matrix (Habib 2.2)
                first_groups = dict(sums.ne.groups)
                first_stats = sums.pair_stats
                est = choose_parameters(sums.ne, sums.betas, cands, rules, forced, opts)
                solved = est.solved
            if estimate and it == min(int(opts["error_model_iteration"]), n_iter - 1):
                # step 4b: the GNSS/INS error model from this iteration (REML, error_model.py)
                ws, strip_nodes, n_node, xfull, sums, nui_sig, nui_tau, model_info = _estimate_step(
                    ws, data, strip_nodes, nui_sig, nui_tau, opts, delta, xfull, sums, solved, it, n_iter, scale,
                    progress, cancel)
                P = ws.P
                prior = nuisance_prior(strip_nodes, n_node, nui_sig, nui_tau)
            # Habib Eq. 25, 26, 28 with the nuisances and their prior
            sol = solve(sums.ne, solved, prior=prior, consider=consider, carried=carried)
            step = sol.delta - delta
            delta = sol.delta
            xfull = np.concatenate([delta, sol.nuisance])
            r = np.concatenate(sums.resid) if sums.resid else np.zeros(0)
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
    finally:
        ws.close()
        ws0.close()
    if not converged:
        warnings.append(f"not converged after {n_iter} iterations (last change {rel.max():.2g} sigma); "
                        "raise iterations or check the data")
    tick(progress, 1.0, "done")

    # step 6: the reported covariance
    sol.covariance = final_covariance(sol, prior, opts, n, solved)
    if model_info is not None and model_info.get("used") == "estimate":
        _honest_under_prior(sol, sums.ne, solved, prior, strip_nodes, error_model(opts, has_vctrl), model_info)
    warnings.extend(correlation_warnings(sol.covariance, solved, opts["corr_warn"]))
    guard = {}
    if opts["nuisance"]:
        guard = _nuisance_diagnostics(sol, strip_nodes, nui_sig, nui_tau, sums.ne, solved, delta, opts, warnings)
        _describe_model(guard["error_model"], model_info, error_model(opts, has_vctrl))
        again = _act_on_guard(guard, opts, options, sums.ne, pair_list, delta, warnings, t_start,
                              (strips, trajectory), dict(control=control, pairs=pairs, params=params,
                                                         progress=progress, cancel=cancel, dask=dask))
        if again is not None:
            return again

    # step 7: the result
    ne_total = sums.ne
    pairs_out = pair_summaries(pair_list, data, first_groups, ne_total, first_stats, delta)
    control_out = control_summary(sums.ctrl_info, first_groups, ne_total, delta) if has_vctrl else None
    res = build_result(delta, sol, est, solved, forced, opts, pairs, names, strips, data, control,
                       strip_nodes, n_node, pairs_out, control_out, warnings, it, converged, history,
                       {"kind": model_kind, "reason": model_reason}, guard,
                       {"calibrate_s": time.perf_counter() - t_start, "pairs_and_tiles_s": t_pairs,
                        "geometry_s": t_geom, "iterations_s": t_iter})
    return with_strip_adjustment(res, strips, trajectory, control, opts)   # trajectory_errors


def _honest_under_prior(sol, ne, solved, prior, strip_nodes, user, model_info) -> None:
    """Honest sigmas when the estimated error model is used: per bias the larger of the reported
    sigma and the one the estimate has if the errors follow the user's prior model instead
    (:func:`lidarcal.calibration.error_model.prior_model_covariance`); correlations kept."""
    alt = prior_model_covariance(ne, solved, prior, strip_nodes, user[0], user[1], sol.sigma0)
    s_rep = np.sqrt(np.clip(np.diag(sol.covariance), 0, None))
    s_alt = np.sqrt(np.clip(np.diag(alt), 0, None))
    s_new = np.maximum(s_rep, s_alt)
    f = np.where(s_rep > 0, s_new / np.where(s_rep > 0, s_rep, 1.0), 1.0)
    sol.covariance = sol.covariance * np.outer(f, f)
    model_info["sigma_under_prior"] = s_alt.tolist()


def _interpolate_nodes(xfull, old_nodes, new_nodes, n_new: int) -> np.ndarray:
    """Biases and nuisances of ``xfull`` with the nuisance series moved to other nodes
    (linear interpolation along each strip's time)."""
    old = np.asarray(xfull[M:], float).reshape(-1, 6)
    new = np.zeros((n_new, 6))
    for (o0, k0, h0), (o1, k1, h1) in zip(old_nodes, new_nodes):
        t_old, t_new = np.arange(k0) * h0, np.arange(k1) * h1
        for c in range(6):
            new[o1:o1 + k1, c] = np.interp(t_new, t_old, old[o0:o0 + k0, c]) if k0 > 1 else old[o0, c]
    return np.concatenate([np.asarray(xfull[:M], float), new.ravel()])


def _sums_on(ws, data, node_dt, old_nodes, xfull, opts, delta, it, n_iter, scale, progress, cancel):
    """The iteration's sums on the nuisance layout of spacing ``node_dt`` (a new workspace
    sharing the tile caches; the current nuisances interpolated to its nodes)."""
    nodes, n_node = nuisance_layout(data, node_dt)
    ws2 = Workspace(data, ws.pairs, opts, M + 6 * n_node, control_xyz=ws.control_xyz,
                    ctrl_ok_ids=ws.ctrl_ok_ids, near_local=ws.near_local, caches=ws.caches,
                    ctrl_caches=ws.ctrl_caches, pool=ws.pool)
    x2 = _interpolate_nodes(xfull, old_nodes, nodes, n_node)
    x2[:M] = delta
    return ws2, nodes, n_node, x2, iteration_sums(ws2, it, n_iter, delta, scale, x2, progress, cancel)


def _estimate_step(ws, data, strip_nodes, sig, taus, opts, delta, xfull, sums, solved, it, n_iter, scale,
                   progress, cancel):
    """Step 4b (docs/calibration.md, *The error model estimated from the data*): this
    iteration's sums on a fine layout (nodes ``error_model_seconds`` apart, within
    ``max_nuisance_nodes``), the REML choice between the prior and an estimated short-correlated
    model (:func:`lidarcal.calibration.error_model.estimate_error_model`), and the layout and
    sums that model needs. Returns the new state and ``estimability.error_model['model']``."""
    spans = [float(np.ptp(d.t)) if d.t.size else 0.0 for d in data]
    fine_dt = node_spacing([2.0 * float(opts["error_model_seconds"])] * 6, [1.0] * 6, spans, opts)
    wf, fnodes, fn, xf, fsums = _sums_on(ws, data, fine_dt, strip_nodes, xfull, opts, delta, it, n_iter,
                                         scale, progress, cancel)
    sig2, taus2, info = estimate_error_model(fsums.ne, solved, fnodes, sig, taus, opts)
    if info["used"] == "prior":
        nuisance_layout(data, opts["nuisance_seconds"])      # back to the layout of ``sums``
        info.update(node_seconds=float(max((h for _, _, h in strip_nodes), default=0.0)),
                    nodes=int(sum(k for _, k, _ in strip_nodes)))
        return ws, strip_nodes, info["nodes"], xfull, sums, sig, taus, info
    dt = node_spacing(taus2, sig2, spans, opts, floor_s=fine_dt)
    if abs(dt - fine_dt) > 1e-9:
        wf, fnodes, fn, xf, fsums = _sums_on(wf, data, dt, fnodes, xf, opts, delta, it, n_iter, scale,
                                             progress, cancel)
    info.update(node_seconds=float(max((h for _, _, h in fnodes), default=0.0)), nodes=int(fn))
    return wf, fnodes, fn, xf, fsums, sig2, taus2, info


def _nuisance_diagnostics(sol, strip_nodes, nui_sig, nui_tau, ne, solved, delta, opts, warnings) -> dict:
    """The GNSS/INS error model the nuisances show next to their prior, and the plain weighted
    solution of the same pairs (the guard, docs/calibration.md); warnings appended in place."""
    guard = {}
    seen = estimated_error_model(sol.nuisance, strip_nodes, nui_sig, nui_tau)
    guard["error_model"] = seen
    loose = [f"{k} ({v['variance_factor']:.0f}x)" for k, v in seen.items() if v["variance_factor"] > 9.0]
    if loose:
        msg = ("the estimated GNSS/INS errors exceed their prior (variance factor above 9: "
               + ", ".join(loose) + "): the nuisances take up a signal the error model does not expect "
               "(a bias they cannot be told from, or a wrong --gnss-*/--ins-* model)")
        log.warning(msg)
        warnings.append(msg)
    # guard: where the nuisance model moves a bias by more than a sigma from the plain solution
    plain, guard_warn = nuisance_guard(ne, solved, delta, sol.covariance, opts)
    guard["plain_solution"] = plain
    for w in guard_warn:
        log.warning(w)
    warnings.extend(guard_warn)
    return guard


def _describe_model(seen: dict, model_info, user) -> None:
    """``estimability.error_model``: per component the model used (sigma, tau_s), the user's
    prior (prior_sigma, prior_tau_s) and what the nuisances show; ``model``: how it was found."""
    from .nuisance import NUISANCE_NAMES

    for c, name in enumerate(NUISANCE_NAMES):
        if name not in seen:
            continue
        v = seen[name]
        unit = 1.0 if c < 3 else 180.0 * 3600.0 / np.pi
        v["sigma"], v["tau_s"] = v.pop("prior_sigma"), v.pop("prior_tau_s")
        v["prior_sigma"], v["prior_tau_s"] = float(user[0][c] * unit), float(user[1][c])
    seen["model"] = model_info or {"used": "prior", "method": "the --gnss-*/--ins-* options as given"}


def _components(seen: dict) -> dict:
    return {k: v for k, v in seen.items() if k != "model"}


def _act_on_guard(guard, opts, options, ne, pair_list, delta, warnings, t_start, data_args, call_kw):
    """What the guard does about a prior model the data reject: with ``error_model='auto'``
    (default) the calibration is made again with the model estimated from the data
    (:func:`_estimate_when_rejected`); with ``switch_to_plain`` again without nuisances
    (:func:`_switch_to_plain`). Returns that result, or None to keep this one."""
    if opts["error_model"] == "auto":
        again = _estimate_when_rejected(guard, opts, options, warnings, t_start, data_args, call_kw)
        if again is not None:
            return again
    if opts["switch_to_plain"]:
        return _switch_to_plain(guard, opts, options, ne, pair_list, delta, warnings, t_start, data_args,
                                call_kw)
    return None


def _estimate_when_rejected(guard, opts, options, warnings, t_start, data_args, call_kw):
    """``error_model='auto'`` (docs/calibration.md, *The error model estimated from the data*):
    the prior GNSS/INS model is kept while the estimated nuisances fit it (every component's
    variance factor ``x^T Q x / n`` at most ``switch_variance_factor``, 9: three sigmas); where
    the data reject it, the calibration is made again with the model estimated by REML
    (``error_model='estimate'``) and says why. Returns that result or None."""
    comps = _components(guard["error_model"])
    vf = {k: float(v["variance_factor"]) for k, v in comps.items()}
    worst = max(vf, key=vf.get) if vf else None
    limit = float(opts["switch_variance_factor"])
    model = guard["error_model"].setdefault("model", {"used": "prior"})
    if worst is None or not vf[worst] > limit:
        model["reason"] = (f"auto: the nuisances fit the prior model (largest variance factor "
                           f"{vf.get(worst, 0.0):.1f} <= {limit:g})")
        return None
    why = (f"the GNSS/INS prior model does not fit this flight (the estimated {worst} errors have "
           f"variance factor {vf[worst]:.0f} > {limit:g} under it): calibrated again with the error "
           "model estimated from the data (error_model='estimate')")
    log.warning(why)
    again = dict(options)
    again.update(error_model="estimate")
    res = calibrate(*data_args, **call_kw, **again)
    res.warnings = [why] + res.warnings
    em = res.estimability.setdefault("error_model", {}).setdefault("model", {})
    em["reason"] = "auto: " + why + (f"; {em['reason']}" if em.get("reason") else "")
    em["rejected_prior"] = {"variance_factor": vf}
    res.options["error_model"] = "auto"
    res.timings["calibrate_s"] = time.perf_counter() - t_start
    return res


def _switch_to_plain(guard, opts, options, ne, pair_list, delta, warnings, t_start, data_args, call_kw):
    """The guard, acting: where the nuisances both exceed their prior and move a bias far from
    the plain solution, the error model does not fit this flight (short-correlated GNSS/INS
    errors, docs/calibration.md *Robustness matrix*): calibrate again without nuisances and
    return that result, or None to keep the nuisance solution."""
    moved = [k for k, v in guard["plain_solution"].items() if abs(v["shift_sigma"]) > opts["switch_sigma"]]
    vf = max((v["variance_factor"] for v in _components(guard["error_model"]).values()), default=0.0)
    far = max((abs(v["shift_sigma"]) for v in guard["plain_solution"].values()), default=0.0)
    if not (moved and vf > opts["switch_variance_factor"]):
        return None
    # decision: a plain solution more than switch_max_sigma (5) from the nuisance one lies
    # in a direction the strips do not determine without the error model (weak plans:
    # laterally offset opposite pairs gave 165x the floor): the nuisance solution is kept
    if far > opts["switch_max_sigma"]:
        msg = (f"the nuisances exceed their prior (variance factor {vf:.0f}) but the plain solution lies "
               f"{far:.1f} sigma away (> {opts['switch_max_sigma']:g}): the plan does not determine the "
               "biases without the error model; the nuisance solution is kept")
        log.warning(msg)
        warnings.append(msg)
        return None
    base = (f"the GNSS/INS error model does not fit this flight: the nuisances exceed their prior "
            f"(variance factor {vf:.0f}) and moved {', '.join(moved)} by more than "
            f"{opts['switch_sigma']:g} sigma from the plain solution")
    why = base + "; calibrated again without nuisances (plain weighted solution, cluster-robust sigmas)"
    log.warning(why)
    again = dict(options)
    again.update(nuisance=False)
    res = calibrate(*data_args, **call_kw, **again)
    # safety: the plain solution must fit the strip pairs (biases only) at least as well
    # as the nuisance one; a plain solution that ran away (weak plans) is not taken
    rms_n = _mean_pair_rms(ne, pair_list, delta)
    rms_p = float(np.nanmean([p["rms_after"] for p in res.pairs if p["rms_after"] is not None])) \
        if res.pairs else float("nan")
    if not (rms_p <= 1.05 * rms_n):
        msg = (f"{base}; the plain solution fits the strip pairs worse (RMS {rms_p:.3f} m against "
               f"{rms_n:.3f} m) and is not taken: the nuisance solution is kept")
        log.warning(msg)
        warnings.append(msg)
        guard["plain_rejected"] = {"rms_plain": rms_p, "rms_nuisance": rms_n}
        return None
    res.warnings = [why] + warnings + res.warnings
    res.estimability["switched_from_nuisance"] = {"reason": why, "rms_plain": rms_p,
                                                  "rms_nuisance": rms_n, **guard}
    res.timings["calibrate_s"] = time.perf_counter() - t_start
    return res


def _mean_pair_rms(ne, pair_list, delta) -> float:
    """Mean over the strip pairs of the RMS normal distance with the biases ``delta`` applied."""
    vals = [ne.groups[p.name].rms(delta) for p in pair_list if p.name in ne.groups]
    vals = [v for v in vals if np.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def build_result(delta, sol, est, solved, forced, opts, pairs, names, strips, data, control,
                 strip_nodes, n_node, pairs_out, control_out, warnings, it, converged, history,
                 bias_model, guard, timings) -> CalibrationResult:
    """Step 7: status and reasons of every parameter, the estimability report, the estimated
    trajectory errors, the options as used; a :class:`CalibrationResult`."""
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
                    "nuisance": bool(opts["nuisance"]), "bias_model": dict(bias_model)}
    estimability.update(guard)      # plain_solution (guard) and error_model (as estimated)
    if opts["nuisance"]:
        means, traj_errors = trajectory_error_entries(sol, data, names, strip_nodes, n_node)
        estimability["strip_errors"] = means
        estimability["nuisance_nodes"] = [k for _, k, _ in strip_nodes]
    else:
        traj_errors = []
    warnings = list(warnings) + list(est.warnings)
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
        trajectory_errors=traj_errors, history=history, timings=timings)
