"""Reconstruction with the estimated biases (Habib Eq. 13) and, optionally, the estimated
GNSS/INS errors of the calibrated strips (``apply --trajectory-errors``, docs/calibration.md)."""
from __future__ import annotations

import concurrent.futures as cf
from typing import Optional

import numpy as np

from ..biasmodel import PARAM_NAMES, correction
from ..errors import InputError
from ..trajectory import point_geometry
from .attitude import geometry
from .options import DEFAULTS
from .result import CalibrationResult

M = len(PARAM_NAMES)


def model_of(result) -> str:
    """The bias model a calibration was made with: 'full-attitude' or 'quasi-rigorous' (files
    written before the full-attitude mode hold no ``estimability.bias_model``: quasi)."""
    bm = (result.estimability or {}).get("bias_model") or {}
    return bm.get("kind", "quasi-rigorous")


def fast_geometry(xyz, t, trajectory, dt: float = 0.5, step: float = 0.01, time_system=None,
                  check: bool = True):
    """Conventions Section 1 geometry for many points; kept for compatibility, it is
    :func:`lidarcal.trajectory.point_geometry` (which fits the local lines once per trajectory
    sample and interpolates their heading). ``step`` is ignored."""
    return point_geometry(xyz, t, trajectory, dt=dt, check=check, time_system=time_system)


def trajectory_error_at(result: CalibrationResult, t, max_gap_s: float = 30.0) -> np.ndarray:
    """The estimated GNSS/INS errors (N, 6: shift E, N, U in m; pitch, roll, heading in rad) at
    GPS times ``t``, interpolated linearly between the nuisance nodes.

    Each point takes the calibrated strip whose node span is nearest in time (so a file
    holding several flight lines is handled point by point); beyond the span's ends, where
    the strip had no correspondences, the end values are held. Decision: up to ``max_gap_s``
    (30 s, about the GNSS correlation time) from a span; farther the estimate says nothing.
    Raises :class:`InputError` for points farther from every span (the calibration was made
    with ``nuisance=False``, or the points belong to another flight).
    """
    t = np.asarray(t, float).reshape(-1)
    entries = list(result.trajectory_errors or [])
    if entries and t.size:
        spans = np.array([[float(e["t0"]), float(e["t0"]) + float(e["step"]) * (int(e["nodes"]) - 1)]
                          for e in entries])
        dist = np.maximum(np.maximum(spans[None, :, 0] - t[:, None], t[:, None] - spans[None, :, 1]), 0.0)
        owner = np.argmin(dist, axis=1)
        far = dist[np.arange(t.size), owner] > max_gap_s
    else:
        owner = np.zeros(t.size, np.int64)
        far = np.ones(t.size, bool)
    if far.any():
        raise InputError(f"the calibration holds no GNSS/INS error estimate for {int(far.sum())} of "
                         f"{t.size} points (their GPS times lie more than {max_gap_s:g} s from every "
                         "calibrated strip); it needs the calibration of these very strips made with "
                         "nuisance=True (the default), or apply without --trajectory-errors")
    out = np.zeros((t.size, 6))
    for i, e in enumerate(entries):
        sel = owner == i
        if not sel.any():
            continue
        v = np.asarray(e["values"], float).reshape(-1, 6)
        k, t0, step = v.shape[0], float(e["t0"]), float(e["step"])
        if k == 1 or step <= 0:
            out[sel] = v[0]
            continue
        f = np.clip((t[sel] - t0) / step, 0.0, k - 1.0)
        jj = np.minimum(np.floor(f).astype(np.int64), k - 2)
        w = (f - jj)[:, None]
        out[sel] = v[jj] * (1.0 - w) + v[jj + 1] * w
    return out


def bias_refinement(result) -> Optional[np.ndarray]:
    """The strip adjustment's common refinement of the range bias and mirror scale
    (``bias_refinement`` of the ``trajectory_errors`` entries, an (8,) vector; the lever-arm and
    boresight parts are in the series themselves), applied with ``--trajectory-errors``; None
    for files without it (older files, or the calibration's nuisances)."""
    for e in result.trajectory_errors or []:
        r = e.get("bias_refinement")
        if r is not None:
            r = np.asarray(r, float).reshape(-1)
            return r if r.size == M and np.all(np.isfinite(r)) else None
    return None


def apply_calibration(strip, trajectory, result: CalibrationResult, dt: Optional[float] = None,
                      return_geometry: bool = False, workers: int = 2, chunk: int = 65_536,
                      trajectory_errors: bool = False):
    """Habib Eq. 13 on every point of ``strip``: returns ``(xyz_corrected (N,3), correction (N,3))``
    (and the per-point :class:`lidarcal.trajectory.Geometry` when ``return_geometry``).

    ``correction = A(x, z, k, beta) @ delta_hat`` with x, z, k, beta from the trajectory
    (docs/conventions.md Section 1, :func:`fast_geometry`), or the full-attitude geometry when the
    calibration used it (:func:`model_of`); ``xyz_corrected = xyz - correction``.
    The points are processed in chunks of ``chunk`` on ``workers`` threads (numpy releases the
    GIL; the result does not depend on either). The default chunk keeps each pass's arrays in
    the processor's cache: a 500,000-point strip took 45 ms on two threads, against 66 to 97 ms
    in chunks of 250,000 (docs/scale.md).

    ``trajectory_errors``: also remove the GNSS/INS errors the calibration estimated for this
    strip (``trajectory_errors`` of calibration.json, :func:`trajectory_error_at`: the strip
    adjustment of :mod:`lidarcal.calibration.strip_adjustment`, or the nuisance parameters in
    files written before it or with ``strip_adjustment_seconds=0``): a ground shift plus the
    attitude errors through the boresight columns of Eq. 8 (docs/calibration.md, *Strip
    adjustment*). Decision: off by default, because these are estimates of one flight's errors
    (valid for the strips calibrated, not for other flights) and only their strip-to-strip
    differences are well determined. The strip is not modified. Raises
    :class:`lidarcal.errors.TimeSpanError` when the trajectory does not cover the points or
    the time systems differ.
    """
    if dt is None:
        dt = float(result.options.get("dt", DEFAULTS["dt"]))
    kind = model_of(result)
    if kind == "full-attitude" and not trajectory.has_attitude:
        raise InputError("this calibration was made with the full-attitude model (the trajectory had roll, "
                         "pitch and heading); apply it with a trajectory that carries them (the SBET)")
    xyz_in, t = strip.xyz, strip.require_time()
    trajectory.check_covers(t, time_system=strip.time_system)
    trajectory._sample_lines(dt)            # the local lines, fitted once before the threads
    n = xyz_in.shape[0]
    out = np.empty((n, 3))
    corr = np.empty((n, 3))
    geoms = {}

    refine = None
    if trajectory_errors:
        trajectory_error_at(result, t[:: max(1, n // 10_000)])   # refuse early, before any work
        refine = bias_refinement(result)

    def _part(a):
        b = min(a + chunk, n)
        g = geometry(kind, xyz_in[a:b], t[a:b], trajectory, dt=dt)
        c = correction(g, result.delta)
        if trajectory_errors:
            e = trajectory_error_at(result, t[a:b])
            ang = np.zeros((b - a, M))
            ang[:, 3:6] = e[:, 3:6]          # pitch, roll, heading act like dw, dphi, dk
            c = c + e[:, :3] + correction(g, ang)
            if refine is not None:           # the strip adjustment's range / scale refinement
                c = c + correction(g, refine)
        corr[a:b] = c
        np.subtract(xyz_in[a:b], c, out=out[a:b])
        if return_geometry:
            geoms[a] = g

    starts = range(0, n, max(1, int(chunk)))
    if workers > 1 and n > chunk:
        with cf.ThreadPoolExecutor(max_workers=int(workers)) as ex:
            list(ex.map(_part, starts))
    else:
        for a in starts:
            _part(a)
    if return_geometry:
        geom = type(next(iter(geoms.values()))).concatenate(geoms[a] for a in sorted(geoms)) if geoms else \
            geometry(kind, xyz_in, t, trajectory, dt=dt)
        return out, corr, geom
    return out, corr
