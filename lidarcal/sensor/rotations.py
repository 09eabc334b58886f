"""Rotation matrices of the NGA point-scanner sensor model (NGA Section 3, NGA Eq. 3).

Every matrix here is a *frame-to-frame transform* in the sense of NGA Eq. 3 and Appendix C
(Eq. C-1): ``v_to = M @ v_from`` maps the components of a vector in the "from" frame to its
components in the "to" frame. The elementary matrices are the *active* right-hand rotations

    rot_x(a) = [[1, 0, 0], [0, c, -s], [0, s, c]]
    rot_y(a) = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    rot_z(a) = [[c, -s, 0], [s, c, 0], [0, 0, 1]]

(``rot_z(a) @ x_hat`` turns x towards y). The "from" frame is the "to" frame rotated actively
by the angles, so the columns of a matrix are the "from" axes expressed in the "to" frame.
NGA Eq. 48-49 (``M_kappa M_phi M_omega``) is the *passive* (transposed) counterpart used by the
collinearity equations: ``opk_matrix(w, p, k) == (rot_x(w) @ rot_y(p) @ rot_z(k)).T``.

Shapes: every angle argument may be a scalar or an array of shape (N,); the result is (3, 3)
for scalars and (N, 3, 3) otherwise (angles broadcast against each other). Angles in radians.

Frames (NGA Section 3; docs/conventions.md Section 4):
  scanner (z along the laser) -> sensor (z nadir, x forward) -> gimbal -> platform
  (x forward, y right wing, z down) -> local vertical (N, E, down along gravity) ->
  ellipsoid tangential NED (down along the ellipsoid normal) -> ECEF.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "rot_x", "rot_y", "rot_z", "d_rot_x", "d_rot_y", "d_rot_z", "euler_zyx", "euler_zyx_angles",
    "euler_zyx_derivatives", "opk_matrix_derivatives", "m_sen", "m_gim", "m_pla",
    "m_ver", "m_ell",
    "m_ecef", "opk_matrix", "beam_direction", "scan_angles_from_direction", "NED_TO_ENU",
    "ned_to_enu", "enu_to_ned", "matmul", "matvec", "tmatvec",
]


def _cs(a):
    a = np.asarray(a, dtype=float)
    return np.cos(a), np.sin(a)


def _stack(rows):
    """Assemble a (3,3) or (...,3,3) matrix from nested rows of broadcastable arrays."""
    vals = [np.asarray(v, dtype=float) for row in rows for v in row]
    shape = np.broadcast_shapes(*[v.shape for v in vals])
    out = np.empty((3, 3) + shape)          # filled row by row, contiguous, then viewed
    for k, v in enumerate(vals):
        out[k // 3, k % 3] = v
    return np.moveaxis(out, (0, 1), (-2, -1))


def rot_x(a):
    """Active right-hand rotation by ``a`` about x (y turns towards z)."""
    c, s = _cs(a)
    o, z = np.ones_like(c), np.zeros_like(c)
    return _stack([[o, z, z], [z, c, -s], [z, s, c]])


def rot_y(a):
    """Active right-hand rotation by ``a`` about y (z turns towards x)."""
    c, s = _cs(a)
    o, z = np.ones_like(c), np.zeros_like(c)
    return _stack([[c, z, s], [z, o, z], [-s, z, c]])


def rot_z(a):
    """Active right-hand rotation by ``a`` about z (x turns towards y)."""
    c, s = _cs(a)
    o, z = np.ones_like(c), np.zeros_like(c)
    return _stack([[c, -s, z], [s, c, z], [z, z, o]])


def d_rot_x(a):
    """d rot_x(a) / da."""
    c, s = _cs(a)
    z = np.zeros_like(c)
    return _stack([[z, z, z], [z, -s, -c], [z, c, -s]])


def d_rot_y(a):
    """d rot_y(a) / da."""
    c, s = _cs(a)
    z = np.zeros_like(c)
    return _stack([[-s, z, c], [z, z, z], [-c, z, -s]])


def d_rot_z(a):
    """d rot_z(a) / da."""
    c, s = _cs(a)
    z = np.zeros_like(c)
    return _stack([[-s, -c, z], [c, -s, z], [z, z, z]])


def matmul(*ms):
    """Product of (3,3) / (N,3,3) matrices, broadcasting the leading axis."""
    out = ms[0]
    for m in ms[1:]:
        out = np.matmul(out, m)
    return out


def matvec(m, v):
    """``m @ v`` for (…,3,3) matrices and (…,3) vectors, broadcasting leading axes."""
    m = np.asarray(m, dtype=float)
    v = np.asarray(v, dtype=float)
    if m.ndim == 2:
        return v @ m.T
    return np.einsum("...ij,...j->...i", m, v)


def tmatvec(m, v):
    """``m.T @ v`` (the inverse rotation) for (…,3,3) matrices and (…,3) vectors."""
    m = np.asarray(m, dtype=float)
    v = np.asarray(v, dtype=float)
    if m.ndim == 2:
        return v @ m
    return np.einsum("...ji,...j->...i", m, v)


def euler_zyx(roll, pitch, yaw):
    """``rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)``: the aerospace roll-pitch-yaw DCM.

    Maps body components to reference components: the body is first rolled about its x axis,
    then pitched about the once-rotated y axis, then yawed about the twice-rotated z axis
    (intrinsic z-y'-x'' sequence seen from the reference frame). Positive roll lowers the
    body's +y axis (right wing down when z is down), positive pitch raises +x (nose up),
    positive yaw turns +x towards +y (north towards east in NED).
    """
    cr, sr = _cs(roll)
    cp, sp = _cs(pitch)
    cy, sy = _cs(yaw)
    return _stack([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                   [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                   [-sp, cp * sr, cp * cr]])


def euler_zyx_angles(m):
    """Inverse of :func:`euler_zyx`: (roll, pitch, yaw) of (…,3,3) rotation matrices.

    ``pitch = -asin(m[2,0])`` in [-pi/2, pi/2], ``roll = atan2(m[2,1], m[2,2])``,
    ``yaw = atan2(m[1,0], m[0,0])``; unique except at pitch = +-90 deg (gimbal lock).
    Use it to express another system's boresight matrix as NGA M_PLA angles.
    """
    m = np.asarray(m, dtype=float)
    pitch = -np.arcsin(np.clip(m[..., 2, 0], -1.0, 1.0))
    return np.arctan2(m[..., 2, 1], m[..., 2, 2]), pitch, np.arctan2(m[..., 1, 0], m[..., 0, 0])


def euler_zyx_derivatives(roll, pitch, yaw):
    """Analytic d/droll, d/dpitch, d/dyaw of :func:`euler_zyx`: three (..., 3, 3) arrays."""
    rz, ry, rx = rot_z(yaw), rot_y(pitch), rot_x(roll)
    return rz @ ry @ d_rot_x(roll), rz @ d_rot_y(pitch) @ rx, d_rot_z(yaw) @ ry @ rx


def m_ver(roll, pitch, heading):
    """NGA M_VER: platform frame -> local-vertical frame (IMU roll, pitch, heading).

    NGA Eq. 3 and Section 3.6. Platform axes x forward, y right wing, z down; local-vertical axes
    x north, y east, z down along gravity. ``M_VER = rot_z(heading) @ rot_y(pitch) @ rot_x(roll)``
    (active, order roll then pitch then heading), so that as NGA Section 3.6 defines the angles:
    heading is the horizontal angle from north to the platform x axis, positive north-to-east
    (clockwise seen from above); pitch is positive nose up; roll is positive right wing down.
    """
    return euler_zyx(roll, pitch, heading)


def m_pla(boresight_roll, boresight_pitch, boresight_yaw):
    """NGA M_PLA: gimbal frame -> platform frame (boresight / mounting angles).

    NGA Eq. 3 and Section 3.5. Decision (the seed gives no matrix): the same roll-pitch-yaw
    sequence as M_VER, ``rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)``: positive boresight roll turns
    the sensor's +y axis down (the nadir beam then points to the left of the platform, -y),
    positive pitch turns the sensor's +x up (the nadir beam points backward), positive yaw
    turns +x towards the right wing.
    """
    return euler_zyx(boresight_roll, boresight_pitch, boresight_yaw)


def m_gim(gimbal_roll, gimbal_pitch, gimbal_yaw):
    """NGA M_GIM: sensor frame -> gimbal frame (gimbal angles), NGA Eq. 3 and Section 3.4.

    Decision (the seed gives no matrix): the roll-pitch-yaw sequence of M_VER,
    ``rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)``; a single-axis roll-stabilised mount uses roll
    only. All zero gives the identity (sensor aligned with the gimbal).
    """
    return euler_zyx(gimbal_roll, gimbal_pitch, gimbal_yaw)


def m_sen(scan_across, scan_along=0.0):
    """NGA M_SEN: scanner frame -> sensor frame (scan angles of a point scanner).

    NGA Eq. 3 and Sections 3.2-3.3. The laser leaves along the scanner's +z axis, so its
    direction in the sensor frame (x forward, y right, z nadir) is ``M_SEN @ (0, 0, 1)``.
    Decision (the seed gives no matrix): ``M_SEN = rot_x(-scan_across) @ rot_y(scan_along)``,
    which gives the beam direction

        (sin(along), cos(along) sin(across), cos(along) cos(across)),

    so a positive across-track angle points the beam to the right of the sensor (+y, the LAS
    scan-angle sign: negative is left of nadir in the flight direction) and a positive
    along-track angle points it forward (+x). A single-axis (oscillating mirror or rotating
    polygon) scanner has ``scan_along = 0``; a Palmer / two-axis scanner uses both. Note the
    Habib/docs/conventions.md Section 1 angle ``beta = atan(x / z)`` has the opposite sign for a level
    platform (``beta = -scan_across``) because ``z`` is negative there.
    """
    return matmul(rot_x(-np.asarray(scan_across, dtype=float)), rot_y(scan_along))


def beam_direction(scan_across, scan_along=0.0):
    """Unit beam direction in the sensor frame, ``M_SEN @ (0, 0, 1)`` (see :func:`m_sen`)."""
    cx, sx = _cs(scan_across)
    cy, sy = _cs(scan_along)
    return np.stack(np.broadcast_arrays(sy, cy * sx, cy * cx), axis=-1)


def scan_angles_from_direction(d):
    """Inverse of :func:`beam_direction`: (across, along) from (…,3) sensor-frame directions.

    ``across = atan2(d_y, d_z)``, ``along = atan2(d_x, hypot(d_y, d_z))``; exact for any
    direction with ``d_z > 0`` (below the sensor's horizontal plane). The direction need not be
    normalised.
    """
    d = np.asarray(d, dtype=float)
    across = np.arctan2(d[..., 1], d[..., 2])
    along = np.arctan2(d[..., 0], np.hypot(d[..., 1], d[..., 2]))
    return across, along


def m_ell(xi=0.0, eta=0.0):
    """NGA M_ELL: local-vertical frame -> ellipsoid-tangential NED (deflection of the vertical).

    NGA Eq. 3 and Section 3.7. ``xi`` is the north-south and ``eta`` the east-west component of
    the deflection of the vertical, in the usual geodetic sign (astronomic minus geodetic:
    ``xi = Phi - phi``, ``eta = (Lambda - lambda) cos(phi)``), radians. The gravity "down" axis
    then has NED components ``(-xi, -eta, 1)`` to first order. Decision (the seed gives no
    matrix): ``M_ELL = rot_y(-xi) @ rot_x(eta)``, exact as a rotation and carrying the local
    vertical z axis to ``(-sin xi cos eta, -sin eta, cos xi cos eta)``. Both zero (no geoid
    information) gives the identity.
    """
    return matmul(rot_y(-np.asarray(xi, dtype=float)), rot_x(eta))


def m_ecef(lat, lon):
    """NGA M_ECEF: NED at geodetic (lat, lon) -> ECEF, NGA Eq. 3 and Sections 3.7-3.8.

    Columns are the north, east and down unit vectors in ECEF (lat, lon geodetic, radians):
    N = (-sin(lat) cos(lon), -sin(lat) sin(lon), cos(lat)), E = (-sin(lon), cos(lon), 0),
    D = (-cos(lat) cos(lon), -cos(lat) sin(lon), -sin(lat)). Equivalently
    ``rot_z(lon) @ rot_y(-lat - pi/2)``.
    """
    cp, sp = _cs(lat)
    cl, sl = _cs(lon)
    z = np.zeros_like(cp * cl)
    return _stack([[-sp * cl, -sl, -cp * cl],
                   [-sp * sl, cl, -cp * sl],
                   [cp, z, -sp]])


def opk_matrix(omega, phi, kappa):
    """NGA Eq. 48-49: ``M = M_kappa M_phi M_omega`` (passive), ground -> sensor for collinearity.

    The NGA factors are transposed elementary rotations (``M_kappa = rot_z(kappa).T`` etc.), so
    ``M = (rot_x(omega) @ rot_y(phi) @ rot_z(kappa)).T``.
    """
    return np.swapaxes(matmul(rot_x(omega), rot_y(phi), rot_z(kappa)), -1, -2)


def opk_matrix_derivatives(omega, phi, kappa):
    """Analytic d/domega, d/dphi, d/dkappa of :func:`opk_matrix`: three (..., 3, 3) arrays."""
    t = lambda m: np.swapaxes(m, -1, -2)  # noqa: E731
    mw, mp, mk = t(rot_x(omega)), t(rot_y(phi)), t(rot_z(kappa))
    return (mk @ mp @ t(d_rot_x(omega)), mk @ t(d_rot_y(phi)) @ mw, t(d_rot_z(kappa)) @ mp @ mw)


#: NED components -> ENU components (a symmetric permutation with a sign; its own inverse).
NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def ned_to_enu(v):
    """(…,3) NED components -> ENU components: (n, e, d) -> (e, n, -d)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def enu_to_ned(v):
    """(…,3) ENU components -> NED components: (e, n, u) -> (n, e, -u)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)
