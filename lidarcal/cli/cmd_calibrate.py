"""``lidarcal calibrate`` and ``lidarcal apply`` (Habib Sections 2 and 5.1, Eq. 13).

Thin wrappers: argument parsing, reading inputs, calling :mod:`lidarcal.calibration`, writing
outputs atomically. (``lidarcal quality`` lives in ``cmd_quality.py``.)
"""
from __future__ import annotations

import logging
from pathlib import Path

from .common import (add_scale, add_trajectory, check_crs, check_numbers, check_times, dask_client,
                     dropped_control, load_trajectory_for, progress_bar, run_files, sidecar_outputs)

log = logging.getLogger(__name__)


def _option_pairs(items):
    """``--option key=value`` -> dict with numbers/booleans/tuples parsed."""
    import ast

    from ..errors import InputError

    out = {}
    for item in items or []:
        if "=" not in item:
            raise InputError(f"--option {item!r}: write key=value (e.g. --option max_distance=1.0)")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = ast.literal_eval(v.strip())
        except (ValueError, SyntaxError):
            out[k.strip()] = v.strip()
    return out


def _error_model(args) -> dict:
    """Engine options of the GNSS/INS error model from --gnss-sigma/--gnss-tau/--ins-sigma/--ins-tau."""
    from ..errors import InputError

    def pair(text, flag):
        try:
            a, b = (float(v) for v in text.split(","))
        except ValueError:
            raise InputError(f"{flag} {text!r}: give two numbers separated by a comma, e.g. {flag} "
                             + ("0.02,0.03" if flag == "--gnss-sigma" else "9,18")) from None
        if a < 0 or b < 0:
            raise InputError(f"{flag} {text!r}: sigmas cannot be negative")
        return a, b

    from ..calibration import error_model_options

    h = v = rp = hd = None
    if getattr(args, "gnss_sigma", None):
        h, v = pair(args.gnss_sigma, "--gnss-sigma")
    if getattr(args, "ins_sigma", None):
        rp, hd = pair(args.ins_sigma, "--ins-sigma")
    return error_model_options(h, v, getattr(args, "gnss_tau", None), rp, hd, getattr(args, "ins_tau", None))


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="estimate the LiDAR system biases (Habib 2011 quasi-rigorous)",
                       description="Estimate dX, dY, dZ, dw, dphi, dk, dr, dS from overlapping strips "
                                   "(and vertical control) with point-to-TIN-patch correspondences.")
    p.add_argument("strips", nargs="+", help="LAS/LAZ strips (a file holding several flight lines is split "
                                             "by point source id)")
    add_trajectory(p)
    p.add_argument("--control", help="control points CSV (id,x,y,z); vertical control enables dr")
    p.add_argument("--pairs", default="auto", help="strip pairs: auto (default) or 1-2,3-4,... (1-based, "
                                                   "in the order the strips are read)")
    p.add_argument("--params", default=None, help="comma-separated parameters to solve, overriding the "
                                                  "estimability analysis (e.g. dX,dY,dw,dphi,dk,dr,dS)")
    p.add_argument("--out", required=True, help="calibration.json to write")
    p.add_argument("--report", help="HTML report to write")
    p.add_argument("--option", action="append", metavar="KEY=VALUE",
                   help="engine option (see docs/calibration.md), repeatable, e.g. max_distance=1.0")
    p.add_argument("--dask", default=None, metavar="local[:N]|tcp://HOST:PORT",
                   help="run the (strip pair, tile) tasks on Dask: local[:N] starts a LocalCluster of N "
                        "worker processes, tcp://host:port uses a running scheduler; the same result as "
                        "without (docs/scale.md; pip install 'lidarcal[dask]')")
    p.add_argument("--strip-adjustment", action="store_true",
                   help="also adjust the strips of this flight (their GNSS/INS error series, biases held) "
                        "for `apply --trajectory-errors`; costs about half a calibration more "
                        "(docs/calibration.md, *Strip adjustment*)")
    g = p.add_argument_group("GNSS/INS error model (the honest sigmas; from the trajectory's processing "
                             "report; defaults: a post-processed POS AV 610 class solution)")
    g.add_argument("--gnss-sigma", metavar="H,V", help="GNSS position error, 1 sigma, horizontal and "
                                                       "vertical (m); default 0.02,0.03")
    g.add_argument("--gnss-tau", type=float, metavar="S", help="GNSS error correlation time (s); default 30")
    g.add_argument("--ins-sigma", metavar="RP,HEADING", help="INS attitude error, 1 sigma, roll/pitch and "
                                                             "heading (arc-seconds); default 9,18")
    g.add_argument("--ins-tau", type=float, metavar="S", help="INS error correlation time (s); default 60")
    p.set_defaults(func=run_calibrate)

    a = sub.add_parser("apply", help="apply a calibration to a strip (Habib Eq. 13)",
                       description="Reconstruct every point with Habib Eq. 13; header, dimensions and "
                                   "point order are kept.")
    a.add_argument("--calibration", required=True, help="calibration.json from `lidarcal calibrate`")
    add_trajectory(a)
    a.add_argument("input", help="input LAS/LAZ")
    a.add_argument("output", help="output LAS/LAZ (never the input)")
    a.add_argument("--extra-dims", action="store_true",
                   help="store the applied correction as extra dimensions corr_x, corr_y, corr_z")
    a.add_argument("--trajectory-errors", action="store_true",
                   help="also remove the GNSS/INS errors the calibration estimated for this strip (the "
                        "strip adjustment of `calibrate --strip-adjustment`, else its nuisance parameters; "
                        "docs/calibration.md)")
    a.add_argument("--covariance-sets", action="store_true",
                   help="also write NGA pre-computed covariance sets of the corrected points: the "
                        "calibration covariance propagated through Habib Eq. 13 (CovarianceSetID extra "
                        "dimension, set table in a VLR and a .covsets.json sidecar)")
    add_scale(a)
    a.set_defaults(func=run_apply)


def run_calibrate(args) -> int:
    from ..calibration import calibrate
    from ..errors import InputError
    from ..io.control import read_control
    from ..io.slim import read_strips_slim
    from ..options import calibration_options

    # before any work: files, options, numbers (docs/inputs-outputs.md)
    rf = run_files(args, lists=[("strip", args.strips)], inputs=[("--control", args.control)],
                   outputs=[("--out", args.out), ("--report", args.report)])
    check_crs(args)
    check_numbers(args, "gnss_tau", "ins_tau")
    options = _error_model(args)
    if getattr(args, "strip_adjustment", False):
        options["strip_adjustment_seconds"] = 1.0
    options.update(_option_pairs(args.option))
    options = calibration_options(options, prefix="--option ")
    if args.dask:
        from ..distributed import parse_spec

        parse_spec(args.dask)
    strips = read_strips_slim(args.strips)     # coordinates, times and the eligibility fields only
    check_times(strips)
    traj = load_trajectory_for(args, strips[0].crs)
    control = read_control(args.control) if args.control else None
    dropped = {}
    if control is not None:
        dropped = dropped_control(control, strips)
        n_drop = dropped["control_nan"] + dropped["control_outside"]
        if n_drop == dropped["control_total"]:
            raise InputError(f"none of the {n_drop} control points of {args.control} can be used (no finite "
                             "x, y, z or outside the strips); check the file and its CRS")
    prog = None if args.no_progress else progress_bar("calibrate")
    with dask_client(args) as client:
        res = calibrate(strips, traj, control=control, pairs=args.pairs, params=args.params,
                        progress=prog, dask=client, **options)
    res.inputs["files"] = [str(s) for s in args.strips]
    res.inputs["trajectory"] = str(args.trajectory)
    from ..trajectory_rebuild import read_rebuild_metadata, rebuild_note

    rebuilt = read_rebuild_metadata(args.trajectory)
    if rebuilt is not None:                        # docs/trajectory-rebuild.md
        res.inputs["trajectory_rebuilt"] = rebuilt
        res.warnings.append(rebuild_note(rebuilt))
    res.inputs["control_file"] = args.control
    if dropped:
        res.inputs["dropped"] = {k: v for k, v in dropped.items() if k != "message"}
        if dropped.get("message"):
            res.warnings.append(dropped["message"])
    # strip pairs: candidates (auto: every pair), kept for their overlap, used (with accepted
    # point-patch correspondences at the end)
    n_cand = len(strips) * (len(strips) - 1) // 2 if args.pairs == "auto" else len(res.pairs)
    used = sum(1 for p in res.pairs if (p.get("n_after") or 0) > 0)
    res.inputs.setdefault("dropped", {})["pairs"] = {
        "candidates": n_cand, "overlapping": len(res.pairs), "used": used,
        "without_overlap": n_cand - len(res.pairs), "without_correspondences": len(res.pairs) - used}
    if len(res.pairs) - used:
        log.warning("%d of %d overlapping strip pairs gave no accepted correspondence and were not used",
                    len(res.pairs) - used, len(res.pairs))
    with rf.transaction():
        res.save(args.out)
        if args.report:
            from ..quality import calibration_report

            calibration_report(res).save(args.report)
    from ..biasmodel import PARAM_NAMES

    from ..biasmodel import ANGLE_PARAMS, to_display

    print(f"{'param':6s} {'status':9s} {'value':>12s} {'sigma':>10s}  unit")
    for j, name in enumerate(PARAM_NAMES):
        unit = "arcsec" if name in ANGLE_PARAMS else ("1" if name == "dS" else "m")
        sig = f"{to_display(name, res.sigmas[j]):10.4g}" if res.status[name] == "estimated" else f"{'-':>10s}"
        print(f"{name:6s} {res.status[name]:9s} {to_display(name, res.delta[j]):12.5g} {sig}  {unit}")
    print(f"sigma0 {res.sigma0:.4f} m, q {res.q}, m {res.m}, iterations {res.iterations}; wrote {args.out}")
    for w in res.warnings:
        if w != dropped.get("message"):
            log.warning(w)
    return 0


def run_apply(args) -> int:
    from ..calibration import CalibrationResult, apply_calibration
    from ..io.las import read_las

    rf = run_files(args, inputs=[("input", args.input), ("--calibration", args.calibration)],
                   outputs=[("output", args.output)] + sidecar_outputs(args))
    check_crs(args)
    check_numbers(args, "chunk_size")
    res = CalibrationResult.load(args.calibration)
    if not args.covariance_sets:
        # streamed: chunk by chunk, peak memory set by --chunk-size (docs/scale.md)
        from ..io.chunked import open_chunks
        from ..streaming import apply_calibration_file

        with open_chunks(args.input) as src:
            crs = src.crs
        traj = load_trajectory_for(args, crs)
        with rf.transaction(), dask_client(args) as client:
            s = apply_calibration_file(args.input, args.output, traj, res, extra_dims=args.extra_dims,
                                       trajectory_errors=args.trajectory_errors, chunk_size=args.chunk_size,
                                       progress=None if args.no_progress else progress_bar("apply"),
                                       dask=client)
        mc = s["mean_correction"]
        print(f"wrote {args.output}: {s['points']} points, mean correction "
              f"({mc[0]:+.3f}, {mc[1]:+.3f}, {mc[2]:+.3f}) m")
        return 0
    strip = read_las(args.input)
    check_times([strip])
    traj = load_trajectory_for(args, strip.crs)
    xyz, corr, geom = apply_calibration(strip, traj, res, return_geometry=True,
                                        trajectory_errors=args.trajectory_errors)
    extra = None
    if args.extra_dims:
        extra = {"corr_x": corr[:, 0].astype("f4"), "corr_y": corr[:, 1].astype("f4"),
                 "corr_z": corr[:, 2].astype("f4")}
    from ..csm import covariance_sets_for_calibration, write_with_sets

    set_ids, sets = covariance_sets_for_calibration(
        geom, res.covariance, metadata={"calibration": str(args.calibration)})
    with rf.transaction():
        write_with_sets(args.output, strip, set_ids, sets, extra_dims=extra, xyz=xyz)
    print(f"wrote {args.output}: {strip.n} points, {len(sets.ids)} covariance sets")
    return 0
