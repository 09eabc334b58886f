"""Writing a simulated mission to a folder, and :class:`Mission` to load it back.

Files in ``out_dir`` (all written atomically):

- ``strip{N}.laz``: one LAZ per strip, LAS 1.4 point format 6, scale 0.001 m, offset the floor
  of the minimum coordinate, adjusted standard GPS time (global encoding bit set), point
  source id = strip number N, scan angle = mirror encoder angle (degrees, LAS sign: positive
  right of the flight direction), intensity uint16, return number/count, classification =
  true land cover (2 soil, 3 grass, 5 tree, 6 built-up). Points are in pulse order, returns of
  a pulse in range order.
- ``trajectory_sbet.out``: the recorded GNSS/INS trajectory of all strips as an Applanix SBET
  (geodetic latitude/longitude radians via pyproj, ellipsoidal height, roll/pitch/**true**
  heading radians; time in the LAS time system, adjusted standard GPS time). Between strips
  the file has gaps (the turns are not flown).
- ``trajectory.csv``: the same records as ``GpsTime,X,Y,Z,Roll,Pitch,Heading`` in the projected
  CRS, attitude in degrees; its heading is the **grid** heading (the CSV is in map
  coordinates, so :func:`lidarcal.trajectory.read_trajectory` uses it as is).
- ``control.csv``: vertical control points ``id,x,y,z`` at the centres of flat open plazas.
- ``truth.npz``: per strip N, in point order: ``strip{N}_xyz`` (true coordinates),
  ``strip{N}_reflectance``, ``strip{N}_incidence`` (rad), ``strip{N}_class``, and
  ``strip{N}_range`` (true range, m), ``strip{N}_fraction`` (share of the beam energy of the
  return); ``control_xyz`` (true control coordinates).
- ``mission.json``: every setting, the injected biases (docs/conventions.md Section 2 units and in
  arc-seconds), the seed, the CRS, the extinction coefficient, strip facts and file names.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import List

import numpy as np

from ..errors import InputError
from ..io.atomic import atomic_path, atomic_write_json, atomic_write_text

log = logging.getLogger(__name__)

SBET_NAME = "trajectory_sbet.out"
CSV_NAME = "trajectory.csv"
CONTROL_NAME = "control.csv"
TRUTH_NAME = "truth.npz"
MISSION_NAME = "mission.json"


@dataclass
class Mission:
    """A simulated mission on disk. Build with :func:`lidarcal.simulate.simulate` or :meth:`load`."""

    out: Path
    strip_paths: List[Path]
    sbet_path: Path
    csv_path: Path
    control_path: Path
    truth_path: Path
    mission_path: Path
    settings: dict
    biases: dict
    crs: object = None
    seed: int = 0
    strip_ids: List[int] = field(default_factory=list)

    @classmethod
    def load(cls, out_dir) -> "Mission":
        """Load a mission folder written by :func:`lidarcal.simulate.simulate`."""
        out = Path(out_dir)
        mp = out / MISSION_NAME
        if not mp.is_file():
            raise InputError(f"{out} holds no {MISSION_NAME}; simulate the mission first "
                             "(lidarcal simulate --out DIR)")
        try:
            meta = json.loads(mp.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{mp} is not valid JSON ({exc}); simulate the mission again") from None
        import pyproj

        files = meta["files"]
        m = cls(out=out, strip_paths=[out / f for f in files["strips"]], sbet_path=out / files["sbet"],
                csv_path=out / files["csv"], control_path=out / files["control"],
                truth_path=out / files["truth"], mission_path=mp, settings=meta["settings"],
                biases=dict(meta["biases"]), crs=pyproj.CRS.from_user_input(meta["crs"]),
                seed=int(meta["seed"]), strip_ids=[int(s["id"]) for s in meta["strips"]])
        missing = [str(p) for p in m.strip_paths + [m.sbet_path, m.csv_path, m.control_path, m.truth_path]
                   if not p.is_file()]
        if missing:
            raise InputError(f"mission {out} is incomplete: missing {', '.join(missing)}; simulate it again")
        return m

    @property
    def meta(self) -> dict:
        return json.loads(self.mission_path.read_text())

    @property
    def delta(self) -> np.ndarray:
        """The injected biases as an (8,) vector in ``lidarcal.biasmodel.PARAM_NAMES`` order."""
        from ..biasmodel import PARAM_NAMES

        return np.array([self.biases[k] for k in PARAM_NAMES], float)

    def truth(self) -> list:
        """Per strip (order of ``strip_paths``): dict of true 'xyz', 'reflectance',
        'incidence', 'class', 'range', 'fraction' arrays in point order."""
        with np.load(self.truth_path) as z:
            out = []
            for sid in self.strip_ids:
                d = {}
                for key in ("xyz", "reflectance", "incidence", "class", "range", "fraction"):
                    name = f"strip{sid}_{key}"
                    if name in z:
                        d[key] = z[name]
                out.append(d)
            return out

    def control_truth(self) -> np.ndarray:
        with np.load(self.truth_path) as z:
            return z["control_xyz"]

    def trajectory(self, which: str = "sbet"):
        """The recorded trajectory read back with :func:`lidarcal.trajectory.read_trajectory`."""
        from ..trajectory import read_trajectory

        path = self.sbet_path if which == "sbet" else self.csv_path
        return read_trajectory(path, crs=self.crs, time_system="adjusted")


def _crs_obj(code):
    import pyproj

    return pyproj.CRS.from_user_input(code)


def write_strip(out: Path, settings, line, st, spec, origin, crs):
    """Write one strip's LAZ; returns (path, truth entries, facts)."""
    from ..io.las import new_las

    ox, oy = origin
    sid = line.strip_id
    xyz = st["xyz"] + np.array([ox, oy, 0.0])
    path = out / f"strip{sid}.laz"
    dims = {
        "intensity": st["intensity"], "return_number": st["return_number"],
        "number_of_returns": st["number_of_returns"], "classification": st["classification"],
        "point_source_id": np.full(xyz.shape[0], sid, np.uint16), "scan_angle": st["scan_angle"],
        "scan_direction_flag": st["scan_direction_flag"], "edge_of_flight_line": st["edge_of_flight_line"],
    }
    new_las(path, xyz, dims, crs=crs, gps_time=st["gps_time"],
            gps_time_type=settings["gps_time_type"], point_format=6, scale=0.001)
    truth = {
        f"strip{sid}_xyz": st["xyz_true"] + np.array([ox, oy, 0.0]),
        f"strip{sid}_reflectance": st["reflectance"].astype(np.float32),
        f"strip{sid}_incidence": st["incidence"].astype(np.float32),
        f"strip{sid}_class": st["classification"],
        f"strip{sid}_range": st["range"],
        f"strip{sid}_fraction": st["fraction"].astype(np.float32),
    }
    facts = {"id": sid, "file": path.name, "points": int(xyz.shape[0]),
             "pulses": int(line.n_pulses), "heading_deg": spec["heading_deg"],
             "height_m": spec["height"], "speed_mps": spec["speed"], "prf_hz": spec["prf_hz"],
             "scan_rate_hz": spec["scan_rate_hz"], "swath_m": spec["swath_m"],
             "gps_time_start": float(line.t0), "gps_time_end": float(line.t0 + line.duration),
             "target_density_per_m2": spec["density"]}
    return path, truth, facts


def write_outputs(out: Path, settings, biases, seed, scene, lines, written, control, extra, origin) -> Mission:
    """Write the trajectory, control, truth and mission files (see the module docstring).

    ``written``: per strip, the (path, truth entries, facts) of :func:`write_strip`.
    """
    import pyproj

    from ..sensor.crs import grid_north_azimuth
    from ..trajectory import Trajectory, write_sbet, write_trajectory_csv
    from .run import biases_display

    crs = _crs_obj(settings["crs"])
    ox, oy = origin
    strip_paths = [w[0] for w in written]
    truth = {}
    for w in written:
        truth.update(w[1])
    facts = [w[2] for w in written]
    truth["control_xyz"] = control[0] + np.array([ox, oy, 0.0])
    truth_path = out / TRUTH_NAME
    with atomic_path(truth_path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **truth)

    # trajectory: all strips, recorded (what the GNSS/INS delivers)
    te = np.concatenate([ln.te for ln in lines])
    pos = np.concatenate([ln.pos_rec for ln in lines]) + np.array([ox, oy, 0.0])
    roll = np.concatenate([ln.roll_rec for ln in lines])
    pitch = np.concatenate([ln.pitch_rec for ln in lines])
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    grid_heading = wrap(np.concatenate([ln.heading_rec for ln in lines]))
    conv = grid_north_azimuth(pos, crs)               # grid = true + azimuth of true north
    true_heading = wrap(grid_heading - conv)
    geo = pyproj.Transformer.from_crs(crs, "EPSG:4979", always_xy=True)
    lon, lat, _ = geo.transform(pos[:, 0], pos[:, 1], pos[:, 2])
    vel = np.zeros_like(pos)
    for ln, sl in zip(lines, np.split(np.arange(te.size), np.cumsum([ln.te.size for ln in lines])[:-1])):
        p = pos[sl]
        v = np.gradient(p, ln.te, axis=0)
        vel[sl] = np.column_stack([v[:, 1], v[:, 0], -v[:, 2]])   # north, east, down
    sbet_path = out / SBET_NAME
    write_sbet(sbet_path, te, np.radians(lat), np.radians(lon), pos[:, 2], roll, pitch, true_heading,
               vel=vel)
    csv_path = out / CSV_NAME
    write_trajectory_csv(csv_path, Trajectory(te, pos, roll, pitch, grid_heading, crs=crs))

    ids = [f"GCP{i + 1:02d}" for i in range(control[1].shape[0])]
    c = control[1] + np.array([ox, oy, 0.0])
    text = "id,x,y,z\n" + "".join(f"{i},{x:.3f},{y:.3f},{z:.3f}\n" for i, (x, y, z) in zip(ids, c))
    control_path = out / CONTROL_NAME
    atomic_write_text(control_path, text)

    meta = {
        "preset": settings["name"], "seed": int(seed), "crs": crs.to_string(),
        "origin": [ox, oy], "settings": settings,
        "biases": biases, "biases_display": biases_display(biases),
        "bias_units": {"dX": "m", "dY": "m", "dZ": "m", "dw": "rad", "dphi": "rad", "dk": "rad",
                       "dr": "m", "dS": "1"},
        "bias_convention": "x_used = x_true + delta (docs/conventions.md Section 2); biases_display: "
                           "dw dphi dk in arc-seconds",
        "extinction_per_m": extra["extinction_per_m"],
        "scene": scene.summary(),
        "strips": facts,
        "classes": {"2": "soil", "3": "grass", "5": "tree", "6": "built-up"},
        "time_system": settings["gps_time_type"],
        "scan_angle": "mirror encoder angle, degrees, LAS sign (positive right of the flight "
                      "direction); Habib's beta = atan(x / z) is about its negative",
        "point_format": 6,
        "heading": {"sbet": "true heading (from geodetic north)", "csv": "grid heading (from grid north)",
                    "max_abs_convergence_deg": float(np.degrees(np.max(np.abs(conv))))},
        "lever_arm_nominal_m": settings["lever_arm_m"],
        "sensor": _sensor_block(settings, biases),
        "files": {"strips": [p.name for p in strip_paths], "sbet": SBET_NAME, "csv": CSV_NAME,
                  "control": CONTROL_NAME, "truth": TRUTH_NAME},
    }
    mission_path = out / MISSION_NAME
    atomic_write_json(mission_path, meta)
    return Mission(out=out, strip_paths=strip_paths, sbet_path=sbet_path, csv_path=csv_path,
                   control_path=control_path, truth_path=truth_path, mission_path=mission_path,
                   settings=settings, biases=dict(biases), crs=crs, seed=int(seed),
                   strip_ids=[ln.strip_id for ln in lines])


def _sensor_block(settings, biases) -> dict:
    """Nominal (used) and true sensor parameters in NGA terms (lidarcal.sensor.pointscanner.Mounting)."""
    from .run import nominal_mounting, true_mounting

    nom, tru = nominal_mounting(settings), true_mounting(settings, biases)
    return {
        "note": "NGA Eq. 3, local level: boresight = M_PLA (roll, pitch, yaw) rad, r_ins = lever arm "
                "IMU -> laser in the platform frame (x forward, y right, z down), m; the SBET/CSV "
                "positions are the IMU. True range = observed range - dr; true mirror angle = "
                "encoder angle / (1 + dS).",
        "nominal": {"boresight": list(nom.boresight), "r_ins": list(nom.r_ins), "range_offset_m": 0.0,
                    "scan_scale": 1.0},
        "true": {"boresight": list(tru.boresight), "r_ins": list(tru.r_ins), "range_offset_m": -biases["dr"],
                 "scan_scale": 1.0 / (1.0 + biases["dS"])},
    }


def project_origin(settings) -> tuple:
    """Map coordinates of the local origin: the preset's lon/lat projected, rounded to 10 m."""
    import pyproj

    lon, lat = settings["origin_lonlat"]
    tr = pyproj.Transformer.from_crs("EPSG:4326", settings["crs"], always_xy=True)
    x, y = tr.transform(lon, lat)
    if not (math.isfinite(x) and math.isfinite(y)):
        raise InputError(f"origin {lon}, {lat} cannot be projected to {settings['crs']}")
    return (round(x / 10.0) * 10.0, round(y / 10.0) * 10.0)
