"""``lidarcal tpu``: per-point total propagated uncertainty (NGA.SIG.0004 Appendix A, Eq. A-3)."""
from __future__ import annotations

from .common import (add_scale, add_trajectory, check_crs, check_numbers, dask_client, progress_bar, run_files,
                     sidecar_outputs)


def register(subparsers):
    p = subparsers.add_parser(
        "tpu", help="per-point total propagated uncertainty (std X/Y/Z, covariances) as extra dimensions",
        description="Propagate a-priori sensor uncertainties (GNSS, IMU, boresight, lever arm, range, "
                    "scan angle, beam divergence) through the georeferencing equation for every point "
                    "and write a copy of the cloud with TpuStdX/Y/Z and TpuCovXY/XZ/YZ (metres, m^2).")
    p.add_argument("input", help="input LAS/LAZ (never modified)")
    p.add_argument("output", help="output LAS/LAZ")
    add_trajectory(p)
    p.add_argument("--uncertainty", "-u", required=True,
                   help="a-priori uncertainties: pdal-als-tpu JSON (degrees), leeward config.toml "
                        "[uncertainty] (radians) or flat JSON of lidarcal keys (m, rad)")
    p.add_argument("--covariance-sets", action="store_true",
                   help="also group points into NGA pre-computed covariance sets "
                        "(CovarianceSetID dimension, VLR lidarcal/4009 and <output>.covsets.json)")
    p.add_argument("--set-step", type=float, default=0.05,
                   help="relative sigma step that separates covariance sets (default 0.05)")
    add_scale(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..csm.tpu import load_uncertainty, tpu_file
    from ..errors import InputError
    from ..options import check

    rf = run_files(args, inputs=[("input", args.input), ("--uncertainty", args.uncertainty)],
                   outputs=[("output", args.output)] + sidecar_outputs(args))
    check_crs(args)
    check_numbers(args, "set_step")
    unc = load_uncertainty(args.uncertainty)
    for k, v in unc.items():
        check(f"uncertainty {k}", v, "sigma")   # finite, >= 0
    if not any(float(v) > 0 for v in unc.values()):
        raise InputError(f"{args.uncertainty} gives no non-zero uncertainty (every TPU would be 0); give "
                         "the sensor's a-priori sigmas (docs/inputs-outputs.md)")
    progress = None if getattr(args, "no_progress", False) else progress_bar("tpu")
    with rf.transaction():
        if args.covariance_sets:     # the sets group every point's covariance: whole file
            s = tpu_file(args.input, args.output, args.trajectory, args.uncertainty, crs=args.crs,
                         covariance_sets=True, rel_step=args.set_step, progress=progress)
        else:                        # streamed, chunk by chunk (docs/scale.md)
            from ..streaming import tpu_stream_file

            with dask_client(args) as client:
                s = tpu_stream_file(args.input, args.output, args.trajectory, args.uncertainty, crs=args.crs,
                                    chunk_size=args.chunk_size, progress=progress, dask=client)
    extra = f", {s['covariance_sets']} covariance sets" if "covariance_sets" in s else ""
    print(f"{args.output}: {s['points']} points, median std Z {s['median_std_z']:.3f} m "
          f"(95%: {s['p95_std_z']:.3f} m), median horizontal {s['median_std_h']:.3f} m{extra}")
    return 0
