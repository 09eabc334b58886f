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
    c, s = np.cos(k), np.sin(k)
    sb = S * beta
    lat = dX + z * dphi - np.sin(sb) * dr + z * beta * dS       # along u (lateral)
    along = dY - z * dw + x * dk                                  # along d (flight direction)
    up = dZ - x * dphi - np.cos(sb) * dr - x * beta * dS
    out = np.empty((x.size, 3))
    out[:, 0] = c * lat - s * along
    out[:, 1] = s * lat + c * along
    out[:, 2] = up
    return out


def reconstruct(xyz, geom, delta, S: float = 1.0) -> np.ndarray:
    """Habib Eq. 13 (docs/conventions.md Section 2): ``X_corrected = X_biased - A(x, z, k, beta) @ delta``."""
    return np.asarray(xyz, float) - correction(geom, delta, S=S)


def to_display(name: str, value: float) -> float:
    """Value in report units: arc-seconds for the boresight angles, as stored otherwise."""
    return value / ARCSEC if name in ANGLE_PARAMS else value
