"""PDAL filters.python stage ``trajectory``: rebuild the laser's path from multiple returns.

Pairs the first and last returns of each pulse (same ``GpsTime``) per ``PointSourceId`` and
fits the sensor positions by robust least squares (docs/trajectory-rebuild.md) through
:func:`lidarcal.trajectory_rebuild.rebuild_to_file`; writes the trajectory CSV that every
other stage and command reads as ``trajectory``. The points pass through unchanged; the
per-line summary goes into the stage's metadata (``lidarcal_trajectory``).

pdalargs: ``output`` (CSV path) required; ``knot_spacing`` (s, default 2), ``rate`` (s,
default 0.1), ``min_separation`` (m, default 3), ``min_pulses`` (default 20), ``gap`` (s,
default 5), ``robust`` (tukey, the default, or huber), ``accel_psd`` (m^2/s^3, default 0.05), ``attitude``
(default true); ``time_system``, ``crs``.
"""
try:
    from pdal_filters import _common as C
except ImportError:  # loaded by PDAL from a source checkout: the package is the script's folder
    import os as _os
    import sys as _sys

    _here = _os.path.dirname(_os.path.abspath(globals().get("__file__", "")))
    if not _os.path.isfile(_os.path.join(_here, "_common.py")):
        raise ImportError("lidarcal's PDAL stages need the lidarcal package in the Python that PDAL "
                          "embeds: pip install lidarcal there (see docs/pdal.md)") from None
    _sys.path.insert(0, _os.path.dirname(_here))
    from pdal_filters import _common as C

OPTIONS = ("knot_spacing", "rate", "min_separation", "min_pulses", "gap", "robust", "accel_psd", "attitude")
KEYS = dict({"output": None}, **{k: None for k in OPTIONS})


def trajectory(ins, outs):
    from lidarcal.trajectory_rebuild import rebuild_to_file

    global out_metadata
    try:
        given = pdalargs
    except NameError:
        given = None
    args = C.stage_args("trajectory", given, KEYS, required=("output",))
    if "GpsTime" not in ins or "ReturnNumber" not in ins:
        raise C.InputError("lidarcal trajectory stage: the points need GpsTime and ReturnNumber (the first "
                           "and last returns of each pulse are paired)")
    strips = [s for s, _ in C.strips_from_ins(ins, spatialreference, args)]
    opts = {k: args[k] for k in OPTIONS if args.get(k) not in (None, "")}
    try:
        for k in ("knot_spacing", "rate", "min_separation", "gap", "accel_psd"):
            if k in opts:
                opts[k] = float(opts[k])
        if "min_pulses" in opts:
            opts["min_pulses"] = int(opts["min_pulses"])
    except (TypeError, ValueError):
        raise C.InputError(f"lidarcal trajectory stage: {k} must be a number, got {opts[k]!r}") from None
    if "attitude" in opts:
        opts["attitude"] = C.as_bool(opts["attitude"])
    res = rebuild_to_file(strips, args["output"], **opts)
    s = res.summary()
    summary = {"output": str(args["output"]), "epochs": s["epochs"], "lines": len(s["lines"]),
               "pulses_used": s["pulses_used"], "sigma_3d_median_m": s["sigma_3d_median_m"],
               "attitude": s["attitude"], "per_line": s["lines"]}
    out_metadata = C.metadata_node("lidarcal_trajectory", summary,
                                   "laser positions rebuilt from multiple-return pulses")
    return True
