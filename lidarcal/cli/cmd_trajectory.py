"""``lidarcal trajectory``: rebuild the laser's path from multiple-return pulses.

Thin wrapper of :func:`lidarcal.trajectory_rebuild.rebuild_trajectory` (docs/trajectory-rebuild.md):
reads the strips, fits each flight line, writes the CSV atomically (nothing on failure).
"""
from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("trajectory", help="rebuild the sensor trajectory from multiple-return pulses",
                       description="Rebuild the laser positions (GpsTime, X, Y, Z, heading/pitch of the scan "
                                   "plane, per-epoch sigmas, pulses used) from the first and last returns of "
                                   "multiple-return pulses, per flight line (point source id, split at time "
                                   "gaps), by a robust smoothing-spline least-squares fit "
                                   "(docs/trajectory-rebuild.md). The CSV is read by every command that "
                                   "takes --trajectory.")
    p.add_argument("strips", nargs="+", help="LAS/LAZ strips with GPS time and return numbers")
    p.add_argument("--out", required=True, help="trajectory CSV to write")
    p.add_argument("--crs", default=None, help="CRS of the points when the LAS has none (e.g. EPSG:32615)")
    p.add_argument("--knot-spacing", type=float, default=None, metavar="S",
                   help="spline knot spacing in seconds (default 2)")
    p.add_argument("--rate", type=float, default=None, metavar="S", help="output epoch spacing in seconds "
                                                                        "(default 0.1)")
    p.add_argument("--min-separation", type=float, default=None, metavar="M",
                   help="shortest first-to-last return distance used (m, default 3)")
    p.add_argument("--min-pulses", type=int, default=None, metavar="N",
                   help="fewest usable multiple-return pulses per flight line (default 20)")
    p.add_argument("--gap", type=float, default=None, metavar="S",
                   help="a time gap longer than this splits a flight line (s, default 5)")
    p.add_argument("--robust", choices=("tukey", "huber"), default=None,
                   help="robust weights: tukey (Huber start, then biweight; default) or huber")
    p.add_argument("--accel-psd", type=float, default=None, metavar="Q",
                   help="smoothing: acceleration power spectral density (m^2/s^3, default 0.05)")
    p.add_argument("--no-attitude", action="store_true", help="do not estimate heading and pitch")
    p.add_argument("--compare", metavar="TRAJ", help="also print the difference from this trajectory "
                                                     "(e.g. the delivered one) at the pulse times")
    p.set_defaults(func=run_trajectory)


def run_trajectory(args) -> int:
    from ..errors import InputError
    from ..io.las import read_strips
    from ..trajectory_rebuild import rebuild_trajectory
    from .common import check_crs, check_numbers, progress_bar, run_files

    rf = run_files(lists=[("strip", args.strips)],
                   inputs=[("--compare", args.compare)] if args.compare else [],
                   outputs=[("--out", args.out)])
    check_crs(args)
    for k in ("knot_spacing", "rate", "min_separation", "gap", "accel_psd"):
        v = getattr(args, k)
        if v is not None and not (v > 0 and v < float("inf")):
            raise InputError(f"--{k.replace('_', '-')} must be a positive finite number, got {v}")
    if args.min_pulses is not None and args.min_pulses < 3:
        raise InputError(f"--min-pulses must be at least 3, got {args.min_pulses}")
    check_numbers(args)
    strips = read_strips(args.strips)
    if args.crs:
        import pyproj

        for s in strips:
            s.crs = pyproj.CRS.from_user_input(args.crs)
    opts = {k: v for k, v in (("knot_spacing", args.knot_spacing), ("rate", args.rate),
                              ("min_separation", args.min_separation), ("min_pulses", args.min_pulses),
                              ("gap", args.gap), ("robust", args.robust), ("accel_psd", args.accel_psd))
            if v is not None}
    if args.no_attitude:
        opts["attitude"] = False
    ref = None
    if args.compare:                     # read first: a bad --compare file leaves no output
        from ..trajectory import read_trajectory

        ref = read_trajectory(args.compare, crs=args.crs or strips[0].crs, time_system=strips[0].time_system)
    prog = None if args.no_progress else progress_bar("trajectory")
    res = rebuild_trajectory(strips, progress=prog, **opts)
    with rf.transaction():
        res.save(args.out)
    print(f"{'line':28s} {'pulses':>8s} {'multi':>7s} {'used':>7s} {'miss rms':>9s} {'sigma3d':>8s}")
    for ln in res.lines:
        print(f"{ln['name'][:28]:28s} {ln['pulses']:8d} {ln['multiple_return_pulses']:7d} {ln['pulses_used']:7d} "
              f"{ln['beam_miss_rms_m']:9.3f} {ln['sigma_3d_median_m']:8.3f}")
    if ref is not None:
        for c in res.compare(ref):
            dx, dy, dz = c["mean_m"]
            print(f"{c['name'][:28]:28s} vs {Path(args.compare).name}: 3-D RMS {c['rms_3d_m']:.3f} m, mean "
                  f"({dx:+.3f}, {dy:+.3f}, {dz:+.3f}) m over {c['pulses']} pulses")
    print(f"wrote {args.out}: {res.time.size} epochs"
          + (", heading and pitch of the scan plane" if res.heading is not None else ""))
    return 0
