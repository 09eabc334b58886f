"""The quasi-rigorous bias model: Habib Eq. 8 design blocks and Eq. 13 reconstruction.

Written out in ``docs/conventions.md`` Section 2. Unknowns, in this order::

    dX, dY, dZ      lever-arm biases (m) in the laser frame (lateral-right, along-track, up)
    dw, dphi, dk    boresight pitch, roll, heading biases (rad)
    dr              range bias (m)
    dS              mirror-angle scale bias (unitless; the used angle is (1 + dS) * beta)

With ``c = cos k``, ``s = sin k``, ``Sb = S * beta``::

    dXG = c*dX - s*dY + s*z*dw + c*z*dphi - s*x*dk - c*sin(Sb)*dr + c*z*beta*dS
    dYG = s*dX + c*dY - c*z*dw + s*z*dphi + c*x*dk - s*sin(Sb)*dr + s*z*beta*dS
    dZG =                 dZ   -   x*dphi                  -   cos(Sb)*dr -   x*beta*dS

Biased coordinates = true coordinates + (dXG, dYG, dZG) + noise (Habib Eq. 7), where the
biases are errors of the parameters the system used (x_used = x_true + delta, Habib Eq. 5).
"""
from __future__ import annotations

import numpy as np

PARAM_NAMES = ("dX", "dY", "dZ", "dw", "dphi", "dk", "dr", "dS")
PARAM_UNITS = ("m", "m", "m", "rad", "rad", "rad", "m", "1")
ANGLE_PARAMS = ("dw", "dphi", "dk")
ARCSEC = np.pi / (180.0 * 3600.0)


def _geometry_arrays(geom_or_x, z=None, k=None, beta=None):
    if z is None:
        g = geom_or_x
        return (np.asarray(g.x, float), np.asarray(g.z, float), np.asarray(g.k, float),
                np.asarray(g.beta, float))
    return (np.asarray(geom_or_x, float), np.asarray(z, float), np.asarray(k, float),
            np.asarray(beta, float))


def design_matrix(x, z, k, beta, S: float = 1.0) -> np.ndarray:
    """Habib Eq. 8 (docs/conventions.md Section 2): the (N, 3, 8) blocks ``A(x, z, k, beta)``.

    ``A[i] @ delta`` is the ground displacement of point ``i`` caused by the biases ``delta``.
    """
    x = np.atleast_1d(np.asarray(x, float))
    z = np.atleast_1d(np.asarray(z, float))
    k = np.atleast_1d(np.asarray(k, float))
    beta = np.atleast_1d(np.asarray(beta, float))
    c, s = np.cos(k), np.sin(k)
    sb = S * beta
    sin_sb, cos_sb = np.sin(sb), np.cos(sb)
    A = np.zeros((x.size, 3, 8))
    A[:, 0, 0] = c
    A[:, 0, 1] = -s
    A[:, 0, 3] = s * z
    A[:, 0, 4] = c * z
    A[:, 0, 5] = -s * x
    A[:, 0, 6] = -c * sin_sb
    A[:, 0, 7] = c * z * beta
    A[:, 1, 0] = s
    A[:, 1, 1] = c
    A[:, 1, 3] = -c * z
    A[:, 1, 4] = s * z
    A[:, 1, 5] = c * x
    A[:, 1, 6] = -s * sin_sb
    A[:, 1, 7] = s * z * beta
    A[:, 2, 2] = 1.0
    A[:, 2, 4] = -x
    A[:, 2, 6] = -cos_sb
    A[:, 2, 7] = -x * beta
    return A


def correction(geom, delta, S: float = 1.0) -> np.ndarray:
    """The (N, 3) ground displacement ``A(x, z, k, beta) @ delta`` of Habib Eq. 8.

    ``geom`` is a :class:`lidarcal.trajectory.Geometry` (or anything with x, z, k, beta).
    ``delta`` (8,), or (N, 8) for one parameter vector per point (e.g. time-varying GNSS/INS
    attitude errors acting through the boresight columns). Computed without building the
    (N, 3, 8) array, so it streams through large files.
    """
    x, z, k, beta = _geometry_arrays(geom)
    d = np.asarray(delta, float)
    d = d.reshape(8) if d.ndim == 1 else d.reshape(-1, 8).T
    dX, dY, dZ, dw, dphi, dk, dr, dS = d
    sb = beta if S == 1.0 else S * beta          # 1.0 * beta is beta, bit for bit
    # the three body-frame components, term by term in the order of the formulas above
    # (in place: the same floating-point operations, fewer temporaries)
    lat = z * dphi                          # lat = dX + z dphi - sin(Sb) dr + z beta dS (along u)
    lat += dX
    tmp = np.sin(sb)
    tmp *= dr
    lat -= tmp
    np.multiply(z, beta, out=tmp)
    tmp *= dS
    lat += tmp
    along = z * dw                          # along = dY - z dw + x dk (flight direction)
    np.subtract(dY, along, out=along)
    np.multiply(x, dk, out=tmp)
    along += tmp
    up = x * dphi                           # up = dZ - x dphi - cos(Sb) dr - x beta dS
    np.subtract(dZ, up, out=up)
    np.cos(sb, out=tmp)
    tmp *= dr
    up -= tmp
    np.multiply(x, beta, out=tmp)
    tmp *= dS
    up -= tmp
    if is_full(geom):      # full attitude: body-frame displacement rotated by R_att (NGA Eq. 3)
        y = np.asarray(geom.y, float)
        lat = lat - y * dk
        up = up + y * dw
        L, D, U = _rotation_columns(geom.roll, geom.pitch, geom.heading)
        return (np.broadcast_to(lat, x.shape)[:, None] * L + np.broadcast_to(along, x.shape)[:, None] * D
                + np.broadcast_to(up, x.shape)[:, None] * U)
    c, s = _cos_sin(geom, k)
    out = np.empty((x.size, 3))
    np.multiply(c, lat, out=out[:, 0])
    np.multiply(s, along, out=tmp)
    out[:, 0] -= tmp
    np.multiply(s, lat, out=out[:, 1])
    np.multiply(c, along, out=tmp)
    out[:, 1] += tmp
    out[:, 2] = up
    return out


def _cos_sin(geom, k):
    """cos k, sin k: those :func:`lidarcal.trajectory.point_geometry` computed when ``geom`` is
    its (unchanged) output, else computed here."""
    cached = getattr(geom, "_cos_sin_k", None)
    if cached is not None and cached[0] is getattr(geom, "k", None):
        return cached[1], cached[2]
    return np.cos(k), np.sin(k)


def reconstruct(xyz, geom, delta, S: float = 1.0) -> np.ndarray:
    """Habib Eq. 13 (docs/conventions.md Section 2): ``X_corrected = X_biased - A(x, z, k, beta) @ delta``."""
    return np.asarray(xyz, float) - correction(geom, delta, S=S)


def to_display(name: str, value: float) -> float:
    """Value in report units: arc-seconds for the boresight angles, as stored otherwise."""
    return value / ARCSEC if name in ANGLE_PARAMS else value


# --- full-attitude (rigorous) mode ----------------------------------------------------------
# NGA.SIG.0004 Eq. 3 (docs/calibration.md, *Full-attitude mode*): X = P + R_att (R_bore r_laser
# + lever). Linearised in the biases, the displacement of a point is R_att times the same
# partials as Habib Eq. 8 written in the *laser (body) frame* (lateral-right, along, up): the
# quasi-rigorous model is this one with R_att replaced by a rotation about the vertical by the
# trajectory line's heading k (no roll, no pitch, no crab). With the recorded roll, pitch and
# heading, crab angles, pitch offsets and bank no longer enter as model error.

def _rotation_columns(roll, pitch, heading):
    """The three columns (lateral, along, up; each (N, 3) in E, N, Up) of :func:`body_to_map`."""
    r, p, h = (np.atleast_1d(np.asarray(v, float)) for v in (roll, pitch, heading))
    cr, sr, cp, sp, ch, sh = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(h), np.sin(h)
    # M_VER (platform -> NED) entries; the (lat, along, up) <-> (x, y, z) swap P is applied
    # on both sides: R[i, j] = s_i s_j M[pi(i), pi(j)], pi = (1, 0, 2), s = (1, 1, -1)
    m00, m01, m02 = ch * cp, ch * sp * sr - sh * cr, ch * sp * cr + sh * sr
    m10, m11, m12 = sh * cp, sh * sp * sr + ch * cr, sh * sp * cr - ch * sr
    m20, m21, m22 = -sp, cp * sr, cp * cr
    lat = np.column_stack([m11, m01, -m21])
    along = np.column_stack([m10, m00, -m20])
    up = np.column_stack([-m12, -m02, m22])
    return lat, along, up


def body_to_map(roll, pitch, heading) -> np.ndarray:
    """(N, 3, 3) rotations from the laser body frame (lateral-right, along, up) to the map
    frame (E, N, Up): ``P M_VER P`` with ``M_VER = rot_z(heading) rot_y(pitch) rot_x(roll)``
    (NGA Eq. 3, platform x forward, y right, z down; heading clockwise from grid north) and
    ``P`` the axis swap between both frames (its own inverse, and NED<->ENU)."""
    return np.stack(_rotation_columns(roll, pitch, heading), axis=2)


def body_blocks(x, y, z, beta, S: float = 1.0) -> np.ndarray:
    """(N, 3, 8) partials of the point in the laser body frame (lateral, along, up): Habib
    Eq. 8 with k = 0 plus the terms of an along-track offset ``y`` (a boresight rotation
    ``(dw, dphi, dk) x (x, y, z)``)."""
    x = np.atleast_1d(np.asarray(x, float))
    A = design_matrix(x, z, np.zeros_like(x), beta, S)
    y = np.broadcast_to(np.asarray(y, float), x.shape)
    A[:, 0, 5] = -y
    A[:, 2, 3] = y
    return A


def design_matrix_full(x, y, z, beta, roll, pitch, heading, S: float = 1.0) -> np.ndarray:
    """Full-attitude (rigorous) design blocks (N, 3, 8): ``R_att(roll, pitch, heading) @
    body_blocks(x, y, z, beta)`` with x, y, z the point in the body frame (NGA Eq. 3),
    written column by column (the body blocks are sparse)."""
    x = np.atleast_1d(np.asarray(x, float))
    z = np.atleast_1d(np.asarray(z, float))
    y = np.broadcast_to(np.asarray(y, float), x.shape)
    beta = np.atleast_1d(np.asarray(beta, float))
    L, D, U = _rotation_columns(roll, pitch, heading)
    sb = S * beta
    A = np.empty((x.size, 3, 8))
    A[:, :, 0] = L
    A[:, :, 1] = D
    A[:, :, 2] = U
    A[:, :, 3] = -z[:, None] * D + y[:, None] * U
    A[:, :, 4] = z[:, None] * L - x[:, None] * U
    A[:, :, 5] = -y[:, None] * L + x[:, None] * D
    A[:, :, 6] = -np.sin(sb)[:, None] * L - np.cos(sb)[:, None] * U
    A[:, :, 7] = beta[:, None] * A[:, :, 4]
    return A


def is_full(geom) -> bool:
    """True for a full-attitude geometry (:class:`lidarcal.calibration.attitude.AttitudeGeometry`)."""
    return getattr(geom, "roll", None) is not None


def design_blocks(geom, index=slice(None)) -> np.ndarray:
    """The design blocks of the points ``index`` of ``geom``: full attitude when the geometry
    carries it, else Habib Eq. 8."""
    if is_full(geom):
        return design_matrix_full(geom.x[index], geom.y[index], geom.z[index], geom.beta[index],
                                  geom.roll[index], geom.pitch[index], geom.heading[index])
    return design_matrix(geom.x[index], geom.z[index], geom.k[index], geom.beta[index])
