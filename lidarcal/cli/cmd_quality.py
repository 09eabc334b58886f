"""``lidarcal quality``: strip-pair discrepancies (ICPatch, Habib Table 3), check-point accuracy
(Habib Table 4) and profiles (Habib Figure 4), before and after a calibration."""
from __future__ import annotations

import logging
from pathlib import Path

from ..errors import InputError
from .common import (add_trajectory, check_crs, check_numbers, check_times, dropped_control, load_trajectory_for, progress_bar,
                     run_files)

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("quality", help="relative/absolute accuracy of strips before and after calibration "
                                       "(Habib Section 2.4, Tables 3-4, Figure 4)",
                       description="For every overlapping strip pair, the ICPatch rigid-body transformation "
                                   "(XT, YT, ZT, omega, phi, kappa) that co-aligns the strips and the RMS normal "
                                   "distance; check points against the strips' TIN surfaces (mean, std, RMSE); "
                                   "profiles across a building. With --calibration the strips are reconstructed "
                                   "by Habib Eq. 13 and everything is reported before and after.")
    p.add_argument("strips", nargs="+", help="LAS/LAZ strips (with GPS time when --calibration is given)")
    add_trajectory(p, required=False)
    p.add_argument("--control", default=None, help="check points, CSV id,x,y,z (in the point cloud's CRS)")
    p.add_argument("--calibration", default=None, help="calibration.json from `lidarcal calibrate`")
    p.add_argument("--corrected", nargs="+", default=None,
                   help="instead of --calibration: the corrected strips (from `lidarcal apply`), same order")
    p.add_argument("--pairs", default="auto", help="strip pairs, e.g. 1-2,3-4 (1-based, order given) or auto")
    p.add_argument("--min-overlap", type=float, default=0.05,
                   help="automatic pairs: least overlap as a share of the smaller footprint (default 0.05)")
    p.add_argument("--max-distance", type=float, default=1.5,
                   help="ICPatch: largest point-to-patch normal distance, m (default 1.5)")
    p.add_argument("--max-points", type=int, default=20000,
                   help="ICPatch: points of the first strip used per pair (default 20000)")
    p.add_argument("--out", default=None, help="write the results as JSON (e.g. quality.json)")
    p.add_argument("--report", default=None, help="write an HTML report page (e.g. quality.html)")
    p.add_argument("--profiles", default=None, help="folder for the profile PNG (Habib Figure 4)")
    p.add_argument("--profile-line", type=float, nargs=4, metavar=("X0", "Y0", "X1", "Y1"), default=None,
                   help="profile line end points (default: across the largest building in the overlap)")
    p.add_argument("--profile-width", type=float, default=2.0, help="profile corridor width, m (default 2)")
    p.add_argument("--n-profiles", type=int, default=3,
                   help="automatic profiles across the largest buildings (default 3; profile.png, profile_2.png, ...)")
    p.set_defaults(func=cmd_quality)


def _print_summary(res) -> None:
    """One line per pair and per control state on stdout (the CLI's visible result)."""
    for p in res.pairs:
        for state in ("before", "after"):
            t = p.get(state)
            if t is None:
                continue
            x, y, z = t.params[:3]
            print(f"pair {p['pair']} {state:6s}: XT={x:+.3f} YT={y:+.3f} ZT={z:+.3f} m  "
                  f"RMS {t.rms_before:.3f} -> {t.rms_after:.3f} m  ({t.n} pairs)")
        if p.get("error"):
            print(f"pair {p['pair']}: {p['error']}")
    for state, c in (("before", res.control_before), ("after", res.control_after)):
        if c is not None:
            z = c["axes"]["Z"]
            print(f"check points {state:6s}: mean dZ={z['mean']:+.3f} RMSE Z={z['rmse']:.3f} m "
                  f"({c['n_points']} points, {c['n_observations']} observations)")


def cmd_quality(args) -> int:
    from ..io.las import read_strips
    from ..quality import assess_quality
    from ..report import Report

    if args.calibration and not args.trajectory:
        raise InputError("--calibration needs --trajectory (Habib Eq. 13 uses each point's x, z, k, beta)")
    if args.corrected and len(args.corrected) != len(args.strips):
        raise InputError(f"--corrected gives {len(args.corrected)} files for {len(args.strips)} strips; give "
                         "one corrected strip per strip, in the same order")
    # every input and output checked before any work (docs/inputs-outputs.md)
    rf = run_files(args, lists=[("strip", args.strips), ("--corrected", args.corrected or [])],
                   inputs=[("--control", args.control), ("--calibration", args.calibration)],
                   outputs=[("--out", args.out), ("--report", args.report)],
                   folders=[("--profiles", args.profiles)])
    check_crs(args)
    check_numbers(args, "min_overlap", "max_distance", "max_points", "profile_width", "n_profiles")
    if args.profile_line:
        from ..options import check

        for v in args.profile_line:
            check("--profile-line", v, "nodata")
    strips = read_strips(args.strips)
    if args.calibration:
        check_times(strips)
    traj = load_trajectory_for(args, strips[0].crs) if args.trajectory else None
    line = None
    if args.profile_line:
        line = (args.profile_line[:2], args.profile_line[2:])
    bar = progress_bar("quality", enabled=not getattr(args, "no_progress", False))
    dropped = {}
    if args.control:   # before any work: counted, and refused when none can be used
        from ..io.control import read_control

        dropped = dropped_control(read_control(args.control), strips)
        if dropped["control_nan"] + dropped["control_outside"] == dropped["control_total"]:
            raise InputError(f"none of the {dropped['control_total']} check points of {args.control} can be used "
                             "(no finite x, y, z or outside the strips); check the file and its CRS")
    res = assess_quality(strips, traj, control=args.control, calibration=args.calibration, pairs=args.pairs,
                         corrected=read_strips(args.corrected) if args.corrected else None,
                         progress=bar, min_overlap=args.min_overlap,
                         profile=bool(args.profiles or args.report), profile_line=line,
                         profile_width=args.profile_width, n_profiles=max(1, args.n_profiles),
                         icpatch={"max_distance": args.max_distance, "max_points": args.max_points})
    if dropped:
        if dropped.get("message"):
            res.warnings.append(dropped["message"])
        if res.control_before is not None:
            res.control_before["dropped"] = {k: v for k, v in dropped.items() if k != "message"}
    new_folder = Path(args.profiles) if args.profiles and not Path(args.profiles).exists() else None
    try:
        with rf.transaction():
            if args.out:
                res.save(args.out)
            if args.profiles:
                for pth in res.save_profiles(args.profiles):
                    log.info("wrote %s", pth)
            if args.report:
                rep = Report("lidarcal quality: relative and absolute accuracy")
                res.report(rep)
                rep.save(args.report)
    except BaseException:
        if new_folder is not None and new_folder.is_dir() and not any(new_folder.iterdir()):
            new_folder.rmdir()   # the profile folder this run created: a failure leaves nothing
        raise
    _print_summary(res)
    return 0
