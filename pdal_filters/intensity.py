"""PDAL filters.python stage ``intensity``: range, incidence and atmosphere normalisation of
the intensity (Habib Eq. 35-36, docs/conventions.md Section 5).

All the work is :func:`lidarcal.radiometry.correct_strip` (which calls
:func:`lidarcal.radiometry.correct_intensity`), strip by strip (``PointSourceId``), as
``lidarcal intensity`` does per file: the surface normals, the reference range and the uint16
scale are per strip. Writes ``Intensity`` (uint16, rescaled corrected value) and, when
declared with ``add_dimension``, the extra dimensions of ``lidarcal intensity``:
``intensity_corrected=float``, ``intensity_original=uint16``, ``incidence_angle=float``
(degrees), ``range_m=float``, ``radiometric_flags=uint8`` (1 no normal, 2 clipped).

pdalargs: ``trajectory`` required; ``by`` (``PointSourceId``, default, or ``none``: the
whole view as one strip); ``time_system``, ``crs``; any keyword of
:func:`lidarcal.radiometry.correct_intensity` (``visibility_km``, ``range_exponent``,
``reference_range``, ``max_incidence_deg``, ...).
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

#: correct_intensity keywords a pipeline may not set (arrays, callbacks)
_NOT_OPTIONS = {"xyz", "gps_time", "intensity", "trajectory", "normals", "progress", "cancel", "check_time", "prf"}


def _keys():
    import inspect

    from lidarcal.radiometry import correct_intensity

    sig = inspect.signature(correct_intensity)
    keys = {k: None for k in sig.parameters if k not in _NOT_OPTIONS}
    keys["by"] = "PointSourceId"
    return keys


def intensity(ins, outs):
    import numpy as np
    from lidarcal.radiometry import correct_strip

    global out_metadata
    try:
        given = pdalargs
    except NameError:
        given = None
    args = C.stage_args("intensity", given, _keys())
    if "Intensity" not in ins:
        raise C.InputError("the points have no Intensity dimension to correct")
    by = str(args["by"] or "none")
    if by not in ("PointSourceId", "none"):
        raise C.InputError(f"lidarcal intensity stage: by must be PointSourceId or none, got {by!r}")
    if by == "none":
        parts = [(C.strip_from_ins(ins, spatialreference, args, name="points"), np.arange(len(ins["X"])))]
    else:
        parts = C.strips_from_ins(ins, spatialreference, args)
    opts = {k: v for k, v in args.items() if k not in C.COMMON_KEYS and k != "by" and v is not None}
    traj = C.trajectory_for(args, parts[0][0])
    n = len(ins["X"])
    cols = {k: np.zeros(n) for k in ("Intensity", "intensity_corrected", "incidence_angle", "range_m",
                                     "radiometric_flags", "intensity_original")}
    summaries = []
    for strip, idx in parts:
        if "intensity_original" in strip.dims and not np.any(strip.dims["intensity_original"]):
            del strip.dims["intensity_original"]          # declared by add_dimension, still zero
        orig = strip.dims.get("intensity_original", strip.dims["intensity"])
        res = correct_strip(strip, traj, **opts)
        cols["Intensity"][idx] = res.intensity_u16
        cols["intensity_corrected"][idx] = res.corrected
        cols["incidence_angle"][idx] = np.degrees(res.incidence)
        cols["range_m"][idx] = res.range
        cols["radiometric_flags"][idx] = res.flags
        cols["intensity_original"][idx] = orig
        summaries.append(dict(res.summary(), strip=strip.name))
    for name, values in cols.items():
        C.write_out(outs, ins, name, values)
    out_metadata = C.metadata_node("lidarcal_intensity", {"strips": len(parts), "per_strip": summaries},
                                   "Habib et al. 2011 radiometric correction (Eq. 35-36)")
    return True
