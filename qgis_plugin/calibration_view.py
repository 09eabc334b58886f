"""Rows of the calibration table (value, sigma, unit, status) from a calibration JSON / result.

Decision: the dialog reads the saved calibration JSON (the engine's ``CalibrationResult.save``)
rather than a live object, so the table shows exactly what was written: its ``parameters``
block (name -> value, sigma, status; radians and metres). Angles are shown in arc-seconds and
lengths in metres (docs/conventions.md Section 7). A flat layout ('values'/'delta', 'sigmas', 'status') is
accepted too.
"""
import json
import math

NAMES = ("dX", "dY", "dZ", "dw", "dphi", "dk", "dr", "dS")
ANGLES = ("dw", "dphi", "dk")
ARCSEC = 180.0 * 3600.0 / math.pi
LABELS = {"dX": "lever arm X", "dY": "lever arm Y", "dZ": "lever arm Z", "dw": "boresight pitch ω",
          "dphi": "boresight roll φ", "dk": "boresight heading κ", "dr": "range bias", "dS": "mirror-angle scale"}


def _pick(d, *keys):
    for k in keys:
        if isinstance(d, dict) and k in d and d[k] is not None:
            return d[k]
    return None


def _per_param(obj, names):
    """A per-parameter list from a list/tuple or a {name: value} dict."""
    if obj is None:
        return [None] * len(names)
    if isinstance(obj, dict):
        return [obj.get(n) for n in names]
    return list(obj) + [None] * (len(names) - len(obj))


def load(path):
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def rows(data):
    """[(name, label, value, sigma, unit, status)] with angles converted to arc-seconds."""
    if not isinstance(data, dict):
        data = data.to_dict() if hasattr(data, "to_dict") else vars(data)
    params = data.get("parameters")
    if isinstance(params, dict):  # lidarcal.calibration.CalibrationResult.to_dict()
        names = tuple(data.get("parameter_order") or NAMES)
        return [_row(n, (params.get(n) or {}).get("value"), (params.get(n) or {}).get("sigma"),
                     (params.get(n) or {}).get("status")) for n in names]
    names = tuple(_pick(data, "param_names", "names") or NAMES)
    values = _per_param(_pick(data, "values", "delta", "estimates"), names)
    sigmas = _per_param(_pick(data, "sigmas", "sigma", "std"), names)
    status = _per_param(_pick(data, "status", "statuses"), names)
    return [_row(n, v, s, st) for n, v, s, st in zip(names, values, sigmas, status)]


def _row(name, v, s, st):
    if st is not None and str(st) != "estimated":
        s = None  # a held-fixed parameter has no sigma; shown as a dash
    scale, unit = (ARCSEC, "″") if name in ANGLES else ((1.0, "") if name == "dS" else (1.0, "m"))
    return (name, LABELS.get(name, name),
            None if v is None else float(v) * scale,
            None if s is None or (isinstance(s, float) and math.isnan(s)) else float(s) * scale,
            unit, "" if st is None else str(st))


def fmt(value, unit):
    if value is None:
        return "—"
    if unit == "″":
        return "%.1f" % value
    if unit == "m":
        return "%.4f" % value
    return "%.6f" % value
