"""Flight lines, platform motion, GNSS/INS errors and the oscillating-mirror pulse pattern.

For each strip the aircraft flies a straight line (``heading_deg``: navigation azimuth,
clockwise from grid north) at ``height`` m above the scene's base height and ``speed`` m/s.

- **Crab** (``crab_deg``, per strip or for the mission; default 0): the aircraft's heading
  minus its track, as when it flies into a cross wind; the scanner turns with the heading
  while the line keeps its track, so the scan lines are not perpendicular to the flight line
  (what the quasi-rigorous model of Habib Eq. 8 assumes). Pitch offset: ``pitch_offset_deg``.
- **True motion**: the line plus a smooth lateral/vertical path wander, and roll, pitch and
  yaw (about the line heading) that wander by a few tenths of a degree. Both are sums of three
  sinusoids of random period and phase (standard deviation as configured), so they are exact
  at any pulse time.
- **Recorded trajectory** (what the GNSS/INS delivers and the system uses): sampled at
  ``trajectory_rate_hz``; positions = true + first-order Gauss-Markov GNSS error (correlation
  time ``gnss_tau_s``), attitude = true + Gauss-Markov INS error. The system interpolates it
  linearly at the pulse times (as :class:`lidarcal.trajectory.Trajectory` does).
- **Mirror**: an oscillating mirror with a triangular angle-time law (constant angular speed
  between the turning points, ``scan_rate_hz`` full cycles per second, two scan lines per
  cycle), fired at ``prf_hz``. The encoder angle uses the LAS/NGA sign (positive = right of
  the flight direction; Habib's ``beta`` is its negative for a level platform).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def _wander_params(rng, sd, periods):
    """Three sinusoids with random periods in ``periods`` whose sum has standard deviation sd."""
    per = rng.uniform(periods[0], periods[1], 3)
    ph = rng.uniform(0, 2 * np.pi, 3)
    w = rng.uniform(0.5, 1.0, 3)
    amp = sd * w / math.sqrt(0.5 * float(np.sum(w * w))) if sd > 0 else np.zeros(3)
    return np.column_stack([amp, 2 * np.pi / per, ph])


def _wander(params, t):
    out = np.zeros_like(t)
    for a, om, ph in params:
        if a:
            out = out + a * np.sin(om * t + ph)
    return out


def gauss_markov(rng, n, dt, sigma, tau):
    """First-order Gauss-Markov sequence (stationary, standard deviation sigma, corr. time tau)."""
    if sigma <= 0 or n == 0:
        return np.zeros(n)
    phi = math.exp(-dt / tau)
    q = sigma * math.sqrt(1 - phi * phi)
    w = rng.standard_normal(n) * q
    w[0] = rng.standard_normal() * sigma
    # x_k = phi x_{k-1} + w_k, vectorised with scipy's lfilter
    from scipy.signal import lfilter

    return lfilter([1.0], [1.0, -phi], w)


@dataclass
class Line:
    """One flight line: geometry, timing and the motion/error processes (local metres)."""

    strip_id: int
    start: np.ndarray        # (3,) local start of the line (at t0)
    direction: np.ndarray    # (2,) unit horizontal direction
    heading: float           # grid heading (rad, clockwise from grid north)
    speed: float
    t0: float
    duration: float
    prf: float
    scan_rate: float
    half_fov: float
    pitch0: float
    path_lat: np.ndarray
    path_up: np.ndarray
    roll_w: np.ndarray
    pitch_w: np.ndarray
    yaw_w: np.ndarray
    crab: float = 0.0        # heading minus track (rad): the aircraft points into the wind
    # recorded trajectory
    te: np.ndarray = None
    pos_rec: np.ndarray = None
    roll_rec: np.ndarray = None
    pitch_rec: np.ndarray = None
    heading_rec: np.ndarray = None
    _true: tuple = None

    @property
    def n_pulses(self) -> int:
        return int(math.floor(self.duration * self.prf))

    def pulse_times(self, i0, i1):
        return self.t0 + np.arange(i0, i1, dtype=np.float64) / self.prf

    def encoder_angle(self, t):
        """Triangular oscillating-mirror angle (rad, LAS sign) at times t."""
        phase = ((t - self.t0) * self.scan_rate) % 1.0
        tri = np.where(phase < 0.5, 4.0 * phase - 1.0, 3.0 - 4.0 * phase)  # -1..1..-1
        return self.half_fov * tri

    def scan_flags(self, t):
        """LAS scan direction flag (1: angle increasing) and edge-of-flight-line flag (last
        pulse before the mirror turns), at pulse times t."""
        phase = ((t - self.t0) * self.scan_rate) % 1.0
        direction = (phase < 0.5).astype(np.uint8)
        step = self.scan_rate / self.prf           # phase advance per pulse
        edge = ((np.abs(phase - 0.5) < step) & (phase < 0.5)) | (phase > 1.0 - step)
        return direction, edge.astype(np.uint8)

    def true_state(self, t):
        """True IMU position (N,3) and roll, pitch, grid heading (rad) at times t.

        Interpolated from the true motion sampled at the trajectory epochs (the wander has
        periods >= 4 s: linear interpolation at 200 Hz is exact to < 1e-8 rad and 1e-6 m).
        """
        if self._true is None:
            return self.exact_state(t)
        te, pos, roll, pitch, yaw = self._true
        p = np.column_stack([np.interp(t, te, pos[:, i]) for i in range(3)])
        return p, np.interp(t, te, roll), np.interp(t, te, pitch), np.interp(t, te, yaw)

    def exact_state(self, t):
        """True IMU position (N,3) and roll, pitch, grid heading (rad), evaluated analytically."""
        s = (t - self.t0) * self.speed
        lat = _wander(self.path_lat, t)
        up = _wander(self.path_up, t)
        d = self.direction
        u = np.array([d[1], -d[0]])           # right of the flight direction
        pos = np.empty((t.size, 3))
        pos[:, 0] = self.start[0] + d[0] * s + u[0] * lat
        pos[:, 1] = self.start[1] + d[1] * s + u[1] * lat
        pos[:, 2] = self.start[2] + up
        roll = _wander(self.roll_w, t)
        pitch = self.pitch0 + _wander(self.pitch_w, t)
        yaw = self.heading + self.crab + _wander(self.yaw_w, t)
        return pos, roll, pitch, yaw

    def recorded_state(self, t):
        """The recorded trajectory interpolated linearly at t (what the system uses)."""
        pos = np.column_stack([np.interp(t, self.te, self.pos_rec[:, i]) for i in range(3)])
        return (pos, np.interp(t, self.te, self.roll_rec), np.interp(t, self.te, self.pitch_rec),
                np.interp(t, self.te, np.unwrap(self.heading_rec)))


def make_line(spec: dict, settings: dict, base: float, t0: float, rng: np.random.Generator) -> Line:
    """Build a :class:`Line` from a strip spec and the mission settings."""
    head = math.radians(spec["heading_deg"])
    d = np.array([math.sin(head), math.cos(head)])
    L = float(spec["length"])
    c = np.asarray(spec["center"], float)
    start = np.array([c[0] - d[0] * L / 2, c[1] - d[1] * L / 2, base + float(spec["height"])])
    lead = float(settings["lead_s"])
    speed = float(spec["speed"])
    # start the line lead seconds early so the trajectory covers the first pulses' window
    aw = settings["attitude_wander_deg"]
    pw = settings["path_wander_m"]
    line = Line(
        strip_id=int(spec["id"]), start=start, direction=d, heading=head, speed=speed, t0=t0,
        duration=L / speed, prf=float(spec["prf_hz"]), scan_rate=float(spec["scan_rate_hz"]),
        half_fov=math.radians(settings["fov_deg"] / 2.0), pitch0=math.radians(settings["pitch_offset_deg"]),
        path_lat=_wander_params(rng, pw[0], (25.0, 90.0)),
        path_up=_wander_params(rng, pw[1], (25.0, 90.0)),
        roll_w=_wander_params(rng, math.radians(aw[0]), (4.0, 25.0)),
        pitch_w=_wander_params(rng, math.radians(aw[1]), (6.0, 30.0)),
        yaw_w=_wander_params(rng, math.radians(aw[2]), (8.0, 40.0)),
        crab=math.radians(float(spec.get("crab_deg", settings.get("crab_deg", 0.0)))),
    )
    rate = float(settings["trajectory_rate_hz"])
    n = int(math.ceil((line.duration + 2 * lead) * rate)) + 1
    te = t0 - lead + np.arange(n) / rate
    pos, roll, pitch, yaw = line.exact_state(te)
    line._true = (te, pos, roll, pitch, yaw)
    gs = settings["gnss_sigma_m"]
    tau = float(settings["gnss_tau_s"])
    dt = 1.0 / rate
    err = np.column_stack([gauss_markov(rng, n, dt, gs[i], tau) for i in range(3)])
    ins = settings["ins_sigma_deg"]
    itau = float(settings["ins_tau_s"])
    line.te = te
    line.pos_rec = pos + err
    line.roll_rec = roll + gauss_markov(rng, n, dt, math.radians(ins[0]), itau)
    line.pitch_rec = pitch + gauss_markov(rng, n, dt, math.radians(ins[1]), itau)
    line.heading_rec = yaw + gauss_markov(rng, n, dt, math.radians(ins[2]), itau)
    return line
