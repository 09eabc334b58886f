"""Per-point total propagated uncertainty (TPU) of an airborne LiDAR cloud.

The direct georeferencing equation (NGA Eq. 3, written in the local ground frame)::

    X = S(t) + Q(t) (l + R_b R_scan(theta) (0, 0, rho)^T)

is linearised about each point: ``S`` is the trajectory position at the point's time,
``Q`` the platform attitude (roll, pitch, heading; NGA M_VER), ``l`` the lever arm,
``R_b`` the boresight, ``theta`` the scan angle and ``rho`` the range. The line of sight
``r = X - S`` is recovered from the point and the trajectory, so no raw observations are
needed (the point-cloud model of :mod:`lidarcal.csm.pointcloud`). With ``a_i`` the platform
axes in the ground frame (columns of Q) the error sources enter as (NGA Eq. A-2, A-3)::

    position  S          : I                    (ground frame sigmas x, y, z)
    lever arm l          : a_i                  (platform frame sigmas)
    IMU roll, pitch, hdg : e x r                (e: body x, heading-rotated y, vertical:
                                                 the axes of the Euler angles of M_VER)
    boresight            : a_i x r              (small rotations about the body axes)
    scan angle           : a_1 x r              (linear scanner: mirror axis = along-track)
    beam divergence      : a_1 x r, a_2 x r     (sigma = divergence / 4, 1/e^2 full angle)
    range                : r / |r|

so ``Sigma = sum_k J_k sigma_k^2 J_k^T``, all sources independent. Everything is evaluated
element-wise on (N,) arrays (no 3x3 stacks), which is what makes it fast.

Decisions where the spec is silent: IMU errors are errors of the reported Euler angles,
boresight errors small rotations about the body axes; the scanner is a linear (oscillating) scanner whose
mirror rotates about the platform x axis; the beam divergence is an angular pointing
uncertainty of divergence/4 in both directions (a Gaussian beam's 1/e^2 full width is 4
sigma); a trajectory without roll uses 0 (the Titan sample has pitch and azimuth only).
"""
from __future__ import annotations

import logging
import math
import tomllib
from pathlib import Path

import numpy as np

from lidarcal.errors import InputError
from lidarcal.csm.pointcloud import Navigation
from lidarcal.csm.uncertainty import (  # noqa: F401  (public names kept here too)
    UNCERTAINTY_KEYS, _normalise, load_uncertainty, uncertainty_from_doc)

log = logging.getLogger(__name__)

_BLOCK = 65536


def platform_axes(nav: Navigation, t):
    """Platform x (fwd), y (right), z (down) axes in the ground ENU frame: three (N,3) arrays.

    The columns of Q = NED->ENU * Rz(h) Ry(p) Rx(r) (NGA M_VER), written out element-wise.
    """
    return tuple(np.stack(a, -1) for a in _axes_components(nav, t))


def _axes_components(nav, t):
    """Axis components at times t: trig at the trajectory samples, then linear interpolation.

    Decision: interpolating the 9 components instead of the angles is exact at the samples and
    off by O(d_theta^2 / 8) in between (< 1e-9 rad at 200 Hz navigation), and it is three
    times faster than evaluating six trig functions per point.
    """
    key = id(nav)
    cache = getattr(nav, "_axes_cache", None)
    if cache is None or cache[0] != key:
        cr, sr = np.cos(nav.roll), np.sin(nav.roll)
        cp, sp = np.cos(nav.pitch), np.sin(nav.pitch)
        ch, sh = np.cos(nav.heading), np.sin(nav.heading)
        # NED columns of Rz Ry Rx; ENU = (NED y, NED x, -NED z)
        shsp, chsp = sh * sp, ch * sp
        comps = ((sh * cp, ch * cp, sp),
                 (shsp * sr + ch * cr, chsp * sr - sh * cr, -cp * sr),
                 (shsp * cr - ch * sr, chsp * cr + sh * sr, -cp * cr))
        cache = (key, comps)
        nav._axes_cache = cache
    return tuple(tuple(np.interp(t, nav.time, c) for c in a) for a in cache[1])


def _heading_cs(nav, t):
    return np.cos(np.interp(t, nav.time, nav.heading)), np.sin(np.interp(t, nav.time, nav.heading))


def point_covariance(xyz, gps_time, trajectory, uncertainty):
    """Per-point 3x3 TPU covariance pieces: dict of (N,) arrays xx, yy, zz, xy, xz, yz (m^2).

    ``Sigma = sum_k sigma_k^2 J_k J_k^T`` over the independent sources of the module
    docstring (NGA Eq. A-3 with a diagonal a-priori covariance).
    """
    unc = _normalise(uncertainty)
    nav = Navigation.from_any(trajectory)
    xyz = np.asarray(xyz, float)
    t = np.asarray(gps_time, float)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or t.shape != (xyz.shape[0],):
        raise InputError(f"xyz {xyz.shape} and gps_time {t.shape} do not match: give (N,3) and (N,)")
    n = xyz.shape[0]
    if n == 0:
        z = np.zeros(0)
        return dict(xx=z, yy=z, zz=z, xy=z, xz=z, yz=z)
    if not np.all(np.isfinite(t)):
        raise InputError("gps_time contains NaN/inf: drop those points first")
    nav.check_covers(t)
    r = [xyz[:, i] - np.interp(t, nav.time, nav.xyz[:, i]) for i in range(3)]
    rho2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    if np.any(rho2 < 1e-6):
        raise InputError("some points coincide with the trajectory (range ~ 0): wrong trajectory or CRS?")
    axes = _axes_components(nav, t)
    c = [np.zeros(n) for _ in range(6)]  # xx, yy, zz, xy, xz, yz
    tmp = np.empty(n)

    def add(J, var):
        if var == 0.0:
            return
        s = math.sqrt(var)
        J = [j * s for j in J]
        for k, (i, j) in enumerate(((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))):
            np.multiply(J[i], J[j], out=tmp)
            c[k] += tmp

    # lever arm (platform frame)
    for a, k in zip(axes, ("lever_arm_x", "lever_arm_y", "lever_arm_z")):
        add(a, unc[k] ** 2)
    # rotations (NGA Table 7 LOS uncertainty): J = axis x r. The IMU angles are Euler angles of
    # Rz(h) Ry(p) Rx(r): roll turns about the body x axis, pitch about the heading-rotated
    # horizontal y axis, heading about the vertical; boresight, scan angle and beam divergence
    # turn about the body (sensor) axes.
    bd = (unc["beam_divergence"] / 4.0) ** 2
    ch, sh = _heading_cs(nav, t)
    zero = np.zeros(n)
    rot = ((axes[0], unc["roll"] ** 2 + unc["boresight_roll"] ** 2 + unc["scan_angle"] ** 2 + bd),
           (axes[1], unc["boresight_pitch"] ** 2 + bd),
           (axes[2], unc["boresight_yaw"] ** 2),
           ((ch, -sh, zero), unc["pitch"] ** 2),
           ((zero, zero, zero - 1.0), unc["yaw"] ** 2))
    for a, var in rot:
        if var:
            add((a[1] * r[2] - a[2] * r[1], a[2] * r[0] - a[0] * r[2], a[0] * r[1] - a[1] * r[0]), var)
    # range along the unit line of sight
    if unc["range"]:
        inv = 1.0 / np.sqrt(rho2)
        add([ri * inv for ri in r], unc["range"] ** 2)
    # sensor position (ground frame, NGA Table 6 item 4)
    c[0] += unc["sensor_x"] ** 2
    c[1] += unc["sensor_y"] ** 2
    c[2] += unc["sensor_z"] ** 2
    return dict(zip(("xx", "yy", "zz", "xy", "xz", "yz"), c))


def observation_jacobian(xyz, gps_time, trajectory) -> dict:
    """Analytic partials of the ground point wrt each observation error: name -> (N,3).

    The columns :func:`point_covariance` sums (NGA Eq. A-2 for this sensor equation), one per
    error source of :data:`UNCERTAINTY_KEYS` (``beam_divergence`` split into the across-
    (``_x``) and along-track (``_y``) pointing directions), per unit error (m or rad).
    """
    nav = Navigation.from_any(trajectory)
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    t = np.asarray(gps_time, float)
    nav.check_covers(t)
    r = xyz - nav.position(t)
    ax, ay, az = platform_axes(nav, t)
    ch, sh = _heading_cs(nav, t)
    n = t.size
    vert = np.tile([0.0, 0.0, -1.0], (n, 1))
    pitch_axis = np.stack([ch, -sh, np.zeros(n)], -1)
    e = np.eye(3)
    return {"sensor_x": np.tile(e[0], (n, 1)), "sensor_y": np.tile(e[1], (n, 1)), "sensor_z": np.tile(e[2], (n, 1)),
            "roll": np.cross(ax, r), "pitch": np.cross(pitch_axis, r), "yaw": np.cross(vert, r),
            "boresight_roll": np.cross(ax, r), "boresight_pitch": np.cross(ay, r), "boresight_yaw": np.cross(az, r),
            "lever_arm_x": ax, "lever_arm_y": ay, "lever_arm_z": az,
            "range": r / np.linalg.norm(r, axis=1)[:, None], "scan_angle": np.cross(ax, r),
            "beam_divergence_x": np.cross(ax, r), "beam_divergence_y": np.cross(ay, r)}


def point_tpu(xyz, gps_time, trajectory, uncertainty, scan_angle=None) -> dict:
    """Per-point TPU: dict of (N,) arrays std_x, std_y, std_z, cov_xy, cov_xz, cov_yz (m, m^2).

    ``uncertainty`` is a dict of standard deviations (keys :data:`UNCERTAINTY_KEYS`, or a
    document accepted by :func:`load_uncertainty`) or a file path. ``scan_angle`` (LAS
    degrees, optional) is only used as a sanity check of the recovered geometry: a
    trajectory from another flight or time system shows up as a poor correlation between
    the LAS scan angle and the line-of-sight angle, which is logged as a warning.
    """
    unc = _normalise(uncertainty)
    nav = Navigation.from_any(trajectory)
    xyz = np.asarray(xyz, float)
    t = np.asarray(gps_time, float)
    n = xyz.shape[0] if xyz.ndim == 2 else -1
    if n > _BLOCK and t.shape == (n,):
        # cache-sized blocks: the ~90 element-wise passes then stay in L2/L3 cache
        parts = [point_covariance(xyz[s:s + _BLOCK], t[s:s + _BLOCK], nav, unc) for s in range(0, n, _BLOCK)]
        c = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    else:
        c = point_covariance(xyz, t, nav, unc)
    if scan_angle is not None and len(c["xx"]) > 10:
        _check_scan_angle(xyz, gps_time, trajectory, scan_angle)
    return {"std_x": np.sqrt(c["xx"]), "std_y": np.sqrt(c["yy"]), "std_z": np.sqrt(c["zz"]),
            "cov_xy": c["xy"], "cov_xz": c["xz"], "cov_yz": c["yz"]}


def _check_scan_angle(xyz, t, trajectory, scan_angle):
    nav = Navigation.from_any(trajectory)
    r = np.asarray(xyz, float) - nav.position(t)
    ax, ay, az = platform_axes(nav, t)
    ang = np.arctan2(np.einsum("ni,ni->n", r, ay), np.einsum("ni,ni->n", r, az))
    sa = np.asarray(scan_angle, float)
    if np.std(sa) > 0 and np.std(ang) > 0:
        corr = abs(np.corrcoef(sa, ang)[0, 1])
        if corr < 0.9:
            log.warning("LAS scan angle and the line of sight from the trajectory correlate only %.2f: "
                        "check the trajectory, CRS and GPS time system", corr)
        return corr
    return None


def covariance_matrices(tpu: dict) -> np.ndarray:
    """(N,3,3) covariance matrices from the dict of :func:`point_tpu`."""
    n = len(tpu["std_x"])
    C = np.empty((n, 3, 3))
    C[:, 0, 0] = tpu["std_x"] ** 2
    C[:, 1, 1] = tpu["std_y"] ** 2
    C[:, 2, 2] = tpu["std_z"] ** 2
    C[:, 0, 1] = C[:, 1, 0] = tpu["cov_xy"]
    C[:, 0, 2] = C[:, 2, 0] = tpu["cov_xz"]
    C[:, 1, 2] = C[:, 2, 1] = tpu["cov_yz"]
    return C


def _crs_from_config(path):
    """EPSG code of a leeward config.toml ``utm_zone`` (northern hemisphere), or None."""
    p = Path(path)
    if p.suffix.lower() != ".toml":
        return None
    try:
        zone = tomllib.loads(p.read_text(encoding="utf-8")).get("utm_zone")
    except (OSError, tomllib.TOMLDecodeError):
        return None
    if zone is None:
        return None
    log.warning("point cloud has no CRS: using UTM zone %s north (WGS 84) from %s; pass --crs otherwise",
                zone, p.name)
    return f"EPSG:{32600 + int(zone)}"


TPU_DIMS = {"std_x": "TpuStdX", "std_y": "TpuStdY", "std_z": "TpuStdZ", "cov_xy": "TpuCovXY",
            "cov_xz": "TpuCovXZ", "cov_yz": "TpuCovYZ"}


def tpu_file(in_path, out_path, trajectory_path, uncertainty_path, crs=None, covariance_sets=False,
             rel_step=0.05, progress=None, cancel=None, chunk=2_000_000, dtype="float32"):
    """``lidarcal tpu``: read a LAS/LAZ and its trajectory, write a copy with TPU extra dims.

    Extra dimensions (metres, m^2): TpuStdX, TpuStdY, TpuStdZ, TpuCovXY, TpuCovXZ, TpuCovYZ.
    With ``covariance_sets`` the points are also grouped into NGA pre-computed covariance
    sets (CovarianceSetID dimension, VLR and sidecar; :mod:`lidarcal.csm.precomputed`).
    Returns a summary dict (number of points, median/95th percentile sigmas, number of sets).
    """
    from lidarcal.io.las import read_las, write_las
    from lidarcal.progress import tick
    from lidarcal.trajectory import read_trajectory

    unc = load_uncertainty(uncertainty_path)
    strip = read_las(in_path)
    if strip.gps_time is None:
        raise InputError(f"{in_path} has no GPS time: TPU needs each point's time to find the sensor")
    crs = crs or strip.crs or _crs_from_config(uncertainty_path)
    traj = read_trajectory(trajectory_path, crs=crs, time_system=strip.time_system)
    if hasattr(traj, "check_covers"):
        traj.check_covers(strip.gps_time, what="points", time_system=strip.time_system)
    nav = Navigation.from_any(traj)
    n = strip.n
    out = {k: np.empty(n, dtype) for k in TPU_DIMS}
    sa = strip.dims.get("scan_angle")
    for s in range(0, max(n, 1), chunk):
        if cancel is not None:
            cancel.check()
        e = min(n, s + chunk)
        r = point_tpu(strip.xyz[s:e], strip.gps_time[s:e], nav, unc, None if sa is None else sa[s:e])
        for k in out:
            out[k][s:e] = r[k]
        tick(progress, e / max(n, 1) * 0.9, "TPU")
    extra = {TPU_DIMS[k]: v for k, v in out.items()}
    summary = {"points": int(n), "uncertainty": unc}
    if covariance_sets:
        from lidarcal.csm.precomputed import CovarianceSets, dataset_metadata, group_covariances, write_with_sets
        C = covariance_matrices({k: v.astype(float) for k, v in out.items()})
        set_ids, ids, set_cov = group_covariances(C, rel_step=rel_step)
        sets = CovarianceSets(ids, set_cov, metadata=dict(dataset_metadata(strip), source="lidarcal tpu",
                                                          uncertainty=unc))
        write_with_sets(out_path, strip, set_ids, sets, extra_dims=extra)
        summary["covariance_sets"] = int(ids.size)
    else:
        write_las(out_path, strip, extra_dims=extra)
    tick(progress, 1.0, "TPU written")
    hz = np.hypot(out["std_x"], out["std_y"])
    summary.update({"median_std_z": float(np.median(out["std_z"])),
                    "p95_std_z": float(np.percentile(out["std_z"], 95)),
                    "median_std_h": float(np.median(hz))})
    return summary
