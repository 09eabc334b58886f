"""Trajectories: reading (Applanix SBET, delimited text), interpolation, and the per-point
quasi-rigorous geometry of Habib Section 2.1 (docs/conventions.md Section 1).

Decisions where the spec is silent:
- Positions are held in the point cloud's projected CRS, heights as given (SBET heights are
  ellipsoidal; a LAS in a compound CRS with orthometric heights would be off by the geoid
  undulation, which cancels in every strip-to-strip quantity and is logged as a warning).
- SBET field 10 is taken as the true heading (clockwise from true north); field 11 (wander) is
  kept for reference. For geographic inputs the meridian convergence of the target projection
  is stored, so :meth:`Trajectory.grid_heading` gives the heading from grid north.
- Text attitude columns are degrees (``Roll``, ``Pitch``, ``Heading``/``Yaw``/``Azimuth``).
- Time system of a trajectory: 'week' when every time is within one GPS week (0..604800 s),
  'adjusted' (standard GPS time - 1e9) otherwise; both may be forced.
- The local trajectory line of Habib step I-II is a least-squares line of position against
  time over [t - dt, t + dt] (default dt = 0.5 s), computed for all points at once from prefix
  sums. Its horizontal direction gives the heading ``k = atan2(-dX, dY)``; the firing point is
  the trajectory interpolated at ``t``.
"""
from __future__ import annotations

import csv
import io
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from .errors import InputError, TimeSpanError
from .io.atomic import atomic_path

log = logging.getLogger(__name__)

GPS_WEEK_SECONDS = 604800.0
SBET_FIELDS = ("time", "lat", "lon", "alt", "vel_x", "vel_y", "vel_z", "roll", "pitch", "heading",
               "wander", "acc_x", "acc_y", "acc_z", "rate_x", "rate_y", "rate_z")
SBET_DTYPE = np.dtype([(f, "<f8") for f in SBET_FIELDS])

_TIME_NAMES = ("gpstime", "gps_time", "time", "t", "timestamp", "utctime", "gps_seconds", "sow")
_X_NAMES = ("x", "easting", "east", "e")
_Y_NAMES = ("y", "northing", "north", "n")
_Z_NAMES = ("z", "height", "h", "alt", "altitude", "elevation", "ellipsoidheight")
_LAT_NAMES = ("lat", "latitude")
_LON_NAMES = ("lon", "long", "longitude")
_ROLL_NAMES = ("roll",)
_PITCH_NAMES = ("pitch",)
_HEADING_NAMES = ("heading", "yaw", "azimuth", "head")


def detect_time_system(t) -> str:
    """'week' when every time lies within one GPS week, else 'adjusted' standard GPS time."""
    t = np.asarray(t, float)
    return "week" if (t.size and np.nanmin(t) >= 0 and np.nanmax(t) <= GPS_WEEK_SECONDS) else "adjusted"


def _wrap(a):
    """Angles to [-pi, pi): ``(a + pi) % (2 pi) - pi``.

    For arrays, the remainder (slow in numpy) is taken only where ``a + pi`` is outside
    ``(0, 2 pi)``; inside, ``fmod`` returns its argument exactly, so the result is the same
    number bit for bit (tested against the formula)."""
    a = np.asarray(a)
    if a.ndim == 0 or a.dtype != np.float64:
        return (a + np.pi) % (2 * np.pi) - np.pi
    b = a + np.pi
    out = ~((b > 0.0) & (b < 2 * np.pi))
    if out.any():
        b[out] = np.remainder(b[out], 2 * np.pi)
    b -= np.pi
    return b


@dataclass
class Trajectory:
    """Sensor (GNSS/INS) positions in the cloud's projected CRS, with optional attitude.

    ``time`` (M,) strictly increasing GPS seconds; ``xyz`` (M, 3); ``roll``, ``pitch``,
    ``heading`` (M,) radians or None; ``crs``; ``time_system`` ('week' | 'adjusted');
    ``convergence`` (M,) meridian convergence in radians (grid north minus true north) or None.
    """

    time: np.ndarray
    xyz: np.ndarray
    roll: Optional[np.ndarray] = None
    pitch: Optional[np.ndarray] = None
    heading: Optional[np.ndarray] = None
    crs: object = None
    time_system: str = "adjusted"
    path: Optional[str] = None
    convergence: Optional[np.ndarray] = None

    def __post_init__(self):
        self.time = np.asarray(self.time, float)
        self.xyz = np.asarray(self.xyz, float).reshape(-1, 3)
        if self.time.size < 2:
            raise InputError(f"trajectory {self.path or ''} has fewer than 2 records; it cannot be interpolated")
        if self.xyz.shape[0] != self.time.size:
            raise InputError("trajectory times and positions differ in length")
        order = np.argsort(self.time, kind="stable")
        if np.any(np.diff(order) != 1):
            self._reorder(order)
        keep = np.concatenate([[True], np.diff(self.time) > 0])
        if not keep.all():
            log.warning("trajectory: dropped %d records with repeated times", int((~keep).sum()))
            self._reorder(np.nonzero(keep)[0])
        if not np.all(np.isfinite(self.xyz)):
            raise InputError("trajectory holds non-finite positions; check the file's columns and units")

    def _reorder(self, idx):
        self.time = self.time[idx]
        self.xyz = self.xyz[idx]
        for name in ("roll", "pitch", "heading", "convergence"):
            v = getattr(self, name)
            if v is not None:
                setattr(self, name, np.asarray(v, float)[idx])

    # --- spans and checks -------------------------------------------------------------
    @property
    def span(self):
        return float(self.time[0]), float(self.time[-1])

    @property
    def has_attitude(self) -> bool:
        return self.heading is not None

    @property
    def sample_interval(self) -> float:
        """The median time step (s); computed once per time array (a streamed product asks for it
        chunk by chunk, and an hour of 200 Hz records has 720,000 steps)."""
        c = self.__dict__.get("_interval_cache")
        if c is None or c[0] is not self.time:
            c = (self.time, float(np.median(self._steps()[0])))
            self.__dict__["_interval_cache"] = c
        return c[1]

    def check_covers(self, t, what: str = "points", time_system: Optional[str] = None,
                     max_gap: Optional[float] = None) -> None:
        """Raise :class:`TimeSpanError` unless the trajectory covers every time in ``t``.

        Also refuses mixed time systems (GPS week seconds against adjusted standard GPS time)
        and points that fall in a trajectory gap longer than ``max_gap`` (default: 10 sample
        intervals, at least 0.5 s).
        """
        t = np.asarray(t, float)
        if t.size == 0:
            raise InputError(f"no {what} to match with the trajectory")
        t0, t1 = float(np.min(t)), float(np.max(t))
        if time_system and self.time_system and time_system != self.time_system:
            raise TimeSpanError(
                f"time systems differ: the {what} use {_ts_name(time_system)} ({t0:.1f}-{t1:.1f} s) and "
                f"the trajectory {_ts_name(self.time_system)} ({self.span[0]:.1f}-{self.span[1]:.1f} s); "
                "convert one of them (e.g. with the GPS week number) so both use the same system")
        a, b = self.span
        if t1 < a or t0 > b:
            raise TimeSpanError(
                f"the {what} (GPS time {t0:.3f}-{t1:.3f} s) and the trajectory ({a:.3f}-{b:.3f} s) do not "
                "overlap in time; check that this trajectory belongs to these points and that both use "
                "the same GPS time system (week seconds or adjusted standard time)")
        tol = 0.5 * self.sample_interval
        finite = np.isfinite(t0) and np.isfinite(t1)     # (min and max are NaN when a time is)
        inside = finite and t0 >= a - tol and t1 <= b + tol
        outside = None if inside else (t < a - tol) | (t > b + tol)
        if outside is not None and outside.any():
            raise TimeSpanError(
                f"{int(outside.sum())} of {t.size} {what} (GPS time {t0:.3f}-{t1:.3f} s) lie outside the "
                f"trajectory ({a:.3f}-{b:.3f} s); use a trajectory that covers the whole flight line")
        gap = max(10 * self.sample_interval, 0.5) if max_gap is None else max_gap
        steps = self._steps()[0]
        big = self._gaps(gap)
        if big.size and finite:     # only the gaps within [t0, t1] can hold points
            big = big[(self.time[big + 1] > t0) & (self.time[big] <= t1)]
        if big.size:
            i = np.searchsorted(self.time, t, side="right") - 1
            bad = np.isin(i, big)
            if bad.any():
                j = big[np.isin(big, i[bad])][0]
                raise TimeSpanError(
                    f"{int(bad.sum())} {what} fall in trajectory gaps (the first from {self.time[j]:.3f} to "
                    f"{self.time[j + 1]:.3f} s, {steps[j]:.2f} s long, longer than {gap:.2f} s); fill the "
                    "trajectory or drop those points")

    def _gaps(self, gap: float) -> np.ndarray:
        """Indices ``j`` of the steps ``T[j+1] - T[j]`` longer than ``gap``, kept for the last gap
        asked for (each chunk of a streamed product asks again)."""
        c = self.__dict__.get("_gaps_cache")
        if c is None or c[0] is not self.time or c[1] != gap:
            c = (self.time, gap, np.nonzero(self._steps()[0] > gap)[0])
            self.__dict__["_gaps_cache"] = c
        return c[2]

    # --- interpolation ----------------------------------------------------------------
    def _steps(self):
        """Per-sample differences ``(T[j+1] - T[j], xyz[j+1] - xyz[j])``, computed once (they are
        the numbers the per-point formula takes, so interpolation is unchanged bit for bit).
        The cache is keyed on the arrays' identity: assigning new ``time``/``xyz`` refreshes it."""
        c = self.__dict__.get("_steps_cache")
        if c is None or c[0] is not self.time or c[1] is not self.xyz:
            c = (self.time, self.xyz, self.time[1:] - self.time[:-1], self.xyz[1:] - self.xyz[:-1])
            self.__dict__["_steps_cache"] = c
        return c[2], c[3]

    def _bracket(self, t):
        """Index of the sample before each time and the interpolation weight (clamped at the ends).

        The index is ``searchsorted(T, t, 'right') - 1``; for times in order (the points of a
        strip are) it is found from the few samples the times span (:func:`_sorted_index`),
        the same integers at a fraction of the cost."""
        T = self.time
        i = _sorted_index(T, t)
        if i is None:
            i = np.searchsorted(T, t, side="right") - 1
        np.clip(i, 0, T.size - 2, out=i)
        dT, _ = self._steps()
        w = t - np.take(T, i)
        w /= np.take(dT, i)
        np.clip(w, 0.0, 1.0, out=w)
        return i, w

    def position(self, t) -> np.ndarray:
        """Linearly interpolated positions (N, 3) at times ``t`` (held constant beyond the ends)."""
        t = np.asarray(t, float)
        i, w = self._bracket(t)
        return _lerp_rows(self.xyz, self._steps()[1], i, w)

    def _angle(self, values, t):
        if values is None:
            return None
        return _wrap(np.interp(t, self.time, np.unwrap(np.asarray(values, float))))

    def attitude(self, t):
        """(roll, pitch, heading) in radians at times ``t``, interpolated across the +-pi wrap.

        A missing angle comes back as None.
        """
        t = np.asarray(t, float)
        return self._angle(self.roll, t), self._angle(self.pitch, t), self._angle(self.heading, t)

    def grid_heading(self, t):
        """Heading from grid north (true heading minus meridian convergence), radians."""
        _, _, h = self.attitude(t)
        if h is None:
            return None
        if self.convergence is None:
            return h
        return _wrap(h - np.interp(np.asarray(t, float), self.time, self.convergence))

    def local_lines(self, t, dt: float = 0.5):
        """Least-squares trajectory lines over [t - dt, t + dt] (Habib Section 2.1 step I-II).

        Returns ``(position (N,3) at t on the fitted line, velocity (N,3))``. The lines are
        fitted once per trajectory sample (windows centred on the samples, from prefix sums)
        and interpolated to the point times: a window shifted by less than half a sample
        interval changes nothing measurable and the cost is O(M + N) instead of O(N) fits.
        """
        t = np.asarray(t, float)
        pos_s, vel_s = self._sample_lines(dt)
        i, w = self._bracket(t)
        vel = _lerp_rows(vel_s, vel_s[1:] - vel_s[:-1], i, w)
        pos = _lerp_rows(pos_s, pos_s[1:] - pos_s[:-1], i, w)
        return pos, vel

    def _sample_lines(self, dt: float):
        key = float(dt)
        cache = self.__dict__.setdefault("_lines_cache", {})
        if key not in cache:
            cache[key] = self._fit_lines(self.time, dt)
        return cache[key]

    def _fit_lines(self, t, dt: float):
        T = self.time
        T0 = T.mean()
        tc = T - T0
        P = self.xyz
        cs = lambda a: np.concatenate([np.zeros((1,) + a.shape[1:]), np.cumsum(a, axis=0)])  # noqa: E731
        C1, C2 = cs(tc), cs(tc * tc)
        CP, CTP = cs(P), cs(tc[:, None] * P)
        lo = np.searchsorted(T, t - dt, side="left")
        hi = np.searchsorted(T, t + dt, side="right")
        few = (hi - lo) < 2
        if few.any():
            j = np.clip(np.searchsorted(T, t[few]), 1, T.size - 1)
            lo[few], hi[few] = j - 1, j + 1
        n = (hi - lo).astype(float)
        tp = t - T0
        s1 = C1[hi] - C1[lo] - n * tp                       # sum of (tau - t)
        s2 = C2[hi] - C2[lo] - 2 * tp * (C1[hi] - C1[lo]) + n * tp * tp
        sp = CP[hi] - CP[lo]
        stp = CTP[hi] - CTP[lo] - tp[:, None] * sp
        den = n * s2 - s1 * s1
        vel = (n[:, None] * stp - s1[:, None] * sp) / den[:, None]
        pos = (sp - vel * s1[:, None]) / n[:, None]
        return pos, vel


def _sorted_index(T, t, min_points: int = 64):
    """``searchsorted(T, t, side='right') - 1`` for times ``t`` in non-decreasing order, found by
    searching the samples' times among the points' (a few hundred searches for a chunk, and
    one ``np.repeat``) rather than each point among the samples; None when ``t`` is not in
    order (or holds NaN), so the caller searches point by point."""
    n = t.size
    if n < min_points or t.ndim != 1 or not bool(np.all(t[1:] >= t[:-1])):
        return None
    lo = int(np.searchsorted(T, t[0], side="right")) - 1
    hi = int(np.searchsorted(T, t[-1], side="right")) - 1
    # the points of sample j (T[j] <= t < T[j+1]) start at the first t >= T[j]
    starts = np.searchsorted(t, T[lo + 1:hi + 1], side="left")
    counts = np.diff(np.concatenate(([0], starts, [n])))
    return np.repeat(np.arange(lo, hi + 1, dtype=np.intp), counts)


def _lerp_rows(values, steps, i, w):
    """``values[i] + w * (values[i + 1] - values[i])`` row-wise, with ``steps`` the per-row
    differences ``values[1:] - values[:-1]`` and ``i`` valid rows of them (the same numbers; the
    steps gathered a column at a time into one buffer, ``np.take`` unbuffered: a third of the
    time of gathering their rows, on 65,536 points)."""
    out = np.take(values, i, axis=0)
    d = np.empty(i.shape[0])
    for j in range(steps.shape[1]):       # column by column (a broadcast of w[:, None] runs row by row)
        np.take(steps[:, j], i, out=d, mode="wrap")
        d *= w
        out[:, j] += d
    return out


def _ts_name(ts: str) -> str:
    return {"week": "GPS week seconds", "adjusted": "adjusted standard GPS time"}.get(ts, ts)


# --- per-point geometry ------------------------------------------------------------------
@dataclass
class Geometry:
    """Per-point quasi-rigorous quantities (docs/conventions.md Section 1).

    ``x`` lateral offset along u = (cos k, sin k) (right of flight), ``z`` = Z(point) - Z(firing
    point) (negative), ``k`` heading counter-clockwise from grid Y, ``beta = atan(x / z)``,
    ``range`` |point - firing point|, ``firing`` (N, 3) firing positions.
    """

    x: np.ndarray
    z: np.ndarray
    k: np.ndarray
    beta: np.ndarray
    range: np.ndarray
    firing: np.ndarray

    def __len__(self):
        return int(self.x.size)

    @classmethod
    def concatenate(cls, parts) -> "Geometry":
        """One Geometry of consecutive parts (in order)."""
        parts = list(parts)
        return cls(*(np.concatenate([getattr(p, f) for p in parts])
                     for f in ("x", "z", "k", "beta", "range", "firing")))

    def subset(self, index) -> "Geometry":
        return Geometry(self.x[index], self.z[index], self.k[index], self.beta[index],
                        self.range[index], self.firing[index])

    @property
    def laser_direction(self) -> np.ndarray:
        """Unit vectors (N, 3) from the firing point towards the point."""
        x, y = self.x, np.zeros_like(self.x)
        c, s = np.cos(self.k), np.sin(self.k)
        v = np.column_stack([c * x - s * y, s * x + c * y, self.z])
        return v / np.linalg.norm(v, axis=1, keepdims=True)


def point_geometry(xyz, t, trajectory: Trajectory, dt: float = 0.5, check: bool = True,
                   time_system: Optional[str] = None) -> Geometry:
    """x, z, k, beta (and range, firing point) for every point (Habib Section 2.1, docs/conventions.md Section 1).

    ``check`` verifies first that the trajectory covers the point times (and time systems
    agree when ``time_system`` is given).
    """
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    t = np.asarray(t, float)
    if t.shape != (xyz.shape[0],):
        raise InputError("one GPS time per point is needed")
    if check:
        trajectory.check_covers(t, time_system=time_system)
    # the heading of the local line, fitted once per trajectory sample and interpolated (unwrapped)
    k = _wrap(np.interp(t, trajectory.time, _sample_headings(trajectory, dt)))
    firing = trajectory.position(t)
    d = xyz - firing
    c, s = np.cos(k), np.sin(k)
    x = d[:, 0] * c
    x += d[:, 1] * s
    z = d[:, 2]
    beta = np.arctan(x / np.where(z == 0, -1e-9, z))
    rng = np.sqrt(np.einsum("ij,ij->i", d, d))
    g = Geometry(x=x, z=z, k=k, beta=beta, range=rng, firing=firing)
    # cos k and sin k, for lidarcal.biasmodel.correction (the same numbers, not recomputed)
    g._cos_sin_k = (k, c, s)
    return g


def _sample_headings(trajectory: Trajectory, dt: float) -> np.ndarray:
    """Unwrapped heading ``k = atan2(-dX, dY)`` of the local line at every trajectory sample
    (docs/conventions.md Section 1), cached with the lines."""
    cache = trajectory.__dict__.setdefault("_heading_cache", {})
    key = float(dt)
    if key not in cache:
        _, vel_s = trajectory._sample_lines(dt)
        cache[key] = np.unwrap(np.arctan2(-vel_s[:, 0], vel_s[:, 1]))
    return cache[key]


def strip_geometry(strip, trajectory: Trajectory, dt: float = 0.5) -> Geometry:
    """:func:`point_geometry` for a :class:`lidarcal.io.las.Strip` (checks time systems)."""
    return point_geometry(strip.xyz, strip.require_time(), trajectory, dt=dt,
                          time_system=strip.time_system)


# --- readers -----------------------------------------------------------------------------
def _resolve_crs(crs):
    if crs is None:
        return None
    import pyproj

    return pyproj.CRS.from_user_input(crs)


def _project_geographic(lat_rad, lon_rad, h, crs):
    """Project geodetic WGS 84 (radians, ellipsoidal height) to ``crs`` with pyproj."""
    import pyproj

    if crs is None:
        raise InputError("a geographic trajectory (SBET or lat/lon columns) needs the point cloud's CRS "
                         "to be projected into: pass crs= (CLI: --crs EPSG:xxxx) or use a LAS with a CRS")
    crs = pyproj.CRS.from_user_input(crs)
    if crs.is_compound:
        log.warning("the point cloud CRS is compound; trajectory heights are kept ellipsoidal")
    horiz = crs.sub_crs_list[0] if crs.is_compound else crs
    tr = pyproj.Transformer.from_crs("EPSG:4979", horiz, always_xy=True)
    lon_deg, lat_deg = np.degrees(lon_rad), np.degrees(lat_rad)
    x, y = tr.transform(lon_deg, lat_deg)[:2]
    conv = None
    if horiz.is_projected:
        try:
            f = pyproj.Proj(horiz).get_factors(lon_deg, lat_deg)
            conv = np.radians(np.asarray(f.meridian_convergence, float))
        except Exception:  # pragma: no cover - projections without factors
            conv = None
    return np.column_stack([x, y, np.asarray(h, float)]), conv


def read_sbet_records(path) -> np.ndarray:
    """The raw SBET records (structured array of 17 little-endian doubles, SBET_FIELDS)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path} does not exist; check the trajectory path")
    size = path.stat().st_size
    if size == 0 or size % SBET_DTYPE.itemsize:
        raise InputError(f"{path} is not an Applanix SBET: its size ({size} bytes) is not a multiple of "
                         f"{SBET_DTYPE.itemsize} (17 doubles per record)")
    rec = np.fromfile(path, dtype=SBET_DTYPE)
    if not (np.all(np.abs(rec["lat"]) <= np.pi / 2 + 1e-9) and np.all(np.abs(rec["lon"]) <= 2 * np.pi + 1e-9)):
        raise InputError(f"{path}: latitudes/longitudes are not radians; is this really an SBET file?")
    return rec


def read_sbet(path, crs=None, time_system: Optional[str] = None) -> Trajectory:
    """Read an Applanix SBET (17 doubles a record, lat/lon in radians) projected to ``crs``."""
    rec = read_sbet_records(path)
    xyz, conv = _project_geographic(rec["lat"], rec["lon"], rec["alt"], crs)
    return Trajectory(time=rec["time"], xyz=xyz, roll=rec["roll"], pitch=rec["pitch"],
                      heading=rec["heading"], crs=_resolve_crs(crs),
                      time_system=time_system or detect_time_system(rec["time"]),
                      path=str(path), convergence=conv)


def _find(cols: Sequence[str], names: Sequence[str]) -> Optional[int]:
    norm = [c.strip().strip('"').lower().replace(" ", "").replace("-", "") for c in cols]
    for name in names:
        for i, c in enumerate(norm):
            if c == name or c.split("(")[0].split("[")[0] == name:
                return i
    return None


def read_text_trajectory(path, crs=None, time_system: Optional[str] = None) -> Trajectory:
    """Read a delimited text trajectory with a header row.

    Needs a time column and either x, y, z (in ``crs``, the point cloud's CRS) or lat, lon
    (degrees) and height; optional roll, pitch, heading in degrees. Column names are matched
    case-insensitively (``GpsTime,X,Y,Z,Pitch,Azimuth`` works). Delimiters: comma, semicolon,
    tab or spaces.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path} does not exist; check the trajectory path")
    text = path.read_text(errors="replace")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) < 3:
        raise InputError(f"{path} has no trajectory records (a header row and at least two rows are needed)")
    head = lines[0]
    try:
        dialect = csv.Sniffer().sniff(head + "\n" + lines[1], delimiters=",;\t ")
        delim = dialect.delimiter
    except csv.Error:
        delim = None
    cols = head.split() if delim in (" ", None) else next(csv.reader([head], delimiter=delim))
    data = _numeric_rows(path, lines[1:], delim, len(cols))
    if data.ndim != 2 or data.shape[1] != len(cols):
        raise InputError(f"{path}: rows have a different number of columns than the header ({len(cols)})")
    it = _find(cols, _TIME_NAMES)
    if it is None:
        raise InputError(f"{path}: no time column found among {cols}; name it GpsTime or Time")
    ix, iy, iz = _find(cols, _X_NAMES), _find(cols, _Y_NAMES), _find(cols, _Z_NAMES)
    ilat, ilon = _find(cols, _LAT_NAMES), _find(cols, _LON_NAMES)
    conv = None
    if ix is not None and iy is not None and iz is not None:
        xyz = data[:, [ix, iy, iz]]
    elif ilat is not None and ilon is not None and iz is not None:
        xyz, conv = _project_geographic(np.radians(data[:, ilat]), np.radians(data[:, ilon]), data[:, iz], crs)
    else:
        raise InputError(f"{path}: needs columns X, Y, Z (or Lat, Lon, Height); found {cols}")
    ang = lambda i: None if i is None else np.radians(data[:, i])  # noqa: E731
    t = data[:, it]
    return Trajectory(time=t, xyz=xyz, roll=ang(_find(cols, _ROLL_NAMES)), pitch=ang(_find(cols, _PITCH_NAMES)),
                      heading=ang(_find(cols, _HEADING_NAMES)), crs=_resolve_crs(crs),
                      time_system=time_system or detect_time_system(t), path=str(path), convergence=conv)


def _numeric_rows(path, lines, delim, ncols):
    """The rows as an (n, ncols) float array: numpy's C parser (``np.loadtxt``, the same doubles as
    ``float()``: correctly rounded), ten times faster than a Python loop on an hour of 200 Hz
    records; rows it refuses (quotes, empty fields, text) go through ``csv`` and ``float()``,
    which say what is wrong."""
    try:
        data = np.loadtxt(lines, delimiter=None if delim in (" ", None) else delim, dtype=float, ndmin=2,
                          comments=None)
        if data.shape[1] == ncols:
            return data
    except ValueError:
        pass
    if delim in (" ", None):
        rows = [ln.split() for ln in lines]
    else:
        rows = list(csv.reader(io.StringIO("\n".join(lines)), delimiter=delim))
    try:
        return np.array([[float(v) for v in r] for r in rows], dtype=float)
    except ValueError as exc:
        raise InputError(f"{path}: a trajectory row is not numeric ({exc}); the file needs one header row "
                         "and numeric rows") from None


def read_trajectory(path, crs=None, time_system: Optional[str] = None) -> Trajectory:
    """Read a trajectory file: Applanix SBET (binary) or delimited text, detected by content."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path} does not exist; check the trajectory path")
    if path.stat().st_size == 0:
        raise InputError(f"{path} is empty")
    with open(path, "rb") as fh:
        head = fh.read(4096)
    is_text = b"\x00" not in head and all(32 <= b < 127 or b in (9, 10, 13) for b in head)
    if is_text:
        return read_text_trajectory(path, crs=crs, time_system=time_system)
    return read_sbet(path, crs=crs, time_system=time_system)


# --- writers -----------------------------------------------------------------------------
def write_sbet(path, time, lat, lon, alt, roll, pitch, heading, vel=None, wander=None, acc=None,
               rates=None) -> Path:
    """Write an Applanix SBET (lat/lon/angles in radians, heights in metres), atomically."""
    n = np.asarray(time).size
    rec = np.zeros(n, dtype=SBET_DTYPE)
    rec["time"], rec["lat"], rec["lon"], rec["alt"] = time, lat, lon, alt
    rec["roll"], rec["pitch"], rec["heading"] = roll, pitch, heading
    if vel is not None:
        vel = np.asarray(vel, float)
        rec["vel_x"], rec["vel_y"], rec["vel_z"] = vel[:, 0], vel[:, 1], vel[:, 2]
    if wander is not None:
        rec["wander"] = wander
    if acc is not None:
        acc = np.asarray(acc, float)
        rec["acc_x"], rec["acc_y"], rec["acc_z"] = acc[:, 0], acc[:, 1], acc[:, 2]
    if rates is not None:
        rates = np.asarray(rates, float)
        rec["rate_x"], rec["rate_y"], rec["rate_z"] = rates[:, 0], rates[:, 1], rates[:, 2]
    with atomic_path(path) as tmp:
        rec.tofile(tmp)
    return Path(path)


def write_trajectory_csv(path, traj: Trajectory) -> Path:
    """Write ``GpsTime,X,Y,Z[,Roll,Pitch,Heading]`` (angles in degrees), atomically."""
    cols = [traj.time, traj.xyz[:, 0], traj.xyz[:, 1], traj.xyz[:, 2]]
    names = ["GpsTime", "X", "Y", "Z"]
    fmts = ["%.6f", "%.4f", "%.4f", "%.4f"]
    for label, v in (("Roll", traj.roll), ("Pitch", traj.pitch), ("Heading", traj.heading)):
        if v is not None:
            cols.append(np.degrees(v))
            names.append(label)
            fmts.append("%.7f")
    with atomic_path(path) as tmp:
        np.savetxt(tmp, np.column_stack(cols), delimiter=",", header=",".join(names), comments="", fmt=fmts)
    return Path(path)
