"""PDAL filters.python stage ``reconstruct``: apply a calibration (Habib Eq. 13).

``X_corrected = X_biased - A(x, z, k, beta) delta_hat`` through
:func:`lidarcal.calibration.apply_calibration`, strip by strip (``PointSourceId``), as
``lidarcal apply`` does per file. Writes X, Y, Z; when declared with ``add_dimension``
(e.g. ``"CorrectionX=float", "CorrectionY=float", "CorrectionZ=float"``) also the correction
that was subtracted (metres).

pdalargs: ``trajectory`` and ``calibration`` (calibration.json) required; ``dt`` (s, default
the calibration's), ``time_system``, ``crs``; ``trajectory_errors`` (default false): also
remove the GNSS/INS errors the calibration estimated for each strip (``lidarcal apply
--trajectory-errors``).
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

KEYS = {"calibration": None, "dt": None, "trajectory_errors": False}


def reconstruct(ins, outs):
    import numpy as np
    from lidarcal.calibration import CalibrationResult, apply_calibration

    try:
        given = pdalargs
    except NameError:
        given = None
    args = C.stage_args("reconstruct", given, KEYS, required=("trajectory", "calibration"))
    result = CalibrationResult.load(args["calibration"])
    parts = C.strips_from_ins(ins, spatialreference, args)
    traj = C.trajectory_for(args, parts[0][0])
    n = len(ins["X"])
    xyz_all = np.empty((n, 3))
    corr_all = np.empty((n, 3))
    dt = None if args["dt"] in (None, "") else float(args["dt"])
    for strip, idx in parts:
        xyz, corr = apply_calibration(strip, traj, result, dt=dt,
                                      trajectory_errors=C.as_bool(args["trajectory_errors"]))
        xyz_all[idx] = xyz
        corr_all[idx] = corr
    for j, name in enumerate(("X", "Y", "Z")):
        C.write_out(outs, ins, name, xyz_all[:, j])
        C.write_out(outs, ins, "Correction" + name, corr_all[:, j])
    return True
