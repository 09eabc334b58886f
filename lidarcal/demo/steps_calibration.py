"""Demo step: quasi-rigorous calibration of the simulated mission, reconstruction, quality.

Runs :func:`lidarcal.calibration.calibrate` on the mission's strips, trajectory and control,
writes ``calibration.json`` and the corrected strips (Habib Eq. 13, with the applied
correction as extra dimensions), compares everything with the simulator's truth, and adds
the quality assessment (Habib Tables 3-4, Figure 4) to the demo report. Sets
``ctx.products['calibration']`` and ``ctx.products['corrected_strips']``.
"""
from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)

#: ICPatch options of the demo's quality assessment (a transform needs spread, not every point)
DEMO_ICPATCH = {"max_tiles": 6, "max_points": 10_000}


def run(ctx, report) -> None:
    from ..biasmodel import ANGLE_PARAMS, ARCSEC, PARAM_NAMES
    from ..calibration import apply_calibration, calibrate
    from ..io.control import read_control
    from ..io.las import read_strips, write_las
    from ..progress import sub_progress

    m = ctx.mission
    strips = read_strips(m.strip_paths)
    traj = m.trajectory()
    control = read_control(m.control_path)
    with ctx.part("calibrate (Habib steps 1-7)"):
        res = calibrate(strips, traj, control=control, progress=sub_progress(ctx.progress, 0.0, 0.6))
    t_cal = ctx.part_time("calibrate (Habib steps 1-7)")
    cal_path = res.save(ctx.out / "calibration.json")
    ctx.products["calibration"] = cal_path

    out_dir = ctx.out / "corrected"
    out_dir.mkdir(parents=True, exist_ok=True)
    truth = m.truth()
    corrected, corrected_xyz, rows = [], [], []
    with ctx.part("apply Habib Eq. 13, write the corrected strips, compare with truth"):
        for i, s in enumerate(strips):
            xyz, corr = apply_calibration(s, traj, res)
            path = out_dir / f"{s.name or f'strip{i + 1}'}.laz"
            write_las(path, s, xyz=xyz, extra_dims={"corr_x": corr[:, 0].astype("f4"),
                                                    "corr_y": corr[:, 1].astype("f4"),
                                                    "corr_z": corr[:, 2].astype("f4")})
            corrected.append(path)
            corrected_xyz.append(xyz)
            if i < len(truth) and "xyz" in truth[i] and truth[i]["xyz"].shape == s.xyz.shape:
                t = truth[i]["xyz"]
                before = float(np.sqrt(np.mean(np.sum((s.xyz - t) ** 2, axis=1))))
                after = float(np.sqrt(np.mean(np.sum((xyz - t) ** 2, axis=1))))
                row = [s.name, s.n, f"{before:.3f}", f"{after:.3f}"]
                if res.trajectory_errors:   # the strip adjustment of the same model (apply --trajectory-errors)
                    adj, _ = apply_calibration(s, traj, res, trajectory_errors=True)
                    row.append(f"{float(np.sqrt(np.mean(np.sum((adj - t) ** 2, axis=1)))):.3f}")
                rows.append(row)
    ctx.products["in_memory"] = {"strips": strips, "truth": truth, "corrected_xyz": corrected_xyz}
    t_apply = ctx.part_time("apply Habib Eq. 13, write the corrected strips, compare with truth")
    ctx.products["corrected_strips"] = corrected

    report.heading("Geometric calibration (Habib Section 2)")
    report.paragraph(f"Calibrated {len(strips)} strips with {len(control)} control points in "
                     f"{t_cal:.1f} s ({sum(res.inputs.get('points_used', []))} of "
                     f"{sum(s.n for s in strips)} points used); applied Habib Eq. 13 to every point in "
                     f"{t_apply:.1f} s. Sigmas include the GNSS/INS trajectory errors as Gauss-Markov "
                     "nuisance parameters, with a cluster-robust check (docs/calibration.md).")
    injected = m.delta
    tab = []
    for j, name in enumerate(PARAM_NAMES):
        sc, unit = (1 / ARCSEC, '"') if name in ANGLE_PARAMS else (1.0, "m" if name != "dS" else "")
        est, sig = res.delta[j], res.sigmas[j]
        z = abs(est - injected[j]) / sig if sig > 0 else float("nan")
        tab.append([name, res.status[name], f"{injected[j] * sc:.5g}", f"{est * sc:.5g}",
                    f"{sig * sc:.3g}" if sig > 0 else "", f"{z:.2f}" if sig > 0 else "", unit])
    report.table(tab, ["parameter", "status", "injected", "estimated", "sigma", "|error|/sigma", "unit"],
                 caption="Recovered biases against the injected truth (Habib Table 2 style)")
    if rows:
        head = ["strip", "points", "3D RMSE to truth before (m)", "after (m)"]
        if len(rows[0]) > 4:
            head.append("after, estimated GNSS/INS errors also removed (m)")
        report.table(rows, head,
                     caption="Reconstruction (Habib Eq. 13) against the simulator's true coordinates")
    from ..quality import assess_quality, calibration_report

    calibration_report(res, report)
    with ctx.part("quality assessment (Habib Tables 3-4, Figure 4)"):
        q = assess_quality(strips, traj, control=control, calibration=res, icpatch=DEMO_ICPATCH,
                           progress=sub_progress(ctx.progress, 0.6, 1.0))
    report.paragraph("The quality assessment below runs ICPatch on at most "
                     f"{DEMO_ICPATCH['max_tiles']} tiles and {DEMO_ICPATCH['max_points']} points of each pair "
                     "(`lidarcal quality` uses 12 tiles and 20000 points by default), to keep the demo short: "
                     "on the small mission its sigmas are about 1.4 times larger and its shifts within 2 cm "
                     "of the defaults' (benchmarks/bench_demo_quality.py).")
    q.report(report)
    ctx.products["quality_figures"] = q.save_profiles(ctx.out / "figures")
