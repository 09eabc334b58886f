"""NGA frame-scanner sensor model (NGA.SIG.0004 Section 4.2) with CSM-like key functions (NGA 6.1).

Image side (NGA Section 4.2.1-4.2.2)::

    (row, col) -> (line, sample)     l = row - C_l, s = col - C_s, C = half the array size  (Eq. 14-15)
    (line, sample) -> (x, y)         x = a1 l + b1 s + c1,  y = a2 l + b2 s + c2            (Eq. 16-17)
    xb = x - x0, yb = y - y0                                                                (Eq. 19)
    (x', y') = (xb, yb) + lens + refraction corrections                                     (Eq. 18-39)

Ground side: the collinearity condition (NGA Eq. 46-47, 53-54) with ``M = M_kappa M_phi
M_omega`` (NGA Eq. 48-49; docs/conventions.md Section 4) mapping ground components to sensor
components::

    u = M (P - L),   x' = -f u_1 / u_3,   y' = -f u_2 / u_3

i.e. the ray from the perspective centre ``L = (X_L, Y_L, Z_L)`` through the image point is
``M^T (x', y', -f)``. ``image_to_ground`` intersects that ray with a horizontal plane
``Z = height`` or walks the measured range along it (NGA Eq. 40-45: the range is measured from
the image point on the focal plane, so the part ``s = sqrt(f^2 + r^2)`` (Eq. 43, ``r`` from
Eq. 40) inside the camera is removed before the ray is followed, NGA Eq. 44-45).

Decisions where the seed is silent or garbled:
- Frame: a local Cartesian *map* frame, X east, Y north, Z up (metres), e.g. a projected CRS
  with heights; Z is taken as the height above mean sea level for refraction (NGA Eq. 5) and
  ``height`` intersections are horizontal planes of that frame. Earth curvature is ignored;
  the model is exact as geometry in any Cartesian frame (ECEF too) when refraction is off and
  ranges (not heights) are used. ``M`` collapses NGA Eq. 55 (``M_ECEF M_ELL M_VER M_PLA``)
  and ``L`` NGA Eq. 56 into exterior orientation of one frame (one laser pulse / flash).
- Image plane: the positive plane of Eq. 47 with the corrected coordinates ``(x', y')``
  directly (Eq. 53-54 "represents the corrected pair"); the mirror of Eq. 51-52 belongs to the
  negative plane and is not applied. ``nominal()`` makes x follow the samples and y point
  against the lines, so with zero attitude the image is a map (x east, y north).
- Image units (x, y, f, x0, y0, affine, distortion) are arbitrary but consistent (mm by
  convention); ``image_unit`` converts them to metres for the in-camera range of Eq. 43.
- Lens and refraction details: see :mod:`lidarcal.csm.frame_distortion` (inward refraction
  correction, Eq. 24-25 typos, ``'radial'`` Eq. 26-29 and ``'tilted'`` Eq. 31-37 modes). The
  spherically stratified refraction of Eq. 6-8 (> 60 deg obliquity) is not applied to frames.
- ECEF output (NGA 6.1.1 returns geocentric coordinates): convert the map-frame points and
  covariances with :func:`lidarcal.csm.pointcloud.to_ecef` (pyproj, Jacobian-rotated cov).
- Ground covariance of several points with their correlation through the shared parameters:
  :meth:`FrameSensorModel.image_to_ground_joint_cov` (NGA Eq. 65 form); parameter adjustment
  to control points: :func:`lidarcal.csm.frame_resection.resect` (NGA 6.2, Eq. 57-61).

Adjustable parameters (NGA 6.1.3, 6.2), in this order: ``X_L, Y_L, Z_L`` (m), ``omega, phi,
kappa`` (rad), ``f, x0, y0`` (image units). ``param_cov`` is their 9x9 covariance;
``range_sigma`` the range measurement standard deviation (NGA 6.1.1).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..errors import DegenerateError, InputError
from ..io.atomic import atomic_write_json
from .frame_distortion import FrameCorrections
from .frame_geometry import ardc_k, collinearity_projection, opk_and_derivatives

log = logging.getLogger(__name__)

__all__ = ["FrameSensorModel", "FRAME_PARAM_NAMES"]

FRAME_PARAM_NAMES = ("X_L", "Y_L", "Z_L", "omega", "phi", "kappa", "f", "x0", "y0")
_MODEL_NAME = "lidarcal.csm.FrameSensorModel"
_STATE_VERSION = 1


def _vec(a, name):
    a = np.asarray(a, dtype=float)
    if a.size and not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains NaN or infinite values; remove those entries first")
    return a


def _opk_from_matrix(M):
    """(omega, phi, kappa) of a rotation matrix of the NGA Eq. 49 form."""
    phi = float(np.arcsin(np.clip(M[2, 0], -1.0, 1.0)))
    omega = float(np.arctan2(-M[2, 1], M[2, 2]))
    kappa = float(np.arctan2(-M[1, 0], M[0, 0]))
    return omega, phi, kappa


class FrameSensorModel:
    """One frame of a frame-scanning LiDAR (NGA Section 4.2), CSM-style key functions (NGA 6.1).

    Parameters
    ----------
    n_rows, n_cols : array size in pixels (``C_l = n_rows / 2``, ``C_s = n_cols / 2``, Eq. 15).
    focal_length : f, image units.
    affine : ``(a1, b1, c1, a2, b2, c2)`` of NGA Eq. 16-17 (image units per pixel, image units).
    position : ``(X_L, Y_L, Z_L)`` of the perspective centre, map frame, metres.
    attitude : ``(omega, phi, kappa)`` radians (NGA Eq. 48).
    principal_point : ``(x0, y0)`` image units (NGA 4.2.2.2).
    k1, k2, k3, p1, p2 : lens distortion (NGA Eq. 18-25).
    refraction : ``'none'``/False, ``'radial'``/True (NGA Eq. 26-29 about the principal point) or
        ``'tilted'`` (the ray turned towards the true vertical, for tilted frames; the rigorous form
        of NGA Eq. 31-37), with K of NGA Eq. 5 (flying height Z_L, object height Z).
    image_unit : metres per image unit (1e-3 for mm).
    range_from_focal_plane : ranges are measured from the image point (NGA Eq. 43-44); when
        False they are from the perspective centre.
    param_cov : (9, 9) covariance of the adjustable parameters; range_sigma : metres.
    """

    def __init__(self, n_rows, n_cols, focal_length, affine, position=(0.0, 0.0, 0.0),
                 attitude=(0.0, 0.0, 0.0), principal_point=(0.0, 0.0), k1=0.0, k2=0.0, k3=0.0,
                 p1=0.0, p2=0.0, refraction=False, image_unit=1e-3, range_from_focal_plane=True,
                 param_cov=None, range_sigma=0.0):
        if not (float(n_rows) > 0 and float(n_cols) > 0):
            raise InputError(f"frame array size must be positive, got {n_rows} x {n_cols} pixels")
        self.n_rows, self.n_cols = float(n_rows), float(n_cols)
        aff = _vec(affine, "affine")
        if aff.shape != (6,):
            raise InputError("affine must hold the six parameters (a1, b1, c1, a2, b2, c2) of NGA Eq. 16-17")
        self._A = np.array([[aff[0], aff[1]], [aff[3], aff[4]]])
        self._c = np.array([aff[2], aff[5]])
        det = np.linalg.det(self._A)
        if abs(det) < 1e-300 or not np.isfinite(det):
            raise InputError("the array affine (NGA Eq. 16-17) is singular: a1*b2 - b1*a2 = 0; "
                             "check the pixel pitch / affine parameters")
        self._Ainv = np.linalg.inv(self._A)
        pos, att, pp = _vec(position, "position"), _vec(attitude, "attitude"), _vec(principal_point, "principal_point")
        if pos.shape != (3,) or att.shape != (3,) or pp.shape != (2,):
            raise InputError("position needs 3 values (X_L, Y_L, Z_L), attitude 3 (omega, phi, kappa) "
                             "and principal_point 2 (x0, y0)")
        self._params = np.concatenate([pos, att, [float(focal_length)], pp])
        if not np.isfinite(self._params[6]) or self._params[6] <= 0:
            raise InputError(f"focal length must be positive, got {focal_length}")
        dist = _vec([k1, k2, k3, p1, p2], "distortion coefficients")
        self.corrections = FrameCorrections(*dist.tolist(), refraction=refraction)
        if not float(image_unit) > 0:
            raise InputError(f"image_unit (metres per image unit) must be positive, got {image_unit}")
        self.image_unit = float(image_unit)
        self.range_from_focal_plane = bool(range_from_focal_plane)
        self.param_cov = np.zeros((9, 9)) if param_cov is None else param_cov
        rs = float(range_sigma)
        if not (np.isfinite(rs) and rs >= 0):
            raise InputError(f"range_sigma must be a non-negative number of metres, got {range_sigma}")
        self.range_sigma = rs

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def nominal(cls, n_rows, n_cols, pixel_pitch, focal_length, position, attitude=(0.0, 0.0, 0.0), **kw):
        """Square pixels of ``pixel_pitch`` (image units): x = pitch * sample, y = -pitch * line."""
        p = float(pixel_pitch)
        return cls(n_rows, n_cols, focal_length, (0.0, p, 0.0, -p, 0.0, 0.0), position, attitude, **kw)

    @classmethod
    def from_platform(cls, n_rows, n_cols, focal_length, affine, position, roll, pitch, heading,
                      mounting=None, **kw):
        """Exterior orientation from navigation and installation data (NGA Eq. 55-56).

        ``position``: GPS antenna (r_ECEF of NGA Eq. 3) in the local map frame (E, N, Up, m);
        ``roll, pitch, heading`` (rad) of M_VER with a *grid* heading; ``mounting`` a
        :class:`lidarcal.sensor.pointscanner.Mounting` (boresight M_PLA, fixed gimbal M_GIM,
        lever arms). ``M`` (ground -> camera) is the transpose of ``M_ENU<-NED M_ELL M_VER M_PLA
        M_GIM C`` (NGA Eq. 55 with M_ECEF replaced by NED -> ENU, M_ELL = I) and ``L`` is Eq. 56.
        Decision: the camera axes ``C`` in the sensor frame (x forward, y right, z nadir) are
        image x = sensor y (right), image y = sensor x (forward), camera z = -sensor z, so the
        optical axis is the sensor z (nadir) axis of the point scanner and a pixel at
        ``(x', 0)`` looks along the across-track scan angle ``atan(x'/f)``
        (:func:`lidarcal.sensor.rotations.beam_direction`).
        """
        from ..sensor.pointscanner import sensor_rotation
        from ..sensor.rotations import NED_TO_ENU
        pos = _vec(position, "position")
        if pos.shape != (3,):
            raise InputError("position needs the 3 map-frame coordinates (E, N, Up) of the GPS antenna")
        rot, lever_ned = sensor_rotation(roll, pitch, heading, mounting=mounting, n=1)
        cam = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
        M = (NED_TO_ENU @ np.asarray(rot).reshape(3, 3) @ cam).T
        omega, phi, kappa = _opk_from_matrix(M)
        L = pos + NED_TO_ENU @ np.asarray(lever_ned).reshape(3)
        return cls(n_rows, n_cols, focal_length, affine, L, (omega, phi, kappa), **kw)

    @property
    def param_cov(self):
        return self._param_cov

    @param_cov.setter
    def param_cov(self, cov):
        cov = _vec(cov, "param_cov")
        if cov.shape != (9, 9):
            raise InputError(f"param_cov must be 9x9 (parameters {', '.join(FRAME_PARAM_NAMES)}), got {cov.shape}")
        if not np.allclose(cov, cov.T, rtol=1e-10, atol=1e-300):
            raise InputError("param_cov must be symmetric")
        if np.linalg.eigvalsh(cov).min() < -1e-12 * max(np.abs(cov).max(), 1e-300):
            raise InputError("param_cov is not positive semi-definite (a negative eigenvalue); "
                             "check the parameter variances and correlations")
        self._param_cov = cov.copy()

    # ------------------------------------------------------------------ CSM parameter access
    @staticmethod
    def num_parameters() -> int:
        return len(FRAME_PARAM_NAMES)

    @staticmethod
    def parameter_names():
        return FRAME_PARAM_NAMES

    def _index(self, index):
        if isinstance(index, str):
            if index not in FRAME_PARAM_NAMES:
                raise InputError(f"unknown frame parameter {index!r}; use one of {', '.join(FRAME_PARAM_NAMES)}")
            return FRAME_PARAM_NAMES.index(index)
        i = int(index)
        if not 0 <= i < len(FRAME_PARAM_NAMES):
            raise InputError(f"parameter index {index} out of range 0..{len(FRAME_PARAM_NAMES) - 1}")
        return i

    def get_parameter_value(self, index) -> float:
        return float(self._params[self._index(index)])

    def set_parameter_value(self, index, value) -> None:
        i, v = self._index(index), float(value)
        if not np.isfinite(v) or (i == 6 and v <= 0):
            raise InputError(f"invalid value {value} for parameter {FRAME_PARAM_NAMES[i]}")
        self._params[i] = v

    def get_parameter_covariance(self, i, j) -> float:
        return float(self._param_cov[self._index(i), self._index(j)])

    def set_parameter_covariance(self, i, j, value) -> None:
        c = self._param_cov.copy()
        c[self._index(i), self._index(j)] = c[self._index(j), self._index(i)] = float(value)
        self.param_cov = c

    @property
    def parameters(self) -> np.ndarray:
        """Copy of the 9 adjustable parameter values (order of FRAME_PARAM_NAMES)."""
        return self._params.copy()

    @property
    def sensor_position(self) -> np.ndarray:
        return self._params[:3].copy()

    @property
    def sensor_attitude(self) -> np.ndarray:
        return self._params[3:6].copy()

    @property
    def focal_length(self) -> float:
        return float(self._params[6])

    def _rot(self):
        return opk_and_derivatives(*self._params[3:6])

    def rotation(self) -> np.ndarray:
        """M of NGA Eq. 48-49 (ground -> sensor)."""
        return opk_and_derivatives(*self._params[3:6])[0]

    # ------------------------------------------------------------------ image-side transforms
    def row_col_to_line_sample(self, row, col):
        """NGA Eq. 14-15: ``l = row - C_l``, ``s = col - C_s`` (pixel centres at .5 in row/col)."""
        return np.asarray(row, float) - self.n_rows / 2.0, np.asarray(col, float) - self.n_cols / 2.0

    def line_sample_to_row_col(self, line, sample):
        """Inverse of :meth:`row_col_to_line_sample`."""
        return np.asarray(line, float) + self.n_rows / 2.0, np.asarray(sample, float) + self.n_cols / 2.0

    def line_sample_to_xy(self, line, sample):
        """NGA Eq. 16-17 array affine: (line, sample) pixels -> (x, y) image units."""
        l, s = np.asarray(line, float), np.asarray(sample, float)
        return (self._A[0, 0] * l + self._A[0, 1] * s + self._c[0],
                self._A[1, 0] * l + self._A[1, 1] * s + self._c[1])

    def xy_to_line_sample(self, x, y):
        """Inverse of NGA Eq. 16-17."""
        dx, dy = np.asarray(x, float) - self._c[0], np.asarray(y, float) - self._c[1]
        return (self._Ainv[0, 0] * dx + self._Ainv[0, 1] * dy,
                self._Ainv[1, 0] * dx + self._Ainv[1, 1] * dy)

    def _k(self, ground_z):
        """Refraction K and its derivatives for object heights ``ground_z`` (N,)."""
        n = ground_z.shape[0]
        if self.corrections.refraction == "none":
            z = np.zeros(n)
            return z, z, z
        k, kH, kh = ardc_k(self._params[2], ground_z)
        return np.broadcast_to(k, (n,)).copy(), np.broadcast_to(kH, (n,)).copy(), np.broadcast_to(kh, (n,)).copy()

    # ------------------------------------------------------------------ ground -> image
    def _ideal(self, P):
        """Collinearity NGA Eq. 53-54 at ground points P (N,3): ideal (x', y') and partials.

        Returns ``xp, yp, dxp_dP (N,2,3), dxp_dtheta (N,2,9)``.
        """
        M, dMw, dMp, dMk = opk_and_derivatives(*self._params[3:6])
        f = self._params[6]
        D = P - self._params[:3]
        u = D @ M.T
        if np.any(u[:, 2] >= 0.0):
            bad = int(np.count_nonzero(u[:, 2] >= 0.0))
            raise DegenerateError(f"{bad} ground point(s) lie behind or level with the frame sensor "
                                  "(not in front of the lens); they have no image coordinates - "
                                  "check the points, the sensor position and attitude")
        n = P.shape[0]
        xp, yp, Du = collinearity_projection(u, f)
        dP = Du @ M
        dth = np.zeros((n, 2, 9))
        dth[:, :, 0:3] = -dP
        for j, dM in zip((3, 4, 5), (dMw, dMp, dMk)):
            dth[:, :, j] = np.einsum("nij,nj->ni", Du, D @ dM.T)
        dth[:, 0, 6], dth[:, 1, 6] = xp / f, yp / f
        return xp, yp, dP, dth

    def _ground_to_image_full(self, P, line=None, sample=None):
        """Line/sample of P (N,3) with d(l,s)/dP (N,2,3), d(l,s)/dtheta (N,2,9) and the
        ideal coordinates with their partials (used by the range condition)."""
        xp, yp, dxp_dP, dxp_dth = self._ideal(P)
        K, kH, kh = self._k(P[:, 2])
        f, x0, y0 = self._params[6:9]
        rot = self._rot()
        if line is None:
            xb, yb, Jc, cK, cf, cang = self.corrections.invert(xp, yp, K, f, rot)
            l, s = self.xy_to_line_sample(xb + x0, yb + y0)
        else:
            l, s = line, sample
            x, y = self.line_sample_to_xy(l, s)
            xb, yb = x - x0, y - y0
            _, _, Jc, cK, cf, cang = self.corrections.apply(xb, yb, K, f, rot)
        Jinv = np.linalg.inv(Jc)
        G = dxp_dP.copy()
        G[:, :, 2] -= cK * kh[:, None]
        T = dxp_dth.copy()
        T[:, :, 2] -= cK * kH[:, None]
        T[:, :, 6] -= cf
        T[:, :, 3:6] -= cang
        dx_dP = Jinv @ G
        dx_dth = Jinv @ T
        dx_dth[:, 0, 7] += 1.0
        dx_dth[:, 1, 8] += 1.0
        return (l, s, self._Ainv @ dx_dP, self._Ainv @ dx_dth, (xp, yp, dxp_dP, dxp_dth))

    def ground_to_image(self, X, Y=None, Z=None, ground_cov=None, return_cov=False,
                        include_param_cov=False):
        """NGA 6.1.2 GroundToImage: line and sample of ground points (vectorised).

        ``X`` (…,3) or three broadcastable arrays ``X, Y, Z`` (map frame, m). Returns
        ``(line, sample)``; with ``ground_cov`` ((3,3) or (…,3,3), m^2) or ``return_cov`` also
        the (…,2,2) image covariance ``J C_ground J^T`` (``J`` = :meth:`compute_ground_partials`),
        plus ``S C_param S^T`` when ``include_param_cov`` (``S`` = sensor partials). Exact
        inverse of :meth:`image_to_ground` (Newton on the distortion to 1e-12 image units).
        """
        P, shape = self._points(X, Y, Z)
        want_cov = return_cov or ground_cov is not None
        if not want_cov:
            xp, yp, _, _ = self._ideal(P)
            K, _, _ = self._k(P[:, 2])
            xb, yb, *_ = self.corrections.invert(xp, yp, K, self._params[6], self._rot())
            l, s = self.xy_to_line_sample(xb + self._params[7], yb + self._params[8])
            return l.reshape(shape), s.reshape(shape)
        l, s, J, S, _ = self._ground_to_image_full(P)
        cov = np.zeros((P.shape[0], 2, 2))
        if ground_cov is not None:
            C = self._cov(ground_cov, 3, P.shape[0], "ground_cov")
            cov += J @ C @ np.swapaxes(J, 1, 2)
        if include_param_cov:
            cov += S @ self._param_cov @ np.swapaxes(S, 1, 2)
        return l.reshape(shape), s.reshape(shape), cov.reshape(shape + (2, 2))

    def compute_ground_partials(self, X, Y=None, Z=None):
        """NGA 6.1.4 ComputeGroundPartials: d(line, sample)/d(X, Y, Z), (…,2,3), analytic."""
        P, shape = self._points(X, Y, Z)
        return self._ground_to_image_full(P)[2].reshape(shape + (2, 3))

    def compute_sensor_partials(self, X, Y=None, Z=None, index=None, line=None, sample=None):
        """NGA 6.1.3 ComputeSensorPartials: d(line, sample)/d(parameter), analytic.

        Returns (…,2,9) for all parameters, or (…,2) for one ``index`` (int or name). When the
        matching ``line, sample`` are given the inverse distortion is skipped (NGA 6.1.3).
        """
        P, shape = self._points(X, Y, Z)
        if (line is None) != (sample is None):
            raise InputError("give both line and sample, or neither")
        if line is not None:
            line = np.broadcast_to(_vec(line, "line"), shape).ravel()
            sample = np.broadcast_to(_vec(sample, "sample"), shape).ravel()
        S = self._ground_to_image_full(P, line, sample)[3]
        if index is not None:
            return S[:, :, self._index(index)].reshape(shape + (2,))
        return S.reshape(shape + (2, 9))

    # ------------------------------------------------------------------ image -> ground
    def image_to_ground(self, line, sample, height=None, range=None, image_cov=None,
                        return_cov=False, include_param_cov=True, height_sigma=0.0):
        """NGA 6.1.1 ImageToGround: ground point (…,3) of image points (vectorised).

        Exactly one of ``height`` (intersect the ray with ``Z = height``) or ``range``
        (measured range, m, NGA Eq. 40-45) is required; both broadcast with line/sample.
        ``height`` may also be a callable ``dem(X, Y) -> Z`` (vectorised): the ray is then
        intersected with that surface by fixed-point iteration (to 1e-9 m; it converges while
        terrain slope times the tangent of the view angle is below 1) and the covariance uses
        the surface slope (central differences of ``dem``, 1 cm step), ``height_sigma`` being
        the DEM height error.
        With refraction on and ``range`` given, the object height that sets ``K`` (NGA Eq. 5)
        is found by fixed-point iteration (converges to 1e-9 m in a few steps). Decision: the
        range is the chord length (the sensor is assumed to have applied the group index to the
        time of flight; curved path minus chord is micrometres at these angles).

        With ``return_cov`` also returns the (…,3,3) ground covariance (NGA 6.1.1): the image
        covariance ``image_cov`` ((2,2) or (…,2,2), pixel^2 in line/sample), the range variance
        ``range_sigma^2`` (or ``height_sigma^2`` for heights) and, when ``include_param_cov``,
        the stored parameter covariance, propagated with the analytic partials of
        :meth:`image_to_ground_partials`.
        """
        if (height is None) == (range is None):
            raise InputError("image_to_ground needs exactly one of height= (intersect a horizontal "
                             "plane) or range= (measured range, m)")
        line, sample = _vec(line, "line"), _vec(sample, "sample")
        dem = height if callable(height) else None
        cval = _vec(0.0 if dem is not None else (height if height is not None else range),
                    "height" if height is not None else "range")
        line, sample, cval = np.broadcast_arrays(line, sample, cval)
        shape = line.shape
        outside = (np.abs(line) > self.n_rows / 2.0) | (np.abs(sample) > self.n_cols / 2.0)
        if np.any(outside):
            log.warning("%d image point(s) lie outside the %g x %g array; the distortion model is "
                        "extrapolated there", int(np.count_nonzero(outside)), self.n_rows, self.n_cols)
        P = self._image_to_ground_points(line.ravel(), sample.ravel(), cval.ravel(), height is not None, dem)
        if not return_cov:
            return P.reshape(shape + (3,))
        n = P.shape[0]
        B, Bth = self._i2g_partials(P, height is not None, dem)
        Cobs = np.zeros((n, 3, 3))
        if image_cov is not None:
            Cobs[:, :2, :2] = self._cov(image_cov, 2, n, "image_cov")
        sig = float(height_sigma) if height is not None else self.range_sigma
        Cobs[:, 2, 2] = sig * sig
        cov = B @ Cobs @ np.swapaxes(B, 1, 2)
        if include_param_cov:
            cov += Bth @ self._param_cov @ np.swapaxes(Bth, 1, 2)
        return P.reshape(shape + (3,)), cov.reshape(shape + (3, 3))

    def image_to_ground_joint_cov(self, line, sample, height=None, range=None, image_cov=None,
                                  height_sigma=0.0):
        """Ground points (N,3) and their joint (3N, 3N) covariance (NGA 6.3.1, Eq. 65 form).

        The diagonal 3x3 blocks equal :meth:`image_to_ground` ``return_cov=True``; the off-diagonal
        blocks ``Bth_i C_param Bth_j^T`` are the correlation the shared sensor parameters induce
        between points (image and range errors are independent from point to point), which
        relative accuracy needs (:func:`lidarcal.csm.accuracy.relative_covariance`). Points are
        ordered (X1, Y1, Z1, X2, ...).
        """
        if (height is None) == (range is None):
            raise InputError("image_to_ground_joint_cov needs exactly one of height= or range=")
        P, B, Bth = self.image_to_ground_partials(line, sample, height=height, range=range)
        n = P.shape[0]
        Cobs = np.zeros((n, 3, 3))
        if image_cov is not None:
            Cobs[:, :2, :2] = self._cov(image_cov, 2, n, "image_cov")
        sig = float(height_sigma) if height is not None else self.range_sigma
        Cobs[:, 2, 2] = sig * sig
        flat = Bth.reshape(3 * n, 9)
        full = flat @ self._param_cov @ flat.T
        own = B @ Cobs @ np.swapaxes(B, 1, 2)
        idx = np.arange(n)
        blocks = full.reshape(n, 3, n, 3)
        blocks[idx, :, idx, :] += own
        return P, blocks.reshape(3 * n, 3 * n)

    def image_to_ray(self, line, sample, height=None):
        """CSM imaging locus: the perspective centre and unit ground-frame ray directions (N,3).

        The ray is ``M^T (x', y', -f)`` (NGA Eq. 46-47). With refraction the chord direction
        depends on the object height (NGA Eq. 5): give ``height`` then.
        """
        if self.corrections.refraction != "none" and height is None:
            raise InputError("with refraction the ray direction depends on the object height; "
                             "pass height= (metres) to image_to_ray")
        line, sample = _vec(line, "line"), _vec(sample, "sample")
        h = _vec(0.0 if height is None else height, "height")
        line, sample, h = np.broadcast_arrays(line, sample, h)
        x, y = self.line_sample_to_xy(line.ravel(), sample.ravel())
        f = self._params[6]
        K, _, _ = self._k(h.ravel().astype(float))
        rot = self._rot()
        xp, yp, *_ = self.corrections.apply(x - self._params[7], y - self._params[8], K, f, rot)
        d = np.stack([xp, yp, np.full_like(xp, -f)], axis=1) @ rot[0]
        d /= np.linalg.norm(d, axis=1)[:, None]
        return self.sensor_position, d.reshape(line.shape + (3,))

    def image_to_ground_partials(self, line, sample, height=None, range=None):
        """Analytic partials of :meth:`image_to_ground`.

        Returns ``(P (N,3), dP/d(line, sample, c) (N,3,3), dP/dtheta (N,3,9))`` with ``c`` the
        height or range. Implicit-function form: the point satisfies ``F(P, theta) = (line,
        sample, c)`` with ``F`` = ground_to_image plus ``Z`` or the range condition
        ``|P - L| + image_unit * sqrt(f^2 + x'^2 + y'^2)`` (NGA Eq. 40-44), so
        ``dP/dobs = F_P^-1`` and ``dP/dtheta = -F_P^-1 F_theta``.
        """
        is_h = height is not None
        P = self.image_to_ground(line, sample, height=height, range=range).reshape(-1, 3)
        B, Bth = self._i2g_partials(P, is_h, height if callable(height) else None)
        return P, B, Bth

    def _i2g_partials(self, P, is_height, dem=None):
        n = P.shape[0]
        _, _, J, S, (xp, yp, dxp_dP, dxp_dth) = self._ground_to_image_full(P)
        FP = np.zeros((n, 3, 3))
        Fth = np.zeros((n, 3, 9))
        FP[:, :2, :] = J
        Fth[:, :2, :] = S
        if is_height:
            FP[:, 2, 2] = 1.0
            if dem is not None:                # constraint Z - dem(X, Y) = 0
                h = 0.01
                FP[:, 2, 0] = -(self._dem(dem, P[:, 0] + h, P[:, 1]) - self._dem(dem, P[:, 0] - h, P[:, 1])) / (2 * h)
                FP[:, 2, 1] = -(self._dem(dem, P[:, 0], P[:, 1] + h) - self._dem(dem, P[:, 0], P[:, 1] - h)) / (2 * h)
        else:
            D = P - self._params[:3]
            e = D / np.linalg.norm(D, axis=1)[:, None]
            FP[:, 2, :] = e
            Fth[:, 2, 0:3] = -e
            if self.range_from_focal_plane:
                f = self._params[6]
                nv = np.sqrt(xp * xp + yp * yp + f * f)
                w = self.image_unit / nv
                FP[:, 2, :] += w[:, None] * (xp[:, None] * dxp_dP[:, 0, :] + yp[:, None] * dxp_dP[:, 1, :])
                Fth[:, 2, :] += w[:, None] * (xp[:, None] * dxp_dth[:, 0, :] + yp[:, None] * dxp_dth[:, 1, :])
                Fth[:, 2, 6] += w * f
        det = np.linalg.det(FP)
        if np.any(~np.isfinite(det)) or np.any(np.abs(det) < 1e-300):
            raise DegenerateError("the ray is parallel to the height plane for some image points; "
                                  "their ground covariance is undefined - use ranges or drop them")
        B = np.linalg.inv(FP)
        return B, -B @ Fth

    @staticmethod
    def _dem(dem, x, y):
        z = np.broadcast_to(np.asarray(dem(x, y), dtype=float), x.shape)
        if not np.all(np.isfinite(z)):
            raise InputError("the DEM returned NaN/inf for some ray intersections (outside its "
                             "coverage?); extend the DEM or drop those image points")
        return z.copy()

    def _image_to_ground_points(self, l, s, c, is_height, dem=None):
        X0 = self._params[:3]
        if dem is not None:
            h = self._dem(dem, np.full(l.shape, X0[0]), np.full(l.shape, X0[1]))
            for _ in range(200):
                P = self._image_to_ground_points(l, s, h, True)
                hn = self._dem(dem, P[:, 0], P[:, 1])
                if not hn.size or np.max(np.abs(hn - h)) < 1e-10:
                    return self._image_to_ground_points(l, s, hn, True)
                h = hn
            raise DegenerateError("the ray-DEM intersection did not converge (terrain too steep for "
                                  "the viewing angle); use ranges or a smoother DEM")
        rot = self._rot()
        M = rot[0]
        f, x0, y0 = self._params[6:9]
        x, y = self.line_sample_to_xy(l, s)
        xb, yb = x - x0, y - y0
        if not is_height and np.any(c <= 0):
            raise InputError("ranges must be positive metres; remove zero/negative ranges")
        h = c.copy() if is_height else np.full_like(c, X0[2]) - c
        for it in range(60):
            K, _, _ = self._k(h)
            xp, yp, *_ = self.corrections.apply(xb, yb, K, f, rot)
            v = np.stack([xp, yp, np.full_like(xp, -f)], axis=1)
            d = v @ M                                  # M^T v, rows
            if is_height:
                dz = d[:, 2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = (h - X0[2]) / dz
                if np.any(~np.isfinite(t)) or np.any(t <= 0):
                    bad = int(np.count_nonzero(~(np.isfinite(t) & (t > 0))))
                    raise DegenerateError(f"{bad} image ray(s) never reach the requested height (the ray "
                                          "points away from the plane or is parallel to it); check the "
                                          "heights against the sensor Z and attitude")
                return X0 + t[:, None] * d
            nv = np.linalg.norm(v, axis=1)
            rho = c - self.image_unit * nv if self.range_from_focal_plane else c
            if np.any(rho <= 0):
                raise InputError("some ranges are shorter than the in-camera distance from the focal "
                                 "plane to the lens (NGA Eq. 43); check the range units (metres)")
            P = X0 + (rho / nv)[:, None] * d
            if self.corrections.refraction == "none":
                return P
            step = np.max(np.abs(P[:, 2] - h)) if P.size else 0.0
            h = P[:, 2]
            if step < 1e-9:
                return P
        raise DegenerateError("the refraction height iteration of image_to_ground did not converge; "
                              "check the ranges and sensor height")  # pragma: no cover

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _points(X, Y, Z):
        if Y is None and Z is None:
            P = _vec(X, "ground points")
            if P.ndim < 1 or P.shape[-1] != 3:
                raise InputError("ground points must be an (N, 3) array or three arrays X, Y, Z")
            shape = P.shape[:-1]
            return P.reshape(-1, 3), shape
        if Y is None or Z is None:
            raise InputError("give X, Y and Z, or one (N, 3) array")
        X, Y, Z = np.broadcast_arrays(_vec(X, "X"), _vec(Y, "Y"), _vec(Z, "Z"))
        return np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1), X.shape

    @staticmethod
    def _cov(C, k, n, name):
        C = _vec(C, name)
        if C.shape == (k, k):
            C = np.broadcast_to(C, (n, k, k))
        elif C.shape[-2:] == (k, k) and int(np.prod(C.shape[:-2])) == n:
            C = C.reshape(n, k, k)
        else:
            raise InputError(f"{name} must be ({k},{k}) or one ({k},{k}) matrix per point; got {C.shape}")
        if not np.allclose(C, np.swapaxes(C, 1, 2), rtol=1e-9, atol=1e-300):
            raise InputError(f"{name} must be symmetric")
        scale = np.maximum(np.abs(C).max(axis=(1, 2)), 1e-300)
        if np.any(np.linalg.eigvalsh(C).min(axis=1) < -1e-12 * scale):
            raise InputError(f"{name} is not positive semi-definite (a negative variance or a "
                             "correlation beyond +-1); check the matrix")
        return C

    # ------------------------------------------------------------------ state (JSON)
    def to_state(self) -> dict:
        """The sensor state (NGA 6.1: estimated metadata of this collection epoch) as a dict."""
        cr = self.corrections
        return {
            "model": _MODEL_NAME, "version": _STATE_VERSION,
            "frame": "local Cartesian map frame (X east, Y north, Z up, m)",
            "n_rows": self.n_rows, "n_cols": self.n_cols,
            "affine": [self._A[0, 0], self._A[0, 1], self._c[0], self._A[1, 0], self._A[1, 1], self._c[1]],
            "parameter_names": list(FRAME_PARAM_NAMES), "parameters": self._params.tolist(),
            "param_cov": self._param_cov.tolist(), "range_sigma": self.range_sigma,
            "distortion": {"k1": cr.k1, "k2": cr.k2, "k3": cr.k3, "p1": cr.p1, "p2": cr.p2},
            "refraction": cr.refraction, "image_unit": self.image_unit,
            "range_from_focal_plane": self.range_from_focal_plane,
        }

    @classmethod
    def from_state(cls, state) -> "FrameSensorModel":
        if isinstance(state, str):
            try:
                state = json.loads(state)
            except ValueError as exc:
                raise InputError(f"frame sensor state is not valid JSON ({exc}); re-save it with save_state") from None
        if not isinstance(state, dict) or state.get("model") != _MODEL_NAME:
            raise InputError(f"not a frame sensor state (expected model {_MODEL_NAME!r}); "
                             "load a file written by FrameSensorModel.save_state")
        if state.get("version") != _STATE_VERSION:
            raise InputError(f"frame sensor state version {state.get('version')} is not supported "
                             f"(this lidarcal reads version {_STATE_VERSION})")
        try:
            p = [float(v) for v in state["parameters"]]
            if len(p) != 9 or list(state.get("parameter_names", FRAME_PARAM_NAMES)) != list(FRAME_PARAM_NAMES):
                raise InputError("frame sensor state must list the 9 parameters " + ", ".join(FRAME_PARAM_NAMES))
            d = state.get("distortion", {})
            return cls(state["n_rows"], state["n_cols"], p[6], state["affine"], p[0:3], p[3:6], p[7:9],
                       k1=d.get("k1", 0.0), k2=d.get("k2", 0.0), k3=d.get("k3", 0.0),
                       p1=d.get("p1", 0.0), p2=d.get("p2", 0.0), refraction=state.get("refraction", "none"),
                       image_unit=state.get("image_unit", 1e-3),
                       range_from_focal_plane=state.get("range_from_focal_plane", True),
                       param_cov=state.get("param_cov"), range_sigma=state.get("range_sigma", 0.0))
        except KeyError as exc:
            raise InputError(f"frame sensor state lacks the field {exc}; re-save it with save_state") from None
        except (TypeError, ValueError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(f"frame sensor state has a malformed field ({exc}); re-save it with save_state") from None

    def save_state(self, path) -> Path:
        """Write :meth:`to_state` as JSON, atomically."""
        return atomic_write_json(path, self.to_state())

    @classmethod
    def load_state(cls, path) -> "FrameSensorModel":
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise InputError(f"cannot read frame sensor state {path}: {exc.strerror}; check the path") from None
        return cls.from_state(text)
