"""A-priori sensor uncertainties: the files lidarcal reads, as one dict of standard deviations.

Three formats (NGA.SIG.0004 Appendix A needs the a-priori sigmas of every error source):

- the pdal-als-tpu sensor JSON (``{"uncertainties": [{"name": "std_lidar_range", "value": ...}]}``,
  angles in degrees, beam divergence in mrad), e.g. the NCALM Titan files;
- a leeward ``config.toml`` (its ``[uncertainty]`` table, metres and radians);
- a flat JSON/TOML of the canonical keys :data:`UNCERTAINTY_KEYS` in SI units (m, rad).

This module imports nothing else from :mod:`lidarcal.csm`, so the propagation, the covariance sets
and the TPU all read uncertainties without importing each other (no import cycle).
"""
from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

from lidarcal.errors import InputError

__all__ = ["UNCERTAINTY_KEYS", "load_uncertainty", "uncertainty_from_doc", "normalise_uncertainty"]

#: canonical keys (SI: metres, radians) and their defaults when a file does not give them
UNCERTAINTY_KEYS = ("sensor_x", "sensor_y", "sensor_z", "roll", "pitch", "yaw",
                    "boresight_roll", "boresight_pitch", "boresight_yaw",
                    "lever_arm_x", "lever_arm_y", "lever_arm_z", "range", "scan_angle",
                    "beam_divergence")

_DEG = math.pi / 180.0


def _canonical(d):
    out = {k: 0.0 for k in UNCERTAINTY_KEYS}
    unknown = [k for k in d if k not in out and k not in ("units", "system", "source")]
    if unknown:
        raise InputError(f"unknown uncertainty keys {unknown}: use {UNCERTAINTY_KEYS} (metres, radians)")
    for k, v in d.items():
        if k in out:
            try:
                out[k] = float(v)
            except (TypeError, ValueError) as exc:
                raise InputError(f"uncertainty {k}={v!r} is not a number") from exc
            if not math.isfinite(out[k]) or out[k] < 0:
                raise InputError(f"uncertainty {k}={v!r} must be a finite standard deviation >= 0")
    return out


def _from_titan(doc):
    """pdal-als-tpu style JSON: list of {name, value}; angles in degrees, divergence in mrad."""
    vals = {}
    for item in doc["uncertainties"]:
        vals[item["name"]] = float(item["value"])
    m = {"std_lidar_range": [("range", 1.0)],
         "std_scan_angle": [("scan_angle", _DEG)],
         "std_sensor_xy": [("sensor_x", 1.0), ("sensor_y", 1.0)],
         "std_sensor_z": [("sensor_z", 1.0)],
         "std_sensor_rollpitch": [("roll", _DEG), ("pitch", _DEG)],
         "std_sensor_yaw": [("yaw", _DEG)],
         "std_bore_rollpitch": [("boresight_roll", _DEG), ("boresight_pitch", _DEG)],
         "std_bore_yaw": [("boresight_yaw", _DEG)],
         "std_lever_xyz": [("lever_arm_x", 1.0), ("lever_arm_y", 1.0), ("lever_arm_z", 1.0)],
         "beam_divergence": [("beam_divergence", 1e-3)]}
    unknown = [k for k in vals if k not in m]
    if unknown:
        raise InputError(f"unknown uncertainty names {unknown} in the sensor JSON: expected {sorted(m)}")
    out = {}
    for k, v in vals.items():
        for key, f in m[k]:
            out[key] = v * f
    return _canonical(out)


def _from_leeward(table):
    """leeward config.toml [uncertainty]: metres and radians."""
    m = {"gnss_x": "sensor_x", "gnss_y": "sensor_y", "gnss_z": "sensor_z", "roll": "roll",
         "pitch": "pitch", "yaw": "yaw", "boresight_roll": "boresight_roll",
         "boresight_pitch": "boresight_pitch", "boresight_yaw": "boresight_yaw",
         "lever_arm_x": "lever_arm_x", "lever_arm_y": "lever_arm_y", "lever_arm_z": "lever_arm_z",
         "range": "range", "scan_angle": "scan_angle", "beam_divergence": "beam_divergence"}
    unknown = [k for k in table if k not in m]
    if unknown:
        raise InputError(f"unknown keys {unknown} in [uncertainty]: expected {sorted(m)}")
    return _canonical({m[k]: v for k, v in table.items()})


def load_uncertainty(path) -> dict:
    """Read a-priori sensor uncertainties -> dict of standard deviations (m, rad), keys UNCERTAINTY_KEYS.

    Accepts: the pdal-als-tpu JSON (``{"uncertainties": [{"name": "std_lidar_range",
    "value": ...}, ...]}``, angles in degrees, beam divergence in mrad); a leeward
    ``config.toml`` (its ``[uncertainty]`` table, metres/radians; ``beam_divergence`` of
    the top level is used too); or a flat JSON/TOML of the canonical keys in SI units.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read uncertainty file {p}: {exc}") from exc
    try:
        doc = tomllib.loads(text) if p.suffix.lower() == ".toml" else json.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"uncertainty file {p} is not valid {p.suffix[1:] or 'JSON'}: {exc}") from exc
    return uncertainty_from_doc(doc, str(p))


def uncertainty_from_doc(doc, where="uncertainty"):
    """Dict form of :func:`load_uncertainty` (a parsed JSON or TOML document)."""
    if not isinstance(doc, dict):
        raise InputError(f"{where}: expected an object/table")
    try:
        if "uncertainties" in doc:
            return _from_titan(doc)
        if "uncertainty" in doc:
            table = dict(doc["uncertainty"])
            if "beam_divergence" in doc and "beam_divergence" not in table:
                table["beam_divergence"] = doc["beam_divergence"]
            return _from_leeward(table)
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{where}: malformed uncertainty entries ({exc})") from exc
    return _canonical(doc)


def _normalise(unc):
    if isinstance(unc, (str, Path)):
        return load_uncertainty(unc)
    if not isinstance(unc, dict):
        raise InputError("uncertainty must be a dict of standard deviations or a file path")
    if "uncertainties" in unc or "uncertainty" in unc:
        return uncertainty_from_doc(unc)
    return _canonical(unc)


normalise_uncertainty = _normalise
