"""The engine side of lidarcal's PDAL ``filters.python`` stages (docs/pdal.md).

Each stage is one function ``f(arrays, pdalargs, spatialreference) -> (arrays, metadata)``:
``arrays`` the point view as PDAL hands it (dimension name -> 1-D numpy array, PDAL names and
types), ``pdalargs`` a dict, JSON text or None (PDAL 2.8 passes None when the stage has no
``pdalargs``), ``spatialreference`` any form PDAL 2.5-2.8 passes (see
:func:`parse_spatialreference`). It returns the arrays to write (each in its dimension's own
dtype; only dimensions present in ``arrays``) and the stage metadata (a PDAL metadata node).
The scripts in ``pdal_filters/`` are thin shims that call these; nothing here imports PDAL.

- :func:`calibrate`   Habib Eq. 8, 25-28 via :func:`lidarcal.calibration.calibrate`
- :func:`reconstruct` Habib Eq. 13 via :func:`lidarcal.calibration.apply_calibration`
- :func:`intensity`   Habib Eq. 35-36 via :func:`lidarcal.radiometry.correct_strip`
- :func:`covariance`  NGA Eq. 3 linearised via :func:`lidarcal.csm.tpu.point_tpu`, sets by
  :func:`lidarcal.csm.precomputed.group_covariances` (NGA Appendix B), as ``lidarcal tpu``

Decisions where PDAL and the spec are silent:
- the GPS time system of the points is ``pdalargs["time_system"]`` when given, else it is
  detected from the times (:func:`lidarcal.trajectory.detect_time_system`), because the
  ``filters.python`` globals do not carry the LAS global encoding;
- the CRS is the stage's ``spatialreference``, else ``pdalargs["crs"]``;
- strips are told apart by ``PointSourceId`` (ascending), as ``lidarcal`` does when one file
  holds several flight lines.
"""
from __future__ import annotations

import json

import numpy as np

from ..errors import InputError
from .dims import PDAL_TO_LASPY

#: keys every stage accepts (besides its own)
COMMON_KEYS = {"trajectory": None, "time_system": None, "crs": None}


# ---------------------------------------------------------------- spatial reference
def parse_spatialreference(srs, fallback=None):
    """A :class:`pyproj.CRS` (or None) from any ``spatialreference`` PDAL hands a stage.

    Forms (PDAL 2.5-2.8, python plugins 1.6): WKT text (older plugins), PROJJSON (text or
    dict), the ``{"srs": {"wkt", "compoundwkt", "proj4", "json", ...}}`` object of python
    plugins 1.6.7 (as a dict, or its JSON text), empty (``""``, None, or that object with
    empty strings: no spatial reference). ``fallback`` (e.g. ``pdalargs["crs"]``, ``EPSG:nnnn``)
    is used when ``srs`` is empty.
    """
    import pyproj

    def crs_of(value):
        if value is None:
            return None
        if isinstance(value, pyproj.CRS):
            return value
        if isinstance(value, dict):
            if "srs" in value and isinstance(value["srs"], (dict, str)):
                return crs_of(value["srs"])
            if "type" in value:                               # PROJJSON
                return pyproj.CRS.from_json_dict(value)
            for key in ("json", "compoundwkt", "wkt", "horizontal", "proj4"):
                inner = value.get(key)
                if inner:                                     # the richest non-empty form
                    return crs_of(inner)
            return None
        text = str(value).strip()
        if not text:
            return None
        if text.startswith("{"):
            try:
                return crs_of(json.loads(text))
            except json.JSONDecodeError:
                pass
        return pyproj.CRS.from_user_input(text)

    try:
        crs = crs_of(srs)
        if crs is None and fallback:
            crs = crs_of(fallback)
    except (pyproj.exceptions.CRSError, TypeError, ValueError) as exc:
        raise InputError(f"spatial reference not understood ({exc}); set pdalargs crs to EPSG:nnnn") from None
    return crs


def pdal_spatialreference(wkt: str) -> dict:
    """The ``spatialreference`` object python plugins 1.6.7 hand a stage, from WKT (the
    embedded executor's form; keys as PDAL's ``SpatialReference`` JSON, empty strings when
    there is no spatial reference)."""
    empty = {"compoundwkt": "", "horizontal": "", "isgeocentric": False, "isgeographic": False,
             "json": "", "prettycompoundwkt": "", "prettywkt": "", "proj4": "",
             "units": {"horizontal": "unknown", "vertical": ""}, "vertical": "", "wkt": ""}
    if not wkt:
        return {"srs": empty}
    import pyproj

    crs = pyproj.CRS.from_user_input(wkt)
    horiz = crs.sub_crs_list[0] if crs.is_compound and crs.sub_crs_list else crs
    vert = crs.sub_crs_list[1] if crs.is_compound and len(crs.sub_crs_list) > 1 else None
    wkt1 = horiz.to_wkt("WKT1_GDAL") or ""
    out = dict(empty, compoundwkt=crs.to_wkt(), horizontal=wkt1, wkt=wkt1,
               isgeocentric=bool(crs.is_geocentric), isgeographic=bool(crs.is_geographic),
               json=crs.to_json_dict(), prettywkt=horiz.to_wkt("WKT1_GDAL", pretty=True) or "",
               prettycompoundwkt=crs.to_wkt(pretty=True), proj4=_proj4(crs),
               vertical=vert.to_wkt("WKT1_GDAL") if vert is not None else "")
    return {"srs": out}


def _proj4(crs) -> str:
    import warnings

    with warnings.catch_warnings():      # PROJ strings lose information; PDAL sends one anyway
        warnings.simplefilter("ignore", UserWarning)
        return crs.to_proj4() or ""


# ---------------------------------------------------------------- pdalargs, arrays -> Strip
def stage_args(stage: str, pdalargs, keys: dict, required=("trajectory",)) -> dict:
    """Check ``pdalargs`` (dict, JSON text or None) against ``keys`` (name -> default)."""
    if pdalargs is None:
        pdalargs = {}
    if isinstance(pdalargs, str):
        try:
            pdalargs = json.loads(pdalargs) if pdalargs.strip() else {}
        except json.JSONDecodeError:
            raise InputError(f"lidarcal {stage} stage: pdalargs is not JSON: {pdalargs!r}") from None
    if not isinstance(pdalargs, dict):
        raise InputError(f"lidarcal {stage} stage: pdalargs must be a JSON object, got {type(pdalargs).__name__}")
    allowed = dict(COMMON_KEYS, **keys)
    unknown = sorted(set(pdalargs) - set(allowed))
    if unknown:
        raise InputError(f"lidarcal {stage} stage: unknown pdalargs key(s) {', '.join(unknown)}; "
                         f"known keys: {', '.join(sorted(allowed))}")
    missing = [k for k in required if pdalargs.get(k) in (None, "")]
    if missing:
        raise InputError(f"lidarcal {stage} stage: pdalargs must give {', '.join(missing)} "
                         f"(e.g. \"pdalargs\": {{\"{missing[0]}\": \"path\"}})")
    out = dict(allowed)
    out.update(pdalargs)
    if out["time_system"] not in (None, "week", "adjusted"):
        raise InputError(f"lidarcal {stage} stage: time_system must be 'week' or 'adjusted', got {out['time_system']!r}")
    # the engine's option ranges and output guard, shared with the CLI and QGIS (docs/inputs-outputs.md)
    from ..io.outputs import check_parameters
    from ..options import validate

    out = validate(out, prefix=f"lidarcal {stage} stage: pdalargs ")
    files = [(k, out[k]) for k in ("trajectory", "calibration", "control", "uncertainty") if isinstance(out.get(k), str)]
    outputs = [(k, out[k]) for k in ("output", "sets_output") if isinstance(out.get(k), str) and out[k]]
    check_parameters(inputs=[(f"pdalargs {k}", v) for k, v in files], outputs=[(f"pdalargs {k}", v) for k, v in outputs])
    return out


def strip_from_arrays(arrays: dict, crs, args: dict, index=None, name=""):
    """A :class:`lidarcal.io.las.Strip` from PDAL arrays (``index`` selects points)."""
    from ..io.las import Strip
    from ..trajectory import detect_time_system

    for need in ("X", "Y", "Z"):
        if need not in arrays:
            raise InputError(f"the points have no {need} dimension")
    sel = slice(None) if index is None else index
    xyz = np.column_stack([np.asarray(arrays[d], np.float64)[sel] for d in ("X", "Y", "Z")])
    t = np.asarray(arrays["GpsTime"], np.float64)[sel] if "GpsTime" in arrays else None
    dims = {}
    for k, v in arrays.items():
        if k in ("X", "Y", "Z", "GpsTime"):
            continue
        if k == "ScanAngleRank":
            dims["scan_angle"] = np.asarray(v, np.float64)[sel]
        else:
            dims[PDAL_TO_LASPY.get(k, k)] = np.asarray(v)[sel]
    ts = args.get("time_system") or (detect_time_system(t) if t is not None and t.size else None)
    return Strip(xyz=xyz, gps_time=t, dims=dims, crs=crs, time_system=ts, name=name)


def split_by_source(arrays: dict):
    """[(point source id, index array)] in ascending id order (one entry when there is none)."""
    n = len(arrays["X"])
    if "PointSourceId" not in arrays:
        return [(None, np.arange(n))]
    ids = np.asarray(arrays["PointSourceId"])
    order = np.argsort(ids, kind="stable")
    uniq, start = np.unique(ids[order], return_index=True)
    bounds = list(start) + [n]
    return [(int(u), np.sort(order[bounds[i]:bounds[i + 1]])) for i, u in enumerate(uniq)]


def strips_from_arrays(arrays: dict, crs, args: dict):
    """[(Strip, index array)] per PointSourceId."""
    return [(strip_from_arrays(arrays, crs, args, idx, name=f"source{pid}" if pid is not None else "points"), idx)
            for pid, idx in split_by_source(arrays)]


def _trajectory(args: dict, strip):
    from ..trajectory import read_trajectory

    return read_trajectory(args["trajectory"], crs=strip.crs, time_system=strip.time_system)


def _put(outs: dict, arrays: dict, name: str, values) -> None:
    """``outs[name]`` = values in the dimension's own dtype, when the dimension exists."""
    if name in arrays:     # contiguous: PDAL's plugin reads the buffer and ignores strides
        outs[name] = np.ascontiguousarray(np.asarray(values).astype(arrays[name].dtype, copy=False))


def metadata_node(name: str, summary: dict, description: str) -> dict:
    """A PDAL ``out_metadata`` tree: the summary as JSON text, each scalar as a child."""
    children = []
    for k, v in summary.items():
        if isinstance(v, (bool, np.bool_)):  # python plugins 1.6.7 would print a boolean as Python's False
            children.append({"name": k, "value": "true" if v else "false", "type": "string", "description": k,
                             "children": []})
        elif isinstance(v, (int, np.integer)):
            children.append({"name": k, "value": int(v), "type": "integer", "description": k, "children": []})
        elif isinstance(v, (float, np.floating)) and not np.isfinite(v):   # PDAL's JSON has no NaN
            children.append({"name": k, "value": str(float(v)), "type": "string", "description": k, "children": []})
        elif isinstance(v, (float, np.floating)):
            children.append({"name": k, "value": float(v), "type": "double", "description": k, "children": []})
        elif isinstance(v, str):
            children.append({"name": k, "value": v, "type": "string", "description": k, "children": []})
    return {"name": name, "value": json.dumps(summary, default=_jsonable), "type": "string",
            "description": description, "children": children}


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def as_bool(v) -> bool:
    """pdalargs booleans may come as JSON booleans or as text from an override."""
    if isinstance(v, str):
        return v.strip().lower() in ("1", "true", "yes", "on")
    return bool(v)


# ---------------------------------------------------------------- calibrate (Habib Eq. 8, 25-28)
CALIBRATE_KEYS = {"output": "calibration.json", "control": None, "pairs": "auto", "params": None, "apply": False}


def calibrate(arrays: dict, pdalargs, spatialreference):
    """Estimate the 8 biases from every strip of the view (``PointSourceId``); write
    ``output`` (calibration.json); with ``apply`` also return corrected X, Y, Z (Eq. 13)."""
    from ..biasmodel import PARAM_NAMES
    from ..calibration import DEFAULTS, apply_calibration
    from ..calibration import calibrate as run_calibration

    args = stage_args("calibrate", pdalargs, dict(CALIBRATE_KEYS, **{k: None for k in DEFAULTS}))
    crs = parse_spatialreference(spatialreference, args.get("crs"))
    parts = strips_from_arrays(arrays, crs, args)
    strips = [s for s, _ in parts]
    traj = _trajectory(args, strips[0])
    control = None
    if args["control"]:
        from ..io.control import read_control

        control = read_control(args["control"])
    params = args["params"]
    if isinstance(params, str):
        params = [p.strip() for p in params.split(",") if p.strip()]
    engine_opts = {k: args[k] for k in DEFAULTS if args.get(k) is not None}
    result = run_calibration(strips, traj, control=control, pairs=args["pairs"], params=params, **engine_opts)
    result.save(args["output"])
    summary = {"output": str(args["output"]), "strips": len(strips), "sigma0": float(result.sigma0),
               "iterations": int(result.iterations), "converged": bool(result.converged)}
    for j, name in enumerate(PARAM_NAMES):
        summary[name] = float(result.delta[j])
        summary[name + "_sigma"] = float(result.sigmas[j])
        summary[name + "_status"] = result.status.get(name, "fixed")
    outs = {}
    if as_bool(args["apply"]):
        xyz = np.column_stack([np.asarray(arrays[d], np.float64) for d in ("X", "Y", "Z")])
        for strip, idx in parts:
            xyz[idx], _ = apply_calibration(strip, traj, result)
        for j, d in enumerate("XYZ"):
            _put(outs, arrays, d, xyz[:, j])
    return outs, metadata_node("lidarcal_calibration", summary,
                               "Habib et al. 2011 quasi-rigorous calibration (Eq. 8, 25, 26, 28)")


# ---------------------------------------------------------------- reconstruct (Habib Eq. 13)
RECONSTRUCT_KEYS = {"calibration": None, "dt": None, "trajectory_errors": False}


def reconstruct(arrays: dict, pdalargs, spatialreference):
    """``X_corrected = X_biased - A delta_hat`` per strip; also ``CorrectionX/Y/Z`` when declared."""
    from ..calibration import CalibrationResult, apply_calibration

    args = stage_args("reconstruct", pdalargs, RECONSTRUCT_KEYS, required=("trajectory", "calibration"))
    result = CalibrationResult.load(args["calibration"])
    crs = parse_spatialreference(spatialreference, args.get("crs"))
    parts = strips_from_arrays(arrays, crs, args)
    traj = _trajectory(args, parts[0][0])
    n = len(arrays["X"])
    xyz_all, corr_all = np.empty((n, 3)), np.empty((n, 3))
    dt = None if args["dt"] in (None, "") else float(args["dt"])
    for strip, idx in parts:
        xyz_all[idx], corr_all[idx] = apply_calibration(strip, traj, result, dt=dt,
                                                        trajectory_errors=as_bool(args["trajectory_errors"]))
    outs = {}
    for j, d in enumerate("XYZ"):
        _put(outs, arrays, d, xyz_all[:, j])
        _put(outs, arrays, "Correction" + d, corr_all[:, j])
    summary = {"points": int(n), "strips": len(parts), "calibration": str(args["calibration"]),
               "max_correction_m": float(np.abs(corr_all).max()) if n else 0.0}
    return outs, metadata_node("lidarcal_reconstruct", summary, "Habib et al. 2011 Eq. 13")


# ---------------------------------------------------------------- intensity (Habib Eq. 35-36)
#: correct_intensity keywords a pipeline may not set (arrays, callbacks)
_NOT_OPTIONS = {"xyz", "gps_time", "intensity", "trajectory", "normals", "progress", "cancel", "check_time", "prf"}
INTENSITY_DIMS = ("Intensity", "intensity_corrected", "incidence_angle", "range_m", "radiometric_flags",
                  "intensity_original")


def _intensity_keys():
    import inspect

    from ..radiometry import correct_intensity

    keys = {k: None for k in inspect.signature(correct_intensity).parameters if k not in _NOT_OPTIONS}
    keys["by"] = "PointSourceId"
    return keys


def intensity(arrays: dict, pdalargs, spatialreference):
    """Range / incidence / atmosphere normalisation per strip, as ``lidarcal intensity``."""
    from ..radiometry import correct_strip

    args = stage_args("intensity", pdalargs, _intensity_keys())
    if "Intensity" not in arrays:
        raise InputError("the points have no Intensity dimension to correct")
    by = str(args["by"] or "none")
    if by not in ("PointSourceId", "none"):
        raise InputError(f"lidarcal intensity stage: by must be PointSourceId or none, got {by!r}")
    crs = parse_spatialreference(spatialreference, args.get("crs"))
    if by == "none":
        parts = [(strip_from_arrays(arrays, crs, args, name="points"), np.arange(len(arrays["X"])))]
    else:
        parts = strips_from_arrays(arrays, crs, args)
    opts = {k: v for k, v in args.items() if k not in COMMON_KEYS and k != "by" and v is not None}
    traj = _trajectory(args, parts[0][0])
    n = len(arrays["X"])
    cols = {k: np.zeros(n) for k in INTENSITY_DIMS}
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
    outs = {}
    for name, values in cols.items():
        _put(outs, arrays, name, values)
    return outs, metadata_node("lidarcal_intensity", {"strips": len(parts), "per_strip": summaries},
                               "Habib et al. 2011 radiometric correction (Eq. 35-36)")


# ---------------------------------------------------------------- covariance (NGA Eq. 3, App. B)
TPU_NAMES = {"TpuStdX": "std_x", "TpuStdY": "std_y", "TpuStdZ": "std_z", "TpuCovXY": "cov_xy",
             "TpuCovXZ": "cov_xz", "TpuCovYZ": "cov_yz"}
COVSET_DIM = "CovarianceSetID"          # lidarcal.csm.precomputed.COVSET_DIM
COVARIANCE_KEYS = {"uncertainty": None, "set_step": 0.05, "sets_output": None}


def covariance(arrays: dict, pdalargs, spatialreference, view: int = 1):
    """Per-point TPU (NGA Eq. 3 linearised) into the declared ``TpuStd*``/``TpuCov*``, and with
    ``CovarianceSetID`` declared the NGA Appendix B sets of ``lidarcal tpu --covariance-sets``
    (:func:`lidarcal.csm.precomputed.group_covariances`, relative step ``set_step``); with
    ``sets_output`` the set table is written as :meth:`CovarianceSets.to_dict` JSON, so that
    ``<file>.covsets.json`` next to the LAS makes it readable by
    :func:`lidarcal.csm.precomputed.read_sets`. A ``#`` in ``sets_output`` is replaced by
    ``view`` (the shim counts its calls, one per point view, in the order ``writers.las``
    numbers its ``#`` files)."""
    from ..csm.precomputed import COVSET_DIM as ENGINE_DIM
    from ..csm.precomputed import CovarianceSets, dataset_metadata, group_covariances
    from ..csm.tpu import _normalise, covariance_matrices, point_tpu
    from ..io.atomic import atomic_write_json

    assert ENGINE_DIM == COVSET_DIM
    args = stage_args("covariance", pdalargs, COVARIANCE_KEYS, required=("trajectory", "uncertainty"))
    if "CovarianceSetId" in arrays and COVSET_DIM not in arrays:
        raise InputError("lidarcal covariance stage: the dimension is CovarianceSetID (NGA.SIG.0004 "
                         "Table 5), not CovarianceSetId; declare \"CovarianceSetID=uint32\"")
    wanted = [k for k in list(TPU_NAMES) + [COVSET_DIM] if k in arrays]
    if not wanted:
        raise InputError("lidarcal covariance stage: declare the dimensions to write, e.g. "
                         "\"add_dimension\": [\"TpuStdX=float\", \"TpuStdY=float\", \"TpuStdZ=float\"]")
    crs = parse_spatialreference(spatialreference, args.get("crs"))
    strip = strip_from_arrays(arrays, crs, args, name="points")
    if strip.gps_time is None:
        raise InputError("the points have no GpsTime: TPU needs each point's time to find the sensor")
    unc = _normalise(args["uncertainty"])       # file path or object, as point_tpu takes
    traj = _trajectory(args, strip)
    tpu = point_tpu(strip.xyz, strip.gps_time, traj, unc, strip.dims.get("scan_angle"))
    outs = {}
    for dim, key in TPU_NAMES.items():
        _put(outs, arrays, dim, tpu[key])
    summary = {"points": int(strip.n), "median_std_z": float(np.median(tpu["std_z"])),
               "p95_std_z": float(np.percentile(tpu["std_z"], 95))}
    if COVSET_DIM in arrays:
        step = float(args["set_step"])
        if not step > 0:
            raise InputError(f"lidarcal covariance stage: set_step must be positive, got {step}")
        # the stored (float32 when declared float) values, as `lidarcal tpu` groups them
        stored = {k: np.asarray(outs.get(d, tpu[k])).astype(float) for d, k in TPU_NAMES.items()}
        set_ids, ids, set_cov = group_covariances(covariance_matrices(stored), rel_step=step)
        _put(outs, arrays, COVSET_DIM, set_ids)
        summary["covariance_sets"] = int(ids.size)
        if args["sets_output"]:
            sets = CovarianceSets(ids, set_cov, metadata=dict(dataset_metadata(strip), source="lidarcal covariance stage",
                                                              uncertainty=unc))
            path = str(args["sets_output"]).replace("#", str(int(view)))
            atomic_write_json(path, sets.to_dict())
            summary["sets_output"] = path
    return outs, metadata_node("lidarcal_tpu", summary, "NGA.SIG.0004 per-point TPU")


#: stage name -> engine function (the shims in pdal_filters/ call these)
STAGES = {"calibrate": calibrate, "reconstruct": reconstruct, "intensity": intensity, "covariance": covariance}


# ---------------------------------------------------------------- trajectory rebuild
TRAJECTORY_KEYS = {"output": None, "knot_spacing": None, "rate": None, "min_separation": None, "min_pulses": None,
                   "gap": None, "robust": None, "accel_psd": None, "attitude": None}
_FLOAT_KEYS = ("knot_spacing", "rate", "min_separation", "gap", "accel_psd")


def trajectory(arrays: dict, pdalargs, spatialreference):
    """Laser positions rebuilt from the first and last returns of each pulse
    (:func:`lidarcal.trajectory_rebuild.rebuild_to_file`, docs/trajectory-rebuild.md) into the
    CSV ``output``; the points pass through unchanged (no arrays returned)."""
    from ..trajectory_rebuild import rebuild_to_file

    args = stage_args("trajectory", pdalargs, TRAJECTORY_KEYS, required=("output",))
    if "GpsTime" not in arrays or "ReturnNumber" not in arrays:
        raise InputError("lidarcal trajectory stage: the points need GpsTime and ReturnNumber (the first "
                         "and last returns of each pulse are paired)")
    crs = parse_spatialreference(spatialreference, args.get("crs"))
    strips = [s for s, _ in strips_from_arrays(arrays, crs, args)]
    opts = {k: args[k] for k in TRAJECTORY_KEYS if k != "output" and args.get(k) not in (None, "")}
    for k in _FLOAT_KEYS + ("min_pulses",):
        if k in opts:
            try:
                opts[k] = int(opts[k]) if k == "min_pulses" else float(opts[k])
            except (TypeError, ValueError):
                raise InputError(f"lidarcal trajectory stage: {k} must be a number, got {opts[k]!r}") from None
    if "attitude" in opts:
        opts["attitude"] = as_bool(opts["attitude"])
    s = rebuild_to_file(strips, args["output"], **opts).summary()
    summary = {"output": str(args["output"]), "epochs": s["epochs"], "lines": len(s["lines"]),
               "pulses_used": s["pulses_used"], "sigma_3d_median_m": s["sigma_3d_median_m"],
               "attitude": s["attitude"], "per_line": s["lines"]}
    return {}, metadata_node("lidarcal_trajectory", summary, "laser positions rebuilt from multiple-return pulses")
