"""Known laser positions of a simulated mission, and canopy missions for the trajectory rebuild.

The simulator (:mod:`.run`) stores each point as ``origin + r_obs * D`` with the *recorded*
trajectory and the *nominal* mounting (NGA Eq. 3, :func:`.forward.beam_and_origin`), so the
first and last returns of a pulse lie exactly on a beam through that origin (range noise runs
along the beam; only the LAS quantisation of 1 mm moves them off it). That origin is the
laser position a rebuild from multiple returns must find (docs/trajectory-rebuild.md); it
differs from the true firing point by the GNSS/INS error (a few cm) and the lever-arm bias.

:func:`laser_positions` recomputes it at any time from the mission's ``trajectory.csv``
(linear interpolation of the 200 Hz records, as the simulator does) and the nominal lever
arm; :func:`canopy_overrides` gives the settings of a small multi-strip mission over canopy
with flying heights chosen by the caller.
"""
from __future__ import annotations

import numpy as np

from .forward import beam_and_origin
from .run import nominal_mounting


def laser_positions(mission, t) -> np.ndarray:
    """Laser origins (N, 3) in the mission's projected CRS at GPS times ``t``."""
    traj = mission.trajectory("csv")
    t = np.asarray(t, float)
    pos = traj.position(t)
    roll, pitch, heading = traj.attitude(t)
    nom = nominal_mounting(mission.settings)
    _, origin = beam_and_origin(np.zeros(t.size), roll, pitch, heading, pos, nom.boresight, nom.r_ins)
    return origin


def canopy_overrides(heights=(800.0, 1400.0), extent_m=(600.0, 800.0), n_trees: int = 1500,
                     density: float = 0.4, speed: float = 60.0) -> dict:
    """Settings overriding the ``small`` preset: a Habib-style block over canopy.

    Per flying height in ``heights`` two strips: at the first height a north/south pair flown
    in opposite directions along the area's centre; at every further height an east-bound
    pair, offset by 15 % of the area's height each side of the centre (parallel, same
    direction). ``n_trees`` crowns (the canopy fraction grows with it), ``density`` pulses/m^2.
    """
    w, h = extent_m
    strips = []
    for i, H in enumerate(heights):
        for j in range(2):
            if i == 0:
                spec = {"center": [w / 2, h / 2], "heading_deg": 0.0 if j == 0 else 180.0, "length": h}
            else:
                spec = {"center": [w / 2, h / 2 + (j - 0.5) * 0.3 * h], "heading_deg": 90.0, "length": w}
            spec.update({"id": len(strips) + 1, "height": float(H), "speed": speed, "density": density})
            strips.append(spec)
    return {"extent": [0.0, 0.0, w, h], "n_trees": int(n_trees), "n_buildings": 8, "n_control": 12,
            "strips": strips}


def beam_scatter(mission, strip, sigma_m: float, rng=None):
    """A copy of ``strip`` with every point moved by N(0, sigma_m^2) across its beam.

    Processing software computes every return of a pulse along the same beam axis, so
    returns are collinear up to the coordinate quantisation, the timing of the mirror encoder
    and the interpolation of the trajectory; on the real Titan sample the fit leaves about
    3 mm across the beam per return (docs/trajectory-rebuild.md), the simulator's LAZ only its
    1 mm quantisation. This moves each point in the plane normal to the line from its laser
    origin (:func:`laser_positions`) to test the rebuild with that real scatter.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    t = strip.require_time()
    d = strip.xyz - laser_positions(mission, t)
    u = d / np.linalg.norm(d, axis=1)[:, None]
    n = rng.normal(0.0, float(sigma_m), (t.size, 3))
    n -= (n * u).sum(axis=1)[:, None] * u
    out = strip.subset(np.arange(strip.n))
    out.xyz = strip.xyz + n
    return out
