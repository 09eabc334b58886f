"""What every stage shares: pdalargs checking, PDAL arrays -> lidarcal objects, metadata.

Decisions where PDAL and the spec are silent:
- the GPS time system of the points is ``pdalargs["time_system"]`` when given, else it is
  detected from the times (:func:`lidarcal.trajectory.detect_time_system`: all within one GPS
  week -> ``week``, else ``adjusted``), because the ``filters.python`` globals do not carry the
  LAS global encoding;
- the CRS is the stage's ``spatialreference`` (WKT), else ``pdalargs["crs"]``;
- strips are told apart by ``PointSourceId`` (ascending), as ``lidarcal`` does when one file
  holds several flight lines.
"""
from __future__ import annotations

import json

import numpy as np

from lidarcal.errors import InputError  # noqa: F401  (stages raise C.InputError)
from lidarcal.pipeline.dims import PDAL_TO_LASPY

#: keys every stage accepts (besides its own)
COMMON_KEYS = {"trajectory": None, "time_system": None, "crs": None}


def stage_args(stage: str, pdalargs, keys: dict, required=("trajectory",)) -> dict:
    """Check ``pdalargs`` (dict or JSON text) against ``keys`` (name -> default); fill defaults."""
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
    from lidarcal.io.outputs import check_parameters
    from lidarcal.options import validate

    out = validate(out, prefix=f"lidarcal {stage} stage: pdalargs ")
    files = [(k, out[k]) for k in ("trajectory", "calibration", "control", "uncertainty") if isinstance(out.get(k), str)]
    outputs = [(k, out[k]) for k in ("output", "sets_output") if isinstance(out.get(k), str) and out[k]]
    check_parameters(inputs=[(f"pdalargs {k}", v) for k, v in files], outputs=[(f"pdalargs {k}", v) for k, v in outputs])
    return out


def _crs(srs, args):
    import pyproj

    value = srs or args.get("crs")
    if not value:
        return None
    try:
        return pyproj.CRS.from_user_input(value)
    except pyproj.exceptions.CRSError as exc:
        raise InputError(f"spatial reference not understood ({exc}); set pdalargs crs to EPSG:nnnn") from None


def strip_from_ins(ins: dict, srs, args: dict, index=None, name=""):
    """A :class:`lidarcal.io.las.Strip` from PDAL arrays (``index`` selects points)."""
    from lidarcal.io.las import Strip
    from lidarcal.trajectory import detect_time_system

    for need in ("X", "Y", "Z"):
        if need not in ins:
            raise InputError(f"the points have no {need} dimension")
    sel = slice(None) if index is None else index
    xyz = np.column_stack([np.asarray(ins[d], np.float64)[sel] for d in ("X", "Y", "Z")])
    t = None
    if "GpsTime" in ins:
        t = np.asarray(ins["GpsTime"], np.float64)[sel]
    dims = {}
    for k, v in ins.items():
        if k in ("X", "Y", "Z", "GpsTime"):
            continue
        if k == "ScanAngleRank":
            dims["scan_angle"] = np.asarray(v, np.float64)[sel]
        else:
            dims[PDAL_TO_LASPY.get(k, k)] = np.asarray(v)[sel]
    ts = args.get("time_system") or (detect_time_system(t) if t is not None and t.size else None)
    return Strip(xyz=xyz, gps_time=t, dims=dims, crs=_crs(srs, args), time_system=ts, name=name)


def split_by_source(ins: dict):
    """[(point source id, index array)] in ascending id order (one entry when there is none)."""
    n = len(ins["X"])
    if "PointSourceId" not in ins:
        return [(None, np.arange(n))]
    ids = np.asarray(ins["PointSourceId"])
    order = np.argsort(ids, kind="stable")
    uniq, start = np.unique(ids[order], return_index=True)
    bounds = list(start) + [n]
    return [(int(u), np.sort(order[bounds[i]:bounds[i + 1]])) for i, u in enumerate(uniq)]


def strips_from_ins(ins: dict, srs, args: dict):
    """[(Strip, index array)] per PointSourceId."""
    out = []
    for pid, idx in split_by_source(ins):
        out.append((strip_from_ins(ins, srs, args, idx, name=f"source{pid}" if pid is not None else "points"), idx))
    return out


def trajectory_for(args: dict, strip):
    from lidarcal.trajectory import read_trajectory

    return read_trajectory(args["trajectory"], crs=strip.crs, time_system=strip.time_system)


def write_out(outs: dict, ins: dict, name: str, values) -> bool:
    """Put ``values`` into ``outs[name]`` in the dimension's own dtype when the dimension exists."""
    if name not in ins:
        return False
    outs[name] = np.asarray(values).astype(ins[name].dtype, copy=False)
    return True


def metadata_node(name: str, summary: dict, description: str) -> dict:
    """A PDAL ``out_metadata`` tree: the summary as JSON text, each scalar as a child."""
    children = []
    for k, v in summary.items():
        if isinstance(v, bool):
            children.append({"name": k, "value": v, "type": "boolean", "description": k, "children": []})
        elif isinstance(v, (int, np.integer)):
            children.append({"name": k, "value": int(v), "type": "integer", "description": k, "children": []})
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
