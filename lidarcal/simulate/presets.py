"""Mission presets and the default injected biases.

``bcit`` replicates the dataset of Habib et al. (2011) Section 4 (Table 1): six strips over
about 1 km x 2 km at BCIT, Burnaby (122 59'W, 49 15'N, UTM 10N), flying heights 1150 m and
540 m (about 1.5 and 3.7 points/m2), strips 1&2, 3&4 and 4&5 flown in opposite directions and
5&6 parallel in the same direction, 37 vertical control points, a Leica ALS50 at 1.064 um
with 0.33 mrad divergence scanning +-25 deg, and the atmosphere of the flight (29.8 C,
visibility 48.3 km, 101.81 kPa). Strips 1&2 fly north/south along the 2 km side (their
across-track direction is X, as in Habib Table 3), strips 3-6 east/west.

Decision (the seeds are silent): the paper's point counts over the full area would be about
13 million; to stay inside the 60 s budget the bcit scene is 0.8 km x 1.6 km and the
east/west lines are 0.8 km long, keeping both densities, heights, the strip pattern and the
control count.

``small`` is the reduced mission for fast tests: four strips over 300 m x 400 m, two at
600 m (opposite directions, N/S) and two at 300 m (parallel, same direction, E), 12 control
points, a few hundred thousand points.

Default biases: Habib Table 2, experiment II (pitch -29.0", roll -91.0", heading 3.6",
range 0.118 m, scale 0.000104) and lever-arm biases chosen here: dX = +0.03 m (lateral),
dY = -0.02 m (along-track), dZ = 0 (the paper holds the vertical lever arm at its in-situ
value; a non-zero dZ could not be told from dr, docs/conventions.md Section 3).
"""
from __future__ import annotations

import copy
import math

ARCSEC = math.pi / (180.0 * 3600.0)

DEFAULT_BIASES = {
    "dX": 0.03, "dY": -0.02, "dZ": 0.0,
    "dw": -29.0 * ARCSEC, "dphi": -91.0 * ARCSEC, "dk": 3.6 * ARCSEC,
    "dr": 0.118, "dS": 0.000104,
}
ZERO_BIASES = {k: 0.0 for k in DEFAULT_BIASES}

_COMMON = {
    "crs": "EPSG:32610",
    "origin_lonlat": [-122.9833, 49.25],
    "base_height_m": 45.0,
    "relief_m": 12.0,
    "wavelength_um": 1.064,
    "beam_divergence_mrad": 0.33,
    "fov_deg": 50.0,
    "pitch_offset_deg": 0.0,
    "crab_deg": 0.0,                            # heading minus track (a strip may set its own)
    "lever_arm_m": [0.0, 0.25, -0.40],          # nominal, laser frame (lateral, along, up)
    "attitude_wander_deg": [0.3, 0.2, 0.3],     # roll, pitch, yaw standard deviations
    "path_wander_m": [1.5, 0.8],                # lateral, vertical
    "gnss_sigma_m": [0.02, 0.02, 0.03],         # E, N, U
    "gnss_tau_s": 30.0,
    "ins_sigma_deg": [0.0015, 0.0015, 0.003],   # roll, pitch, heading (5.4", 5.4", 10.8")
    "ins_tau_s": 60.0,
    "range_sigma_m": 0.02,
    "footprint_range_jitter": 0.25,             # x footprint * tan(incidence)
    "intensity_noise": 0.03,                    # relative standard deviation
    "intensity_ref_dn": 20000.0,                # DN of rho = 1, normal incidence, at the ref range
    "intensity_ref_range_m": 500.0,
    "pt_prf_exponent": 0.0,                     # P_t ~ (PRF / PRF_ref) ** -exponent
    "pt_ref_prf_hz": 100000.0,
    "visibility_km": 48.3,
    "temperature_c": 29.8,
    "pressure_kpa": 101.81,
    "humidity_pct": 40.0,
    "reflectance": {"tree": [0.42, 0.07], "grass": [0.52, 0.06], "soil": [0.30, 0.05],
                    "built-up": [0.16, 0.05]},
    "canopy_extinction_per_m": 0.3,
    "control_sigma_m": 0.0,
    "trajectory_rate_hz": 200.0,
    "lead_s": 4.0,
    "turn_s": 90.0,
    "gps_time_type": "adjusted",
    "chunk_pulses": 400000,
    "extension_m": 60.0,                        # lines start/end this far outside the area
}

_BCIT_W, _BCIT_H = 800.0, 1600.0
_BCIT = dict(_COMMON, **{
    "name": "bcit",
    "extent": [0.0, 0.0, _BCIT_W, _BCIT_H],
    "start_utc": "2009-07-17T21:37:00",
    "n_buildings": 110, "n_trees": 1400, "n_control": 37, "n_roads": 3,
    "strips": [
        {"id": 1, "center": [_BCIT_W / 2, _BCIT_H / 2], "heading_deg": 0.0, "length": _BCIT_H,
         "height": 1150.0, "speed": 60.0, "density": 1.5},
        {"id": 2, "center": [_BCIT_W / 2, _BCIT_H / 2], "heading_deg": 180.0, "length": _BCIT_H,
         "height": 1150.0, "speed": 60.0, "density": 1.5},
        {"id": 3, "center": [_BCIT_W / 2, 330.0], "heading_deg": 90.0, "length": _BCIT_W,
         "height": 540.0, "speed": 60.0, "density": 3.7},
        {"id": 4, "center": [_BCIT_W / 2, 630.0], "heading_deg": 270.0, "length": _BCIT_W,
         "height": 540.0, "speed": 60.0, "density": 3.7},
        {"id": 5, "center": [_BCIT_W / 2, 930.0], "heading_deg": 90.0, "length": _BCIT_W,
         "height": 540.0, "speed": 60.0, "density": 3.7},
        {"id": 6, "center": [_BCIT_W / 2, 1230.0], "heading_deg": 90.0, "length": _BCIT_W,
         "height": 540.0, "speed": 60.0, "density": 3.7},
    ],
})

_SW, _SH = 300.0, 400.0
_SMALL = dict(_COMMON, **{
    "name": "small",
    "extent": [0.0, 0.0, _SW, _SH],
    "start_utc": "2021-06-01T18:00:00",
    "n_buildings": 10, "n_trees": 120, "n_control": 12, "n_roads": 1,
    "relief_m": 6.0,
    "lead_s": 3.0,
    "turn_s": 30.0,
    "extension_m": 30.0,
    "strips": [
        {"id": 1, "center": [_SW / 2, _SH / 2], "heading_deg": 0.0, "length": _SH,
         "height": 600.0, "speed": 50.0, "density": 0.5},
        {"id": 2, "center": [_SW / 2, _SH / 2], "heading_deg": 180.0, "length": _SH,
         "height": 600.0, "speed": 50.0, "density": 0.5},
        {"id": 3, "center": [_SW / 2, 130.0], "heading_deg": 90.0, "length": _SW,
         "height": 300.0, "speed": 50.0, "density": 1.0},
        {"id": 4, "center": [_SW / 2, 270.0], "heading_deg": 90.0, "length": _SW,
         "height": 300.0, "speed": 50.0, "density": 1.0},
    ],
})

PRESETS = {"bcit": _BCIT, "small": _SMALL}


def expand_strip(spec: dict, settings: dict) -> dict:
    """Fill ``prf_hz`` and ``scan_rate_hz`` from the target density (flat-ground swath).

    Pulse density = PRF / (speed * swath) with swath = 2 H tan(FOV / 2); the scan rate makes
    the along-track line spacing (speed / (2 f), two lines a cycle) equal to the mean point
    spacing 1 / sqrt(density).
    """
    s = dict(spec)
    half = math.radians(settings["fov_deg"] / 2.0)
    swath = 2.0 * s["height"] * math.tan(half)
    if "prf_hz" not in s:
        s["prf_hz"] = round(s["density"] * s["speed"] * swath, 1)
    if "scan_rate_hz" not in s:
        s["scan_rate_hz"] = round(s["speed"] * math.sqrt(s["density"]) / 2.0, 3)
    s["swath_m"] = swath
    s["length"] = float(s["length"]) + 2.0 * float(settings.get("extension_m", 0.0))
    return s


def preset(name: str) -> dict:
    """A deep copy of preset ``name``."""
    return copy.deepcopy(PRESETS[name])
