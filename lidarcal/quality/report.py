"""HTML sections of a quality assessment (Habib Tables 3-4, Figure 4) and of a calibration
result (Habib Table 2), on a :class:`lidarcal.report.Report`.
"""
from __future__ import annotations

import numpy as np

from .icpatch import ARCSEC


def quality_sections(q, report):
    """Add the quality sections of ``q`` (a :class:`lidarcal.quality.QualityResult`) to ``report``."""
    report.heading("Relative accuracy: strip-pair discrepancies (Habib Section 2.4, Table 3)")
    report.paragraph("ICPatch rigid-body transformation mapping the first strip of each pair onto the second "
                     "(X_B = c + T + R (X_A - c) about the overlap centroid c), and the RMS normal distance "
                     "of the point-to-patch pairs at the identity and after the transformation.")
    if q.pairs:
        report.table(q.pair_table(), header=["pair", "directions", "state", "XT (m)", "YT (m)", "ZT (m)",
                                                "omega (\")", "phi (\")", "kappa (\")", "RMS before (m)",
                                                "RMS after ICPatch (m)", "pairs"],
                     caption="Discrepancies between overlapping strips before and after calibration")
    else:
        report.paragraph("No overlapping strip pair was assessed.")
    for p in q.pairs:
        if p.get("error"):
            report.warning(f"pair {p['pair']}: {p['error']}",
                           concerns=f"strip pair {p['pair']} ({p.get('a', '')}, {p.get('b', '')})")
    if q.control_before is not None:
        report.heading("Absolute accuracy: check points (Habib Table 4)")
        report.paragraph("Residuals LiDAR minus check point, heights from each covering strip's TIN. A surface "
                         "fixes a height, not a planimetric position: dX and dY are not measurable here.")
        header = ["statistic", "before"] + (["after"] if q.control_after is not None else [])
        report.table(q.control_table(), header=header, caption="Check-point accuracy")
        report.table(q.point_rows(), header=["check point", "dZ before (m)"]
                     + (["dZ after (m)"] if q.control_after is not None else []),
                     caption="Residual of each check point (mean over the strips covering it)")
    pngs = [p["png"] for p in q.profiles] or ([q.profile_png] if q.profile_png else [])
    if pngs:
        report.heading("Profiles through overlapping strips (Habib Figure 4)")
        for k, png in enumerate(pngs):
            report.figure(png, f"Profile {k + 1} across a building, strips in colour, before and after")
    for w in q.warnings:
        report.warning(w, concerns="quality assessment")
    return report



def quality_report(q, report=None):
    """The quality sections on ``report`` (a new :class:`lidarcal.report.Report` when None)."""
    from ..report import Report

    return quality_sections(q, report or Report("lidarcal quality"))


def calibration_report(res, report=None):
    """The calibration result as report sections (angles in arc-seconds): ``lidarcal calibrate
    --report`` and the demo."""
    from ..biasmodel import ANGLE_PARAMS, PARAM_NAMES, PARAM_UNITS
    from ..report import Report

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
                     "RMS after (m)"], caption="Strip pairs (Habib Eq. 11) and control (Eq. 12)")
    _model_sections(rep, est)
    for w in res.warnings:
        rep.warning(w, concerns="calibration")
    return rep


def _model_sections(rep, est: dict) -> None:
    """The bias model used and why, the GNSS/INS error model the nuisances show next to its
    prior, and the plain solution of the guard (docs/calibration.md)."""
    bm = est.get("bias_model") or {}
    if bm:
        rep.paragraph(f"Bias model: {bm.get('kind', '?')} ({bm.get('reason', '')}).")
    switched = est.get("switched_from_nuisance")
    if switched:
        rep.paragraph(f"Calibrated without GNSS/INS nuisances: {switched.get('reason', '')}.")
    seen = dict(est.get("error_model") or (switched or {}).get("error_model") or {})
    how = seen.pop("model", None)
    if how:
        gain = how.get("likelihood_gain")
        rep.paragraph(f"GNSS/INS error model used: {how.get('used', '?')} ({how.get('method', '')}"
                      + (f"; 2 delta log L {gain:.1f} against the prior model" if gain is not None else "")
                      + (f"; nodes {how['node_seconds']:.2f} s apart" if how.get("node_seconds") else "")
                      + ").")
    if seen:
        g = _fmt
        rep.table([[k, v.get("unit", ""), g(v.get("sigma"), ".3g"), g(v.get("tau_s"), ".3g"),
                    g(v.get("prior_sigma"), ".3g"), g(v.get("prior_tau_s"), ".3g"),
                    g(v.get("rms"), ".3g"), g(v.get("variance_factor"), ".2f"), g(v.get("implied_tau_s"), ".3g")]
                   for k, v in seen.items()],
                  ["component", "unit", "sigma used", "tau used (s)", "prior sigma", "prior tau (s)",
                   "RMS estimated", "variance factor", "implied tau (s)"],
                  caption="GNSS/INS error model: used, the prior (--gnss-*/--ins-*), and as seen in the "
                          "estimated nuisances")
    plain = est.get("plain_solution") or (switched or {}).get("plain_solution") or {}
    rows = [[k, _fmt(v.get("shift_sigma"), "+.2f")] for k, v in plain.items()] if plain else []
    if rows:
        rep.table(rows, ["parameter", "plain minus nuisance solution (sigma)"],
                  caption="Guard: the plain weighted solution of the same pairs")


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)
