"""``lidarcal info`` (what a LAS/LAZ and a trajectory hold) and ``lidarcal geometry``
(per-point quasi-rigorous x, z, k, beta and range written as extra dimensions)."""
from __future__ import annotations

import json

import numpy as np

from .common import (add_common, add_scale, add_trajectory, check_crs, check_numbers, check_times, dask_client,
                     load_trajectory_for, run_files)


def register(sub) -> None:
    p = sub.add_parser("info", help="summarise LAS/LAZ files (and how a trajectory matches them)")
    p.add_argument("files", nargs="+", help="LAS/LAZ files")
    add_trajectory(p, required=False)
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    add_common(p)
    p.set_defaults(func=_info)

    g = sub.add_parser("geometry", help="write per-point x, z, k, beta, range (Habib Section 2.1) as extra dimensions",
                       description="Compute the quasi-rigorous per-point quantities of docs/conventions.md Section 1 from "
                                   "the points and the trajectory, and write a copy of the file with them added.")
    g.add_argument("input", help="input LAS/LAZ")
    g.add_argument("output", help="output LAS/LAZ (never the input)")
    add_trajectory(g)
    g.add_argument("--dt", type=float, default=0.5, help="half-width of the local trajectory line, s (default 0.5)")
    add_scale(g)
    add_common(g)
    g.set_defaults(func=_geometry)


def _summary(strip, traj=None) -> dict:
    lo, hi = strip.xyz.min(axis=0), strip.xyz.max(axis=0)
    d = {
        "file": strip.path, "points": strip.n,
        "version": str(strip.las.header.version) if strip.las is not None else None,
        "point_format": strip.las.header.point_format.id if strip.las is not None else None,
        "crs": strip.crs.name if strip.crs is not None else None,
        "bounds": {"min": lo.round(3).tolist(), "max": hi.round(3).tolist()},
        "point_source_ids": strip.point_source_ids.tolist(),
        "gps_time": None if strip.gps_time is None else [float(strip.gps_time.min()), float(strip.gps_time.max())],
        "time_system": strip.time_system,
        "dimensions": sorted(strip.dims),
    }
    if traj is not None and strip.gps_time is not None:
        from ..errors import LidarcalError
        from ..trajectory import strip_geometry

        try:
            g = strip_geometry(strip, traj)
            sa = strip.scan_angle_deg
            d["trajectory"] = {
                "span": list(traj.span), "time_system": traj.time_system,
                "range_m": [float(g.range.min()), float(g.range.max())],
                "beta_deg": [float(np.degrees(g.beta).min()), float(np.degrees(g.beta).max())],
                "heading_k_deg_median": float(np.degrees(np.median(g.k))),
                "corr_beta_vs_minus_scan_angle": (float(np.corrcoef(np.degrees(g.beta), -sa)[0, 1])
                                                  if sa is not None and np.std(sa) > 0 else None),
            }
        except LidarcalError as exc:
            d["trajectory"] = {"error": str(exc)}
    return d


def _info(args) -> int:
    from ..io.las import read_las

    run_files(args, lists=[("file", args.files)])
    check_crs(args)
    out = []
    traj = None
    for f in args.files:
        s = read_las(f)
        if args.trajectory and traj is None:
            traj = load_trajectory_for(args, s.crs)
        out.append(_summary(s, traj))
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    for d in out:
        print(f"{d['file']}: {d['points']} points, LAS {d['version']} format {d['point_format']}, CRS {d['crs']}")
        print(f"  bounds {d['bounds']['min']} .. {d['bounds']['max']}")
        print(f"  point sources {d['point_source_ids']}, GPS time {d['gps_time']} ({d['time_system']})")
        print(f"  dimensions: {', '.join(d['dimensions'])}")
        if "trajectory" in d:
            print(f"  trajectory: {json.dumps(d['trajectory'])}")
    return 0


def _geometry(args) -> int:
    from ..io.chunked import open_chunks
    from ..streaming import geometry_file

    rf = run_files(args, inputs=[("input", args.input)], outputs=[("output", args.output)])
    check_crs(args)
    check_numbers(args, "dt", "chunk_size")
    with open_chunks(args.input) as src:
        crs = src.crs
    traj = load_trajectory_for(args, crs)
    with rf.transaction(), dask_client(args) as client:
        s = geometry_file(args.input, args.output, traj, dt=args.dt, chunk_size=args.chunk_size, dask=client)
    print(f"wrote {args.output}: {s['points']} points, range {s['range_min']:.1f}-{s['range_max']:.1f} m")
    return 0
