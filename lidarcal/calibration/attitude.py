"""Which bias model the calibration uses, and the full-attitude point geometry.

- **Full attitude** (rigorous, NGA Eq. 3 linearised, :func:`lidarcal.biasmodel.design_matrix_full`)
  when the trajectory carries roll, pitch and heading (an SBET always does): each point is
  expressed in the laser body frame with the recorded attitude, so crab angles (heading minus
  track), pitch offsets and bank enter the partials instead of the model error.
- **Quasi-rigorous** (Habib Eq. 8) for position-only trajectories: heading from the local
  trajectory line, level platform (docs/conventions.md Section 1).

Option ``attitude_model``: ``'auto'`` (default: full when the trajectory has attitude),
``'full'`` (refused without attitude), ``'quasi'``. See docs/calibration.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from ..biasmodel import body_to_map
from ..errors import InputError
from ..trajectory import Geometry, point_geometry

MODELS = ("auto", "full", "quasi")


@dataclass
class AttitudeGeometry(Geometry):
    """Per-point full-attitude geometry: ``x`` (lateral), ``y`` (along), ``z`` (up) of the
    point in the laser body frame, ``beta = atan(x / z)`` its scan angle, the recorded
    ``roll``, ``pitch`` and grid ``heading`` (rad, NGA: clockwise from grid north); ``k``,
    ``range`` and ``firing`` as in :class:`lidarcal.trajectory.Geometry`."""

    y: np.ndarray = None
    roll: np.ndarray = None
    pitch: np.ndarray = None
    heading: np.ndarray = None

    _FIELDS = ("x", "z", "k", "beta", "range", "firing", "y", "roll", "pitch", "heading")

    @classmethod
    def concatenate(cls, parts) -> "AttitudeGeometry":
        parts = list(parts)
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls._FIELDS))

    def subset(self, index) -> "AttitudeGeometry":
        return AttitudeGeometry(*(getattr(self, f)[index] for f in self._FIELDS))


def choose_model(trajectory, option: str = "auto", crab_deg=(), pitch_deg=(),
                 threshold_deg: float = 1.0) -> Tuple[str, str]:
    """``(kind, reason)``: 'full-attitude' or 'quasi-rigorous' and why.

    'auto': the full attitude when the trajectory carries it and a strip's mean crab (heading
    minus track) or pitch exceeds ``threshold_deg``, where Habib Eq. 8's level, no-crab
    geometry becomes model error (z dphi sin(crab): 2 cm at 600 m for Habib's roll bias and 5
    deg of crab); below it Eq. 8 (decision: on the simulated bcit mission, 0.3 deg of crab and
    pitch, both models' corrections agree to 7 mm, and Eq. 8 keeps the measured results)."""
    if option not in MODELS:
        raise InputError(f"attitude_model must be one of {', '.join(MODELS)} (got {option!r})")
    has = trajectory.roll is not None and trajectory.pitch is not None and trajectory.heading is not None
    if option == "quasi":
        return "quasi-rigorous", "attitude_model='quasi' was asked for (Habib Eq. 8, heading from the trajectory line)"
    if option == "full" and not has:
        raise InputError("attitude_model='full' needs a trajectory with roll, pitch and heading (an SBET or a "
                         "CSV with attitude columns); this one has positions only: use attitude_model='auto'")
    if has and option == "full":
        return "full-attitude", ("attitude_model='full': bias partials with the recorded roll, pitch and "
                                 "heading (NGA Eq. 3)")
    if has:
        worst_c = max((abs(c) for c in crab_deg), default=0.0)
        worst_p = max((abs(p) for p in pitch_deg), default=0.0)
        if worst_c > threshold_deg or worst_p > threshold_deg:
            return "full-attitude", (f"the trajectory carries roll, pitch and heading and the strips fly with up to "
                                     f"{worst_c:.1f} deg of crab and {worst_p:.1f} deg of pitch (> {threshold_deg:g} "
                                     "deg): bias partials with the full attitude (NGA Eq. 3), so crab and pitch "
                                     "offset are not model error")
        return "quasi-rigorous", (f"crab up to {worst_c:.1f} deg and pitch up to {worst_p:.1f} deg (<= "
                                  f"{threshold_deg:g} deg): Habib Eq. 8 with the heading of the local trajectory "
                                  "line; attitude_model='full' forces the full attitude")
    return "quasi-rigorous", ("the trajectory has positions only: Habib Eq. 8 with the heading of the local "
                              "trajectory line (level platform)")


def attitude_geometry(xyz, t, trajectory, dt: float = 0.5, check: bool = False,
                      time_system: Optional[str] = None) -> AttitudeGeometry:
    """Full-attitude geometry of the points ``xyz`` at GPS times ``t``: the point minus the
    firing position, rotated into the body frame by the recorded attitude (NGA Eq. 3)."""
    g = point_geometry(xyz, t, trajectory, dt=dt, check=check, time_system=time_system)
    roll, pitch, _ = trajectory.attitude(t)
    heading = trajectory.grid_heading(t)
    R = body_to_map(roll, pitch, heading)
    d = np.asarray(xyz, float).reshape(-1, 3) - g.firing
    p = np.einsum("nji,nj->ni", R, d)          # R^T d
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    beta = np.arctan(x / np.where(z == 0, -1e-9, z))
    return AttitudeGeometry(x=x, z=z, k=g.k, beta=beta, range=g.range, firing=g.firing, y=y,
                            roll=np.asarray(roll, float), pitch=np.asarray(pitch, float),
                            heading=np.asarray(heading, float))


def geometry(kind: str, xyz, t, trajectory, dt: float = 0.5, check: bool = False, time_system=None):
    """The geometry of the bias model ``kind`` ('full-attitude' or 'quasi-rigorous')."""
    if kind == "full-attitude":
        return attitude_geometry(xyz, t, trajectory, dt=dt, check=check, time_system=time_system)
    return point_geometry(xyz, t, trajectory, dt=dt, check=check, time_system=time_system)
