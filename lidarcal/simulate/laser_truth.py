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


def canopy_overrides(heights=(800.0, 1100.0, 1400.0), extent_m=(500.0, 500.0), n_trees: int = 900,
                     density: float = 0.4, speed: float = 60.0) -> dict:
    """Settings overriding the ``small`` preset: one strip per height over ``extent_m``,
    alternating north/south and east/west, ``n_trees`` crowns (canopy fraction grows with it)."""
    w, h = extent_m
    strips = []
    for i, H in enumerate(heights):
        ns = i % 2 == 0
        off = (i // 2 - 0.5 * ((len(heights) - 1) // 2)) * 0.2 * (w if ns else h)
        strips.append({"id": i + 1, "center": [w / 2 + (off if ns else 0.0), h / 2 + (0.0 if ns else off)],
                       "heading_deg": [0.0, 90.0, 180.0, 270.0][i % 4], "length": h if ns else w,
                       "height": float(H), "speed": speed, "density": density})
    return {"extent": [0.0, 0.0, w, h], "n_trees": int(n_trees), "n_buildings": 6, "n_control": 8,
            "strips": strips}
